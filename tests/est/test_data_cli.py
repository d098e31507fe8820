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
    # the authors' capture pads its frames, the NAE one does not
    assert objects["ball"]["inserted_rate"] > 0.04
    assert max(objects[o]["inserted_rate"] for o in ("Bamboo", "Bottle", "Green")) < 0.005
    assert plot.stat().st_size > 10_000


@pytest.mark.real
def test_summary_reports_exclusions_and_glitches(oipp_real, tmp_path, capsys):
    out = tmp_path / "s.json"
    assert main(["data", "summary", str(oipp_real), "--format", "oipp-csv", "--json", str(out)]) == 0
    stats = json.loads(out.read_text())["objects"]
    assert 0.15 < stats["ball"]["glitch_rate"] < 0.4
    assert stats["empty_bottle"]["excluded"] >= 1
    # the sand can's marker turns on a ~6 cm circle: the one object a single rotation explains
    can = stats["sand_can"]
    assert can["tumble_ratio"] < 0.3 < min(s["tumble_ratio"] for o, s in stats.items() if o != "sand_can")
    assert 0.04 < can["tumble_radius"] < 0.09 and 1.8 < can["tumble_frequency"] < 3.5
    assert "excluded empty_bottle#" in capsys.readouterr().out


def _small_builtin(monkeypatch, tmp_path):
    """``--format sim`` loads 2 throws per object (cached under tmp_path) instead of 100."""
    from oipp_est.world import builtin

    real = builtin.load_builtin
    monkeypatch.setenv("OIPP_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(builtin, "load_builtin", lambda: real(2, 3))


def test_summary_and_analyze_of_the_simulator_need_no_folder(monkeypatch, tmp_path, capsys):
    _small_builtin(monkeypatch, tmp_path)
    out = tmp_path / "s.json"
    assert main(["data", "summary", "--format", "sim", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["objects"]["ball"]["throws"] == 2
    assert main(["data", "analyze", "--format", "sim", "--json", str(out)]) == 2  # never clobbered silently
    assert "pass --force" in capsys.readouterr().err
    assert main(["data", "analyze", "--format", "sim", "--json", str(out), "--force"]) == 0
    objects = json.loads(out.read_text())["objects"]
    assert objects["ball"]["dataset"] == "sim" and objects["ball"]["pds_mean"] > 0
    assert "sim           ball" in capsys.readouterr().out


def test_analyze_pairs_formats_with_folders():
    from oipp_ctrl.cli.data import dataset_pairs

    assert dataset_pairs(["a", "b"], ["oipp-csv"]) == [("a", "oipp-csv"), ("b", "oipp-csv")]
    assert dataset_pairs([], ["sim"]) == [(None, "sim")]
    assert dataset_pairs(["a"], ["sim", "nae-npz"]) == [(None, "sim"), ("a", "nae-npz")]
    for dirs, formats in ((["a"], ["sim"]), ([], ["oipp-csv"]), (["a", "b"], ["oipp-csv", "sim"])):
        with pytest.raises(SystemExit, match="folder"):
            dataset_pairs(dirs, formats)


def test_data_commands_report_a_bad_file_in_one_line(tmp_path, capsys):
    bad = tmp_path / "ball" / "ball_0.csv"
    bad.parent.mkdir()
    bad.write_text("".join(f"{i / 120},0.0,1.5,{1e9 if i == 7 else 0.0}\n" for i in range(30)))
    assert main(["data", "summary", str(tmp_path), "--format", "oipp-csv"]) == 1  # an input error
    err = capsys.readouterr().err
    assert err == f"oipp data summary: error: {bad}: row 7: coordinate beyond 100 m in [0.0, 1.5, 1000000000.0] " \
                  "(positions must be in metres)\n"
    assert main(["data", "analyze", str(tmp_path), str(tmp_path), "--format", "oipp-csv", "--format", "nae-npz",
                 "--format", "oipp", "--json", str(tmp_path / "a.json")]) == 2
    assert capsys.readouterr().err.startswith("oipp data analyze: error: give --format once")
