"""``oipp serve`` (a catcher on a transport), ``oipp replay`` (recorded throws into it) and
``oipp bench tick`` (per-tick cost of the online catcher).

Examples::

    oipp serve --transport ros2 --protocol quadruped --predictor oipp-nae --controller mpc
    oipp replay --data ../shared/data/oipp-real --format oipp-csv --throws 100 --transport udp \\
        --protocol quadruped --predictor ekf-physics --controller mpc --json out/replay.json
    oipp bench tick --predictors newton,ekf-physics,oipp-nae --controller mpc --protocol quadruped --json out/tick.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

DEFAULT_FORMAT = "sim"
"""Dataset format whose filter preset and plane height a catcher uses unless told otherwise."""


def _add_catcher_flags(p: argparse.ArgumentParser) -> None:
    from oipp_est.data.loaders import FORMATS  # light: numpy only

    p.add_argument("--protocol", default="quadruped", help="paper | quadruped | path to a TOML (default: %(default)s)")
    p.add_argument("--predictor", default="ekf-physics", help="predictor name (default: %(default)s)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH",
                   help="checkpoint of a learned predictor (repeatable)")
    p.add_argument("--controller", default="mpc", help="pid | pid-paper | p | mpc (default: %(default)s)")
    p.add_argument("--format", default=DEFAULT_FORMAT, choices=FORMATS,
                   help="data format: sets the filter preset and the plane (default: %(default)s)")
    p.add_argument("--data", default=None,
                   help="dataset folder: the throws replayed, the SVR's training throws (unused for --format sim)")
    p.add_argument("--plane-height", type=float, default=None, help="catching plane, m (default: per format)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split and the predictors (default: 0)")


def _add_transport_flags(p: argparse.ArgumentParser) -> None:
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
    p.add_argument("--frame-id", default=d.frame_id, help="frame of the ROS 2 messages (z up)")
    p.add_argument("--network", action="store_true",
                   help="DDS on the machine's interfaces (default: loopback only, no multicast)")


_TRANSPORT_FLAGS = ("transport", "host", "catcher_port", "source_port", "domain_id", "object_topic", "object_type",
                    "base_topic", "command_topic", "command_type", "impact_topic", "frame_id")
_CATCHER_FLAGS = ("protocol", "predictor", "controller", "format", "data", "plane_height", "seed")


def _transport_config(args):
    from oipp_ctrl.runtime.transport import TransportConfig

    values = {k: getattr(args, k) for k in _TRANSPORT_FLAGS if k != "transport"}
    return TransportConfig(kind=args.transport, loopback_only=not args.network, **values)


def _plane(args) -> float:
    from oipp_est.data.loaders import DEFAULT_PLANE_HEIGHT

    return DEFAULT_PLANE_HEIGHT[args.format] if args.plane_height is None else args.plane_height


def _load(args, plane_height: float):
    """The dataset of ``--data`` / ``--format`` (``--format sim`` needs no folder)."""
    from oipp_est.data.loaders import load

    if args.data is None and args.format != "sim":
        raise SystemExit(f"--format {args.format} needs --data DIR (only --format sim has built-in throws)")
    return load(args.data, args.format, plane_height=plane_height).dataset


def _ekf(fmt: str):
    from oipp_est.ekf import EKFConfig

    return EKFConfig.preset("sim" if fmt == "sim" else "real")


def _svr_training(args):
    """Training and validation throws of the seen objects (the SVR's), as ``oipp catch`` takes them."""
    from oipp_est.data.split import augment, make_split, subset

    ds = _load(args, _plane(args))
    split = make_split(ds, None, None, seed=args.seed)
    return augment(subset(ds, split, "train", "seen"), rng=args.seed), subset(ds, split, "val", "seen")


def build_catcher(args):
    """The catcher the flags describe."""
    from oipp_ctrl.evaluate_command import parse_checkpoints
    from oipp_ctrl.runtime.catcher import Catcher

    train = val = None
    if args.predictor == "svr":
        train, val = _svr_training(args)
    return Catcher.from_names(args.predictor, args.controller, args.protocol, plane_height=_plane(args),
                              checkpoints=parse_checkpoints(args.checkpoint), ekf=_ekf(args.format),
                              train=train, val=val, seed=args.seed)


def run_serve(args) -> int:
    """The ``serve`` command."""
    from oipp_ctrl.runtime.serve import serve
    from oipp_ctrl.runtime.transport import open_catcher

    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})  # a core of its own: no migration, no sharing with the source
    catcher = build_catcher(args)
    catcher.warm_up()
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    with open_catcher(_transport_config(args)) as endpoint:
        print(f"ready: {args.predictor} + {args.controller}, {args.protocol} protocol, {args.transport}", flush=True)
        try:
            stats = serve(catcher, endpoint, measured_base=not args.sim_base, duration=args.duration,
                          idle_exit=args.idle_exit, stop=lambda: bool(stopping))
        except KeyboardInterrupt:
            stats = None
    if stats is not None and args.stats:
        Path(args.stats).write_text(json.dumps(stats.to_dict(catcher), indent=2))
    return 0


def _serve_argv(args, stats: Path) -> list[str]:
    argv = [sys.executable, "-m", "oipp_ctrl", "serve", "--stats", str(stats), "--idle-exit", "30"]
    for key in _CATCHER_FLAGS + _TRANSPORT_FLAGS:
        value = getattr(args, key)
        if value is not None:
            argv += [f"--{key.replace('_', '-')}", str(value)]
    for ck in args.checkpoint:
        argv += ["--checkpoint", ck]
    if args.network:
        argv.append("--network")
    if args.serve_cpu is not None:
        argv += ["--cpu", str(args.serve_cpu)]
    return argv


def _pick_throws(args, config):
    """Throws to replay (copy 0, crossing after the history) of the chosen objects, in a seeded order."""
    from oipp_ctrl.catching import prepare_case

    ds = _load(args, config.plane_height)
    names = [s.strip() for s in args.objects.split(",")] if args.objects else ds.objects
    ds = ds.select(names)
    trajs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unusable throws are skipped here, counted by the caller
        for i in np.random.default_rng(args.seed).permutation(len(ds)):
            tr = ds[int(i)]
            if tr.copy_id == 0 and prepare_case(tr, "replay", config) is not None:
                trajs.append(tr)
            if len(trajs) == args.throws:
                break
    return trajs


def _offline_misses(args, trajs, cases, starts, robot, protocol, config) -> np.ndarray:
    """The offline closed loop on the same trials (batched predictions, the same controller)."""
    from oipp_ctrl.catching import predict_cases, simulate_throw, smooth_predictions
    from oipp_ctrl.evaluate_command import parse_checkpoints
    from oipp_ctrl.protocol import make_controller
    from oipp_ctrl.registry import make_predictor
    from oipp_est.ekf import observe_many

    ekf = _ekf(args.format)
    train = val = None
    if args.predictor == "svr":
        train, val = _svr_training(args)
    pred = make_predictor(args.predictor, train=train, val=val, checkpoints=parse_checkpoints(args.checkpoint),
                          seed=args.seed, ekf=ekf)
    preds = predict_cases(pred, cases, observe_many(trajs, ekf), config.plane_height)
    misses = []
    for case, p, st in zip(cases, preds, starts, strict=True):
        p = smooth_predictions(case, p, config.target_smoothing)
        ctrl = make_controller(args.controller, robot, protocol)
        misses.append(simulate_throw(case, p, ctrl, robot, st[None]).miss[0])
    return np.array(misses)


def run_replay(args) -> int:
    """The ``replay`` command."""
    from oipp_ctrl.catching import prepare_case
    from oipp_ctrl.protocol import catch_config, load_protocol, robot_config
    from oipp_ctrl.runtime.replay import Faults, back_to_back, replay
    from oipp_ctrl.runtime.transport import open_source

    try:
        faults = Faults.parse(args.faults)
    except ValueError as exc:  # a malformed --faults value: a user error
        raise SystemExit(str(exc)) from exc
    protocol = load_protocol(args.protocol)
    robot = robot_config(protocol)
    config, _ = catch_config(protocol, _plane(args), args.seed)
    wire = None
    if args.transport == "ros2":
        from oipp_ctrl.runtime.ros2 import wire_stamp as wire
    trajs = back_to_back(_pick_throws(args, config), wire=wire)
    cases = [prepare_case(tr, "replay", config) for tr in trajs]
    if not cases:
        raise SystemExit("replay: no usable throws (none crosses the plane after the history)")
    rng = np.random.default_rng([args.seed, 1])
    radius = config.start_radius * np.sqrt(rng.uniform(size=len(cases)))
    angle = rng.uniform(0, 2 * np.pi, len(cases))
    starts = [c.impact + r * np.array([np.cos(a), np.sin(a)]) for c, r, a in zip(cases, radius, angle, strict=True)]
    server, stats_path = None, Path(tempfile.mkdtemp()) / "serve_stats.json"
    if not args.connect:
        server = subprocess.Popen(_serve_argv(args, stats_path), stdout=subprocess.PIPE, text=True)
        line = server.stdout.readline()
        if not line.startswith("ready"):
            server.kill()
            raise SystemExit(f"replay: the catcher did not start (said {line!r})")
    try:
        with open_source(_transport_config(args)) as endpoint:
            t0 = time.perf_counter()
            runs = replay(endpoint, trajs, cases, starts, robot, rate=args.rate, faults=faults, seed=args.seed)
            wall = time.perf_counter() - t0
    finally:
        serve_stats = None
        if server is not None:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=30)
            serve_stats = json.loads(stats_path.read_text()) if stats_path.is_file() else None
    misses = np.array([r.miss for r in runs])
    offline = _offline_misses(args, trajs, cases, starts, robot, protocol, config)
    lat = np.concatenate([r.latency_ms for r in runs]) if runs else np.zeros(0)
    deadline_ms = robot.dt * 1e3
    result = {
        "throws": len(runs), "trials": len(runs),
        "success": {f"{r:.2f}": float(np.mean(misses <= r)) for r in config.radii},
        "offline_success": {f"{r:.2f}": float(np.mean(offline <= r)) for r in config.radii},
        "same_outcome_as_offline": float(np.mean([np.array_equal(misses <= r, offline <= r) for r in config.radii])),
        "max_miss_difference_m": float(np.max(np.abs(misses - offline))),
        "latency_ms": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
        if lat.size else None,
        "deadline_misses": int((lat > deadline_ms).sum() + sum(r.unanswered for r in runs)),
        "late_ticks": int(sum(r.late for r in runs)),
        "dropped": int(sum(r.unanswered for r in runs)),
        "faults": {k: int(sum(r.injected[k] for r in runs)) for k in ("dropped", "outliers", "jittered")},
        "catcher": serve_stats,
        "wall_seconds": wall,
        "config": {"data": args.data, "format": args.format, "objects": args.objects, "rate": args.rate,
                   "seed": args.seed, "faults": dataclasses.asdict(faults), "protocol": args.protocol,
                   "predictor": args.predictor, "controller": args.controller, "checkpoints": args.checkpoint,
                   "transport": dataclasses.asdict(_transport_config(args)), "plane_height": config.plane_height,
                   "robot": dataclasses.asdict(robot), "labels": [c.label for c in cases]},
    }
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("throws", "success", "offline_success", "latency_ms",
                                             "deadline_misses", "dropped")}, indent=2))
    return 0


def run_bench_tick(args) -> int:
    """The ``bench tick`` command."""
    import torch

    from oipp_ctrl.evaluate_command import parse_checkpoints
    from oipp_ctrl.protocol import catch_config, load_protocol, make_controller, robot_config
    from oipp_ctrl.registry import make_predictor
    from oipp_ctrl.runtime.bench import bench_predictor, machine
    from oipp_ctrl.runtime.catcher import CatcherConfig
    from oipp_est.data.split import make_split, subset

    torch.set_num_threads(1)
    protocol = load_protocol(args.protocol)
    robot = robot_config(protocol)
    h = _plane(args)
    catch, _ = catch_config(protocol, h, args.seed)
    ekf = _ekf(args.format)
    ds = _load(args, h)
    split = make_split(ds, None, None, seed=args.seed)
    test = [tr for tr in subset(ds, split, "test", "seen") if tr.copy_id == 0] or [tr for tr in ds if tr.copy_id == 0]
    throws = [test[i] for i in np.linspace(0, len(test) - 1, min(args.throws, len(test))).round().astype(int)]
    config = CatcherConfig(plane_height=h, history=catch.history, target_smoothing=catch.target_smoothing, ekf=ekf)
    results = {}
    for name in [s.strip() for s in args.predictors.split(",") if s.strip()]:
        train = val = None
        if name == "svr":
            args.predictor = name
            train, val = _svr_training(args)
        pred = make_predictor(name, train=train, val=val, checkpoints=parse_checkpoints(args.checkpoint),
                              seed=args.seed, ekf=ekf)
        stats = bench_predictor(name, pred, lambda: make_controller(args.controller, robot, protocol), robot, config,
                                throws, args.naive_throws, args.seed)
        results[name] = dataclasses.asdict(stats)
        print(f"{name:12s} tick median {stats.median_ms:7.3f} ms  p99 {stats.p99_ms:7.3f} ms  "
              f"(filter {stats.filter_ms:.3f}, predict {stats.predict_ms:.3f}, control {stats.control_ms:.3f})  "
              f"naive {stats.reference_median_ms:8.2f} ms  x{stats.ratio:6.1f}  {'met' if stats.met else 'NOT met'}",
              flush=True)
    if args.json:
        out = Path(args.json)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(results, indent=2))
        run = {"machine": machine(), "protocol": args.protocol, "controller": args.controller, "format": args.format,
               "data": args.data, "throws": [tr.label for tr in throws], "naive_throws": args.naive_throws,
               "robot": dataclasses.asdict(robot), "catcher": dataclasses.asdict(config)}
        out.with_suffix(".config.json").write_text(json.dumps(run, indent=2, default=str))
    print(f"machine: {machine()}")
    return 0


def register(subparsers) -> None:
    """Add the ``serve``, ``replay`` and ``bench`` commands."""
    p = subparsers.add_parser("serve", help="run a catcher on a transport (ROS 2 or UDP)",
                              description="Run a catcher: object samples and base states in, commands out.")
    _add_catcher_flags(p)
    _add_transport_flags(p)
    p.add_argument("--sim-base", action="store_true", help="simulate the base instead of reading its state")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--idle-exit", type=float, default=None, help="stop after this many seconds without a message")
    p.add_argument("--stats", default=None, help="write the run's statistics (JSON) here on exit")
    p.add_argument("--cpu", type=int, default=None, help="pin the catcher to this CPU core (default: not pinned)")
    p.set_defaults(func=run_serve)

    p = subparsers.add_parser("replay", help="stream recorded throws into a catcher and score the catches",
                              description="Replay recorded throws at their timing into a catcher over a transport.")
    _add_catcher_flags(p)
    _add_transport_flags(p)
    p.add_argument("--throws", type=int, default=20, help="throws replayed (one trial each) (default: %(default)s)")
    p.add_argument("--objects", default=None, help="objects A,B (default: all)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="speed-up of the recorded timing; 0: lock-step, as fast as the catcher answers "
                        "(default: %(default)s)")
    p.add_argument("--faults", default=None, help="dropout=P,outliers=P[,jitter=S,burst=N] (default: none)")
    p.add_argument("--connect", action="store_true", help="use a catcher already serving instead of starting one")
    p.add_argument("--serve-cpu", type=int, default=None,
                   help="pin the catcher it starts to this CPU core (default: not pinned)")
    p.add_argument("--json", default="out/replay.json", help="result file (default: %(default)s)")
    p.set_defaults(func=run_replay)

    p = subparsers.add_parser("bench", help="benchmarks of the online catcher")
    sub = p.add_subparsers(dest="bench", required=True)
    b = sub.add_parser("tick", help="per-tick cost of the online catcher against a naive reference")
    _add_catcher_flags(b)
    b.add_argument("--predictors", default="newton,ekf-physics,oipp-nae", help="comma-separated predictor names")
    b.add_argument("--throws", type=int, default=5, help="throws timed (default: %(default)s)")
    b.add_argument("--naive-throws", type=int, default=1, help="throws of the naive reference (default: %(default)s)")
    b.add_argument("--json", default=None, help="result file; its config goes beside it")
    b.set_defaults(func=run_bench_tick)
