"""The ``oipp`` console script: one dispatcher, each command registered by its own module.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable taking the parsed namespace and returning an exit code. Command
modules import their heavy dependencies (torch, casadi, scikit-learn, matplotlib, ...) inside
the functions that run a command, so that building the parser (``oipp --help``) stays fast.

Every parser of every command shares :class:`HelpFormatter` (defaults shown) and a one-line
description. :func:`main` applies the error policy of ``docs/errors.md``: an expected user
error prints one line ``oipp <command>: error: <message>`` and exits 2 (usage) or 1 (input), an interrupt exits 130,
anything else is a bug and keeps its traceback; ``--debug`` (or ``OIPP_DEBUG=1``) re-raises.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import multiprocessing
import os
import signal
import socket
import sys
import threading
import time

DESCRIPTION = "OIPP: impact-point prediction of thrown objects and catching control."
"""The one-line description of ``oipp --help``."""

COMMAND_MODULES = tuple(f"oipp_ctrl.cli.{name}" for name in (
    "data",  # oipp data summary|analyze
    "world",  # oipp world generate|calibrate
    "evaluate",  # oipp evaluate
    "train",  # oipp train
    "tsne",  # oipp tsne
    "cv",  # oipp cv
    "catch",  # oipp catch
    "sweep",  # oipp sweep
    "loop",  # oipp loop
    "serve",  # oipp serve
    "replay",  # oipp replay
    "bench",  # oipp bench tick
))
"""One module per command, in the order ``oipp --help`` lists them; each has ``register(subparsers)``."""

EXIT_USAGE_ERROR = 2
"""Exit status of a usage error: argparse's, a flag value the command refuses, an output that exists."""

EXIT_DATA_ERROR = 1
"""Exit status of an input error: a file, recording, checkpoint or config that is missing or malformed.
(A bug exits 1 too, but with Python's traceback instead of one line.)"""

EXIT_INTERRUPTED = 130
"""Exit status after Ctrl-C (128 + SIGINT, as shells report it)."""

PATH_ERRORS = (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError)
"""Operating-system errors about an input path the user gave: data errors (so is ``tomllib.TOMLDecodeError``)."""

DATA_ERRORS = (
    "oipp_est.types.DataError",
    "oipp_est.types.CheckpointError",
    "oipp_est.config.ConfigError",
)
"""The project's own exceptions for bad input data, by ``module.Class``: exit :data:`EXIT_DATA_ERROR`."""

USAGE_ERRORS = (
    "oipp_ctrl.registry.UnknownPredictorError",
    "oipp_ctrl.registry.UnknownControllerError",
    "oipp_ctrl.runtime.transport.TransportError",
    "oipp_ctrl.runtime.realtime.RealtimeError",
    "oipp_ctrl.parallel.ExecutorError",
)
"""The project's own exceptions for a bad flag value, by ``module.Class``: exit :data:`EXIT_USAGE_ERROR`
(so is :class:`FileExistsError`, an output that exists without ``--force``).

Both lists are looked up among the modules already imported when an error happens (an exception
of a module that was never imported cannot have been raised), so that the dispatcher imports none
of them up front."""

DEBUG_ENV = "OIPP_DEBUG"
"""Environment variable that, set to 1, makes :func:`main` re-raise with the full traceback."""

EPILOG = ("Run 'oipp COMMAND --help' for the options of a command. Exit status: 0 success; 2 usage error; "
          "1 input error (both one line on stderr); 130 interrupted; 1 with a traceback: a bug. --debug or "
          "OIPP_DEBUG=1 shows the traceback of every error (docs/errors.md).")


def one_line(text: str | None) -> str | None:
    """The first paragraph of ``text`` on one line (a command's help, never a whole docstring)."""
    if not text:
        return text
    return " ".join(text.strip().split("\n\n")[0].split())


def _shows_default(action: argparse.Action) -> bool:
    """Whether the help of ``action`` should end with its default."""
    default = action.default
    if default is None or default is False or default is argparse.SUPPRESS:
        return False
    if isinstance(default, list | tuple) and not default:
        return False
    if action.help is argparse.SUPPRESS or "(default" in (action.help or ""):
        return False
    return bool(action.option_strings) or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Argparse's defaults formatter, quiet about ``None`` / ``False`` / empty defaults and
    about helps that already state their default; options without a help get their default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        return f"{text} (default: %(default)s)".lstrip() if _shows_default(action) else text

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help and _shows_default(action):
            action = copy.copy(action)
            action.help = "(default: %(default)s)"
        return super()._format_action(action)


class _SubParsers(argparse._SubParsersAction):
    """Sub-commands whose help and description are one line (the description defaults to the
    help) and which remember their full name (``oipp data summary``) for error messages."""

    def add_parser(self, name: str, **kwargs) -> argparse.ArgumentParser:
        help_line = kwargs.get("help")
        if help_line not in (None, argparse.SUPPRESS):
            kwargs["help"] = help_line = one_line(help_line)
        else:
            help_line = None
        kwargs["description"] = one_line(kwargs.get("description") or help_line)
        parser = super().add_parser(name, **kwargs)
        parser.set_defaults(_command=parser.prog)
        flags = ", ".join("--" + f.replace("_", "-") for f in OUTPUT_FLAGS + OUTPUT_DIR_FLAGS)
        parser.add_argument("--force", action="store_true", help=f"overwrite the outputs ({flags}) if they exist")
        return parser


class Parser(argparse.ArgumentParser):
    """The parser class of ``oipp`` and of all its sub-commands (see :class:`HelpFormatter`)."""

    def __init__(self, *args, formatter_class: type = HelpFormatter, **kwargs) -> None:
        super().__init__(*args, formatter_class=formatter_class, **kwargs)
        self.register("action", "parsers", _SubParsers)


def version() -> str:
    """The installed version of the ``oipp`` distribution."""
    from oipp_est.outputs import package_version  # here: importlib.metadata, needed by --version only

    return package_version()


class _VersionAction(argparse._VersionAction):
    """``--version``, which looks the version up only when asked."""

    def __call__(self, parser, namespace, values, option_string=None):
        self.version = f"%(prog)s {version()}"
        super().__call__(parser, namespace, values, option_string)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every available command."""
    parser = Parser(prog="oipp", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action=_VersionAction, help="print the version of oipp and exit")
    parser.add_argument("--debug", action="store_true",
                        help=f"re-raise errors with their full traceback (also: {DEBUG_ENV}=1)")
    parser.set_defaults(_command="oipp")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def _imported(qualified_names: tuple[str, ...]) -> list[type[BaseException]]:
    found = []
    for qualified in qualified_names:
        module, _, cls = qualified.rpartition(".")
        if module in sys.modules:
            found.append(getattr(sys.modules[module], cls))
    return found


def data_error_types() -> tuple[type[BaseException], ...]:
    """The exception classes that are input-data errors, among the modules imported so far."""
    import tomllib

    return (*PATH_ERRORS, tomllib.TOMLDecodeError, *_imported(DATA_ERRORS))


def usage_error_types() -> tuple[type[BaseException], ...]:
    """The exception classes that are usage errors, among the modules imported so far."""
    return (FileExistsError, *_imported(USAGE_ERRORS))


def user_error_types() -> tuple[type[BaseException], ...]:
    """Every exception class that is a user error (usage or data), among the modules imported so far."""
    return usage_error_types() + data_error_types()


def error_message(exc: BaseException) -> str:
    """The one-line message of a user error."""
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc) or type(exc).__name__
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())


def _debugging(args: argparse.Namespace) -> bool:
    return bool(args.debug) or os.environ.get(DEBUG_ENV, "") not in ("", "0")


OUTPUT_FLAGS = ("json", "table", "plot")
"""Output-file flags that a command run never overwrites without ``--force``."""

OUTPUT_DIR_FLAGS = ("plot_dir",)
"""Output-folder flags: a folder that already holds files is not written into without ``--force``."""


def refuse_clobbering(args: argparse.Namespace) -> None:
    """Raise :class:`FileExistsError` before anything runs when an output file exists, or an
    output folder holds files (no ``--force``)."""
    if getattr(args, "force", False):
        return
    for flag in OUTPUT_FLAGS:
        value = getattr(args, flag, None)
        if isinstance(value, str | os.PathLike) and os.path.isfile(value):
            raise FileExistsError(f"{value} exists (--{flag}); pass --force to overwrite it, or choose another path")
    for flag in OUTPUT_DIR_FLAGS:
        value = getattr(args, flag, None)
        if isinstance(value, str | os.PathLike) and os.path.isdir(value) and any(os.scandir(value)):
            raise FileExistsError(f"{value} already holds files (--{flag.replace('_', '-')}); pass --force to write "
                                  "over them, or choose another folder")


TASK_ERROR = "oipp_ctrl.parallel.TaskError"
"""A failed task of a command's executor (:mod:`oipp_ctrl.parallel`): judged by the exception it carries."""


def task_cause(exc: BaseException) -> tuple[BaseException, str]:
    """The exception a failed task raised and `` (in task ...)`` naming it; ``(exc, "")`` for any other."""
    task_error = _imported((TASK_ERROR,))
    if task_error and isinstance(exc, task_error[0]):
        return exc.cause, f" (in task {exc.where})"
    return exc, ""


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse ``argv``, run the chosen command and return its exit status.

    Argparse's usage errors exit through argparse (status 2). A user error prints one line
    ``oipp <command>: error: <message>`` to stderr and returns 2 for a usage error
    (:data:`USAGE_ERRORS`, an existing output, ``SystemExit`` with a message) or 1 for an input
    error (:data:`DATA_ERRORS`, :data:`PATH_ERRORS`, a TOML syntax error), also when a task of
    the command's executor raised it (the line then names the task); Ctrl-C returns 130;
    any other exception propagates with its traceback. With ``--debug`` or ``OIPP_DEBUG=1``
    every exception propagates.
    """
    args = build_parser().parse_args(argv)
    try:
        refuse_clobbering(args)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if _debugging(args):
            raise
        print(f"{args._command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemExit as exc:
        if _debugging(args) or not isinstance(exc.code, str):
            raise
        print(f"{args._command}: error: {error_message(exc)}", file=sys.stderr)
        return EXIT_USAGE_ERROR
    except Exception as exc:
        cause, where = task_cause(exc)
        if _debugging(args) or not isinstance(cause, user_error_types()):
            raise
        print(f"{args._command}: error: {error_message(cause)}{where}", file=sys.stderr)
        return EXIT_USAGE_ERROR if isinstance(cause, usage_error_types()) else EXIT_DATA_ERROR


INTERRUPT_GRACE = 0.5
"""Seconds a Ctrl-C waits for the command to stop by itself before the process exits anyway, s."""


def _exit_soon_after_ctrl_c(grace: float = INTERRUPT_GRACE) -> None:
    """Make a Ctrl-C end the process within ``grace`` s even inside a long library call.

    Python raises ``KeyboardInterrupt`` only when the main thread returns to the interpreter;
    a single call into a compiled library (an SVR fit, a large array operation) can take
    seconds. The signal's wake-up byte reaches a watcher thread at once; if the command has not
    exited ``grace`` s later, the watcher stops the worker processes and exits with status 130.
    Outputs are written atomically (temp file + rename), so none is left half-written.
    """
    reader, writer = socket.socketpair()
    writer.setblocking(False)
    signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)

    def watch(reader: socket.socket, _writer: socket.socket) -> None:  # holds the writing end open
        while signal.SIGINT not in reader.recv(64):
            pass
        time.sleep(grace)
        for child in multiprocessing.active_children():
            child.terminate()
        print("oipp: interrupted", file=sys.stderr, flush=True)
        os._exit(EXIT_INTERRUPTED)

    threading.Thread(target=watch, args=(reader, writer), name="ctrl-c", daemon=True).start()


def entry() -> None:
    """The ``oipp`` console script: :func:`main`, then exit without the interpreter's teardown.

    When a command returns, its outputs are written and closed (atomically, ``oipp_est.outputs``);
    tearing down the libraries it imported (torch, scikit-learn, matplotlib) takes another
    1.5-3 s, which neither a finished command nor a Ctrl-C should wait for. An exception that
    propagates (a bug, ``--debug``) and argparse's own exits leave the normal way. A Ctrl-C
    ends the process within :data:`INTERRUPT_GRACE` s (:func:`_exit_soon_after_ctrl_c`).
    """
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        _exit_soon_after_ctrl_c()
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    entry()
