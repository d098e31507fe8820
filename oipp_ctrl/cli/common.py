"""What the ``oipp`` commands share: argparse types for their flags and the data loading they print.

Nothing here imports more than numpy, so that building the parser (``oipp --help``) stays fast.
"""

from __future__ import annotations

import argparse
import warnings


def names(text: str | None) -> tuple[str, ...] | None:
    """``"a, b,"`` -> ``("a", "b")``; ``None`` stays ``None`` (a flag that was not given)."""
    if text is None:
        return None
    return tuple(s.strip() for s in text.split(",") if s.strip())


def name_list(text: str) -> str:
    """An argparse type: a comma-separated list with at least one name (returned as given)."""
    if not any(part.strip() for part in text.split(",")):
        raise argparse.ArgumentTypeError(f"expected one or more comma-separated names, got {text!r}")
    return text


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def count(text: str) -> int:
    """An argparse type: an integer >= 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return value


def parse_ks(text: str) -> tuple[int, ...]:
    """``"60,30,10"`` or ranges ``"1:80"`` / ``"5:80:5"`` (inclusive), comma-separated."""
    ks: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if ":" in part:
            bits = [int(b) for b in part.split(":")]
            lo, hi, step = bits[0], bits[1], bits[2] if len(bits) > 2 else 1
            if step < 1:
                raise argparse.ArgumentTypeError(f"--ks range step must be >= 1, got {part!r}")
            ks.extend(range(lo, hi + 1, step))
        elif part:
            ks.append(int(part))
    if not ks or min(ks) < 1:
        raise argparse.ArgumentTypeError(f"--ks needs positive steps to impact, got {text!r}")
    return tuple(sorted(set(ks)))


def parse_checkpoints(items: list[str]) -> dict[str, str]:
    """``--checkpoint NAME=PATH`` arguments as a name -> path mapping."""
    out = {}
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise argparse.ArgumentTypeError(f"--checkpoint expects NAME=PATH, got {item!r}")
        out[name] = path
    return out


def add_checkpoint_flag(p: argparse.ArgumentParser) -> None:
    """The repeatable ``--checkpoint NAME=PATH`` flag of every command that builds predictors."""
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="checkpoint of a learned predictor (repeatable)")


def load_reporting_exclusions(data, fmt: str, plane_height: float):
    """``oipp_est.data.loaders.load`` with each excluded throw printed as one line (not warned)."""
    from oipp_est.data.loaders import load

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exclusions are printed below and kept in the JSON
        loaded = load(data, fmt, plane_height=plane_height)
    for label, reason in loaded.excluded:
        print(f"excluded {label}: {reason}")
    return loaded
