"""The ``oipp`` console script: one dispatcher, each command registered by its own module.

Each command module exposes ``register(subparsers)``, which adds its parser and sets
``func`` to a callable taking the parsed namespace and returning an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = (
    "oipp_est.data.commands",  # oipp data summary|analyze
    "oipp_est.world.commands",  # oipp world generate|calibrate
    "oipp_ctrl.evaluate_command",  # oipp evaluate
    "oipp_learn.commands",  # oipp train, oipp tsne
    "oipp_learn.cv_command",  # oipp cv
    "oipp_ctrl.commands",  # oipp catch, oipp loop
    "oipp_ctrl.runtime.commands",  # oipp serve, oipp replay, oipp bench
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every available command."""
    parser = argparse.ArgumentParser(prog="oipp", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: parse ``argv`` and run the chosen command."""
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
