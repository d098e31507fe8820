"""Checkpoints: round trip gives identical predictions; damaged or mismatched files raise."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from learn_synth import drag_flight, truth_observation

from oipp_est.types import CheckpointError
from oipp_learn.checkpoint import FORMAT_VERSION, load_checkpoint, save_checkpoint
from oipp_learn.models import MODEL_SPECS, build_model
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import Normalizer, WindowConfig

WINDOW = WindowConfig(history=15, plane_height=0.63, max_future=150)


def norm() -> Normalizer:
    return Normalizer(np.zeros(9), np.full(9, 2.0), np.zeros(3), np.ones(3), 0.5, 0.2)


def queries():
    rng = np.random.default_rng(1)
    obs = [truth_observation(drag_flight(rng, "ball", i, 0.1)) for i in range(2)]
    return [(obs[0], 14), (obs[0], 40), (obs[1], 60), (obs[1], 20)]


@pytest.mark.parametrize("name", sorted(MODEL_SPECS))
def test_round_trip_gives_identical_predictions(tmp_path, name):
    torch.manual_seed(0)
    model = build_model(name, norm())
    path = save_checkpoint(tmp_path / f"{name}.pt", model, WINDOW, train_config={}, split={})
    loaded, window, payload = load_checkpoint(path, expect_model=name)
    assert window == WINDOW and payload["format_version"] == FORMAT_VERSION
    q = queries()
    a = LearnedPredictor(model, WINDOW).predict_many(q, 0.63)
    b = load_predictor(str(path)).predict_many(q, 0.63)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.time_to_impact, b.time_to_impact)
    assert loaded.spec == model.spec


@pytest.fixture
def saved(tmp_path):
    model = build_model("oipp-dpe", norm())
    return save_checkpoint(tmp_path / "m.pt", model, WINDOW, train_config={}, split={})


def test_corrupted_file_raises(tmp_path, saved):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(saved.read_bytes()[:500])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    noise = tmp_path / "noise.pt"
    noise.write_bytes(np.random.default_rng(0).bytes(2000))
    with pytest.raises(CheckpointError, match="noise.pt"):
        load_checkpoint(noise)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "absent.pt")


def _rewrite(path, **changes):
    payload = torch.load(path, weights_only=True)
    payload.update(changes)
    torch.save(payload, path)
    return path


def test_version_and_keys_are_checked(saved):
    _rewrite(saved, format_version=FORMAT_VERSION + 1)
    with pytest.raises(CheckpointError, match="format version"):
        load_checkpoint(saved)
    payload = torch.load(saved, weights_only=True)
    del payload["normalizer"]
    payload["format_version"] = FORMAT_VERSION
    torch.save(payload, saved)
    with pytest.raises(CheckpointError, match="normalizer"):
        load_checkpoint(saved)


def test_mismatched_model_raises(saved):
    with pytest.raises(CheckpointError, match="expected 'oipp-nae'"):
        load_checkpoint(saved, expect_model="oipp-nae")
    spec = torch.load(saved, weights_only=True)["spec"] | {"hidden": 64}
    _rewrite(saved, spec=spec)
    with pytest.raises(CheckpointError, match="weights do not fit"):
        load_checkpoint(saved)
    _rewrite(saved, spec=spec | {"hidden": 128, "head": "oipp-nae"})
    with pytest.raises(CheckpointError, match="stored with head"):
        load_checkpoint(saved)


def test_not_a_dict_and_unknown_name(tmp_path):
    path = tmp_path / "list.pt"
    torch.save([1, 2, 3], path)
    with pytest.raises(CheckpointError, match="expected a dict"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="neither a known model"):
        load_predictor("no-such-model")
