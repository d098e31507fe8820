"""EKF-physics: rollout to the plane, covariance, filter-fed predictions."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est.baselines.physics import (
    PhysicsConfig,
    PhysicsPredictor,
    clip_parameters,
    rollout_single,
    rollout_to_plane,
)
from oipp_est.dynamics import rk4_step_jacobian
from oipp_est.ekf import EKFConfig, observe, process_noise, run_filter
from oipp_est.impact import path_impact
from tests.synth import P0, PLANE, V0, drag_throw, parabola, parabola_impact


def test_rollout_of_exact_ballistic_state_within_1mm():
    x = np.concatenate([P0, V0, [0.0], np.zeros(3)])[None]
    batch = rollout_to_plane(x, None, PLANE, PhysicsConfig())
    truth, t_hit = parabola_impact()
    assert np.linalg.norm(batch.points[0] - truth) < 1e-3
    assert batch.time_to_impact[0] == pytest.approx(t_hit, abs=1e-4)


def test_rollout_matches_sampled_drag_path():
    kd, lift = 0.4, (0.0, 0.0, 0.1)
    t, p, *_ = drag_throw(kd, n=200, lift=lift)
    truth = path_impact(t, p, PLANE)
    x = np.concatenate([P0, V0, [kd], lift])[None]
    batch = rollout_to_plane(x, None, PLANE, PhysicsConfig())
    assert np.linalg.norm(batch.points[0] - truth.point) < 1e-9


def test_pure_parabola_through_the_filter_within_1mm():
    cfg = EKFConfig(init_drag=0.0)
    obs = observe(parabola().trajectory(), cfg)
    truth, _ = parabola_impact()
    pred = PhysicsPredictor(PhysicsConfig(ekf=cfg))
    for end in (60, 90):
        assert np.linalg.norm(pred.predict(obs, end, PLANE).point - truth) < 1e-3


def test_drag_throw_beats_a_parabola(rng):
    flight = drag_throw(0.3)
    noisy = flight.trajectory(noise=0.001, rng=rng)
    truth = path_impact(flight.t, flight.p, PLANE)
    cfg = EKFConfig(init_drag_std=0.3, accel_std=0.5, timing_std=0.0)  # a prior wide enough for k_d = 0.3
    obs = observe(noisy, cfg)
    end = truth.index - 30
    est = PhysicsPredictor(PhysicsConfig(ekf=cfg)).predict(obs, end, PLANE)
    ballistic = rollout_to_plane(np.concatenate([obs.states[end, :6], np.zeros(4)])[None], None, PLANE,
                                 PhysicsConfig())
    err = np.linalg.norm(est.point - truth.point)
    assert err < 0.02
    assert err < 0.5 * np.linalg.norm(ballistic.points[0] - truth.point)


def test_covariance_is_psd_and_shrinks_towards_impact(rng):
    flight = drag_throw(0.2)
    obs = observe(flight.trajectory(noise=0.002, rng=rng))
    truth = path_impact(flight.t, flight.p, PLANE)
    batch = PhysicsPredictor().predict_many([(obs, truth.index - k) for k in (60, 30, 5)], PLANE)
    assert batch.cov.shape == (3, 2, 2)
    for c in batch.cov:
        assert np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
    traces = np.trace(batch.cov, axis1=1, axis2=2)
    assert traces[0] > traces[1] > traces[2]


def test_many_equals_single_and_state_below_plane(rng):
    obs = observe(drag_throw(0.2).trajectory(noise=0.002, rng=rng))
    pred = PhysicsPredictor()
    batch = pred.predict_many([(obs, 40), (obs, 70)], PLANE)
    assert np.allclose(batch.points[1], pred.predict(obs, 70, PLANE).point, atol=1e-9)
    low = rollout_to_plane(np.array([[1.0, 2.0, 0.2, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]]), None, PLANE,
                           PhysicsConfig())
    assert np.allclose(low.points[0], [1.0, 2.0, PLANE]) and low.time_to_impact[0] == 0.0
    with pytest.raises(IndexError):
        pred.predict(obs, obs.t.size + 3, PLANE)


def _assert_single_equals_batched(x, P, config, plane=PLANE):
    """rollout_single of one state equals the batched rollout of that state alone, bit for bit."""
    batch = rollout_to_plane(x[None], None if P is None else P[None], plane, config)
    point, tti, cov = rollout_single(x, P, plane, config)
    np.testing.assert_array_equal(point, batch.points[0])
    assert tti == batch.time_to_impact[0]
    if P is None:
        assert cov is None
    else:
        assert cov.shape == (2, 2)
        np.testing.assert_array_equal(cov, batch.cov[0])  # NaN where the batch's is NaN
    return point, tti, cov


def _forward_impact_covariance(x, P, plane, config):
    """The impact covariance by the forward recursion P <- F P F^T + Q on 10 x 10 (the reference)."""
    Q = process_noise(config.ekf, config.step)
    cur = clip_parameters(x[None], config)
    if cur[0, 2] <= plane:  # at or below the plane already: no crossing to map to
        return np.full((2, 2), np.nan)
    for _ in range(int(np.ceil(config.horizon / config.step))):
        nxt, F = rk4_step_jacobian(cur, config.step)
        P = F[0] @ P @ F[0].T + Q
        if nxt[0, 2] <= plane:
            G = np.hstack([np.eye(2), -nxt[0, 3:5, None] / nxt[0, 5]])
            return G @ P[:3, :3] @ G.T
        cur = nxt
    return np.full((2, 2), np.nan)


def test_backward_impact_covariance_equals_the_forward_recursion(rng):
    """The two-row backward pass gives the forward G P_N G^T (round-off only), batched and single."""
    config, runs = _filtered_throws(rng, n_throws=2)
    checked = 0
    for run in runs:
        for k in range(0, run.x.shape[0], 9):
            x, P = run.x[k], run.P[k]
            ref = _forward_impact_covariance(x, P, PLANE, config)
            if not np.isfinite(ref).all():
                continue
            batch = rollout_to_plane(x[None], P[None], PLANE, config).cov[0]
            np.testing.assert_allclose(batch, ref, rtol=1e-10, atol=1e-15)
            checked += 1
    assert checked >= 10


def _filtered_throws(rng, n_throws=3):
    """Filter runs of a few noisy drag-plus-lift throws (every tick, the first at rest included)."""
    cfg = EKFConfig.preset("sim")
    runs = []
    for kd, lift in zip((0.1, 0.3, 0.0), ((0.0, 0.05, 0.1), (0.05, -0.05, 0.0), (0.0, 0.0, 0.0)), strict=True):
        v0 = V0 + rng.uniform(-0.5, 0.5, 3)
        runs.append(run_filter(*drag_throw(kd, n=130, v0=v0, lift=lift).noisy(0.002, rng), cfg))
    return PhysicsConfig(ekf=cfg), runs[:n_throws]


@pytest.mark.slow  # the quick run checks chosen ticks: the clipping and plane cases below
def test_single_rollout_equals_batched_over_every_tick(rng):
    config, runs = _filtered_throws(rng)
    n_below = 0
    for run in runs:
        assert np.all(run.x[0, 3:6] == 0.0)  # the first tick rolls out from rest
        for x, P in zip(run.x, run.P, strict=True):
            _, tti, cov = _assert_single_equals_batched(x, P, config)
            _assert_single_equals_batched(x, None, config)
            if tti == 0.0:
                n_below += 1
                assert np.isnan(cov).all()
            else:
                assert np.isfinite(cov).all()
    assert n_below > 0  # the last ticks of each throw are below the plane


def test_single_rollout_clipping_horizon_and_plane_cases(rng):
    config, runs = _filtered_throws(rng, 1)
    x, P = runs[0].x[40], runs[0].P[40]
    for kd in (-5.0, 50.0, np.inf):  # clipped to [0, max_drag]
        xc = x.copy()
        xc[6] = kd
        _assert_single_equals_batched(xc, P, config)
    xc = x.copy()
    xc[7:10] = (30.0, -20.0, 5.0)  # lift norm clipped to max_lift
    _assert_single_equals_batched(xc, P, config)
    low = np.array([1.0, 2.0, 0.2, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0])
    point, tti, cov = _assert_single_equals_batched(low, P, config)
    assert np.allclose(point, [1.0, 2.0, PLANE]) and tti == 0.0 and np.isnan(cov).all()
    # parabola fallback past the horizon: the steps the batch takes to cross, then a horizon just
    # short of them (fallback, cov NaN) and just long enough (crossing, cov finite)
    _, tti, _ = _assert_single_equals_batched(x, P, config)
    steps = int(np.ceil(tti / config.step))  # the crossing is in step number `steps` (1-based)
    for extra, finite in ((-1.5, False), (-0.5, True)):
        short = PhysicsConfig(ekf=config.ekf, horizon=(steps + extra) * config.step)
        _, _, cov = _assert_single_equals_batched(x, P, short)
        assert np.isfinite(cov).all() == finite
    high = np.array([0.0, 0.0, 50.0, 1.0, 0.5, 2.0, 0.1, 0.0, 0.0, 0.0])  # > 3 s to fall
    _, _, cov = _assert_single_equals_batched(high, P, config)
    assert np.isnan(cov).all()


def test_predict_state_equals_predict(rng):
    obs = observe(drag_throw(0.2).trajectory(noise=0.002, rng=rng))
    pred = PhysicsPredictor()
    for end in (10, 50, 90):
        ref = pred.predict(obs, end, PLANE)
        x, P = pred.filtered_states([(obs, end)])
        est = pred.predict_state(x[0], P[0], PLANE)
        np.testing.assert_allclose(est.point, ref.point, rtol=0, atol=1e-9)
        np.testing.assert_allclose(est.cov, ref.cov, rtol=0, atol=1e-9)
        assert est.time_to_impact == pytest.approx(ref.time_to_impact, abs=1e-9)
    assert pred.predict_state(x[0], None, PLANE).cov is None
    with pytest.raises(ValueError):
        rollout_single(np.zeros(6), None, PLANE, pred.config)


def test_the_online_form_without_covariance_gives_the_same_point_and_time():
    from oipp_est.baselines.physics import PhysicsPredictor
    from oipp_est.ekf_online import OnlineEKF
    from oipp_est.online import PhysicsOnline

    pred = PhysicsPredictor()
    flight = drag_throw(0.05, lift=np.array([0.0, 0.04, 0.02]))
    with_cov, point_only = PhysicsOnline(pred), PhysicsOnline(pred, covariance=False)
    ekf = OnlineEKF(pred.config.ekf)
    for ti, z in zip(flight.t, flight.p, strict=True):
        post = ekf.step(ti, z)
        with_cov.update(ti, z, post)
        point_only.update(ti, z, post)
        a, b = with_cov.predict(PLANE), point_only.predict(PLANE)
        np.testing.assert_array_equal(a.point, b.point)
        assert a.time_to_impact == b.time_to_impact and a.cov is not None and b.cov is None
