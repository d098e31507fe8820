"""EKF-physics: rollout to the plane, covariance, filter-fed predictions."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor, rollout_to_plane
from oipp_est.ekf import EKFConfig, observe
from oipp_est.impact import path_impact
from oipp_est.types import DT
from tests.est.helpers import P0, PLANE, V0, drag_throw, parabola, parabola_impact, trajectory


def test_rollout_of_exact_ballistic_state_within_1mm():
    x = np.concatenate([P0, V0, [0.0], np.zeros(3)])[None]
    batch = rollout_to_plane(x, None, PLANE, PhysicsConfig())
    truth, t_hit = parabola_impact()
    assert np.linalg.norm(batch.points[0] - truth) < 1e-3
    assert batch.time_to_impact[0] == pytest.approx(t_hit, abs=1e-4)


def test_rollout_matches_sampled_drag_path():
    kd, lift = 0.4, (0.0, 0.0, 0.1)
    p, _ = drag_throw(kd, n=200, lift=lift)
    truth = path_impact(np.arange(200) * DT, p, PLANE)
    x = np.concatenate([P0, V0, [kd], lift])[None]
    batch = rollout_to_plane(x, None, PLANE, PhysicsConfig())
    assert np.linalg.norm(batch.points[0] - truth.point) < 1e-9


def test_pure_parabola_through_the_filter_within_1mm():
    t, p = parabola()
    cfg = EKFConfig(init_drag=0.0)
    obs = observe(trajectory(t, p), cfg)
    truth, _ = parabola_impact()
    pred = PhysicsPredictor(PhysicsConfig(ekf=cfg))
    for end in (60, 90):
        assert np.linalg.norm(pred.predict(obs, end, PLANE).point - truth) < 1e-3


def test_drag_throw_beats_a_parabola(rng):
    p, _ = drag_throw(0.3)
    t = np.arange(p.shape[0]) * DT
    z = p + 0.001 * rng.standard_normal(p.shape)
    truth = path_impact(t, p, PLANE)
    cfg = EKFConfig(init_drag_std=0.3, accel_std=0.5, timing_std=0.0)  # a prior wide enough for k_d = 0.3
    obs = observe(trajectory(t, z), cfg)
    end = truth.index - 30
    est = PhysicsPredictor(PhysicsConfig(ekf=cfg)).predict(obs, end, PLANE)
    ballistic = rollout_to_plane(np.concatenate([obs.states[end, :6], np.zeros(4)])[None], None, PLANE,
                                 PhysicsConfig())
    err = np.linalg.norm(est.point - truth.point)
    assert err < 0.02
    assert err < 0.5 * np.linalg.norm(ballistic.points[0] - truth.point)


def test_covariance_is_psd_and_shrinks_towards_impact(rng):
    p, _ = drag_throw(0.2)
    t = np.arange(p.shape[0]) * DT
    obs = observe(trajectory(t, p + 0.002 * rng.standard_normal(p.shape)))
    truth = path_impact(t, p, PLANE)
    batch = PhysicsPredictor().predict_many([(obs, truth.index - k) for k in (60, 30, 5)], PLANE)
    assert batch.cov.shape == (3, 2, 2)
    for c in batch.cov:
        assert np.allclose(c, c.T) and np.linalg.eigvalsh(c).min() > 0
    traces = np.trace(batch.cov, axis1=1, axis2=2)
    assert traces[0] > traces[1] > traces[2]


def test_many_equals_single_and_state_below_plane(rng):
    p, _ = drag_throw(0.2)
    t = np.arange(p.shape[0]) * DT
    obs = observe(trajectory(t, p + 0.002 * rng.standard_normal(p.shape)))
    pred = PhysicsPredictor()
    batch = pred.predict_many([(obs, 40), (obs, 70)], PLANE)
    assert np.allclose(batch.points[1], pred.predict(obs, 70, PLANE).point, atol=1e-9)
    low = rollout_to_plane(np.array([[1.0, 2.0, 0.2, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0]]), None, PLANE,
                           PhysicsConfig())
    assert np.allclose(low.points[0], [1.0, 2.0, PLANE]) and low.time_to_impact[0] == 0.0
    with pytest.raises(IndexError):
        pred.predict(obs, t.size + 3, PLANE)
