"""Training: one batch can be overfitted, the loop writes its files, resumes, and configs load."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from oipp_est.data.split import make_split
from oipp_learn.checkpoint import load_checkpoint
from oipp_learn.losses import LossConfig, TorchBatch, compute_loss
from oipp_learn.models import build_model
from oipp_learn.physics import AeroConfig, AeroModel
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.train import CONFIG_DIR, TrainConfig, epoch_batches, prepare_data, train_model
from oipp_learn.windows import Normalizer, ThrowBank, WindowConfig
from tests.synth import TINY, truth_observe


@pytest.mark.parametrize("name", ["oipp-dpe", "oipp-nae", "residual"])
def test_overfit_one_batch(flights, name):
    trajs = flights.trajectories[-4:]  # the high-drag object
    bank = ThrowBank(truth_observe(trajs), trajs, WindowConfig(max_future=20))
    ids = np.flatnonzero(bank.steps_to_impact() <= 6)[:8]  # late windows: short rollouts
    b = TorchBatch.of(bank.gather(ids, future=20))
    torch.manual_seed(0)
    model = build_model(name, Normalizer.fit(bank.gather(np.arange(len(bank.windows)))))
    if name == "residual":  # a prior without drag: the residual must learn it
        model.aero = AeroModel(AeroConfig(max_drag=0.0))
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    losses = []
    for _ in range(200):
        loss, _ = compute_loss(model, b, LossConfig())
        losses.append(float(loss.detach()))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert losses[-1] < 0.05 * losses[0]
    assert min(losses[-10:]) < 0.05


def test_epoch_batches_bucket_by_k():
    rng = np.random.default_rng(0)
    k = np.array([9, 1, 5, 3, 7, 2])
    batches = epoch_batches(np.arange(6), k, 2, True, rng)
    assert sorted(map(sorted, (k[b].tolist() for b in batches))) == [[1, 2], [3, 5], [7, 9]]
    flat = np.concatenate(epoch_batches(np.arange(6), k, 4, False, rng))
    assert sorted(flat.tolist()) == list(range(6))


def test_train_writes_checkpoint_and_resumes(flights, tmp_path):
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    data = prepare_data(flights, split, TINY, seed=0, observe=truth_observe, observe_key="truth")
    out = tmp_path / "m.pt"
    summary = train_model(data, "oipp-dpe", TINY, out, seed=0, progress=False)
    assert summary["epochs"] == 2
    for suffix in (".png", ".json"):
        assert out.with_suffix(suffix).is_file()
    assert json.loads(out.with_suffix(".json").read_text())["train_config"]["batch_size"] == 16
    model, window, payload = load_checkpoint(out, expect_model="oipp-dpe")
    assert payload["split"]["unseen"] == ["leaf"]
    assert payload["split"]["train"]["ball"] == list(split.train["ball"])
    assert len(payload["history"]) == 2
    q = [(truth_observe([flights[0]])[0], 30)]
    a = load_predictor(str(out)).predict_many(q, 0.63)
    b = LearnedPredictor(model, window).predict_many(q, 0.63)
    np.testing.assert_array_equal(a.points, b.points)
    longer = replace(TINY, max_epochs=3)
    summary = train_model(data, "oipp-dpe", longer, out, seed=0, resume=True, progress=False)
    assert summary["epochs"] == 3
    assert [h["epoch"] for h in load_checkpoint(out)[2]["history"]] == [0, 1, 2]


@pytest.mark.parametrize("name", ["dpe", "oipp-nae"])
def test_same_config_gives_the_same_checkpoint_bytes(flights, tmp_path, name):
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    cfg = replace(TINY, max_epochs=2)
    data = prepare_data(flights, split, cfg, seed=0, observe=truth_observe)
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    a = train_model(data, name, cfg, tmp_path / "a" / "m.pt", seed=3, progress=False)
    b = train_model(data, name, cfg, tmp_path / "b" / "m.pt", seed=3, progress=False)
    assert a["best_val_ie"] == b["best_val_ie"] and a["stop_reason"] == "max_epochs"
    assert (tmp_path / "a" / "m.pt").read_bytes() == (tmp_path / "b" / "m.pt").read_bytes()
    c = train_model(data, name, cfg, tmp_path / "c.pt", seed=4, progress=False)
    assert c["best_val_ie"] != a["best_val_ie"]


@pytest.mark.parametrize("name", ["dpe", "recommended"])
def test_a_resumed_run_writes_the_bytes_of_an_uninterrupted_one(flights, tmp_path, name):
    """Stopped after 1 epoch and resumed to 2, or resumed once finished, the checkpoint is the
    uninterrupted run's byte for byte (its history read back from the resume state pickles as
    the fresh one does)."""
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    cfg = replace(TINY, max_epochs=2, fusion_groups=2) if name == "recommended" else replace(TINY, max_epochs=2)
    data = prepare_data(flights, split, cfg, seed=0, observe=truth_observe)
    whole = tmp_path / "whole" / "m.pt"
    train_model(data, name, cfg, whole, seed=0, progress=False)
    parts = tmp_path / "parts" / "m.pt"
    if name == "dpe":
        train_model(data, name, replace(cfg, max_epochs=1), parts, seed=0, progress=False)
        train_model(data, name, cfg, parts, seed=0, resume=True, progress=False)
        assert parts.read_bytes() == whole.read_bytes()
    train_model(data, name, cfg, whole, seed=0, resume=True, progress=False)  # finished: refitted, rewritten
    again = tmp_path / "again" / "m.pt"
    train_model(data, name, cfg, again, seed=0, progress=False)
    assert whole.read_bytes() == again.read_bytes()


def test_the_safety_time_cap_is_reported_as_such(flights, tmp_path):
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    cfg = replace(TINY, max_epochs=50, max_minutes=1e-9)
    data = prepare_data(flights, split, cfg, seed=0, observe=truth_observe)
    with pytest.warns(RuntimeWarning, match="safety cap"):
        summary = train_model(data, "dpe", cfg, tmp_path / "m.pt", seed=0, progress=False)
    assert summary["stop_reason"] == "safety time cap" and summary["epochs"] == 1


def test_shipped_cpu_config_ends_by_epochs():
    cfg = TrainConfig.named("cpu")
    assert cfg.max_minutes == 0 and cfg.max_epochs >= 1


def test_an_existing_run_is_never_overwritten_or_resumed_with_other_settings(flights, tmp_path):
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    cfg = replace(TINY, max_epochs=1)
    data = prepare_data(flights, split, cfg, seed=0, observe=truth_observe)
    out = tmp_path / "m.pt"
    train_model(data, "dpe", cfg, out, seed=0, progress=False)
    before = out.read_bytes()
    with pytest.raises(FileExistsError, match="--resume"):
        train_model(data, "dpe", cfg, out, seed=0, progress=False)
    with pytest.raises(ValueError, match="seed 0"):
        train_model(data, "dpe", replace(cfg, max_epochs=2), out, seed=1, resume=True, progress=False)
    other = prepare_data(flights, make_split(flights, ("ball", "box"), ("leaf",), seed=9), cfg, seed=0,
                         observe=truth_observe)
    with pytest.raises(ValueError, match="another split"):
        train_model(other, "dpe", replace(cfg, max_epochs=2), out, seed=0, resume=True, progress=False)
    assert out.read_bytes() == before
    again = train_model(data, "dpe", cfg, out, seed=0, progress=False, overwrite=True)
    assert again["epochs"] == 1 and out.read_bytes() == before
    assert not list(tmp_path.glob("*.tmp"))


def test_resuming_a_finished_run_trains_no_further(flights, tmp_path):
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    cfg = replace(TINY, max_epochs=20, patience=1)
    data = prepare_data(flights, split, cfg, seed=0, observe=truth_observe)
    first = train_model(data, "dpe", cfg, tmp_path / "m.pt", seed=0, progress=False)
    assert first["stop_reason"] == "early stopping" and first["epochs"] < 20
    again = train_model(data, "dpe", cfg, tmp_path / "m.pt", seed=0, resume=True, progress=False)
    assert again["epochs"] == first["epochs"] and again["stop_reason"] == "early stopping"


def test_resume_without_state_raises(flights, tmp_path):
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    data = prepare_data(flights, split, TINY, seed=0, observe=truth_observe)
    with pytest.raises(FileNotFoundError, match="resume state"):
        train_model(data, "dpe", TINY, tmp_path / "x.pt", resume=True, progress=False)


def test_named_configs_load(tmp_path):
    assert TrainConfig.named("cpu") == TrainConfig()
    paper = TrainConfig.named("paper")
    assert (paper.batch_size, paper.lr, paper.lr_nae, paper.max_epochs) == (512, 3e-5, 1e-4, 30000)
    assert (CONFIG_DIR / "train_paper.toml").is_file()
    bad = tmp_path / "bad.toml"
    bad.write_text("batch_size = 8\nlearning_rate = 1.0\n")
    with pytest.raises(ValueError, match="learning_rate"):
        TrainConfig.from_toml(bad)
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)


def test_a_checkpoint_trained_with_another_filter_config_filters_with_it(flights, tmp_path):
    from dataclasses import asdict

    from oipp_est.ekf import EKFConfig, observe_many
    from oipp_learn.checkpoint import read_checkpoint
    from oipp_learn.train import default_observe

    sim = EKFConfig.preset("sim")
    assert sim != EKFConfig()
    split = make_split(flights, ("ball", "box"), ("leaf",), seed=0)
    assert default_observe("sim")[0].config == sim and default_observe("oipp")[0].config == EKFConfig()
    assert default_observe("sim")[1].startswith("default (sim data)")  # the format's own preset
    observe, key = default_observe("oipp", sim)
    data = prepare_data(flights, split, TINY, seed=0, observe=observe, observe_key=key)
    assert data.filter_config == sim
    out = tmp_path / "sim.pt"
    summary = train_model(data, "dpe", TINY, out, seed=0, progress=False)
    assert summary["filter_config"] == asdict(sim)
    payload = read_checkpoint(out)
    assert payload["filter_config"] == asdict(sim) and payload["data"]["ekf"].startswith("custom")
    pred = load_predictor(str(out))
    assert pred.filter_config == sim  # the stored config, not the default
    trajs = flights.trajectories[:2]
    ends = (20, 40)
    default_states = [(o, e) for o in observe_many(trajs) for e in ends]  # made by the default filter
    sim_states = [(o, e) for o in observe_many(trajs, sim) for e in ends]
    refiltered = pred.predict_many(default_states, 0.63)
    np.testing.assert_allclose(refiltered.points, pred.predict_many(sim_states, 0.63).points, atol=1e-9)
    model, window, _ = load_checkpoint(out)
    as_default = LearnedPredictor(model, window).predict_many(default_states, 0.63)  # the old, hard-coded filter
    assert not np.allclose(as_default.points, refiltered.points)
    with pytest.raises(ValueError, match="filter_config"):  # resuming with another filter is refused
        plain = prepare_data(flights, split, TINY, seed=0, observe=default_observe("oipp")[0], observe_key="x")
        train_model(plain, "dpe", replace(TINY, max_epochs=3), out, seed=0, resume=True, progress=False)
