"""The shipped checkpoints: every model loads by name, offline, is small and was trained on sim."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est.impact import trajectory_impact
from oipp_learn.checkpoint import read_checkpoint
from oipp_learn.models import MODEL_SPECS
from oipp_learn.predictor import load_predictor, shipped_checkpoint
from oipp_learn.train import fields_read_by, stored_config
from tests.synth import drag_flight, truth_observation

MAX_BYTES = 2 * 1024 * 1024
"""Size limit of a shipped checkpoint."""

EARLY_IE = 0.5
"""Largest acceptable impact error 60 steps before impact on a plain drag flight, m (untrained
weights are off by more than 1 m there)."""


SHIPPED = sorted([*MODEL_SPECS, "oipp-fusion"])


@pytest.fixture(scope="module")
def default_sim_split():
    """The default split of the built-in simulated dataset, as a checkpoint stores it."""
    from oipp_est.data.loaders import load
    from oipp_est.data.split import make_split
    from oipp_learn.train import TrainConfig, split_to_dict

    return split_to_dict(make_split(load(None, "sim", plane_height=0.63).dataset)), TrainConfig.named("cpu")


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_checkpoints_are_the_documented_training_runs(name, default_sim_split):
    """Trained on the default split (so that no test throw of `oipp evaluate --format sim` was seen in
    training) with the shipped cpu config."""
    split, cfg = default_sim_split
    payload = read_checkpoint(shipped_checkpoint(name))
    assert payload["split"] == split
    # fields added to the config after a checkpoint was trained read as their defaults then; a
    # network does not read the fusion's own fields
    stored = fields_read_by(stored_config(payload["train_config"]), payload["model"])
    assert stored == cfg.read_by(payload["model"])


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_checkpoint(name):
    path = shipped_checkpoint(name)
    assert path.stat().st_size <= MAX_BYTES
    payload = read_checkpoint(path)
    assert payload["model"] == name
    assert payload["data"]["format"] == "sim"  # never weights trained on the real recordings
    pred = load_predictor(name)
    traj = drag_flight(np.random.default_rng(0), "ball", 0, 0.05)
    obs = truth_observation(traj)
    imp = trajectory_impact(traj, 0.63, truth=True)
    out = pred.predict_many([(obs, imp.index - 60), (obs, imp.index - 10)], 0.63)
    assert np.isfinite(out.points).all() and np.all(out.time_to_impact > 0)
    err = np.linalg.norm(out.points[:, :2] - imp.point[:2], axis=1)
    assert err[0] < EARLY_IE, f"{name}: IE {err[0]:.3f} m at k = 60 on a plain drag flight"
