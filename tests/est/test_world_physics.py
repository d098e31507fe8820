"""World simulator physics: closed forms, terminal velocity, Magnus rule, yaw symmetry, RK4 order."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from oipp_est.types import GRAVITY
from oipp_est.world.aero import ForceParams, PreparedParams, aero_terms
from oipp_est.world.catalogue import ObjectSpec, get_spec
from oipp_est.world.integrate import IntegratorConfig, integrate
from oipp_est.world.sampler import ThrowConfig, sample_throws

STILL = ThrowConfig(gust_std=0.0)


def _flight(spec: ObjectSpec, n: int, seed: int, throw: ThrowConfig = STILL, config: IntegratorConfig | None = None):
    y0, par = sample_throws(spec, n, np.random.default_rng(seed), throw)
    return y0, par, integrate(y0, par, config or IntegratorConfig())


def test_vacuum_flight_is_the_closed_form_parabola():
    y0, _, fb = _flight(get_spec("boomerang"), 4, 0, replace(STILL, air_density=0.0))
    t = np.arange(fb.pv.shape[1]) * fb.half_dt
    for i in range(4):
        n = fb.n_half[i]
        expected = y0[i, :3] + np.outer(t[:n], y0[i, 3:6]) + 0.5 * np.outer(t[:n] ** 2, GRAVITY)
        np.testing.assert_allclose(fb.pv[i, :n, :3], expected, atol=1e-10)
        np.testing.assert_allclose(fb.pv[i, :n, 3:6], y0[i, 3:6] + np.outer(t[:n], GRAVITY), atol=1e-10)
        np.testing.assert_allclose(fb.acc[i, : (n + 1) // 2], np.tile(GRAVITY, ((n + 1) // 2, 1)), atol=1e-12)


def test_drag_only_flight_reaches_terminal_velocity_and_loses_energy():
    spec = ObjectSpec("drop", "drag", "test", mass=0.005, area=0.0028, length=0.07, cd0=0.6,
                      speed=(3.0, 3.0), elevation=(90.0, 90.0))
    throw = replace(STILL, release_height=(30.0, 30.0))
    _, par, fb = _flight(spec, 1, 0, throw, IntegratorConfig(max_time=4.5))
    v_terminal = np.sqrt(9.81 / (par.k[0] * spec.cd0))
    v = fb.pv[0, : fb.n_half[0], 3:6]
    assert np.linalg.norm(v[-1]) == pytest.approx(v_terminal, rel=1e-4)
    np.testing.assert_allclose(v[:, :2], 0.0, atol=1e-12)
    energy = 0.5 * (v**2).sum(axis=1) + 9.81 * fb.pv[0, : fb.n_half[0], 2]
    assert (np.diff(energy) < 0).all()


def _prepared(**changes) -> PreparedParams:
    spec = get_spec("ball")
    _, par = sample_throws(spec, 1, np.random.default_rng(0), STILL)
    return PreparedParams.of(replace(par, heading=np.zeros(1), **changes))


def _state(v: tuple[float, float, float]) -> np.ndarray:
    y = np.zeros((9, 1))
    y[3:6, 0] = v
    return y


def test_magnus_force_follows_the_right_hand_rule():
    # spin about +z (counter-clockwise seen from above), flight along +x: w x v along +y
    prep = _prepared(spin0=np.array([[0.0, 0.0, 40.0]]))
    terms = aero_terms(0.0, _state((6.0, 0.0, 0.0)), prep, None)
    magnus = terms["magnus"][:, 0]
    assert magnus[1] > 0 and abs(magnus[0]) < 1e-12 and abs(magnus[2]) < 1e-12
    # backspin (axis -left = -y for a throw along +x) lifts
    prep = _prepared(spin0=np.array([[0.0, -40.0, 0.0]]))
    assert aero_terms(0.0, _state((6.0, 0.0, 0.0)), prep, None)["magnus"][2, 0] > 0
    # the Magnus coefficient grows with the spin parameter and saturates below its maximum
    mags = []
    for w in (5.0, 20.0, 80.0, 400.0):
        prep = _prepared(spin0=np.array([[0.0, 0.0, w]]))
        mags.append(aero_terms(0.0, _state((6.0, 0.0, 0.0)), prep, None)["magnus"][1, 0])
    assert np.all(np.diff(mags) > 0)
    par = prep.params
    assert mags[-1] < par.k[0] * 36.0 * par.magnus_max[0]


def test_sidespin_curves_the_flight_to_the_left():
    spec = replace(get_spec("spin_ball"), spin_axis=(0.0, 0.0, 1.0), spin_axis_spread=0.0)
    throw = replace(STILL, heading_spread=0.0)
    y0, _, fb = _flight(spec, 3, 1, throw)
    for i in range(3):
        end = fb.pv[i, fb.n_half[i] - 1, :3]
        assert end[1] - y0[i, 1] > 0.05


def test_lift_is_perpendicular_to_the_relative_velocity():
    spec = get_spec("frisbee")
    _, par = sample_throws(spec, 5, np.random.default_rng(3), STILL)
    prep = PreparedParams.of(par)
    y = np.zeros((9, 5))
    y[3:6] = np.random.default_rng(4).normal(size=(3, 5)) * 5.0
    y[6] = 0.3
    terms = aero_terms(0.2, y, prep, None)
    dots = np.einsum("ib,ib->b", terms["lift"], y[3:6])
    np.testing.assert_allclose(dots, 0.0, atol=1e-9)


def _yawed(y0: np.ndarray, par: ForceParams, yaw: float) -> tuple[np.ndarray, ForceParams]:
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    y1 = y0.copy()
    y1[:, 3:6] = y0[:, 3:6] @ rot.T
    return y1, replace(par, heading=par.heading + yaw, spin0=par.spin0 @ rot.T)


@pytest.mark.parametrize("name", ["boomerang", "spin_ball", "big_sized_plane"])
def test_yawed_throw_gives_the_yawed_trajectory(name):
    y0, par = sample_throws(get_spec(name), 3, np.random.default_rng(5), STILL)
    yaw = np.deg2rad(37.0)
    y1, par1 = _yawed(y0, par, yaw)
    a = integrate(y0, par, IntegratorConfig())
    b = integrate(y1, par1, IntegratorConfig())
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(a.n_half, b.n_half)
    rel = a.pv[:, :, :3] - y0[:, None, :3]
    np.testing.assert_allclose(b.pv[:, :, :3] - y0[:, None, :3], rel @ rot.T, atol=1e-9)


@pytest.mark.parametrize("name", ["carpet", "boomerang"])
def test_rk4_error_falls_16x_when_the_step_halves(name):
    y0, par = sample_throws(get_spec(name), 1, np.random.default_rng(1), STILL)
    runs = {s: integrate(y0, par, IntegratorConfig(substeps=s)).pv[0] for s in (5, 10, 40)}
    n = min(len(r) for r in runs.values()) - 2
    e_coarse = np.abs(runs[5][:n] - runs[40][:n]).max()
    e_fine = np.abs(runs[10][:n] - runs[40][:n]).max()
    assert 13.0 < e_coarse / e_fine < 19.0


def test_gusty_air_changes_light_objects_more_than_dense_ones():
    still, gusty = {}, {}
    for name in ("sand_can", "shuttlecock"):
        from oipp_est.world.simulation import WorldConfig, simulate_truth
        for store, std in ((still, 0.0), (gusty, 0.5)):
            cfg = WorldConfig(throw=replace(ThrowConfig(), gust_std=std))
            tr = simulate_truth([name], 5, 2, cfg)
            store[name] = np.array([tr.truth(i)[1][-1] for i in range(5)])
    shift = {n: np.abs(gusty[n][:, :2] - still[n][:, :2]).mean() for n in still}
    assert shift["shuttlecock"] > 3 * shift["sand_can"]


def test_integrator_rejects_steps_over_one_millisecond_and_bad_shapes():
    with pytest.raises(ValueError, match="1 ms"):
        IntegratorConfig(substeps=2)
    y0, par = sample_throws(get_spec("ball"), 2, np.random.default_rng(0), STILL)
    with pytest.raises(ValueError, match="y0"):
        integrate(y0[:1], par, IntegratorConfig())
