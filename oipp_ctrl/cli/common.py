"""What the ``oipp`` commands share: argparse types for their flags and the data loading they print.

Nothing here imports more than numpy, so that building the parser (``oipp --help``) stays fast.
"""

from __future__ import annotations

import argparse
import math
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


def positive_float(text: str) -> float:
    """A finite number > 0 (argparse type)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def rt_priority(text: str) -> int:
    """An argparse type: a SCHED_FIFO priority, an integer in 1..99."""
    value = int(text)
    if not 1 <= value <= 99:
        raise argparse.ArgumentTypeError(f"expected a real-time priority in 1..99, got {text!r}")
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


def int_list(text: str) -> tuple[int, ...]:
    """An argparse type: ``"0"`` or ``"0,1,2"`` as a tuple of integers (at least one)."""
    try:
        values = tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected one or more comma-separated integers, got {text!r}")
    return values


def seconds_list(text: str) -> tuple[float, ...]:
    """An argparse type: ``"0.25"`` or ``"0.25,0.4"`` as a tuple of finite times >= 0 s (at least one)."""
    try:
        values = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated times in s, got {text!r}") from None
    if not values or not all(math.isfinite(v) and v >= 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected one or more finite times >= 0 s, got {text!r}")
    return values


def add_handover_flag(p: argparse.ArgumentParser) -> None:
    """``--handover T[,T..]``: also catch with the truth before / from T s before the impact."""
    p.add_argument("--handover", type=seconds_list, default=(), metavar="T[,T..]",
                   help="also catch with each predictor's answers and the truth swapped at T s before the impact: "
                        "<name>+truth-early@T (truth until T, the predictor after) and <name>+truth-late@T")


def add_lead_flag(p: argparse.ArgumentParser) -> None:
    """``--calibration-lead physics|own``: the time to impact the error models are binned by."""
    from oipp_est.types import LEADS

    p.add_argument("--calibration-lead", choices=LEADS, default="physics",
                   help="bin the fitted error models by the EKF-physics rollout's time to impact of each query "
                        "(physics, the default: the closest lead for most predictors) or by the predictor's own (own)")


def add_parallel_flags(p: argparse.ArgumentParser, what: str, throws_per_task: int | None = None) -> None:
    """``--jobs N`` and ``--ray [ADDRESS]`` (:mod:`oipp_ctrl.parallel`) of a command whose tasks are ``what``;
    with ``throws_per_task``, also ``--throws-per-task`` (its default)."""
    p.add_argument("--jobs", type=positive_int, default=1,
                   help=f"worker processes of {what} (with --ray local: Ray's CPUs when > 1, else every core)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run the tasks on Ray: an embedded Ray on this machine (no ADDRESS) or the cluster at "
                        "ADDRESS (host:port, or 'auto'); results are the same as without; needs pip install "
                        "\".[ray]\"")
    if throws_per_task is not None:
        p.add_argument("--throws-per-task", type=count, default=throws_per_task,
                       help="throws per prediction and closed-loop task (0: one task per predictor and pair); "
                            "the same results with any --jobs or --ray")


def add_kernels_flag(p: argparse.ArgumentParser) -> None:
    """``--kernels portable|native`` of a command that trains (:mod:`oipp_learn.kernels`)."""
    from oipp_learn.kernels import KERNEL_CHOICES

    p.add_argument("--kernels", choices=KERNEL_CHOICES, default=None,
                   help="training kernels: portable (the same checkpoint on every x86-64 machine; the default, "
                        "unless OIPP_KERNELS says otherwise) or native (this processor's own, about 2-3 times "
                        "faster, reproducible on this machine only)")


def open_executor(args: argparse.Namespace):
    """:func:`oipp_ctrl.parallel.open_executor` of the command's ``--jobs`` and ``--ray``."""
    from oipp_ctrl.parallel import open_executor as opened

    return opened(args.jobs, args.ray)
