"""Lean online EKF equals the filterpy filter; single-state dynamics fast paths equal the vectorised ones."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig, initial_prior, run_filter
from oipp_est.ekf_online import OnlineEKF, run_online
from oipp_est.types import DT, DataError
from tests.synth import drag_throw

FIELDS = ("x", "P", "x_prior", "P_prior", "F", "innovation", "S")


def _state(rng):
    return np.concatenate([rng.normal(0, 1, 3), rng.normal(0, 4, 3), [rng.uniform(0, 0.5)], rng.normal(0, 0.2, 3)])


def _throws(rng):
    """Throws of the filter's own model with noise, and each kind of glitch."""
    out = {}
    for name, kd, lift in (("plain", 0.2, (0.0, 0.0, 0.0)), ("lift", 0.1, (0.05, -0.1, 0.02))):
        out[name] = drag_throw(kd, n=110, lift=lift).noisy(0.002, rng)
    t, z = out["plain"]
    z_missing = z.copy()
    z_missing[[5, 12, 13, 60]] = np.nan
    out["missing"] = (t, z_missing)
    keep = np.r_[0:20, 24:50, 57:t.size]  # gaps of 4 and 7 frames: RK4 substeps
    out["gaps"] = (t[keep], z[keep])
    z_out = z.copy()
    z_out[[30, 45]] += np.array([[0.0, 0.4, 0.0], [0.3, 0.0, -0.2]])
    out["outliers"] = (t, z_out)
    z_jump = z.copy()
    z_jump[50:] += np.array([0.0, 1.0, 0.0])  # persists: gated max_rejects times, then re-locked
    out["relock"] = (t, z_jump)
    jitter = t + rng.uniform(-0.3, 0.3, t.size) * DT  # irregular stamps: a new substep length each sample
    out["jitter"] = (jitter, z)
    return out


def _assert_runs_equal(ref, lean, where):
    for field in FIELDS:
        a, b = getattr(ref, field), getattr(lean, field)
        assert a.shape == b.shape, (where, field)
        assert np.allclose(a, b, atol=1e-9, rtol=0, equal_nan=True), (where, field, np.nanmax(np.abs(a - b)))
    assert np.array_equal(ref.accepted, lean.accepted), where
    assert np.allclose(ref.nis, lean.nis, atol=1e-9, rtol=1e-12, equal_nan=True), where


@pytest.mark.parametrize("preset", ["real", "sim"])
def test_online_equals_run_filter_with_gaps_missing_frames_and_outliers(rng, preset):
    cfg = EKFConfig.preset(preset)
    for name, (t, z) in _throws(rng).items():
        ref = run_filter(t, z, cfg)
        _assert_runs_equal(ref, run_online(t, z, cfg), f"{preset}/{name}")
        if name == "relock":
            k = cfg.max_rejects
            assert not ref.accepted[50 : 50 + k].any() and ref.accepted[50 + k]
        if name == "outliers":
            assert not ref.accepted[[30, 45]].any()
        if name == "missing":
            assert np.isnan(ref.nis[[5, 12, 13, 60]]).all()


def test_online_equals_run_filter_with_an_explicit_prior(rng):
    t, z = _throws(rng)["lift"]
    x0, P0 = initial_prior(z[0], EKFConfig())
    x0[dyn.VEL] = [3.0, 0.5, 3.5]
    P0 = P0 * 0.5
    _assert_runs_equal(run_filter(t, z, prior=(x0, P0)), run_online(t, z, prior=(x0, P0)), "prior")


def test_step_outputs_equal_the_filter_outputs(rng):
    t, z = _throws(rng)["missing"]
    s_ref, cov_ref = run_filter(t, z).outputs()
    kf = OnlineEKF()
    for k in range(t.size):
        post = kf.step(t[k], z[k])
        assert post.t == t[k] and post.s.shape == (9,) and post.cov.shape == (9, 9)
        assert np.allclose(post.s, s_ref[k], atol=1e-9, rtol=0)
        assert np.allclose(post.cov, cov_ref[k], atol=1e-9, rtol=0)
    assert kf.steps == t.size


def test_reset_starts_a_new_throw(rng):
    throws = _throws(rng)
    (t1, z1), (t2, z2) = throws["plain"], throws["lift"]
    kf = OnlineEKF()
    for tk, zk in zip(t1, z1, strict=True):
        kf.step(tk, zk)
    kf.reset()
    ref = run_filter(t2, z2)
    for k in range(t2.size):
        post = kf.step(t2[k], z2[k])
    assert np.allclose(post.x, ref.x[-1], atol=1e-9, rtol=0)


def test_single_state_dynamics_fast_paths_equal_the_vectorised_ones(rng):
    states = [_state(rng) for _ in range(20)]
    at_rest = np.zeros(dyn.AUG_DIM)
    at_rest[dyn.DRAG] = 0.3
    for x in [*states, at_rest]:
        for h in (DT, 0.5 * DT, 0.05):
            nxt, F = dyn.rk4_step_jacobian(x, h)
            nxt1, F1 = dyn.rk4_step_jacobian_single(x, h)
            assert np.allclose(nxt1, nxt, atol=1e-12, rtol=1e-12)
            assert np.allclose(F1, F, atol=1e-12, rtol=1e-12)
        s, J = dyn.output_state(x)
        s1, J1 = dyn.output_state_single(x)
        assert np.allclose(s1, s, atol=1e-12, rtol=1e-12) and np.allclose(J1, J, atol=1e-12, rtol=1e-12)
    with pytest.raises(ValueError, match="length 10"):
        dyn.rk4_step_jacobian_single(np.zeros(9), DT)


def test_bad_input_raises():
    kf = OnlineEKF()
    with pytest.raises(DataError, match="first measurement"):
        kf.step(0.0, np.full(3, np.nan))
    with pytest.raises(DataError, match=r"shape \(3,\)"):
        kf.step(0.0, np.zeros(2))
    kf.step(0.0, np.zeros(3))
    kf.step(DT, np.zeros(3))
    with pytest.raises(DataError, match="step 2: time"):
        kf.step(DT, np.zeros(3))
    with pytest.raises(DataError, match="strictly increasing"):
        run_online(np.array([0.0, DT, DT]), np.zeros((3, 3)))


def test_revise_gives_the_posterior_of_the_sample_in_the_first_place(rng):
    """A frame stepped as missing (at another stamp), then revised with its sample: every posterior
    from then on is that of the filter that had the sample in time, to the bit (an outlier and a
    re-lock included)."""
    for name in ("outliers", "relock"):
        t, z = _throws(rng)[name]
        ref, kf = OnlineEKF(), OnlineEKF()
        revised = {}
        for k in range(t.size):
            expected = ref.step(t[k], z[k])
            if k in (3, 30, 31, 52, 70):
                kf.step(t[k] + 0.2 * DT, np.full(3, np.nan))
                got = revised[k] = kf.revise(t[k], z[k])
            else:
                got = kf.step(t[k], z[k])
            for field in ("s", "cov", "x", "P", "innovation", "S"):
                np.testing.assert_array_equal(getattr(got, field), getattr(expected, field), err_msg=f"{name} {k}")
            assert (got.accepted, got.t) == (expected.accepted, expected.t)
            assert got.nis == expected.nis or (np.isnan(got.nis) and np.isnan(expected.nis))
            assert (kf.steps, kf.rejects) == (ref.steps, ref.rejects)
        gated = {"outliers": 30, "relock": 52}[name]  # the outlier / the jump, rejected by the gate
        assert not revised[gated].accepted and revised[70].accepted


def test_revise_refuses_what_it_cannot_revise(rng):
    t, z = _throws(rng)["plain"]
    kf = OnlineEKF()
    kf.step(t[0], z[0])
    with pytest.raises(DataError, match="only a step after the first"):
        kf.revise(t[0], z[0])
    kf.step(t[1], z[1])
    before = kf.x.copy()
    with pytest.raises(DataError, match=r"after .* s expected"):
        kf.revise(t[0], z[1])  # not after the step before the last
    with pytest.raises(DataError, match="shape"):
        kf.revise(t[1], z[1, :2])
    np.testing.assert_array_equal(kf.x, before)  # unchanged
    assert kf.steps == 2
