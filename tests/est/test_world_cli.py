"""``oipp world generate`` (same seed, same bytes) and ``oipp world calibrate`` on the real data."""

from __future__ import annotations

import json

import pytest

from oipp_ctrl.cli import main
from oipp_est.data.store import load_dataset
from oipp_est.world.catalogue import CATALOGUE


def _bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_generate_writes_the_project_format_with_the_same_bytes_for_the_same_seed(tmp_path):
    for name in ("a", "b"):
        assert main(["world", "generate", "--out", str(tmp_path / name), "--throws-per-object", "2",
                     "--seed", "4"]) == 0
    main(["world", "generate", "--out", str(tmp_path / "c"), "--throws-per-object", "2", "--seed", "5"])
    assert _bytes(tmp_path / "a") == _bytes(tmp_path / "b")
    assert _bytes(tmp_path / "a")["ball.npz"] != _bytes(tmp_path / "c")["ball.npz"]
    ds = load_dataset(tmp_path / "a")
    assert len(ds) == 2 * len(CATALOGUE) and all(tr.has_truth for tr in ds)
    meta = json.loads((tmp_path / "a" / "world_config.json").read_text())
    assert meta["seed"] == 4 and meta["config"]["sensor"]["noise_std"] == 0.001


def test_generate_rejects_unknown_config_keys(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nnoise = 1\n")
    assert main(["world", "generate", "--out", str(tmp_path / "x"), "--config", str(bad),
                 "--throws-per-object", "1"]) == 1  # an input error
    assert "unknown key(s) ['noise']" in capsys.readouterr().err


@pytest.mark.real
def test_calibrate_writes_an_honest_table(oipp_real, tmp_path):
    out = tmp_path / "cal.json"
    assert main(["world", "calibrate", "--json", str(out), "--real", str(oipp_real), "--throws-per-object", "4",
                 "--plot-dir", str(tmp_path / "plots")]) == 0
    table = json.loads(out.read_text())
    assert len(table["rows"]) == 12
    for row in table["rows"]:
        assert row["nearest"] in CATALOGUE and row["namesake_stats"] is not None
        assert row["nearest_distance"] <= row["namesake_distance"] + 1e-12
    assert table["coverage"]["sim_objects_above_0.25"] >= 5
    assert (tmp_path / "plots" / "calibration_overlay.png").stat().st_size > 10_000
