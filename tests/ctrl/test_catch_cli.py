"""``oipp catch`` end to end on a tiny project-format dataset: files, layout, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest

from oipp_ctrl import report
from oipp_ctrl.cli import main
from oipp_est.data.store import save_dataset
from oipp_est.types import Dataset
from tests.synth import parabola

RADII = ["0.05", "0.10", "0.15", "0.20"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    rng = np.random.default_rng(3)  # per throw: its release velocity, then 2 mm noise on the 1.5 s above 0.3 m
    trajs = [parabola(180, p0=(0.0, 0.0, 1.6), v0=np.array([2.4, 0.3, 2.0]) + rng.normal(0.0, 0.2, 3)).above(0.3)
             .trajectory(name, i, noise=0.002, rng=rng, truth=True, source="synthetic")
             for name, count in (("ball", 10), ("box", 2)) for i in range(count)]
    out = tmp_path_factory.mktemp("tiny")
    save_dataset(Dataset(trajs, "tiny"), out)
    return out


def _catch(data, out, *extra):
    args = ["catch", "--data", str(data), "--format", "oipp", "--predictors", "oracle,ekf-physics",
            "--controllers", "pid,p,mpc", "--trials", "3", "--seen", "ball", "--unseen", "box",
            "--json", str(out / "c.json"), "--table", str(out / "c.md"), "--plot-dir", str(out / "plots"), *extra]
    assert main(args) == 0
    return json.loads((out / "c.json").read_text())


@pytest.fixture(scope="module")
def run(tiny_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("run1")
    return out, _catch(tiny_data, out)


def test_json_layout_is_the_issues(run):
    out, res = run
    assert res["radii"] == [0.05, 0.10, 0.15, 0.20]
    assert list(res["results"]) == [f"{p}/{c}" for p in ("oracle", "ekf-physics") for c in ("pid", "p", "mpc")]
    for rates in res["results"].values():
        assert set(rates) == {"seen", "unseen"}
        for group in rates.values():
            assert list(group) == RADII
            assert all(0.0 <= v <= 1.0 for v in group.values())
            assert list(group.values()) == sorted(group.values())  # a wider basket never catches less
    # the oracle from a 0.3 m disc with 0.7 s to go always catches; so does the bound
    for ctrl in ("pid", "p", "mpc"):
        assert all(v == 1.0 for g in res["results"][f"oracle/{ctrl}"].values() for v in g.values())
    assert all(v == 1.0 for g in res["bound"].values() for v in g.values())
    assert res["prediction_errors"]["oracle"] == {"point": 0.0, "time": 0.0}
    assert 0.0 < res["prediction_errors"]["ekf-physics"]["point"] < 0.5
    assert res["details"]["oracle/mpc"]["solves"] > 0 and res["details"]["oracle/pid"]["solves"] == 0
    assert res["schema_version"] == 1 and res["oipp_version"]
    config = json.loads((out / "c.config.json").read_text())
    assert config.pop("schema_version") == 1 and config.pop("oipp_version") == res["oipp_version"]
    assert config.pop("libraries") == res["libraries"]
    assert config == res["config"]
    assert config["seen"] == ["ball"] and config["unseen"] == ["box"]
    assert config["catch"]["trials_per_object"] == 3 and config["throws_with_trials"] == {"seen": 1, "unseen": 2}


def test_markdown_is_laid_out_like_table_one(run):
    out, res = run
    lines = (out / "c.md").read_text().splitlines()
    header = next(i for i, ln in enumerate(lines) if ln.startswith("| Method"))
    assert lines[header] == "| Method | Controller | " + " | ".join(f"r={r}" for r in RADII) + " |"
    end = next(i for i in range(header, len(lines)) if not lines[i].startswith("|"))
    rows = lines[header + 2 : end]
    assert len(rows) == 7 and rows[-1].startswith("| physical bound |")
    cells = rows[5].strip("|").split("|")  # ekf-physics / mpc
    assert [c.strip() for c in cells[:2]] == ["ekf-physics", "mpc"]
    seen, unseen = cells[2].strip().split("/")
    assert float(seen) == pytest.approx(res["results"]["ekf-physics/mpc"]["seen"]["0.05"], abs=0.005)
    assert float(unseen) == pytest.approx(res["results"]["ekf-physics/mpc"]["unseen"]["0.05"], abs=0.005)


def test_markdown_ends_with_the_r010_matrix(run):
    out, res = run
    text = (out / "c.md").read_text()
    matrix = text[text.index("Success at r = 0.10 m"):].splitlines()
    header = next(ln for ln in matrix if ln.startswith("| Method"))
    ctrls = [c.strip() for c in header.strip("|").split("|")[1:]]
    row = next(ln for ln in matrix if ln.startswith("| ekf-physics |")).strip("|").split("|")
    cell = row[1 + ctrls.index("mpc")].strip()
    assert cell == "{:.2f}/{:.2f}".format(*(res["results"]["ekf-physics/mpc"][g]["0.10"] for g in ("seen", "unseen")))
    with pytest.raises(ValueError, match="radius 0.33"):
        report.radius_matrix(res, 0.33)


def test_plots_are_png_files(run):
    out, _ = run
    names = {"success_vs_radius.png", "paths_seen.png", "paths_unseen.png",
             "error_vs_time_seen.png", "error_vs_time_unseen.png"}
    assert {p.name for p in (out / "plots").iterdir()} == names
    for name in names:
        assert (out / "plots" / name).read_bytes()[:8] == PNG_MAGIC


def _untimed(res: dict) -> dict:
    return {key: value for key, value in res.items() if key != "timing"}


def test_same_seed_same_json_another_seed_other_trials(run, tiny_data, tmp_path):
    _, first = run
    assert _untimed(_catch(tiny_data, tmp_path)) == _untimed(first)
    other = _catch(tiny_data, tmp_path, "--seed", "5", "--force")
    assert other["details"]["ekf-physics/mpc"] != first["details"]["ekf-physics/mpc"]


@pytest.mark.slow
def test_same_seed_same_json_regardless_of_jobs(run, tiny_data, tmp_path):
    _, first = run
    assert _untimed(_catch(tiny_data, tmp_path, "--jobs", "2")) == _untimed(first)


def test_unknown_controller_is_refused(tiny_data, tmp_path, capsys):
    args = ["catch", "--data", str(tiny_data), "--format", "oipp", "--predictors", "oracle", "--controllers",
            "pid,lqr", "--json", str(tmp_path / "c.json"), "--table", str(tmp_path / "c.md"),
            "--plot-dir", str(tmp_path / "plots")]
    assert main(args) == 2
    assert "oipp catch: error: unknown controller(s)" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()


def test_output_files_are_optional(tiny_data, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["catch", "--data", str(tiny_data), "--format", "oipp", "--predictors", "oracle", "--controllers",
                 "pid", "--trials", "2", "--seen", "ball", "--unseen", "box"]) == 0
    assert "| oracle | pid |" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
    assert main(["catch", "--data", str(tiny_data), "--format", "oipp", "--predictors", "oracle", "--controllers",
                 "pid", "--trials", "2", "--seen", "ball", "--unseen", "box", "--json", "c.json"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.config.json", "c.json"]


def test_handover_rows_are_in_the_table_and_the_json(tiny_data, tmp_path, capsys):
    assert main(["catch", "--data", str(tiny_data), "--format", "oipp", "--predictors", "oracle,ekf-physics",
                 "--controllers", "pid", "--trials", "2", "--seen", "ball", "--unseen", "box", "--handover", "0.25",
                 "--json", str(tmp_path / "c.json")]) == 0
    out = capsys.readouterr().out
    assert "| ekf-physics+truth-early@0.25 | pid |" in out and "| ekf-physics+truth-late@0.25 | pid |" in out
    result = json.loads((tmp_path / "c.json").read_text())
    assert set(result["results"]) == {"oracle/pid", "ekf-physics/pid", "ekf-physics+truth-early@0.25/pid",
                                      "ekf-physics+truth-late@0.25/pid"}
    assert result["config"]["handover"] == [0.25]


def test_adapted_rows_learn_from_the_objects_earlier_throws(tiny_data, tmp_path, capsys):
    """``--adapt`` with the JSON of ``oipp cv --adapt``: each predictor is caught again as
    ``<name>+adapted``; its answers differ from the plain ones, the oracle gets no such row, and
    the run's config records the prior's file and the memory's window."""
    from oipp_est.adaptation import AdaptationPrior

    eye = np.eye(3)[None]
    prior = AdaptationPrior((0.0, float("inf")), np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye,
                            0.02 * eye, np.ones(1), np.ones(1))
    cv_json = tmp_path / "cv.json"
    cv_json.write_text(json.dumps({"predictors": {"ekf-physics": {"adapted": {"prior": prior.as_dict()}}}}))
    assert main(["catch", "--data", str(tiny_data), "--format", "oipp", "--predictors", "oracle,ekf-physics",
                 "--controllers", "pid", "--trials", "4", "--seen", "ball", "--unseen", "box", "--adapt",
                 str(cv_json), "--adapt-window", "3", "--json", str(tmp_path / "c.json")]) == 0
    assert "| ekf-physics+adapted | pid |" in capsys.readouterr().out
    result = json.loads((tmp_path / "c.json").read_text())
    assert set(result["results"]) == {"oracle/pid", "ekf-physics/pid", "ekf-physics+adapted/pid"}
    errors = result["prediction_errors"]
    assert errors["ekf-physics+adapted"] != errors["ekf-physics"]
    assert result["config"]["adapt"] == str(cv_json) and result["config"]["adapt_window"] == 3


@pytest.mark.parametrize("bad", ["-0.1", "x", "inf", ""])
def test_a_bad_handover_time_is_refused(tiny_data, tmp_path, capsys, bad):
    with pytest.raises(SystemExit) as exc:
        main(["catch", "--data", str(tiny_data), "--format", "oipp", "--predictors", "oracle", f"--handover={bad}"])
    assert exc.value.code == 2
    assert "argument --handover" in capsys.readouterr().err
