"""Side drift: the offset by hand, the rollouts with it, and its fit on banking and steady worlds."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_ctrl import registry
from oipp_est.baselines.physics import (
    DRIFT_NAME,
    PhysicsConfig,
    PhysicsPredictor,
    clip_parameters,
    rollout_single,
    rollout_to_plane,
)
from oipp_est.drift import (
    drift_feature,
    fit_side_drift,
    forecast_deviations,
    side_drift_offset,
    side_drift_offset_single,
)
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.impact import trajectory_impact
from oipp_est.types import DT, GRAVITY, Dataset, Trajectory

PLANE = 0.63


def test_the_offset_by_hand():
    x = np.zeros((4, 10))
    x[:, 3:6] = [[3.0, 0.0, -1.0], [0.0, 2.0, 1.0], [3.0, 0.0, 0.0], [0.0, 0.0, -4.0]]
    x[:, 7:10] = [[0.0, 0.1, 0.0], [0.3, 0.0, 0.4], [0.0, 0.1, 0.0], [0.1, 0.0, 0.0]]
    tau = np.array([0.5, 0.2, np.nan, 0.3])
    np.testing.assert_allclose(drift_feature(x[:2], tau[:2]), [0.1 * 10.0 * 0.25, 0.5 * 5.0 * 0.04])
    off = side_drift_offset(x, tau, 2.0)
    # moving +x the left is +y; moving +y the left is -x; no time or no horizontal speed: no offset
    np.testing.assert_allclose(off, [[0.0, 2.0 * 0.25], [-2.0 * 0.1, 0.0], [0.0, 0.0], [0.0, 0.0]])


def _states(rng, n=6):
    x = np.zeros((n, 10))
    x[:, :3] = np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(1.2, 2.0, n)]
    x[:, 3:6] = np.c_[rng.uniform(2.0, 4.0, n), rng.uniform(-1.0, 1.0, n), rng.uniform(-1.0, 3.0, n)]
    x[:, 6] = rng.uniform(0.0, 0.3, n)
    x[:, 7:10] = rng.normal(0.0, 0.1, (n, 3))
    return x


def test_the_single_state_offset_is_the_batch_one_to_the_bit():
    rng = np.random.default_rng(5)
    x = rng.normal(0.0, 2.0, (200, 10))
    tau = rng.uniform(0.0, 1.0, 200)
    x[:10, 3:5] = 0.0  # no heading: no offset
    x[10:15, 3] = np.nan
    x[15:20, 7] = np.inf
    tau[20:25] = (np.nan, np.inf, -np.inf, 0.0, -0.2)
    batch = side_drift_offset(x, tau, 0.37)
    for i in range(200):
        assert side_drift_offset_single(x[i], tau[i], 0.37) == tuple(batch[i].tolist())
    assert side_drift_offset_single(x[0].tolist(), 0.5, 0.37) == (0.0, 0.0)


def test_the_rollouts_move_the_point_by_the_offset_and_agree():
    x = _states(np.random.default_rng(0))
    plain, drifted = PhysicsConfig(), PhysicsConfig(side_drift=0.4)
    a, b = rollout_to_plane(x, None, PLANE, plain), rollout_to_plane(x, None, PLANE, drifted)
    np.testing.assert_array_equal(a.time_to_impact, b.time_to_impact)
    np.testing.assert_allclose(b.points[:, :2] - a.points[:, :2], side_drift_offset(x, a.time_to_impact, 0.4),
                               atol=1e-12)
    assert np.all(np.linalg.norm(b.points[:, :2] - a.points[:, :2], axis=1) > 1e-3)
    for i in range(len(x)):
        point, tti, _ = rollout_single(x[i], None, PLANE, drifted)
        np.testing.assert_allclose(point, b.points[i], atol=1e-9)
        assert tti == pytest.approx(b.time_to_impact[i], abs=1e-12)


def banking_world(rng, gamma: float, throws: int = 16, name: str = "disc") -> Dataset:
    """Throws whose side force grows in time, ``gamma t`` m/s^2 to the left of the release heading
    (gamma 0: a steady lift, which the filter's model holds), quadratic drag 0.1 1/m, a small upward
    lift, 1 mm noise, 120 Hz."""
    trajs = []
    for i in range(throws):
        p = np.array([*rng.uniform(-0.2, 0.2, 2), 1.8])
        v = np.array([rng.uniform(3.0, 4.0), rng.uniform(-0.4, 0.4), rng.uniform(2.5, 3.5)])
        left = np.array([-v[1], v[0], 0.0]) / np.hypot(v[0], v[1])
        lift = np.array([-v[1], v[0], 0.0]) / np.hypot(v[0], v[1]) * -0.05  # lifts upward in flight

        def acc(t, v, left=left, lift=lift):
            s = np.linalg.norm(v)
            return GRAVITY - 0.1 * s * v + s * np.cross(lift, v) + gamma * t * left

        ts, ps = [0.0], [p.copy()]
        t = 0.0
        while p[2] > 0.3 and len(ts) < 400:
            k1v = acc(t, v)
            k2v = acc(t + DT / 2, v + DT / 2 * k1v)
            k3v = acc(t + DT / 2, v + DT / 2 * k2v)
            k4v = acc(t + DT, v + DT * k3v)
            k1p, k2p, k3p, k4p = v, v + DT / 2 * k1v, v + DT / 2 * k2v, v + DT * k3v
            p = p + DT / 6 * (k1p + 2 * k2p + 2 * k3p + k4p)
            v = v + DT / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
            t += DT
            ts.append(t)
            ps.append(p.copy())
        ps = np.array(ps) + rng.normal(0.0, 1e-3, (len(ps), 3))
        trajs.append(Trajectory(np.array(ts), ps, name, i, source="test"))
    return Dataset(tuple(trajs), "banking")


def _early_errors(predictor, ds, k=60):
    obs = observe_many(list(ds), EKFConfig())
    queries, truth = [], []
    for tr, o in zip(ds, obs, strict=True):
        imp = trajectory_impact(tr, PLANE)
        queries.append((o, imp.index - k))
        truth.append(imp.point[:2])
    return np.linalg.norm(predictor.predict_many(queries, PLANE).points[:, :2] - np.array(truth), axis=1)


def test_the_fit_learns_a_banking_worlds_drift_and_nothing_from_a_steady_one():
    rng = np.random.default_rng(3)
    left, right, steady = (banking_world(rng, g) for g in (3.0, -3.0, 0.0))
    fit_left, fit_right, fit_steady = (fit_side_drift(ds, EKFConfig()) for ds in (left, right, steady))
    assert fit_left.beta > 0.05 and fit_right.beta < -0.05
    assert abs(fit_steady.beta) < 0.1 * min(fit_left.beta, -fit_right.beta)
    assert fit_left.rms_after < 0.8 * fit_left.rms_before and fit_left.forecasts > 100
    # on throws the fit never saw, the drifted rollout misses less early on (0.5 s before the impact)
    held_out = banking_world(np.random.default_rng(4), 3.0, throws=8)
    plain = PhysicsPredictor(PhysicsConfig(ekf=EKFConfig()))
    drifted = PhysicsPredictor(PhysicsConfig(ekf=EKFConfig(), side_drift=fit_left.beta), name=DRIFT_NAME)
    assert _early_errors(drifted, held_out).mean() < 0.8 * _early_errors(plain, held_out).mean()


def test_the_fit_reads_only_original_throws_and_checks_its_input():
    ds = banking_world(np.random.default_rng(5), 3.0, throws=4)
    copies = Dataset(ds.trajectories + tuple(Trajectory(tr.t, tr.p + [5.0, 0.0, 0.0], tr.object_name, tr.throw_id,
                                                        copy_id=1) for tr in ds), "with copies")
    np.testing.assert_array_equal(forecast_deviations(ds)[1], forecast_deviations(copies)[1])
    with pytest.raises(ValueError, match="no training throws"):
        fit_side_drift([])
    with pytest.raises(ValueError, match="horizons"):
        fit_side_drift(ds, horizons=(0, 12))
    with pytest.raises(ValueError, match="longer than"):
        fit_side_drift(ds, start=1000)


def test_ekf_drift_is_built_by_name_from_training_throws():
    ds = banking_world(np.random.default_rng(6), 3.0, throws=6)
    with pytest.raises(ValueError, match="'ekf-drift' needs training throws"):
        registry.make_predictor("ekf-drift")
    pred = registry.make_predictor("ekf-drift", train=ds, ekf=EKFConfig())
    assert pred.name == "ekf-drift" and registry.needs_training("ekf-drift") and not registry.needs_training("newton")
    clipped = fit_side_drift(ds, EKFConfig(), clip=lambda x: clip_parameters(x, PhysicsConfig(ekf=EKFConfig())))
    assert pred.config.side_drift == clipped.beta == pred.drift_fit.beta
