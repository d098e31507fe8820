"""numpy fast path of every learned model: equal to the torch model and predictor to float32 round-off."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oipp_est.ekf import EKFConfig, refilter
from oipp_est.types import DT, Observation
from oipp_learn.fast_models import FastDirect, FastNAE, FastResidual, fast_engine
from oipp_learn.fast_rollout import FastPredictor, fast_predictor
from oipp_learn.models import MODEL_SPECS, ModelSpec, build_model
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import Normalizer, WindowConfig, history_from_states
from tests.synth import parabola, sim_observations

TOL = 1e-4
"""Largest difference allowed between float32 torch and float32 numpy, m (or m/s, m/s^2, s)."""
PLANE = 0.63
"""Catching plane of the shipped models, m."""
SHIPPED = sorted(MODEL_SPECS)
ROLLOUT = [name for name in SHIPPED if MODEL_SPECS[name].kind == "rollout"]

NORM = Normalizer(
    np.array([0.0, 0.0, -0.3, 2.0, 0.0, -1.0, 0.0, 0.0, -9.0]),
    np.array([0.5, 0.5, 0.5, 1.0, 1.0, 2.0, 1.0, 1.0, 2.0]),
    np.zeros(3),
    np.ones(3),
    0.5,
    0.2,
)


@pytest.fixture(scope="module")
def shipped() -> dict[str, LearnedPredictor]:
    """The seven shipped torch predictors."""
    return {name: load_predictor(name) for name in SHIPPED}


@pytest.fixture(scope="module")
def throws() -> list[Observation]:
    """Two simulated throws as the default filter sees them."""
    return sim_observations((0, 777), PLANE)


def _ticks(obs: Observation, stride: int = 6) -> list[int]:
    """Every ``stride``-th tick from sample 14, and the two samples past the last one above the plane."""
    last = int(np.nonzero(obs.states[:, 2] > PLANE)[0].max())
    ends = set(range(14, last + 1, stride)) | {last + 1, last + 2}
    return sorted(e for e in ends if e < obs.states.shape[0])


def _assert_same(out, ref, where: str) -> None:
    assert out.point[2] == ref.point[2], where
    assert np.allclose(out.point, ref.point, atol=TOL, rtol=0), (where, out.point, ref.point)
    assert abs(out.time_to_impact - ref.time_to_impact) < TOL, (where, out.time_to_impact, ref.time_to_impact)
    if ref.path is None:
        assert out.path is None, where
    else:
        assert out.path.shape == ref.path.shape, (where, out.path.shape, ref.path.shape)
        assert np.allclose(out.path, ref.path, atol=TOL, rtol=0), where


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_predict_equals_torch_over_simulated_throws(name, shipped, throws):
    learned = shipped[name]
    fast = fast_predictor(learned)
    assert (fast.name, fast.window, fast.learned) == (learned.name, learned.window, learned)
    for i, obs in enumerate(throws):
        for end in _ticks(obs):
            ref = learned.predict(obs, end, PLANE)
            _assert_same(fast.predict(obs, end, PLANE), ref, f"{name} throw {i} tick {end}")


def test_ticks_past_the_plane_exercise_the_impact_at_the_start(shipped, throws):
    """The ticks past the plane start below it; a rollout whose first step descends has its impact
    at the start (time 0), and the fast path agrees there. Whether the first step descends depends
    on the weights (the shipped OIPP-NAE and its FC variant rise for one step first), so the branch
    is required of the rollout models together, not of each."""
    started = []
    for name in ROLLOUT:
        fast = fast_predictor(shipped[name])
        for obs in throws:
            last = int(np.nonzero(obs.states[:, 2] > PLANE)[0].max())
            ref = shipped[name].predict(obs, last + 1, PLANE)
            _assert_same(fast.predict(obs, last + 1, PLANE), ref, f"{name} tick {last + 1}")
            started.append(ref.time_to_impact == 0.0)
    assert any(started)


def foreign_to(learned, throws) -> Observation:
    """The first 50 samples of a throw filtered with a preset that is not ``learned``'s filter
    (the simulator's for a model of the default filter, the default for one of another)."""
    obs = throws[0]
    other = EKFConfig.preset("sim") if learned.filter_config == EKFConfig() else EKFConfig()
    return refilter([Observation(obs.t[:50], obs.p[:50], obs.states[:50])], other)[0]


@pytest.mark.parametrize("name", SHIPPED)
def test_foreign_filter_observation_is_filtered_again(name, shipped, throws):
    learned = shipped[name]
    fast = fast_predictor(learned)
    foreign = foreign_to(learned, throws)
    assert foreign.filter_config != learned.filter_config
    end = 45
    out = fast.predict(foreign, end, PLANE)
    _assert_same(out, learned.predict(foreign, end, PLANE), f"{name} tick {end}")
    as_own = Observation(foreign.t, foreign.p, foreign.states)  # the same states, claimed as the model's own
    assert not np.allclose(fast.predict(as_own, end, PLANE).point, out.point, atol=TOL, rtol=0)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_short_histories_are_left_padded(name, shipped, throws):
    learned = shipped[name]
    fast = fast_predictor(learned)
    for end in (0, 3, 9):  # fewer samples than the window's 15
        _assert_same(fast.predict(throws[1], end, PLANE), learned.predict(throws[1], end, PLANE), f"{name} {end}")


@pytest.mark.parametrize("name", ROLLOUT)
def test_shipped_start_below_and_no_crossing(name, shipped, throws):
    learned = shipped[name]
    fast = fast_predictor(learned)
    obs, end = throws[1], 30
    z = obs.states[end, 2]
    _assert_same(fast.predict(obs, end, z + 0.5), learned.predict(obs, end, z + 0.5), f"{name} start below")
    never = fast.predict(obs, end, z - 100.0)  # not reached within max_future: the fallback
    _assert_same(never, learned.predict(obs, end, z - 100.0), f"{name} fallback")
    assert never.time_to_impact == pytest.approx(learned.window.max_future * DT, abs=1e-9)
    assert never.path.shape == (learned.window.max_future + 1, 3)


@pytest.mark.parametrize("name", ["dpe", "oipp-dpe"])
def test_direct_models_refuse_another_plane(name, shipped, throws):
    fast = fast_predictor(shipped[name])
    with pytest.raises(ValueError, match="cannot answer"):
        fast.predict(throws[0], 30, PLANE + 0.1)
    assert fast.predict(throws[0], 30, PLANE).path is None


@pytest.mark.parametrize("name", ROLLOUT)
def test_shipped_rollout_120_equals_torch(name, shipped, throws):
    model = shipped[name].model
    fast = fast_engine(model)
    for end in (20, 50):
        hist = history_from_states(throws[0].states, end, 15)
        ref = _torch_rollout(model, hist, 120)
        out = fast.rollout(hist, 120)
        assert out.shape == ref.shape == (120, 9)
        assert np.allclose(out, ref, atol=TOL, rtol=0), np.abs(out - ref).max()


# -- random weights: every architecture, including the ones without shipped weights ---------


def _model(name: str, seed: int = 0, spec: ModelSpec | None = None):
    """Random weights; NAE-type cores get one top-layer unit wired as a slow integrator that the
    decoded height reads with a negative weight, so that their paths descend and cross planes."""
    torch.manual_seed(seed)
    model = build_model(name, NORM, spec).eval()
    if model.spec.head in ("nae", "oipp-nae"):
        H = model.spec.hidden
        rows = [0, H, 2 * H, 3 * H]  # unit 0's gates i, f, g, o in torch's layout
        with torch.no_grad():
            model.core.weight_ih_l1[rows] = 0.0
            model.core.weight_hh_l1[rows] = 0.0
            model.core.bias_hh_l1[rows] = 0.0
            model.core.bias_ih_l1[rows] = torch.tensor([10.0, 10.0, 0.02, 10.0])  # i, f, o ~ 1; c grows 0.02/step
            model.decoder.weight[2, 0] = -3.0
    if model.spec.head == "residual":
        with torch.no_grad():  # a residual that is not zero (training starts from zero)
            model.residual[2].weight.normal_(0.0, 0.05)
            model.residual[2].bias.normal_(0.0, 0.05)
    return model


FLIGHT = parabola(60, p0=(0.0, 0.0, 1.6), v0=(3.0, 0.5, 3.0)).observation()
"""A ballistic flight seen with its true states, for the random-weight models."""


def _torch_rollout(model, hist, steps, plane=None):
    with torch.inference_mode():
        pl = None if plane is None else torch.tensor([plane], dtype=torch.float32)
        return model.rollout(torch.as_tensor(hist)[None], steps, plane=pl)[0].numpy()


def _descending_plane(path_z: np.ndarray, k: int = 30) -> float:
    """A plane height that the path first reaches, downwards, between steps j and j + 1 (the first j >= k)."""
    j = next(j for j in range(k, path_z.size - 1) if path_z[j + 1] < path_z[: j + 1].min())  # test model must descend
    return float(0.5 * (path_z[: j + 1].min() + path_z[j + 1]))


@pytest.mark.parametrize("name", ROLLOUT)
def test_rollout_equals_the_torch_model(name):
    model = _model(name)
    fast = fast_engine(model)
    hist = history_from_states(FLIGHT.states, 30, 15)
    free_ref, free = _torch_rollout(model, hist, 80), fast.rollout(hist, 80)
    assert free.shape == free_ref.shape == (80, 9)
    assert np.allclose(free, free_ref, atol=TOL, rtol=0)
    plane = _descending_plane(free_ref[:, 2])
    ref, out = _torch_rollout(model, hist, 80, plane), fast.rollout(hist, 80, plane)
    assert out.shape == ref.shape and out.shape[0] < 80  # stopped at the plane, where torch stops
    assert np.allclose(out, ref, atol=TOL, rtol=0)
    assert out[-1, 2] <= plane < out[-2, 2]
    short = history_from_states(FLIGHT.states, 4, 7)  # another history length: its own buffers
    assert np.allclose(fast.rollout(short, 5), _torch_rollout(model, short, 5), atol=TOL, rtol=0)
    assert np.allclose(fast.rollout(hist, 80), free, atol=0, rtol=0)  # no state left from the last call


@pytest.mark.parametrize("name", ROLLOUT)
def test_predict_equals_the_learned_predictor(name):
    model = _model(name, seed=1)
    learned = LearnedPredictor(model, WindowConfig(history=15, max_future=120))
    fast = FastPredictor(learned)
    obs = FLIGHT
    for end in (3, 20, 40):  # 3: a short history, left-padded
        origin_z = obs.states[end, 2]
        hist = history_from_states(obs.states, end, 15)
        plane = origin_z + _descending_plane(_torch_rollout(model, hist, 120)[:, 2])
        # a start just below the plane, a crossing, and a plane never reached (the fallback, last)
        for h in (origin_z + 1e-3, plane, origin_z - 100.0):
            _assert_same(fast.predict(obs, end, h), learned.predict(obs, end, h), f"{name} end {end} plane {h}")
    queries = [(obs, 20), (obs, 40)]
    many, many_ref = fast.predict_many(queries, 0.63), learned.predict_many(queries, 0.63)
    assert np.array_equal(many.points, many_ref.points)


@pytest.mark.parametrize("name", ["dpe", "oipp-dpe"])
def test_direct_equals_the_torch_model(name):
    model = _model(name)
    fast = fast_engine(model)
    assert isinstance(fast, FastDirect)
    for end in (3, 20, 40):
        hist = history_from_states(FLIGHT.states, end, 15)
        with torch.inference_mode():
            ref_point, ref_tti = model.direct(torch.as_tensor(hist)[None])
        point, tti = fast.direct(hist)
        assert np.allclose(point, ref_point[0].numpy(), atol=TOL, rtol=0)
        assert abs(tti - float(ref_tti[0])) < TOL


def test_transformer_with_two_layers_and_other_widths():
    spec = ModelSpec("oipp-nae-tr", "transformer", "oipp-nae", hidden=32, tf_layers=2, tf_heads=2, tf_ff=48)
    model = _model("oipp-nae-tr", spec=spec)
    hist = history_from_states(FLIGHT.states, 30, 15)
    assert np.allclose(fast_engine(model).rollout(hist, 40), _torch_rollout(model, hist, 40), atol=TOL, rtol=0)


def test_engines_by_head():
    assert isinstance(fast_engine(build_model("residual", NORM)), FastResidual)
    assert isinstance(fast_engine(build_model("nae", NORM)), FastNAE)
    for name in ("dpe", "residual"):
        with pytest.raises(ValueError, match="FastNAE runs heads"):
            FastNAE(build_model(name, NORM))
    with pytest.raises(ValueError, match="FastNAE runs heads"):  # the NAE feedback needs an FC encoder
        FastNAE(build_model("x", NORM, ModelSpec("x", "lstm", "nae")))
