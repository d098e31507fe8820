"""The flags that describe a catcher and its transport, shared by ``oipp serve``, ``replay`` and ``bench``.

Only argparse and the format profiles are imported up front (``oipp --help`` stays fast).
"""

from __future__ import annotations

import argparse

from oipp_est.data.formats import FORMATS, ekf_config, format_profile, plane_height

DEFAULT_FORMAT = "sim"
"""Dataset format whose filter preset and plane height a catcher uses unless told otherwise."""


def add_catcher_flags(p: argparse.ArgumentParser) -> None:

    p.add_argument("--protocol", default="quadruped", help="paper | quadruped | path to a TOML (default: %(default)s)")
    p.add_argument("--predictor", default="ekf-physics", help="predictor name (default: %(default)s)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="checkpoint of a learned predictor (repeatable)")
    p.add_argument("--controller", default="mpc",
                   help="pid | pid-paper | p | mpc | mpc-hedge, or a registered name (default: %(default)s)")
    p.add_argument("--format", default=DEFAULT_FORMAT, choices=FORMATS,
                   help="data format: sets the filter preset and the plane (default: %(default)s)")
    p.add_argument("--data", default=None,
                   help="dataset folder: the throws replayed, the training throws of SVR and EKF-drift "
                   "(unused for --format sim)")
    p.add_argument("--plane-height", type=float, default=None, help="catching plane, m (default: per format)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split and the predictors (default: 0)")
    p.add_argument("--solve-time-limit", type=float, default=None, metavar="S",
                   help="wall-clock limit of each MPC solve, s (its iterate at the limit is used): keeps a slow "
                        "solve within the tick's deadline on a robot, at the price of commands that depend on the "
                        "machine's speed (default: none, the offline loop's commands)")


def add_adapt_flags(p: argparse.ArgumentParser, object_flag: bool = True, memory_file: bool = True) -> None:
    """``--adapt JSON [--object NAME] [--adapt-window N]``: the served catcher learns the thrown object
    (``--object`` with ``object_flag``; and, with ``memory_file``, ``--adapt-memory FILE``: its memory
    outlives the process)."""
    p.add_argument("--adapt", default=None, metavar="JSON",
                   help="few-shot adaptation to the thrown object (oipp_est.adaptation): its prior, a file of "
                        "AdaptationPrior.as_dict() or the JSON of oipp cv --adapt (the --predictor's prior fitted on "
                        "every object); the catcher learns from each throw that lands (default: off)")
    if object_flag:
        p.add_argument("--object", default="",
                       help="name of the object thrown, whose landed throws --adapt learns from (an object-name "
                            "message on the transport names another for the throws after it)")
    p.add_argument("--adapt-window", type=int, default=0, metavar="N",
                   help="landed throws --adapt remembers (default 0: all)")
    if not memory_file:
        return
    p.add_argument("--adapt-memory", default=None, metavar="JSON",
                   help="the catcher's memory of landed throws: read from this file where it exists (its prior then "
                        "stands in for --adapt), written back on exit (default: the memory lives with the process)")


def add_transport_flags(p: argparse.ArgumentParser) -> None:
    from oipp_ctrl.runtime.transport import TransportConfig

    d = TransportConfig()
    p.add_argument("--transport", choices=("udp", "ros2"), default=d.kind,
                   help="UDP datagrams or ROS 2 (DDS through cyclonedds)")
    p.add_argument("--host", default=d.host, help="UDP address (default: %(default)s)")
    p.add_argument("--catcher-port", type=int, default=d.catcher_port,
                   help="UDP port of the catcher (default: %(default)s)")
    p.add_argument("--source-port", type=int, default=d.source_port,
                   help="UDP port of the source (default: %(default)s)")
    p.add_argument("--domain-id", type=int, default=d.domain_id, help="DDS domain (default: %(default)s)")
    p.add_argument("--object-topic", default=d.object_topic, help="ROS 2 topic of the object samples")
    p.add_argument("--object-type", choices=("point", "pose"), default=d.object_type,
                   help="PointStamped or PoseStamped (default: %(default)s)")
    p.add_argument("--base-topic", default=d.base_topic, help="nav_msgs/Odometry of the base (default: %(default)s)")
    p.add_argument("--command-topic", default=d.command_topic, help="ROS 2 topic of the base velocity commands")
    p.add_argument("--command-type", choices=("twist-stamped", "twist"), default=d.command_type,
                   help="TwistStamped or Twist")
    p.add_argument("--impact-topic", default=d.impact_topic, help="ROS 2 topic of the predicted impact point")
    p.add_argument("--object-name-topic", default=d.object_name_topic,
                   help="ROS 2 topic (std_msgs/String) naming the object the next throws are of")
    p.add_argument("--frame-id", default=d.frame_id, help="frame of the ROS 2 messages (z up)")
    p.add_argument("--network", action="store_true",
                   help="DDS on the machine's interfaces (default: loopback only, no multicast)")


TRANSPORT_FLAGS = ("transport", "host", "catcher_port", "source_port", "domain_id", "object_topic", "object_type",
                    "base_topic", "command_topic", "command_type", "impact_topic", "object_name_topic", "frame_id")
CATCHER_FLAGS = ("protocol", "predictor", "controller", "format", "data", "plane_height", "seed", "solve_time_limit")


def transport_config(args):
    from oipp_ctrl.runtime.transport import TransportConfig

    values = {k: getattr(args, k) for k in TRANSPORT_FLAGS if k != "transport"}
    return TransportConfig(kind=args.transport, loopback_only=not args.network, **values)


def load_data(args, plane: float):
    """The dataset of ``--data`` / ``--format`` (``--format sim`` needs no folder)."""
    from oipp_est.data.loaders import load

    if args.data is None and format_profile(args.format).needs_folder:
        raise SystemExit(f"--format {args.format} needs --data DIR (only --format sim has built-in throws)")
    return load(args.data, args.format, plane_height=plane).dataset


def seen_training(args):
    """Training and validation throws of the seen objects (what SVR and EKF-drift are fitted on), as
    ``oipp catch`` takes them."""
    from oipp_ctrl.catch_table import training_throws
    from oipp_est.data.split import make_split

    ds = load_data(args, plane_height(args.format, args.plane_height))
    return training_throws(ds, make_split(ds, None, None, seed=args.seed), args.seed)


def catcher_protocol(args) -> dict:
    """The protocol of ``--protocol``, with ``--solve-time-limit`` as its MPCs' ``time_limit``."""
    from oipp_ctrl.protocol import check_protocol, load_protocol

    protocol = load_protocol(args.protocol)
    if args.solve_time_limit is None:
        return protocol
    if args.controller not in ("mpc", "mpc-hedge"):
        raise SystemExit(f"--solve-time-limit applies to the MPC controllers (mpc, mpc-hedge), not {args.controller!r}")
    if not args.solve_time_limit > 0:
        raise SystemExit(f"--solve-time-limit must be > 0 s, got {args.solve_time_limit}")
    protocol = {**protocol, "mpc": {**protocol.get("mpc", {}), "time_limit": args.solve_time_limit}}
    check_protocol(protocol, f"{args.protocol} with --solve-time-limit")
    return protocol


def build_catcher(args):
    """The catcher the flags describe."""
    from oipp_ctrl.cli.common import parse_checkpoints
    from oipp_ctrl.registry import needs_training
    from oipp_ctrl.runtime.catcher import Catcher

    train = val = None
    if needs_training(args.predictor):
        train, val = seen_training(args)
    catcher = Catcher.from_names(args.predictor, args.controller, catcher_protocol(args),
                                 plane_height=plane_height(args.format, args.plane_height),
                                 checkpoints=parse_checkpoints(args.checkpoint), ekf=ekf_config(args.format),
                                 train=train, val=val, seed=args.seed)
    catcher.memory = adaptation_memory(args)
    catcher.object_name = getattr(args, "object", "")
    return catcher


def adaptation_memory(args):
    """The served catcher's :class:`~oipp_est.adaptation.ObjectMemory` (None without ``--adapt`` or an
    existing ``--adapt-memory``). SystemExit naming the file where one cannot be read or disagrees."""
    from pathlib import Path

    from oipp_est.adaptation import ObjectMemory

    adapt, stored = getattr(args, "adapt", None), getattr(args, "adapt_memory", None)
    if stored and Path(stored).exists():
        try:
            memory = ObjectMemory.from_dict(_read_json("--adapt-memory", stored))
        except ValueError as exc:
            raise SystemExit(f"--adapt-memory {stored}: {exc}") from None
        if adapt and load_adaptation_prior(adapt, args.predictor).as_dict() != memory.prior.as_dict():
            raise SystemExit(f"--adapt-memory {stored} was learned under another prior than --adapt {adapt}")
        return memory
    if stored and not adapt:
        raise SystemExit(f"--adapt-memory {stored} does not exist yet: give --adapt the prior to start it with")
    if not adapt:
        return None
    if args.adapt_window < 0:
        raise SystemExit(f"--adapt-window must be >= 0, got {args.adapt_window}")
    return ObjectMemory(load_adaptation_prior(adapt, args.predictor), args.adapt_window)


def load_adaptation_prior(path: str, predictor: str):
    """The :class:`~oipp_est.adaptation.AdaptationPrior` in ``path``: a prior's dict, or the JSON of
    ``oipp cv --adapt`` (``predictors.<predictor>.adapted.prior``). SystemExit naming what is missing."""
    from oipp_est.adaptation import AdaptationPrior

    d = _read_json("--adapt", path)
    if isinstance(d, dict) and "predictors" in d:
        entry = d["predictors"].get(predictor, {})
        if "adapted" not in entry or "prior" not in entry["adapted"]:
            raise SystemExit(f"--adapt {path}: no adapted prior of predictor {predictor!r} "
                             f"(run oipp cv --adapt with it; the file has {sorted(d['predictors'])})")
        d = entry["adapted"]["prior"]
    try:
        return AdaptationPrior.from_dict(d)
    except ValueError as exc:
        raise SystemExit(f"--adapt {path}: {exc}") from None


def _read_json(flag: str, path: str):
    """The JSON in ``path``, given by ``flag``; SystemExit naming both where it cannot be read."""
    import json
    from pathlib import Path

    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise SystemExit(f"{flag} {path}: cannot read a JSON file ({exc})") from None
