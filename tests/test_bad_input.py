"""Bad input through the command line, case by case: one line naming the problem, the exit status
of its kind (1: input, 2: usage), no traceback, and no output file written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from oipp_ctrl.cli import main
from oipp_est.data.store import save_dataset
from oipp_est.types import Dataset
from oipp_learn.predictor import shipped_checkpoint
from tests.synth import parabola

DATA, USAGE = 1, 2


def _csv_folder(root: Path, rows: str | bytes) -> Path:
    (root / "ball").mkdir(parents=True)
    path = root / "ball" / "ball_0.csv"
    path.write_bytes(rows if isinstance(rows, bytes) else rows.encode())
    return path


def _throw_rows(scale_t: float = 1.0, bad_row: int | None = None) -> str:
    flight = parabola(60)
    t, p = flight.t, flight.p[:, [0, 2, 1]]  # the CSV files are y up
    if bad_row is not None:
        p[bad_row, 1] = 1e9
    return "".join(f"{ti * scale_t},{x},{y},{z}\n" for ti, (x, y, z) in zip(t, p, strict=True))


def _project_data(root: Path) -> Path:
    trajs = [parabola(130, v0=np.array([3.0, 0.5, 3.5]) + 0.05 * i).trajectory(name, i)
             for name, n in (("ball", 6), ("box", 2)) for i in range(n)]
    save_dataset(Dataset(trajs, "tiny"), root)
    return root


def case_coordinate_beyond_100_m(tmp):
    path = _csv_folder(tmp / "d", _throw_rows(bad_row=7))
    return ["data", "summary", str(tmp / "d"), "--format", "oipp-csv"], DATA, f"{path}: row 7: coordinate beyond 100 m"


def case_times_in_milliseconds(tmp):
    path = _csv_folder(tmp / "d", _throw_rows(scale_t=1000.0))
    return ["data", "summary", str(tmp / "d"), "--format", "oipp-csv"], DATA, f"{path}: median time step"


def case_binary_csv(tmp):
    path = _csv_folder(tmp / "d", "t,x,y,z\n".encode("utf-16"))
    return ["data", "summary", str(tmp / "d"), "--format", "oipp-csv"], DATA, f"{path}:"


def case_folder_named_like_a_recording(tmp):
    (tmp / "d" / "ball" / "ball_0.csv").mkdir(parents=True)
    return ["data", "summary", str(tmp / "d"), "--format", "oipp-csv"], DATA, "not a file"


def case_truncated_npz(tmp):
    folder = tmp / "d" / "trimmed_Ball_1"
    folder.mkdir(parents=True)
    flight = parabola(40)
    np.savez(folder / "trimmed_Ball_0.npz", time_step=flight.t, position=flight.p)
    raw = (folder / "trimmed_Ball_0.npz").read_bytes()
    (folder / "trimmed_Ball_0.npz").write_bytes(raw[: len(raw) // 2])
    return ["data", "summary", str(tmp / "d"), "--format", "nae-npz"], DATA, "trimmed_Ball_0.npz: unreadable npz"


def case_manifest_of_the_wrong_shape(tmp):
    (tmp / "d").mkdir()
    (tmp / "d" / "manifest.json").write_text("[]")
    return ["data", "summary", str(tmp / "d"), "--format", "oipp"], DATA, "manifest.json"


def case_checkpoint_of_another_model(tmp):
    data = _project_data(tmp / "d")
    return (["evaluate", "--data", str(data), "--format", "oipp", "--predictors", "nae", "--seen", "ball",
             "--unseen", "box", "--checkpoint", f"nae={shipped_checkpoint('dpe')}"], DATA,
            "checkpoint holds model 'dpe', expected 'nae'")


def case_unknown_format(tmp):
    return ["catch", "--data", str(tmp), "--format", "csv"], DATA, "unknown format 'csv'"


def case_missing_protocol(tmp):
    return ["catch", "--format", "sim", "--protocol", str(tmp / "nope.toml")], DATA, "protocol config"


def case_protocol_typo(tmp):
    bad = tmp / "typo.toml"
    bad.write_text("[mpc]\nhorizn = 3\n")
    return ["catch", "--format", "sim", "--protocol", str(bad)], DATA, "[mpc]: unknown key(s) ['horizn']"


def case_no_controller(tmp):
    return ["catch", "--format", "sim", "--controllers", ","], USAGE, "expected one or more comma-separated names"


def case_zero_jobs(tmp):
    return ["catch", "--format", "sim", "--jobs", "0"], USAGE, "expected an integer >= 1"


def case_negative_objects_per_group(tmp):
    return ["catch", "--format", "sim", "--objects-per-group", "-1"], USAGE, "expected an integer >= 0"


def case_unknown_controller(tmp):
    data = _project_data(tmp / "d")
    return (["catch", "--data", str(data), "--format", "oipp", "--predictors", "oracle", "--controllers", "lqr",
             "--seen", "ball", "--unseen", "box"], USAGE, "unknown controller(s) ['lqr']")


def case_unknown_predictor(tmp):
    data = _project_data(tmp / "d")
    return (["evaluate", "--data", str(data), "--format", "oipp", "--predictors", "gpt", "--seen", "ball",
             "--unseen", "box"], USAGE, "unknown predictor 'gpt'")


def _prior_file(path: Path, per_predictor: str | None = None) -> Path:
    """A few-shot prior's dict in ``path``; under ``per_predictor``, in the layout of ``oipp cv --adapt``."""
    import json

    from oipp_est.adaptation import AdaptationPrior

    eye = np.eye(3)[None]
    d = AdaptationPrior((0.0, float("inf")), np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye,
                        0.02 * eye, np.ones(1), np.ones(1)).as_dict()
    if per_predictor is not None:
        d = {"predictors": {per_predictor: {"adapted": {"prior": d}}}}
    path.write_text(json.dumps(d))
    return path


def _catch_tiny(tmp, predictors: str, prior: Path) -> list[str]:
    return ["catch", "--data", str(_project_data(tmp / "d")), "--format", "oipp", "--predictors", predictors,
            "--controllers", "pid", "--seen", "ball", "--unseen", "box", "--adapt", str(prior)]


def case_catch_adapt_nothing_but_the_oracle(tmp):
    return _catch_tiny(tmp, "oracle", _prior_file(tmp / "p.json")), USAGE, "no predictor to adapt besides the oracle"


def case_catch_adapt_one_prior_for_two_predictors(tmp):
    return (_catch_tiny(tmp, "oracle,newton,ekf-physics", _prior_file(tmp / "p.json")), USAGE,
            "holds one prior, for one predictor, but 2 are caught")


def case_catch_adapt_a_predictor_without_a_prior(tmp):
    path = _prior_file(tmp / "cv.json", per_predictor="newton")
    return _catch_tiny(tmp, "ekf-physics", path), USAGE, "no adapted prior of predictor 'ekf-physics'"


CASES = {name.removeprefix("case_"): fn for name, fn in globals().copy().items() if name.startswith("case_")}


@pytest.mark.parametrize("name", list(CASES))
def test_bad_input_is_one_line_of_its_kind_and_writes_nothing(name, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("OIPP_DEBUG", raising=False)
    argv, code, message = CASES[name](tmp_path)
    out = tmp_path / "out"
    argv = [*argv, "--json", str(out / "r.json")]
    before = sorted(p for p in tmp_path.rglob("*"))
    try:
        status = main(argv)
    except SystemExit as exc:  # argparse's own usage errors
        status = exc.code
    err = capsys.readouterr().err
    assert status == code, err
    assert message in err, err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("oipp ") and ": error: " in last and message in last
    assert not out.exists() and sorted(p for p in tmp_path.rglob("*")) == before  # nothing written
