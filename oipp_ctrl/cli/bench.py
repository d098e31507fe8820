"""``oipp bench tick``: the online catcher's per-tick cost against a naive reference;
``oipp bench stalls``: how late a process that does nothing wakes up on this machine.

Example::

    oipp bench tick --predictors newton,ekf-physics,oipp-nae --controller mpc --protocol quadruped --json out/tick.json
    oipp bench stalls --seconds 60 --priority 60 --json out/stalls.json
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from oipp_ctrl.cli.catcher_args import add_catcher_flags, catcher_protocol, load_data
from oipp_ctrl.cli.common import positive_float, rt_priority
from oipp_est.data.formats import ekf_config, plane_height
from oipp_est.outputs import write_json


def register(subparsers) -> None:
    """Add the ``bench`` command group."""
    p = subparsers.add_parser("bench", help="benchmarks of the online catcher")
    sub = p.add_subparsers(dest="bench", required=True)
    b = sub.add_parser("tick", help="per-tick cost of the online catcher against a naive reference")
    add_catcher_flags(b)
    b.add_argument("--predictors", default="newton,ekf-physics,oipp-nae", help="comma-separated predictor names")
    b.add_argument("--throws", type=int, default=5, help="throws timed (default: %(default)s)")
    b.add_argument("--naive-throws", type=int, default=1, help="throws of the naive reference (default: %(default)s)")
    b.add_argument("--json", default=None, help="result file; its config goes beside it")
    b.set_defaults(func=run_bench_tick)
    s = sub.add_parser("stalls", help="late wake-ups of a sleeping process on every core: the machine's floor")
    s.add_argument("--seconds", type=positive_float, default=60.0, help="how long to probe (default: %(default)s)")
    s.add_argument("--priority", type=rt_priority, default=None,
                   help="real-time priority of the probes (default: the normal priority, where any busy process "
                        "of a core shows up as a stall)")
    s.add_argument("--period", type=positive_float, default=None, help="the probe's sleep, s (default: 0.005)")
    s.add_argument("--late", type=positive_float, default=None,
                   help="a wake-up this much later than due is a stall, s (default: 0.002)")
    s.add_argument("--json", default=None, help="result file")
    s.set_defaults(func=run_bench_stalls)


def run_bench_stalls(args) -> int:
    """The ``bench stalls`` command."""
    import json
    import time

    from oipp_ctrl.runtime import stalls

    period = stalls.PERIOD if args.period is None else args.period
    late = stalls.LATE if args.late is None else args.late
    with stalls.stall_probes(args.priority, period=period, late=late) as record:
        time.sleep(args.seconds)
    result = {**record.summary(), "per_minute": len(record.all()) * 60.0 / record.seconds,
              "config": {"priority": args.priority, "period": period, "late": late}}
    print(json.dumps(result, indent=2))
    if args.json:
        write_json(args.json, result)
    return 0


def run_bench_tick(args) -> int:
    """The ``bench tick`` command."""
    from oipp_ctrl.catch_table import training_throws
    from oipp_ctrl.cli.common import parse_checkpoints
    from oipp_ctrl.protocol import catch_config, robot_config
    from oipp_ctrl.registry import make_controller, make_predictor, needs_training
    from oipp_ctrl.runtime.bench import bench_predictor, machine
    from oipp_ctrl.runtime.catcher import CatcherConfig
    from oipp_ctrl.runtime.realtime import one_math_thread
    from oipp_est.data.split import make_split, subset

    protocol = catcher_protocol(args)
    robot = robot_config(protocol)
    h = plane_height(args.format, args.plane_height)
    catch, _ = catch_config(protocol, h, args.seed)
    ekf = ekf_config(args.format)
    ds = load_data(args, h)
    split = make_split(ds, None, None, seed=args.seed)
    test = [tr for tr in subset(ds, split, "test", "seen") if tr.copy_id == 0] or [tr for tr in ds if tr.copy_id == 0]
    throws = [test[i] for i in np.linspace(0, len(test) - 1, min(args.throws, len(test))).round().astype(int)]
    config = CatcherConfig(plane_height=h, history=catch.history, target_smoothing=catch.target_smoothing, ekf=ekf)
    results = {}
    for name in [s.strip() for s in args.predictors.split(",") if s.strip()]:
        train = val = None
        if needs_training(name):
            train, val = training_throws(ds, split, args.seed)
        pred = make_predictor(name, train=train, val=val, checkpoints=parse_checkpoints(args.checkpoint),
                              seed=args.seed, ekf=ekf)
        with one_math_thread():  # as `oipp serve` runs the catcher
            stats = bench_predictor(name, pred, lambda: make_controller(args.controller, robot, protocol), robot,
                                    config, throws, args.naive_throws, args.seed)
        results[name] = dataclasses.asdict(stats)
        print(f"{name:12s} tick median {stats.median_ms:7.3f} ms  p99 {stats.p99_ms:7.3f} ms  "
              f"(filter {stats.filter_ms:.3f}, predict {stats.predict_ms:.3f}, control {stats.control_ms:.3f})  "
              f"naive {stats.reference_median_ms:8.2f} ms  x{stats.ratio:6.1f}  {'met' if stats.met else 'NOT met'}",
              flush=True)
    if args.json:
        out = Path(args.json)
        write_json(out, results, stamp=False)  # keyed by predictor: the version goes beside it
        run = {"machine": machine(), "protocol": args.protocol, "controller": args.controller, "format": args.format,
               "data": args.data, "throws": [tr.label for tr in throws], "naive_throws": args.naive_throws,
               "robot": dataclasses.asdict(robot), "catcher": dataclasses.asdict(config)}
        write_json(out.with_suffix(".config.json"), run, default=str)
    print(f"machine: {machine()}")
    return 0
