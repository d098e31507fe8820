"""``oipp replay``: recorded throws streamed at their timing into a catcher, and the catches scored.

Example::

    oipp replay --data ../shared/data/oipp-real --format oipp-csv --throws 100 --transport udp \\
        --protocol quadruped --predictor ekf-physics --controller mpc --json out/replay.json

With ``--adapt JSON`` the catcher it starts learns each object from its throws that land
(``oipp serve --adapt``): the objects take turns, each one's throws in recording order, every
throw named on the transport before it is streamed (``publish_object_name``), and the offline
reference is corrected the same way (:func:`oipp_ctrl.catching.tick_posteriors`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import resource
import signal
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from oipp_ctrl.cli.catcher_args import (
    CATCHER_FLAGS,
    TRANSPORT_FLAGS,
    adaptation_memory,
    add_adapt_flags,
    add_catcher_flags,
    add_transport_flags,
    catcher_protocol,
    load_data,
    seen_training,
    transport_config,
)
from oipp_ctrl.cli.common import positive_float, rt_priority
from oipp_est.data.formats import ekf_config, plane_height
from oipp_est.outputs import write_json

PEER_WAIT = 10.0
"""Longest wait for the catcher's readers to match the replay's writers before the first throw, s."""


def register(subparsers) -> None:
    """Add the ``replay`` command."""
    p = subparsers.add_parser("replay", help="stream recorded throws into a catcher and score the catches",
                              description="Replay recorded throws at their timing into a catcher over a transport.")
    add_catcher_flags(p)
    add_adapt_flags(p, object_flag=False, memory_file=False)  # names go on the transport; memories start empty
    add_transport_flags(p)
    p.add_argument("--throws", type=int, default=20, help="throws replayed (one trial each) (default: %(default)s)")
    p.add_argument("--objects", default=None, help="objects A,B (default: all)")
    p.add_argument("--rate", type=float, default=1.0,
                   help="speed-up of the recorded timing; 0: lock-step, as fast as the catcher answers "
                        "(default: %(default)s)")
    p.add_argument("--faults", default=None, help="dropout=P,outliers=P[,jitter=S,burst=N] (default: none)")
    p.add_argument("--frame-timeout", type=positive_float, default=None,
                   help="the catcher's watchdog for frames that did not come (serve's flag; in lock-step, "
                        "--rate 0, give 0.05) (default: no watchdog)")
    p.add_argument("--connect", action="store_true", help="use a catcher already serving instead of starting one")
    p.add_argument("--serve-cpu", type=int, default=None,
                   help="pin the catcher it starts to this CPU core (default: not pinned)")
    p.add_argument("--serve-priority", type=rt_priority, default=None,
                   help="real-time priority of the catcher it starts (serve's --priority) (default: none)")
    p.add_argument("--priority", type=rt_priority, default=None,
                   help="run the replay itself (the simulated motion capture and base) under SCHED_FIFO at this "
                        "priority (default: the normal time-sharing priority)")
    p.add_argument("--stall-probe", type=rt_priority, default=None, metavar="PRIORITY",
                   help="run a probe on every core at this real-time priority (above the catcher's and the "
                        "replay's) that records when a sleeping process woke late, and count the deadline "
                        "misses that came during such a platform stall (default: no probe)")
    p.add_argument("--json", default="out/replay.json", help="result file (default: %(default)s)")
    p.set_defaults(func=run_replay)


def _serve_argv(args, stats: Path) -> list[str]:
    argv = [sys.executable, "-m", "oipp_ctrl", "serve", "--stats", str(stats), "--idle-exit", "30"]
    for key in CATCHER_FLAGS + TRANSPORT_FLAGS:
        value = getattr(args, key)
        if value is not None:
            argv += [f"--{key.replace('_', '-')}", str(value)]
    for ck in args.checkpoint:
        argv += ["--checkpoint", ck]
    if args.network:
        argv.append("--network")
    if args.serve_cpu is not None:
        argv += ["--cpu", str(args.serve_cpu)]
    if args.serve_priority is not None:
        argv += ["--priority", str(args.serve_priority)]
    if args.frame_timeout is not None:
        argv += ["--frame-timeout", str(args.frame_timeout)]
    if args.adapt is not None:  # the objects are named on the transport, throw by throw
        argv += ["--adapt", args.adapt, "--adapt-window", str(args.adapt_window)]
    return argv


def _pick_throws(args, config):
    """Throws to replay (copy 0, crossing after the history) of the chosen objects, in a seeded order
    (with ``--adapt``: the objects in turn, each one's throws in recording order)."""
    from oipp_ctrl.catching import prepare_case
    from oipp_est.adaptation import throw_numbers

    ds = load_data(args, config.plane_height)
    names = [s.strip() for s in args.objects.split(",")] if args.objects else ds.objects
    ds = ds.select(names)

    def usable(tr) -> bool:
        return tr.copy_id == 0 and prepare_case(tr, "replay", config) is not None

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unusable throws are skipped here, counted by the caller
        if args.adapt is None:
            order = np.random.default_rng(args.seed).permutation(len(ds))
            return list(itertools.islice((tr for tr in (ds[int(i)] for i in order) if usable(tr)), args.throws))
        queues = []
        for name in names:
            own = [tr for tr in ds if tr.object_name == name]
            queues.append([own[int(i)] for i in np.argsort(throw_numbers([tr.label for tr in own]), kind="stable")
                           if usable(own[int(i)])])
    rounds = itertools.zip_longest(*queues)  # the first throw of every object, then the second, ...
    return [tr for tr in itertools.chain.from_iterable(rounds) if tr is not None][:args.throws]


def _offline_misses(args, trajs, cases, starts, robot, protocol, config) -> tuple[np.ndarray, np.ndarray | None]:
    """The offline closed loop on the same trials (batched predictions, the same controller),
    corrected as the catcher's memory corrects them with ``--adapt``; and with ``--adapt`` the
    same loop without the correction (else None)."""
    from oipp_ctrl.catching import (
        adapted_predictions,
        predict_cases,
        simulate_throw,
        smooth_predictions,
        tick_posteriors,
    )
    from oipp_ctrl.cli.catcher_args import load_adaptation_prior
    from oipp_ctrl.cli.common import parse_checkpoints
    from oipp_ctrl.registry import make_controller, make_predictor, needs_training
    from oipp_est.ekf import observe_many

    ekf = ekf_config(args.format)
    train = val = None
    if needs_training(args.predictor):
        train, val = seen_training(args)
    pred = make_predictor(args.predictor, train=train, val=val, checkpoints=parse_checkpoints(args.checkpoint),
                          seed=args.seed, ekf=ekf)
    observations = observe_many(trajs, ekf)
    plain = predict_cases(pred, cases, observations, config.plane_height)

    def misses(preds) -> np.ndarray:
        out = []
        for case, p, st in zip(cases, preds, starts, strict=True):
            p = smooth_predictions(case, p, config.target_smoothing)
            ctrl = make_controller(args.controller, robot, protocol)
            out.append(simulate_throw(case, p, ctrl, robot, st[None]).miss[0])
        return np.array(out)

    if args.adapt is None:
        return misses(plain), None
    prior = load_adaptation_prior(args.adapt, args.predictor)
    posteriors = tick_posteriors(prior, cases, plain, observations, args.adapt_window)
    adapted = [adapted_predictions(c, p, o, prior, *posteriors[c.label])
               for c, p, o in zip(cases, plain, observations, strict=True)]
    return misses(adapted), misses(plain)


def _deadline_misses(run, deadline_ms: float) -> int:
    """Samples of one replayed throw answered later than ``deadline_ms`` or never."""
    return sum(n for _, _, n in run.late_runs(deadline_ms * 1e-3))


def _stall_summary(runs, stalls, deadline_ms: float) -> dict | None:
    """The probe's platform stalls, and how many deadline misses (runs of consecutive ones, and
    samples) came while one lasted: from the first late sample's due time to the last one's
    answer (None: no probe)."""
    if stalls is None:
        return None
    late = [run for r in runs for run in r.late_runs(deadline_ms * 1e-3)]
    during = [n for start, end, n in late if stalls.overlapping(start, end)]
    return {**stalls.summary(), "miss_runs": len(late), "miss_runs_during_stalls": len(during),
            "deadline_misses_during_stalls": int(sum(during))}


def _steal_summary(runs, deadline_ms: float) -> dict | None:
    """CPU time the host took while the throws streamed, in all and split by whether a throw had a
    deadline miss: whether the misses go with the host's preemptions (None: not reported)."""
    if not runs or any(r.steal_s is None for r in runs):
        return None
    missed = np.array([_deadline_misses(r, deadline_ms) > 0 for r in runs])
    steal = np.array([r.steal_s for r in runs])
    return {"seconds": float(steal.sum()), "throws_with_misses": int(missed.sum()),
            "mean_s_throws_with_misses": float(steal[missed].mean()) if missed.any() else None,
            "mean_s_other_throws": float(steal[~missed].mean()) if (~missed).any() else None}


def run_replay(args) -> int:
    """The ``replay`` command."""
    from oipp_ctrl.catching import prepare_case, radius_rates
    from oipp_ctrl.protocol import catch_config, load_protocol, robot_config
    from oipp_ctrl.runtime.realtime import realtime_scheduling
    from oipp_ctrl.runtime.replay import Faults, back_to_back, replay
    from oipp_ctrl.runtime.stalls import stall_probes
    from oipp_ctrl.runtime.transport import open_source

    try:
        faults = Faults.parse(args.faults)
    except ValueError as exc:  # a malformed --faults value: a user error
        raise SystemExit(str(exc)) from exc
    catcher_protocol(args)  # a flag the catcher would refuse stops here, with its reason
    if args.adapt is not None:
        adaptation_memory(args)  # so does a prior it could not read, or a negative window
    protocol = load_protocol(args.protocol)  # the offline reference: never a solve time limit
    robot = robot_config(protocol)
    config, _ = catch_config(protocol, plane_height(args.format, args.plane_height), args.seed)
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
    probes = stall_probes(args.stall_probe) if args.stall_probe is not None else contextlib.nullcontext()
    try:
        with probes as stalls, realtime_scheduling(args.priority), open_source(transport_config(args)) as endpoint:
            if not endpoint.wait_for_peer(PEER_WAIT):  # ROS 2 delivers only what is written after matching
                raise SystemExit(f"replay: the catcher did not subscribe to every topic within {PEER_WAIT:g} s")
            t0, faults0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF).ru_majflt
            names = [tr.object_name for tr in trajs] if args.adapt is not None else None
            runs = replay(endpoint, trajs, cases, starts, robot, rate=args.rate, faults=faults, seed=args.seed,
                          names=names)
            wall, major_faults = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_majflt - faults0
    finally:
        serve_stats = None
        if server is not None:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=30)
            serve_stats = json.loads(stats_path.read_text()) if stats_path.is_file() else None
    misses = np.array([r.miss for r in runs])
    offline, unadapted = _offline_misses(args, trajs, cases, starts, robot, protocol, config)
    lat = np.concatenate([r.latency_ms for r in runs]) if runs else np.zeros(0)
    deadline_ms = robot.dt * 1e3
    result = {
        "throws": len(runs), "trials": len(runs),
        "success": radius_rates(misses, config.radii),
        "offline_success": radius_rates(offline, config.radii),
        "miss_m": misses.tolist(), "offline_miss_m": offline.tolist(),
        "same_outcome_as_offline": float(np.mean([np.array_equal(misses <= r, offline <= r) for r in config.radii])),
        "max_miss_difference_m": float(np.max(np.abs(misses - offline))),
        "latency_ms": {"median": float(np.median(lat)), "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
        if lat.size else None,
        "deadline_misses": sum(_deadline_misses(r, deadline_ms) for r in runs),
        "host_steal": _steal_summary(runs, deadline_ms),
        "platform_stalls": _stall_summary(runs, stalls, deadline_ms),
        "replay_major_faults": int(major_faults),
        "late_ticks": int(sum(r.late for r in runs)),
        "dropped": int(sum(r.unanswered for r in runs)),
        "faults": {k: int(sum(r.injected[k] for r in runs)) for k in ("dropped", "outliers", "jittered")},
        "catcher": serve_stats,
        "wall_seconds": wall,
        "config": {"data": args.data, "format": args.format, "objects": args.objects, "rate": args.rate,
                   "seed": args.seed, "faults": dataclasses.asdict(faults), "protocol": args.protocol,
                   "predictor": args.predictor, "controller": args.controller, "checkpoints": args.checkpoint,
                   "solve_time_limit": args.solve_time_limit, "stall_probe": args.stall_probe,
                   "transport": dataclasses.asdict(transport_config(args)), "plane_height": config.plane_height,
                   "robot": dataclasses.asdict(robot), "labels": [c.label for c in cases],
                   "adapt": args.adapt, "adapt_window": args.adapt_window},
    }
    if unadapted is not None:  # what the adaptation bought: the same trials offline without it
        result["unadapted_offline_success"] = radius_rates(unadapted, config.radii)
        result["unadapted_offline_miss_m"] = unadapted.tolist()
    write_json(args.json, result)
    print(json.dumps({k: result[k] for k in ("throws", "success", "offline_success", "latency_ms",
                                             "deadline_misses", "dropped")}, indent=2))
    return 0
