"""The ``oipp`` dispatcher: light imports, version, help texts, the error policy and ``oipp loop``."""

from __future__ import annotations

import argparse
import errno
import os
import signal
import subprocess
import sys
import time
import tomllib
from importlib import import_module, metadata
from pathlib import Path

import numpy as np
import pytest

from oipp_ctrl import cli
from oipp_ctrl.cli import build_parser, main
from oipp_ctrl.cli import data as data_commands
from oipp_est.types import CheckpointError, DataError

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "casadi", "sklearn", "matplotlib", "scipy.signal", "osqp")


def _run(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env={**os.environ, **env})


def _parsers(parser: argparse.ArgumentParser):
    """``parser`` and every sub-command parser below it."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield from _parsers(sub)


def _subcommand_actions(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield action


# --- imports, version -------------------------------------------------------------------

def test_building_the_parser_imports_no_heavy_dependency():
    code = ("import sys; from oipp_ctrl.cli import build_parser; build_parser(); "
            f"print(sorted(m for m in {HEAVY!r} if m in sys.modules))")
    done = _run("-c", code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]", "imported while building the parser: " + done.stdout


def test_version_is_the_installed_distributions(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out == f"oipp {metadata.version('oipp')}\n"


# --- help texts ---------------------------------------------------------------------------

def test_every_parser_shows_the_defaults_of_its_options():
    checked = 0
    for parser in _parsers(build_parser()):
        assert issubclass(parser.formatter_class, cli.HelpFormatter), parser.prog
        formatter = parser._get_formatter()
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction | argparse._VersionAction | argparse._SubParsersAction):
                continue
            if cli._shows_default(action):
                text = " ".join(formatter._format_action(action).split())
                assert "(default: " in text, f"{parser.prog} {action.option_strings}: {text}"
                checked += 1
    assert checked >= 30  # the commands have dozens of options with defaults


def test_default_formatter_stays_quiet_about_unset_defaults():
    parser = cli.Parser(prog="p")
    parser.add_argument("--n", type=int, default=3, help="count")
    parser.add_argument("--bare", type=float, default=0.5)
    parser.add_argument("--unset", help="optional value")
    parser.add_argument("--flag", action="store_true", help="a switch")
    parser.add_argument("--said", default=1, help="a value (default: one)")
    text = " ".join(parser.format_help().split())
    assert "count (default: 3)" in text and "--bare BARE (default: 0.5)" in text
    assert "optional value --flag" in text and "a switch --said" in text  # no "(default: None/False)"
    assert "(default: one) (default" not in text


def test_every_command_has_a_one_line_help_and_description():
    root = build_parser()
    for parser in _parsers(root):
        if parser is not root:
            assert parser.description and "\n" not in parser.description, parser.prog
        for action in _subcommand_actions(parser):
            for choice in action._choices_actions:
                assert choice.help and "\n" not in choice.help, f"{parser.prog} {choice.dest}"
    assert cli.one_line("First line\ncontinued.\n\nSecond paragraph.") == "First line continued."


def test_loop_documents_its_flags(capsys):
    with pytest.raises(SystemExit):
        main(["loop", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for expected in ("--kp X Y proportional gain per axis, 1/s (default: 7 4", "--ki X Y integral gain",
                     "--kd X Y derivative gain", "--latency LATENCY actuation delay, s", "(default: 0.0)",
                     "--plot PLOT output PNG"):
        assert expected in text


# --- error policy -------------------------------------------------------------------------

def _toml_error() -> tomllib.TOMLDecodeError:
    try:
        tomllib.loads("a = ")
    except tomllib.TOMLDecodeError as exc:
        return exc
    raise AssertionError("tomllib accepted 'a = '")


def _user_errors():
    from oipp_ctrl.registry import UnknownPredictorError
    from oipp_ctrl.runtime.transport import TransportError
    from oipp_est.world.settings import WorldConfigError

    data, usage = 1, 2
    return [
        (DataError("throws/ball_0.csv: row 3: NaN or infinite position"), "throws/ball_0.csv: row 3: NaN or infinite",
         data),
        (CheckpointError("m.pt: format version 9"), "m.pt: format version 9", data),
        (WorldConfigError("w.toml [sensor]: unknown key(s) ['noise']"), "w.toml [sensor]: unknown key(s)", data),
        (UnknownPredictorError("unknown predictor 'gpt'"), "unknown predictor 'gpt'", usage),
        (TransportError("port 5005 in use"), "port 5005 in use", usage),
        (_toml_error(), "Invalid value (at end of document)", data),
        (FileNotFoundError(errno.ENOENT, "No such file or directory", "a.toml"), "a.toml: No such file or directory",
         data),
        (IsADirectoryError(errno.EISDIR, "Is a directory", "out"), "out: Is a directory", data),
        (PermissionError(errno.EACCES, "Permission denied", "/x"), "/x: Permission denied", data),
        (FileExistsError("out.json exists (--json); pass --force"), "out.json exists (--json)", usage),
        (SystemExit("give --format once"), "give --format once", usage),
        (DataError("first line\n  second line"), "first line; second line", data),
    ]


@pytest.fixture
def raising(monkeypatch):
    """Make ``oipp data summary`` raise the given exception."""

    def arrange(exc: BaseException) -> None:
        def run(args):
            raise exc

        monkeypatch.setattr(data_commands, "run_summary", run)

    monkeypatch.delenv(cli.DEBUG_ENV, raising=False)
    return arrange


def test_user_errors_print_one_line_and_exit_1_for_input_2_for_usage(raising, capsys):
    for exc, message, code in _user_errors():
        raising(exc)
        assert main(["data", "summary", "--format", "sim"]) == code, repr(exc)
        err = capsys.readouterr().err
        assert err.startswith(f"oipp data summary: error: {message}"), err
        assert err.count("\n") == 1 and "Traceback" not in err


def test_every_listed_user_error_is_an_exception_class():
    for qualified in cli.DATA_ERRORS + cli.USAGE_ERRORS:
        module, _, name = qualified.rpartition(".")
        assert issubclass(getattr(import_module(module), name), Exception), qualified
    assert set(cli.user_error_types()) >= {DataError, CheckpointError, FileNotFoundError, tomllib.TOMLDecodeError}


@pytest.mark.parametrize("exc", [RuntimeError("bug"), ValueError("plain"), KeyError("k"), TypeError("t")])
def test_other_exceptions_keep_their_traceback(raising, exc):
    raising(exc)
    with pytest.raises(type(exc)):
        main(["data", "summary", "--format", "sim"])


def test_exit_codes_and_usage_errors_keep_argparse_behaviour(raising, capsys):
    raising(SystemExit(3))
    with pytest.raises(SystemExit) as info:
        main(["data", "summary", "--format", "sim"])
    assert info.value.code == 3
    with pytest.raises(SystemExit) as info:
        main(["data", "summary"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: oipp data summary") and "the following arguments are required: --format" in err


def test_interrupt_exits_130(raising, capsys):
    raising(KeyboardInterrupt())
    assert main(["data", "summary", "--format", "sim"]) == 130
    assert capsys.readouterr().err == "oipp data summary: interrupted\n"


def test_debug_flag_and_environment_reraise(raising, monkeypatch):
    raising(DataError("bad.csv: row 1: junk"))
    with pytest.raises(DataError, match="junk"):
        main(["--debug", "data", "summary", "--format", "sim"])
    monkeypatch.setenv(cli.DEBUG_ENV, "1")
    with pytest.raises(DataError, match="junk"):
        main(["data", "summary", "--format", "sim"])
    raising(KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        main(["data", "summary", "--format", "sim"])
    monkeypatch.setenv(cli.DEBUG_ENV, "0")
    assert main(["data", "summary", "--format", "sim"]) == 130


def test_console_script_reports_a_bad_folder_in_one_line(tmp_path):
    missing = tmp_path / "nope"
    done = _run("-m", "oipp_ctrl", "data", "summary", str(missing), "--format", "oipp-csv")
    assert done.returncode == 1 and "Traceback" not in done.stderr
    assert done.stderr == f"oipp data summary: error: {missing}: not a folder\n"
    debug = _run("-m", "oipp_ctrl", "data", "summary", str(missing), "--format", "oipp-csv", OIPP_DEBUG="1")
    assert debug.returncode == 1
    assert "Traceback" in debug.stderr and "DataError" in debug.stderr


# --- oipp loop ----------------------------------------------------------------------------

def _max_pole(loop, gain: float) -> float:
    import control

    return float(np.abs(control.poles(control.feedback(gain * loop, 1))).max())


@pytest.mark.parametrize("latency", [0.0, 0.03])
def test_loop_gain_margin_is_the_gain_factor_at_which_the_loop_goes_unstable(latency):
    from oipp_ctrl.analysis import analyse, loop_transfer
    from oipp_ctrl.pid import PIDConfig
    from oipp_ctrl.robot import RobotConfig

    pid, robot = PIDConfig(), RobotConfig(latency=latency)
    for axis in (0, 1):
        rep = analyse(pid, robot, axis)
        loop, _ = loop_transfer(pid, robot, axis)
        assert 1 < rep.gain_margin < np.inf and rep.lower_gain_margin is None
        assert 0 < rep.gain_margin_hz <= 60.0 + 1e-9
        for gain in np.geomspace(1e-5, 0.98 * rep.gain_margin, 12):
            assert _max_pole(loop, gain) < 1, (axis, gain)
        assert _max_pole(loop, 1.02 * rep.gain_margin) > 1


def test_loop_prints_margins_with_their_meaning_and_both_plots(tmp_path, capsys):
    out = tmp_path / "plots" / "loop.png"
    assert main(["loop", "--plot", str(out)]) == 0
    text = capsys.readouterr().out
    assert "axis x: gain margin 12.63 (+22.0 dB at 60.00 Hz), phase margin 91.2 deg" in text
    assert "gain margin 0.00" not in text
    assert "gain margin: the factor by which the loop gain can grow before the closed loop goes unstable" in text
    assert out.stat().st_size > 10_000 and (tmp_path / "plots" / "loop_y.png").stat().st_size > 10_000
    assert main(["loop", "--plot", str(out), "--kp", "-1", "4", "--force"]) == 2
    assert "oipp loop: error: PIDConfig.kp must be two gains >= 0" in capsys.readouterr().err


def test_loop_without_a_plot_prints_the_margins_only(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["loop"]) == 0
    assert "axis y: gain margin" in capsys.readouterr().out and not list(tmp_path.iterdir())


def test_existing_outputs_are_never_overwritten_without_force(tmp_path, capsys):
    out = tmp_path / "loop.png"
    out.write_bytes(b"keep me")
    assert main(["loop", "--plot", str(out)]) == 2
    assert f"{out} exists (--plot); pass --force" in capsys.readouterr().err
    assert out.read_bytes() == b"keep me" and not (tmp_path / "loop_y.png").exists()  # nothing ran
    assert main(["loop", "--plot", str(out), "--force"]) == 0
    assert out.read_bytes() != b"keep me"
    assert all(any(a.dest == "force" for a in sub._actions) for sub in _subparsers(build_parser()))


# --- the runtime commands -----------------------------------------------------------------

def test_runtime_commands_need_data_only_outside_the_simulator(capsys):
    assert main(["bench", "tick", "--format", "oipp", "--predictors", "newton"]) == 2
    assert capsys.readouterr().err == ("oipp bench tick: error: --format oipp needs --data DIR "
                                       "(only --format sim has built-in throws)\n")
    assert main(["replay", "--faults", "dropout=2", "--json", "unused.json"]) == 2
    assert capsys.readouterr().err.startswith("oipp replay: error: --faults: shares in [0, 1)")
    with pytest.raises(SystemExit) as info:
        main(["serve", "--format", "csv"])
    assert info.value.code == 2 and "invalid choice: 'csv'" in capsys.readouterr().err


@pytest.mark.parametrize(("flag", "value", "message"), [
    ("--controllers", ",", "one or more comma-separated names"),
    ("--predictors", " , ", "one or more comma-separated names"),
    ("--jobs", "0", "integer >= 1"),
    ("--trials", "-3", "integer >= 1"),
    ("--objects-per-group", "-1", "integer >= 0"),
])
def test_catch_refuses_empty_lists_and_impossible_counts(flag, value, message, capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["catch", "--format", "sim", flag, value, "--json", str(tmp_path / "c.json"),
              "--table", str(tmp_path / "c.md"), "--plot-dir", str(tmp_path / "p")])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()


def _subparsers(parser):
    """Every leaf sub-command parser of ``parser``."""
    import argparse

    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                leaves = _subparsers(sub)
                out.extend(leaves or [sub])
    return out


def test_ctrl_c_ends_the_console_script_within_its_grace_inside_a_long_library_call():
    """A Ctrl-C during one long compiled call (which defers Python's KeyboardInterrupt until it
    returns) ends the process within the grace period, with status 130 and the message."""
    code = ("import numpy as np, sys\n"
            "from oipp_ctrl.cli import _exit_soon_after_ctrl_c\n"
            "_exit_soon_after_ctrl_c(0.3)\n"
            "a = np.random.default_rng(0).random((4000, 4000))\n"
            "print('ready', flush=True)\n"
            "for _ in range(20):\n"
            "    np.linalg.svd(a)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout.readline().strip() == "ready"
    time.sleep(0.5)  # inside the first decomposition (seconds long)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    rc = proc.wait(timeout=60)
    took = time.perf_counter() - t0
    assert rc == 130 and "interrupted" in proc.stderr.read()
    assert took < 2.5, f"took {took:.2f} s"  # grace 0.3 s; one decomposition alone takes longer
