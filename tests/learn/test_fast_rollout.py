"""numpy fast path of OIPP-NAE-type models: equal to the torch model and predictor to float32 round-off."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oipp_est.types import DT, GRAVITY, Observation
from oipp_learn.fast_rollout import FastNAE, FastNAEPredictor
from oipp_learn.models import build_model
from oipp_learn.predictor import LearnedPredictor
from oipp_learn.windows import Normalizer, WindowConfig, history_from_states

TOL = 1e-4
"""Largest difference allowed between float32 torch and float32 numpy, m (or m/s, m/s^2)."""

NORM = Normalizer(
    np.array([0.0, 0.0, -0.3, 2.0, 0.0, -1.0, 0.0, 0.0, -9.0]),
    np.array([0.5, 0.5, 0.5, 1.0, 1.0, 2.0, 1.0, 1.0, 2.0]),
    np.zeros(3),
    np.ones(3),
    0.5,
    0.2,
)


def _model(name: str, seed: int = 0):
    """Random weights, plus one top-layer unit wired as a slow integrator that the decoded
    height reads with a negative weight: the rolled-out path descends steadily and crosses planes."""
    torch.manual_seed(seed)
    model = build_model(name, NORM).eval()
    H = model.spec.hidden
    rows = [0, H, 2 * H, 3 * H]  # unit 0's gates i, f, g, o in torch's layout
    with torch.no_grad():
        model.core.weight_ih_l1[rows] = 0.0
        model.core.weight_hh_l1[rows] = 0.0
        model.core.bias_hh_l1[rows] = 0.0
        model.core.bias_ih_l1[rows] = torch.tensor([10.0, 10.0, 0.02, 10.0])  # i, f, o ~ 1; c grows 0.02/step
        model.decoder.weight[2, 0] = -3.0
    return model


def _flight(n: int = 60) -> Observation:
    t = np.arange(n) * DT
    v0 = np.array([3.0, 0.5, 3.0])
    p = np.array([0.0, 0.0, 1.6]) + t[:, None] * v0 + 0.5 * t[:, None] ** 2 * GRAVITY
    v = v0 + t[:, None] * GRAVITY
    return Observation(t, p, np.hstack([p, v, np.tile(GRAVITY, (n, 1))]))


def _torch_rollout(model, hist, steps, plane=None):
    with torch.inference_mode():
        pl = None if plane is None else torch.tensor([plane], dtype=torch.float32)
        return model.rollout(torch.as_tensor(hist)[None], steps, plane=pl)[0].numpy()


def _descending_plane(path_z: np.ndarray, k: int = 30) -> float:
    """A plane height that the path first reaches, downwards, between steps k and k + 1."""
    assert path_z[k + 1] < path_z[: k + 1].min(), "test model must descend"
    return float(0.5 * (path_z[: k + 1].min() + path_z[k + 1]))


@pytest.mark.parametrize("name", ["oipp-nae", "oipp-nae-fc"])
def test_rollout_equals_the_torch_model(name):
    model = _model(name)
    fast = FastNAE(model)
    hist = history_from_states(_flight().states, 30, 15)
    free_ref, free = _torch_rollout(model, hist, 80), fast.rollout(hist, 80)
    assert free.shape == free_ref.shape == (80, 9)
    assert np.allclose(free, free_ref, atol=TOL, rtol=0)
    plane = _descending_plane(free_ref[:, 2])
    ref, out = _torch_rollout(model, hist, 80, plane), fast.rollout(hist, 80, plane)
    assert out.shape == ref.shape and out.shape[0] < 80  # stopped at the plane, where torch stops
    assert np.allclose(out, ref, atol=TOL, rtol=0)
    assert out[-1, 2] <= plane < out[-2, 2]


def test_predict_equals_the_learned_predictor():
    model = _model("oipp-nae", seed=1)
    learned = LearnedPredictor(model, WindowConfig(history=15, max_future=120))
    fast = FastNAEPredictor(learned)
    obs = _flight()
    for end in (3, 20, 40):  # 3: a short history, left-padded
        origin_z = obs.states[end, 2]
        hist = history_from_states(obs.states, end, 15)
        plane = origin_z + _descending_plane(_torch_rollout(model, hist, 120)[:, 2])
        # a start just below the plane, a crossing, and a plane never reached (the fallback, last)
        for h in (origin_z + 1e-3, plane, origin_z - 100.0):
            ref, out = learned.predict(obs, end, h), fast.predict(obs, end, h)
            assert np.allclose(out.point, ref.point, atol=TOL, rtol=0) and out.point[2] == h
            assert abs(out.time_to_impact - ref.time_to_impact) < TOL * DT * 100
            assert out.path.shape == ref.path.shape
            assert np.allclose(out.path, ref.path, atol=TOL, rtol=0)
        assert ref.time_to_impact == pytest.approx(120 * DT, abs=1e-6)  # the fallback: max_future steps
    queries = [(obs, 20), (obs, 40)]
    many, many_ref = fast.predict_many(queries, 0.63), learned.predict_many(queries, 0.63)
    assert np.array_equal(many.points, many_ref.points)


@pytest.mark.parametrize("name", ["nae", "dpe", "residual", "oipp-nae-tr"])
def test_unsupported_models_raise(name):
    with pytest.raises(ValueError, match="FastNAE runs head 'oipp-nae'"):
        FastNAE(build_model(name, NORM))
