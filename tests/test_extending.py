"""Adding a data format and a simulated object takes the entries docs/architecture.md names, nothing more.

(Adding a predictor and a controller: tests/ctrl/test_registry.py.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from oipp_est.data import formats, loaders
from oipp_est.types import DT
from oipp_est.world import catalogue
from oipp_est.world.builtin import cache_key, dataset_meta
from oipp_est.world.simulation import WorldConfig, simulate


def _read_tsv(path):
    """A toy reader: tab-separated t, x, y, z (z up)."""
    rows = np.loadtxt(path, delimiter="\t", ndmin=2)
    return rows[:, 0], rows[:, 1:4]


def test_a_new_recording_format_is_a_profile_and_a_layout(tmp_path, monkeypatch):
    profile = formats.FormatProfile("lab-tsv", up_axis="z", plane_height=0.8, ekf_preset="real")
    monkeypatch.setitem(formats.PROFILES, "lab-tsv", profile)  # the entry in oipp_est/data/formats.py
    monkeypatch.setitem(loaders.LAYOUTS, "lab-tsv", loaders.RecordingLayout("*", ".tsv", str, _read_tsv))  # loaders
    t = np.arange(130) * DT
    p = np.column_stack([2.0 * t, 0.1 * t, 1.6 + 3.0 * t - 4.905 * t**2])
    (tmp_path / "puck").mkdir()
    np.savetxt(tmp_path / "puck" / "puck_0.tsv", np.column_stack([t, p]), delimiter="\t")
    loaded = loaders.load(tmp_path, "lab-tsv", plane_height=formats.plane_height("lab-tsv"))
    (traj,) = loaded.dataset.trajectories
    assert traj.object_name == "puck" and np.allclose(traj.p, p) and not loaded.excluded
    assert formats.ekf_config("lab-tsv") == formats.ekf_config("oipp-csv")


def test_a_new_simulated_object_is_one_catalogue_entry(monkeypatch):
    before = cache_key(dataset_meta(1, 0, WorldConfig()))
    base = catalogue.get_spec("ball")
    toy = dataclasses.replace(base, name="toy_ball", mass=2 * base.mass, source="test: a heavier ball")
    monkeypatch.setitem(catalogue.CATALOGUE, "toy_ball", toy)  # the entry in oipp_est/world/catalogue.py
    (heavy,), (ball,) = simulate(["toy_ball"], 1, seed=4), simulate(["ball"], 1, seed=4)
    assert heavy.object_name == "toy_ball" and heavy.p.shape[1] == 3
    # same release (the same seed and throw settings), half the drag deceleration: it flies farther
    assert np.hypot(*(heavy.p[-1, :2] - heavy.p[0, :2])) > np.hypot(*(ball.p[-1, :2] - ball.p[0, :2]))
    assert cache_key(dataset_meta(1, 0, WorldConfig())) != before  # the built-in dataset rebuilds itself
    monkeypatch.delitem(catalogue.CATALOGUE, "toy_ball")
    assert cache_key(dataset_meta(1, 0, WorldConfig())) == before
    monkeypatch.setitem(catalogue.CATALOGUE, "ball", dataclasses.replace(base, cd0=base.cd0 + 0.01))
    assert cache_key(dataset_meta(1, 0, WorldConfig())) != before  # so does an edited one
