"""``oipp catch`` (the catching table of RQ3) and ``oipp loop`` (PID loop analysis).

Example::

    oipp catch --format sim --protocol paper --predictors oracle,ekf-physics \\
        --controllers pid,p,mpc --json out/catch.json --table out/catch.md --plot-dir out/plots

The protocol TOML (``oipp_ctrl/configs/catch_<protocol>.toml``) gives the defaults; flags override
them. The run's full configuration is written beside the JSON (``<json>.config.json``) and
under its ``"config"`` key. Predictions are computed once per predictor (one batched call
for every tick of every test throw that was dealt a trial) and reused for every controller and
trial; with ``--jobs N`` predictions and closed loops share one pool of N processes.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path

import numpy as np
from tqdm import tqdm

from oipp_ctrl import report
from oipp_ctrl.catching import (
    CatchConfig,
    bound_rates,
    oracle_predictions,
    predict_cases,
    prediction_errors,
    prepare_case,
    run_controller,
    smooth_predictions,
    success_rates,
    trial_starts,
)
from oipp_ctrl.evaluate_command import parse_checkpoints
from oipp_ctrl.protocol import CONTROLLERS, catch_config, load_protocol, make_controller, robot_config
from oipp_ctrl.robot import RobotConfig


def _names(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    return tuple(s.strip() for s in text.split(",") if s.strip())


def _catch_job(key: str, ctrl_name: str, cases, preds, starts, robot: RobotConfig, protocol: dict):
    """One predictor/controller pair over every trial (module level so a worker can run it)."""
    t0 = time.perf_counter()
    out = run_controller(cases, preds, starts, lambda: make_controller(ctrl_name, robot, protocol), robot)
    out["seconds"] = time.perf_counter() - t0
    return key, out


def _predict_job(name: str, cases, observations, config: CatchConfig, predictor_kwargs: dict):
    """Every tick's predictions of one predictor (module level so a worker can run it)."""
    from oipp_ctrl.registry import make_predictor

    t0 = time.perf_counter()
    if name == "oracle":
        preds = [oracle_predictions(c) for c in cases]
    else:
        preds = predict_cases(make_predictor(name, **predictor_kwargs), cases, observations, config.plane_height)
    preds = [smooth_predictions(c, p, config.target_smoothing) for c, p in zip(cases, preds, strict=True)]
    return name, preds, time.perf_counter() - t0


def _one_thread() -> None:
    """Worker initialiser: one math thread per process (the pool provides the parallelism)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _schedule(names, controllers, predict_args, catch_args, jobs: int):
    """Predictions of every predictor, then its controller pairs as soon as they are ready.

    With ``jobs > 1`` both kinds of work share one process pool, so the closed loops of a fast
    predictor run while a slow one (SVR fit, NAE rollouts) is still predicting. Returns
    ``(predictions, predict_seconds, outputs)``; the content does not depend on ``jobs``.
    """
    predictions, seconds, outputs = {}, {}, {}
    bar = tqdm(total=len(names) * (1 + len(controllers)), desc="predict + catch", unit="job")
    if jobs <= 1:
        for name in names:
            _, predictions[name], seconds[name] = _predict_job(name, *predict_args)
            bar.update(1)
            for c in controllers:
                key, outputs[key] = _catch_job(f"{name}/{c}", c, catch_args[0], predictions[name], *catch_args[1:])
                bar.update(1)
    else:
        with ProcessPoolExecutor(jobs, initializer=_one_thread) as pool:
            predicting = {pool.submit(_predict_job, name, *predict_args) for name in names}
            pending = set(predicting)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    bar.update(1)
                    if fut in predicting:  # a predictor finished: queue its controller pairs
                        name, predictions[name], seconds[name] = fut.result()
                        pending |= {pool.submit(_catch_job, f"{name}/{c}", c, catch_args[0], predictions[name],
                                                *catch_args[1:]) for c in controllers}
                    else:
                        key, outputs[key] = fut.result()
    bar.close()
    return ({n: predictions[n] for n in names}, {n: seconds[n] for n in names},
            {k: outputs[k] for k in report.keys(names, controllers)})


def register(subparsers) -> None:
    """Add the ``catch`` and ``loop`` commands."""
    p = subparsers.add_parser("catch", help="closed-loop catching success rates (paper Table I)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="dataset folder (unused for --format sim)")
    p.add_argument("--format", required=True)
    p.add_argument("--predictors", default="oracle,ekf-physics", help="comma-separated; 'oracle' = truth")
    p.add_argument("--controllers", default="pid,mpc", help=f"comma-separated from {CONTROLLERS}")
    p.add_argument("--protocol", default="paper", help="paper | quadruped | path to a TOML")
    p.add_argument("--accel-limit", type=float, default=None, help="m/s^2 (0: none)")
    p.add_argument("--start-radius", type=float, default=None, help="start disc radius, m")
    p.add_argument("--latency", type=float, default=None, help="observation-to-command latency, s")
    p.add_argument("--trials", type=int, default=None, help="trials per object")
    p.add_argument("--target-smoothing", type=float, default=None,
                   help="low-pass time constant on the predicted point and impact time, s (0: off)")
    p.add_argument("--objects-per-group", type=int, default=None, help="objects per seen/unseen group (0: all)")
    p.add_argument("--plane-height", type=float, default=None, help="catching plane, m (default per format)")
    p.add_argument("--seen", default=None, help="seen objects A,B (default: the documented split)")
    p.add_argument("--unseen", default=None, help="unseen objects C,D or 'all'")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH")
    p.add_argument("--seed", type=int, default=0, help="seed of split, predictors and start positions")
    p.add_argument("--jobs", type=int, default=1, help="worker processes over predictor/controller pairs")
    p.add_argument("--json", required=True)
    p.add_argument("--table", required=True)
    p.add_argument("--plot-dir", required=True)
    p.set_defaults(func=run_catch)
    from oipp_ctrl.analysis import register_loop

    register_loop(subparsers)


def _robot_and_config(args, protocol: dict, plane_height: float) -> tuple[RobotConfig, CatchConfig, int]:
    robot = robot_config(protocol, accel_limit=args.accel_limit, latency=args.latency)
    config, per_group = catch_config(protocol, plane_height, args.seed, start_radius=args.start_radius,
                                     trials_per_object=args.trials, target_smoothing=args.target_smoothing)
    if args.objects_per_group is not None:
        per_group = args.objects_per_group
    return robot, config, per_group


def run_catch(args) -> int:
    """The ``catch`` command."""
    from oipp_est.data.loaders import DEFAULT_PLANE_HEIGHT, load
    from oipp_est.data.split import augment, describe_split, make_split, similar_seen_first, subset
    from oipp_est.ekf import EKFConfig, observe_many

    protocol = load_protocol(args.protocol)
    h = DEFAULT_PLANE_HEIGHT[args.format] if args.plane_height is None else args.plane_height
    robot, config, per_group = _robot_and_config(args, protocol, h)
    controllers = _names(args.controllers)
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad:
        raise SystemExit(f"unknown controller(s) {bad}; choose from {CONTROLLERS}")
    ds = load(args.data, args.format, plane_height=h).dataset
    split = make_split(ds, _names(args.seen), _names(args.unseen), seed=args.seed)
    print(describe_split(ds, split, _names(args.seen), _names(args.unseen)))
    groups = {"seen": similar_seen_first(split), "unseen": split.unseen}
    if per_group > 0:
        groups = {g: objs[:per_group] for g, objs in groups.items()}
    cases, trajs = [], []
    for group, objs in groups.items():
        part = subset(ds, split, "test", group)
        for tr in part:
            if tr.object_name in objs and tr.copy_id == 0:
                case = prepare_case(tr, group, config)
                if case is not None:
                    cases.append(case)
                    trajs.append(tr)
    if not cases:
        raise SystemExit("no usable test throws for catching")
    # trials are dealt over all usable throws; only the throws that got one are predicted
    starts = trial_starts(cases, config)
    used = [i for i, st in enumerate(starts) if st.shape[0]]
    cases, trajs, starts = [cases[i] for i in used], [trajs[i] for i in used], [starts[i] for i in used]
    ekf = EKFConfig.preset("sim" if args.format == "sim" else "real")
    observations = observe_many(trajs, ekf)
    checkpoints = parse_checkpoints(args.checkpoint)
    names = _names(args.predictors)
    train = val = None
    if any(n == "svr" or n in checkpoints for n in names):
        train = augment(subset(ds, split, "train", "seen"), rng=args.seed)
        val = subset(ds, split, "val", "seen")
    kwargs = {"train": train, "val": val, "checkpoints": checkpoints, "seed": args.seed, "ekf": ekf}
    t_run = time.perf_counter()
    predictions, pred_seconds, outputs = _schedule(
        names, controllers, (cases, observations, config, kwargs), (cases, starts, robot, protocol), args.jobs)
    run_seconds = time.perf_counter() - t_run
    result = {
        "radii": list(config.radii),
        "results": {k: success_rates(cases, outputs[k]["miss"], config.radii) for k in outputs},
        "bound": bound_rates(cases, starts, robot, config.radii),
        "prediction_errors": {p: prediction_errors(cases, predictions[p]) for p in names},
        "details": {k: {"fallbacks": o["fallbacks"], "solves": o["solves"],
                        "mean_miss": float(np.mean(np.concatenate(o["miss"])))} for k, o in outputs.items()},
        "timing": {"predict_seconds": pred_seconds, "wall_seconds": run_seconds, "jobs": args.jobs,
                   "pair_seconds": {k: round(o["seconds"], 2) for k, o in outputs.items()}},
    }
    run_config = {
        "data": args.data, "format": args.format, "protocol": args.protocol, "plane_height": h,
        "predictors": list(names), "controllers": list(controllers), "checkpoints": checkpoints,
        "seen": list(groups["seen"]), "unseen": list(groups["unseen"]), "seed": args.seed,
        "throws_with_trials": {g: sum(c.group == g for c in cases) for g in ("seen", "unseen")},
        "catch": dataclasses.asdict(config), "robot": dataclasses.asdict(robot), "controllers_config": protocol,
        "ekf": dataclasses.asdict(ekf),
    }
    result["config"] = run_config
    report.write_json(args.json, result)
    report.write_json(Path(args.json).with_suffix(".config.json"), run_config)
    title = f"Catching success, {args.protocol} protocol, {args.format} data"
    Path(args.table).parent.mkdir(parents=True, exist_ok=True)
    matrix_radius = 0.10 if 0.10 in config.radii else config.radii[0]
    matrix = report.radius_matrix(result, matrix_radius)
    Path(args.table).write_text(report.markdown_table(result, title) + "\n" + matrix)
    plot_dir = Path(args.plot_dir)
    plot_dir.mkdir(parents=True, exist_ok=True)
    report.plot_success(result, plot_dir / "success_vs_radius.png")
    for group in ("seen", "unseen"):
        idx = next((i for i, c in enumerate(cases) if c.group == group), None)
        if idx is None:
            continue
        case = cases[idx]
        targets = {p: predictions[p][idx].points for p in names}
        paths = {k: outputs[k]["paths"][0] for k in outputs if idx == 0 and outputs[k]["paths"]}
        if not paths:
            paths = {k: run_controller([case], [predictions[k.rsplit("/", 1)[0]][idx]], [starts[idx][:1]],
                                       lambda k=k: make_controller(k.rsplit("/", 1)[1], robot, protocol),
                                       robot)["paths"][0] for k in outputs}
        report.plot_paths(case.label, case.impact, targets, paths, plot_dir / f"paths_{group}.png")
        report.paths_over_time(case.t_ticks, case.impact, targets, paths, plot_dir / f"error_vs_time_{group}.png",
                               case.t_impact)
    print(report.markdown_table(result, title))
    return 0
