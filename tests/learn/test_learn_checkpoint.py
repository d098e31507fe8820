"""Checkpoints: round trip gives identical predictions; damaged or mismatched files raise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from oipp_est.types import CheckpointError
from oipp_learn.checkpoint import FORMAT_VERSION, load_checkpoint, save_checkpoint
from oipp_learn.models import MODEL_SPECS, build_model
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import Normalizer, WindowConfig
from tests.synth import drag_flight, truth_observation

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


# -- the stored filter config ------------------------------------------------------------------------
def test_the_filter_config_is_stored_as_data_and_given_to_the_predictor(tmp_path):
    from dataclasses import asdict

    from oipp_est.ekf import EKFConfig
    from oipp_learn.fusion import FUSION_NAME, FusionPredictor

    sim = EKFConfig.preset("sim")
    model = build_model("dpe", norm())
    path = save_checkpoint(tmp_path / "sim.pt", model, WINDOW, filter_config=sim, train_config={}, split={})
    assert torch.load(path, weights_only=True)["filter_config"] == asdict(sim)
    assert load_predictor(str(path)).filter_config == sim
    plain = save_checkpoint(tmp_path / "plain.pt", model, WINDOW, train_config={}, split={})
    assert torch.load(plain, weights_only=True)["filter_config"] is None  # states of another source
    assert load_predictor(str(plain)).filter_config == EKFConfig()
    edges = (0.0, 0.5, float("inf"))
    table = {"edges": list(edges), "point_weight": [0.5, 0.0], "tti_weight": [0.5, 0.0],
             "error": {"edges": list(edges), "cov": [np.eye(2).tolist()] * 2, "counts": [5, 5]}, "counts": [5, 5]}
    fused = save_checkpoint(tmp_path / "fusion.pt", model, WINDOW, name=FUSION_NAME, fusion=table, fusion_late=None,
                            filter_config=sim, train_config={}, split={})
    pred = load_predictor(str(fused))
    assert isinstance(pred, FusionPredictor) and pred.filter_config == sim and pred.net.filter_config == sim
    assert pred.physics.config.ekf == sim and pred.online().filter_config == sim


def test_a_stored_filter_config_with_an_unknown_field_or_bad_value_raises(saved):
    from dataclasses import asdict

    from oipp_est.ekf import EKFConfig

    good = asdict(EKFConfig())
    _rewrite(saved, filter_config=good | {"pos_sdt": 0.01})
    with pytest.raises(CheckpointError, match=r"m.pt \[filter_config\]: unknown key\(s\) \['pos_sdt'\]"):
        load_predictor(str(saved))
    with pytest.raises(CheckpointError, match="pos_sdt"):
        load_checkpoint(saved)
    _rewrite(saved, filter_config=good | {"accel_std": -1.0})
    with pytest.raises(CheckpointError, match=r"m.pt \[filter_config\]: EKFConfig.accel_std"):
        load_predictor(str(saved))
    _rewrite(saved, filter_config=good | {"max_rejects": "3"})
    with pytest.raises(CheckpointError, match=r"max_rejects: expected an integer"):
        load_predictor(str(saved))
    _rewrite(saved, filter_config=repr(EKFConfig()))
    with pytest.raises(CheckpointError, match="expected a table"):
        load_predictor(str(saved))
    payload = torch.load(saved, weights_only=True)
    del payload["filter_config"]
    torch.save(payload, saved)
    with pytest.raises(CheckpointError, match="lacks key.*filter_config"):
        load_checkpoint(saved)


def test_version_1_checkpoints_read_their_filter_back_from_the_text(saved):
    from oipp_est.ekf import EKFConfig
    from oipp_learn.checkpoint import filter_config_of

    sim = EKFConfig.preset("sim")
    payload = torch.load(saved, weights_only=True)
    del payload["filter_config"]
    payload |= {"format_version": 1, "data": {"ekf": f"default (sim data): {sim!r}"}}
    torch.save(payload, saved)
    assert load_predictor(str(saved)).filter_config == sim
    assert filter_config_of(payload | {"data": {"ekf": "truth"}}, saved) == EKFConfig()  # v1 always ran the default
    assert filter_config_of(payload | {"data": {}}, saved) == EKFConfig()
    for text in ("EKFConfig(pos_std=__import__('os').getpid())", "EKFConfig(0.1)", "EKFConfig(pos_std=0.1, bogus=1)"):
        with pytest.raises(CheckpointError, match="m.pt"):
            filter_config_of(payload | {"data": {"ekf": text}}, saved)


def test_shipped_checkpoints_store_their_filter_config():
    from dataclasses import asdict

    from oipp_est.ekf import EKFConfig
    from oipp_learn.checkpoint import read_checkpoint
    from oipp_learn.predictor import shipped_checkpoint

    # trained on the simulator, all of them read its filter preset, the one evaluate and catch run on sim data
    trained_with = EKFConfig.preset("sim")
    assert trained_with != EKFConfig()
    for name in [*sorted(MODEL_SPECS), "oipp-fusion"]:
        payload = read_checkpoint(shipped_checkpoint(name))
        assert payload["format_version"] == FORMAT_VERSION
        assert payload["filter_config"] == asdict(trained_with)  # what they were trained with
        assert repr(trained_with) in payload["data"]["ekf"]
        assert load_predictor(name).filter_config == trained_with
