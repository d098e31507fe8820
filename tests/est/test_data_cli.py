"""The ``oipp data`` commands end to end."""

from __future__ import annotations

import json

import pytest

from oipp_ctrl.cli import main


@pytest.mark.real
def test_analyze_real_folders_side_by_side(oipp_real, nae_real, tmp_path):
    out = tmp_path / "pds.json"
    plot = tmp_path / "pds.png"
    assert main(["data", "analyze", str(oipp_real), str(nae_real), "--format", "oipp-csv", "--format", "nae-npz",
                 "--json", str(out), "--plot", str(plot)]) == 0
    objects = json.loads(out.read_text())["objects"]
    assert objects["ball"]["pds_mean"] == pytest.approx(0.092, rel=0.03)
    lifting = [objects[o]["pds_mean"] for o in ("big_sized_plane", "boomerang", "carpet", "soft_frisbee")]
    nae = [objects[o]["pds_mean"] for o in ("Bamboo", "Bottle", "Green")]
    assert max(nae) < min(lifting)
    assert plot.stat().st_size > 10_000


@pytest.mark.real
def test_summary_reports_exclusions_and_glitches(oipp_real, tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["data", "summary", str(oipp_real), "--format", "oipp-csv", "--json", str(out)]) == 0
    stats = json.loads(out.read_text())["objects"]
    assert 0.15 < stats["ball"]["glitch_rate"] < 0.4
    assert stats["empty_bottle"]["excluded"] >= 1
    assert "excluded empty_bottle#" in capsys.readouterr().out
