"""Result files: atomic writes, and the stamps every JSON result carries."""

from __future__ import annotations

import json
from importlib import metadata

from oipp_est import outputs


def test_a_json_result_is_stamped_with_schema_package_and_library_releases(tmp_path):
    payload = {"config": {"seed": 0}, "libraries": "overwritten", "schema_version": 99}
    path = outputs.write_json(tmp_path / "r.json", payload)
    got = json.loads(path.read_text())
    assert list(got)[:3] == ["schema_version", "oipp_version", "libraries"]
    assert got["schema_version"] == outputs.SCHEMA_VERSION and got["config"] == {"seed": 0}
    assert set(got["libraries"]) == set(outputs.RESULT_LIBRARIES)
    assert got["libraries"]["numpy"] == metadata.version("numpy")
    assert got["libraries"]["torch"] == metadata.version("torch")
    assert payload["libraries"] == "overwritten"  # the input is unchanged
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left


def test_a_missing_library_is_named_missing(monkeypatch):
    monkeypatch.setattr(outputs, "RESULT_LIBRARIES", ("numpy", "no-such-distribution-oipp"))
    assert outputs.library_versions() == {"numpy": metadata.version("numpy"), "no-such-distribution-oipp": "missing"}


def test_an_unstamped_file_keeps_its_layout(tmp_path):
    path = outputs.write_json(tmp_path / "r.json", {"ekf-physics": 1.0}, stamp=False)
    assert json.loads(path.read_text()) == {"ekf-physics": 1.0}
