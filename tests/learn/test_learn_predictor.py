"""The Predictor wrapper: batched equals single, the rollout crossing, plane checks, padding."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oipp_est.impact import path_impact
from oipp_est.types import DT, GRAVITY, ImpactBatch, Observation, Predictor
from oipp_learn.models import build_model
from oipp_learn.predictor import LearnedPredictor
from oipp_learn.windows import Normalizer, WindowConfig
from tests.synth import drag_flight, truth_observation

WINDOW = WindowConfig(history=15, plane_height=0.63, max_future=150)
SHORT = WindowConfig(history=15, plane_height=0.63, max_future=25)
"""Untrained rollout models rarely cross the plane: keep their rollouts short."""


def norm() -> Normalizer:
    return Normalizer(np.zeros(9), np.full(9, 2.0), np.zeros(3), np.ones(3), 0.5, 0.2)


def test_batched_equals_single_and_fills_everything():
    torch.manual_seed(0)
    pred = LearnedPredictor(build_model("oipp-nae", norm()), SHORT)
    assert isinstance(pred, Predictor)
    rng = np.random.default_rng(2)
    obs = [truth_observation(drag_flight(rng, "box", i, 0.1)) for i in range(3)]
    queries = [(o, e) for o in obs for e in (14, 30, 55)]
    batch = pred.predict_many(queries, 0.63)
    assert isinstance(batch, ImpactBatch) and batch.points.shape == (9, 3)
    np.testing.assert_allclose(batch.points[:, 2], 0.63)
    for i, (o, e) in enumerate(queries):
        one = pred.predict(o, e, 0.63)
        np.testing.assert_allclose(one.point, batch.points[i], atol=1e-6)
        assert one.time_to_impact == pytest.approx(batch.time_to_impact[i], abs=1e-6)
        assert one.path is not None and one.path.shape[1] == 3
    assert len(pred.predict_many([], 0.63)) == 0


def test_residual_rollout_crossing_matches_impact_geometry():
    """With no aerodynamic acceleration the residual model is a ballistic Euler rollout whose
    interpolated crossing must equal oipp_est.impact.path_impact of the same discrete path."""
    model = build_model("residual", norm())
    pred = LearnedPredictor(model, WINDOW)
    n = 20
    p_last, v_last = np.array([0.3, -0.1, 1.5]), np.array([2.0, 0.4, 1.0])
    states = np.zeros((n, 9))
    states[:, :3] = p_last
    states[:, 3:6] = v_last
    states[:, 6:9] = GRAVITY
    obs = Observation(np.arange(n) * DT, states[:, :3].copy(), states)
    est = pred.predict(obs, n - 1, 0.63)
    p, v, path = p_last.copy(), v_last.copy(), [p_last.copy()]
    for _ in range(150):
        v = v + DT * GRAVITY
        p = p + DT * v
        path.append(p.copy())
    imp = path_impact(np.arange(len(path)) * DT, np.array(path), 0.63)
    np.testing.assert_allclose(est.point, imp.point, atol=2e-4)
    assert est.time_to_impact == pytest.approx(imp.time, abs=1e-4)
    assert est.path[-1, 2] <= 0.63 < est.path[-2, 2]


def test_direct_model_refuses_another_plane():
    pred = LearnedPredictor(build_model("oipp-dpe", norm()), WINDOW)
    rng = np.random.default_rng(0)
    obs = truth_observation(drag_flight(rng, "ball", 0, 0.0))
    assert pred.predict_many([(obs, 20)], 0.63).points.shape == (1, 3)
    with pytest.raises(ValueError, match="trained for a plane at 0.63"):
        pred.predict_many([(obs, 20)], 1.0)


def test_short_history_is_padded():
    pred = LearnedPredictor(build_model("dpe", norm()), WINDOW)
    rng = np.random.default_rng(0)
    obs = truth_observation(drag_flight(rng, "ball", 0, 0.0))
    out = pred.predict_many([(obs, 3), (obs, 0)], 0.63)
    assert np.isfinite(out.points).all()
    with pytest.raises(IndexError):
        pred.predict_many([(obs, 500)], 0.63)


def test_chunks_do_not_change_results():
    torch.manual_seed(1)
    model = build_model("oipp-nae-fc", norm())
    rng = np.random.default_rng(4)
    obs = truth_observation(drag_flight(rng, "ball", 0, 0.05))
    q = [(obs, e) for e in range(14, 40, 3)]
    a = LearnedPredictor(model, SHORT, chunk=3).predict_many(q, 0.63)
    b = LearnedPredictor(model, SHORT, chunk=100).predict_many(q, 0.63)
    c = LearnedPredictor(model, SHORT, chunk=100, rollout_chunk=2).predict_many(q, 0.63)  # height-sorted pairs
    np.testing.assert_allclose(a.points, b.points, atol=1e-5)
    np.testing.assert_allclose(c.points, b.points, atol=1e-5)
    np.testing.assert_allclose(c.time_to_impact, b.time_to_impact, atol=1e-6)


def test_observations_of_another_filter_are_refiltered_with_the_training_one():
    from oipp_est.ekf import EKFConfig, observe_many

    torch.manual_seed(0)
    pred = LearnedPredictor(build_model("dpe", norm()), WINDOW)
    rng = np.random.default_rng(5)
    trajs = [drag_flight(rng, "box", i, 0.1) for i in range(2)]
    own = observe_many(trajs)  # the default EKFConfig, as in training
    other = observe_many(trajs, EKFConfig.preset("sim"))
    assert not np.allclose(own[0].states, other[0].states)  # the presets do differ
    ends = (20, 40)
    a = pred.predict_many([(o, e) for o in own for e in ends], 0.63)
    b = pred.predict_many([(o, e) for o in other for e in ends], 0.63)
    np.testing.assert_allclose(b.points, a.points, atol=1e-9)
    untagged = [(Observation(o.t, o.p, o.states, None, o.object_name), e) for o in other for e in ends]
    c = pred.predict_many(untagged, 0.63)  # no filter recorded: the states are used as given
    assert not np.allclose(c.points, a.points)
