"""``oipp sweep``: score a grid of filter, controller and protocol settings.

The work is :mod:`oipp_ctrl.sweep`. Example (the PID/P gain search of docs/control.md, a packaged sweep)::

    oipp sweep --config tune_pid --json out/tune_pid.json --table out/tune_pid.md --plot out/tune_pid.png

``--config`` is a packaged sweep (``oipp_ctrl/configs/sweeps/<name>.toml``: ``tune_pid``,
``tune_ekf``) or a path to a sweep TOML; ``--data``, ``--format`` and ``--set KEY=VALUE`` replace
the file's ``[sweep]`` keys. The
table is printed in any case; ``--json`` writes the result with the run's configuration under
``"config"`` (and beside it as ``<json>.config.json``), ``--plot`` the score surface. The grid
points run as tasks on ``--jobs N`` processes or on Ray (``--ray [ADDRESS]``), with the same result.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from oipp_ctrl.cli.common import add_parallel_flags, open_executor

# the sweep (data loading, filter, controllers) and matplotlib are imported where the command runs


def register(subparsers) -> None:
    """Add the ``sweep`` command."""
    p = subparsers.add_parser("sweep", help="score a grid of filter, controller and protocol settings",
                              description=__doc__.splitlines()[0])
    p.add_argument("--config", required=True, metavar="SWEEP",
                   help="packaged sweep name (tune_pid, tune_ekf) or a sweep TOML path")
    p.add_argument("--data", default=None, help="dataset folder (replaces the file's [sweep] data)")
    p.add_argument("--format", default=None, help="data format (replaces the file's [sweep] format)")
    p.add_argument("--set", action="append", default=[], type=setting, metavar="KEY=VALUE", dest="settings",
                   help="replace a [sweep] key, VALUE in TOML syntax (e.g. protocol=paper, per_object=2); repeatable")
    add_parallel_flags(p, "the grid points")
    p.add_argument("--json", default=None, help="result JSON (its config beside it as .config.json)")
    p.add_argument("--table", default=None, help="Markdown table file (the table is printed in any case)")
    p.add_argument("--plot", default=None, help="PNG of the score surface")
    p.set_defaults(func=run_sweep)


def setting(text: str) -> tuple[str, object]:
    """An argparse type: ``KEY=VALUE`` with a TOML value (a bare word is a string)."""
    import tomllib

    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"--set expects KEY=VALUE, got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    return key.strip(), parsed


def run_sweep(args: argparse.Namespace) -> int:
    """The ``sweep`` command."""
    from oipp_ctrl import sweep as sw

    sweep = sw.load_sweep(args.config, **{**dict(args.settings), "data": args.data, "format": args.format})
    with open_executor(args) as executor:
        result = sw.run_sweep(sweep, executor)
    config = sw.run_config(sweep)
    result["config"] = config
    title = f"Sweep {Path(sweep.file).stem}"
    text = sw.markdown(result, title)
    if args.json:
        from oipp_ctrl import report

        report.write_json(args.json, result)
        report.write_json(Path(args.json).with_suffix(".config.json"), config)
    if args.table:
        from oipp_est.outputs import write_text

        write_text(args.table, text)
    if args.plot:
        sw.plot(result, args.plot)
    print(text)
    return 0
