"""The shipped checkpoints: every model loads by name, offline, is small and was trained on sim."""

from __future__ import annotations

import numpy as np
import pytest
from learn_synth import drag_flight, truth_observation

from oipp_est.impact import trajectory_impact
from oipp_learn.checkpoint import read_checkpoint
from oipp_learn.models import MODEL_SPECS
from oipp_learn.predictor import load_predictor, shipped_checkpoint

MAX_BYTES = 2 * 1024 * 1024
"""Size limit of a shipped checkpoint."""

EARLY_IE = 0.5
"""Largest acceptable impact error 60 steps before impact on a plain drag flight, m (untrained
weights are off by more than 1 m there)."""


@pytest.mark.parametrize("name", sorted(MODEL_SPECS))
def test_shipped_checkpoint(name):
    path = shipped_checkpoint(name)
    assert path.stat().st_size <= MAX_BYTES
    payload = read_checkpoint(path)
    assert payload["model"] == name
    assert payload["data"]["format"] == "sim"  # never weights trained on the real recordings
    assert payload["train_config"] == read_checkpoint(shipped_checkpoint("dpe"))["train_config"]
    pred = load_predictor(name)
    traj = drag_flight(np.random.default_rng(0), "ball", 0, 0.05)
    obs = truth_observation(traj)
    imp = trajectory_impact(traj, 0.63, truth=True)
    out = pred.predict_many([(obs, imp.index - 60), (obs, imp.index - 10)], 0.63)
    assert np.isfinite(out.points).all() and np.all(out.time_to_impact > 0)
    err = np.linalg.norm(out.points[:, :2] - imp.point[:2], axis=1)
    assert err[0] < EARLY_IE, f"{name}: IE {err[0]:.3f} m at k = 60 on a plain drag flight"
