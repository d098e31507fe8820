"""``oipp catch`` (the catching table of RQ3) and ``oipp loop`` (PID loop analysis).

Example::

    oipp catch --format sim --protocol paper --predictors oracle,ekf-physics \\
        --controllers pid,p,mpc --json out/catch.json --table out/catch.md --plot-dir out/plots

The protocol TOML (``oipp_ctrl/configs/catch_<protocol>.toml``) gives the defaults; flags override
them. The run's full configuration is written beside the JSON (``<json>.config.json``) and
under its ``"config"`` key. Predictions are computed once per predictor (one batched call
for every tick of every test throw that was dealt a trial) and reused for every controller and
trial; with ``--jobs N`` predictions and closed loops share one pool of N processes.

The body of the command is the library function :func:`catch_benchmark` (dataset, split and
objects in; success rates, bound, prediction errors and the raw outcomes out), which other
commands (``oipp cv``) call with predictors of their own.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from oipp_ctrl.catching import (
    CatchConfig,
    ThrowCase,
    ThrowPredictions,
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
from oipp_ctrl.evaluate_command import count, name_list, parse_checkpoints, positive_int
from oipp_ctrl.robot import RobotConfig
from oipp_est.types import Dataset, Predictor, Split, Trajectory

if TYPE_CHECKING:
    from oipp_est.ekf import EKFConfig

# the controllers (casadi, osqp) and the report (matplotlib) are imported where a command runs, so
# that building the parser (``oipp --help``) does not load them


def _names(text: str | None) -> tuple[str, ...] | None:
    if text is None:
        return None
    return tuple(s.strip() for s in text.split(",") if s.strip())


def _catch_job(key: str, ctrl_name: str, cases, preds, starts, robot: RobotConfig, protocol: dict):
    """One predictor/controller pair over every trial (module level so a worker can run it)."""
    from oipp_ctrl.protocol import make_controller

    t0 = time.perf_counter()
    out = run_controller(cases, preds, starts, lambda: make_controller(ctrl_name, robot, protocol), robot)
    out["seconds"] = time.perf_counter() - t0
    return key, out


def _predict_job(name: str, cases, observations, config: CatchConfig, predictor_kwargs: dict,
                 predictor: Predictor | None = None):
    """Every tick's predictions of one predictor (module level so a worker can run it); the
    predictor is ``predictor`` when given, else built by name from ``predictor_kwargs``."""
    from oipp_ctrl.registry import make_predictor

    t0 = time.perf_counter()
    if name == "oracle" and predictor is None:
        preds = [oracle_predictions(c) for c in cases]
    else:
        if predictor is None:
            predictor = make_predictor(name, **predictor_kwargs)
        preds = predict_cases(predictor, cases, observations, config.plane_height)
    preds = [smooth_predictions(c, p, config.target_smoothing) for c, p in zip(cases, preds, strict=True)]
    return name, preds, time.perf_counter() - t0


def _one_thread() -> None:
    """Worker initialiser: one math thread per process (the pool provides the parallelism)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _schedule(names, controllers, predict_args, catch_args, jobs: int, prebuilt: Mapping[str, Predictor] | None = None,
              progress: bool = True):
    """Predictions of every predictor, then its controller pairs as soon as they are ready.

    With ``jobs > 1`` both kinds of work share one process pool, so the closed loops of a fast
    predictor run while a slow one (SVR fit, NAE rollouts) is still predicting. Returns
    ``(predictions, predict_seconds, outputs)``; the content does not depend on ``jobs``.
    ``prebuilt`` maps names to ready predictors (the others are built by name).
    """
    from oipp_ctrl import report

    prebuilt = dict(prebuilt or {})
    predictions, seconds, outputs = {}, {}, {}
    bar = tqdm(total=len(names) * (1 + len(controllers)), desc="predict + catch", unit="job", disable=not progress)
    if jobs <= 1:
        for name in names:
            _, predictions[name], seconds[name] = _predict_job(name, *predict_args, prebuilt.get(name))
            bar.update(1)
            for c in controllers:
                key, outputs[key] = _catch_job(f"{name}/{c}", c, catch_args[0], predictions[name], *catch_args[1:])
                bar.update(1)
    else:
        with ProcessPoolExecutor(jobs, initializer=_one_thread) as pool:
            predicting = {pool.submit(_predict_job, name, *predict_args, prebuilt.get(name)) for name in names}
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
    p.add_argument("--predictors", type=name_list, default="oracle,ekf-physics",
                   help="comma-separated; 'oracle' = truth")
    p.add_argument("--controllers", type=name_list, default="pid,mpc",
                   help="comma-separated from pid, pid-paper, p, mpc, mpc-hedge")
    p.add_argument("--protocol", default="paper", help="paper | quadruped | path to a TOML")
    p.add_argument("--accel-limit", type=float, default=None, help="m/s^2 (0: none)")
    p.add_argument("--start-radius", type=float, default=None, help="start disc radius, m")
    p.add_argument("--latency", type=float, default=None, help="observation-to-command latency, s")
    p.add_argument("--trials", type=positive_int, default=None, help="trials per object")
    p.add_argument("--target-smoothing", type=float, default=None,
                   help="low-pass time constant on the predicted point and impact time, s (0: off)")
    p.add_argument("--objects-per-group", type=count, default=None, help="objects per seen/unseen group (0: all)")
    p.add_argument("--plane-height", type=float, default=None, help="catching plane, m (default per format)")
    p.add_argument("--seen", default=None, help="seen objects A,B (default: the documented split)")
    p.add_argument("--unseen", default=None, help="unseen objects C,D or 'all'")
    p.add_argument("--checkpoint", action="append", default=[], metavar="NAME=PATH")
    p.add_argument("--seed", type=int, default=0, help="seed of split, predictors and start positions")
    p.add_argument("--jobs", type=positive_int, default=1, help="worker processes over predictor/controller pairs")
    p.add_argument("--json", default=None, help="result JSON (its config beside it as .config.json)")
    p.add_argument("--table", default=None, help="Markdown table file (the table is printed in any case)")
    p.add_argument("--plot-dir", default=None, help="folder for the success and path plots")
    p.set_defaults(func=run_catch)
    from oipp_ctrl.analysis import register_loop

    register_loop(subparsers)


def _robot_and_config(args, protocol: dict, plane_height: float) -> tuple[RobotConfig, CatchConfig, int]:
    from oipp_ctrl.protocol import catch_config, robot_config

    robot = robot_config(protocol, accel_limit=args.accel_limit, latency=args.latency)
    config, per_group = catch_config(protocol, plane_height, args.seed, start_radius=args.start_radius,
                                     trials_per_object=args.trials, target_smoothing=args.target_smoothing)
    if args.objects_per_group is not None:
        per_group = args.objects_per_group
    return robot, config, per_group


class NoCatchCasesError(ValueError):
    """No test throw of the named objects is usable for catching."""


@dataclasses.dataclass
class CatchRun:
    """What :func:`catch_benchmark` measured.

    Attributes
    ----------
    result : dict
        ``radii``, ``results`` (success per group and radius of each ``predictor/controller``),
        ``bound``, ``prediction_errors``, ``details`` and ``timing`` (the layout of
        :mod:`oipp_ctrl.report`).
    cases, trajs, starts : lists
        The throws that were dealt a trial (:class:`ThrowCase`, their trajectories, the trial
        start positions ``(B_i, 2)``), in one order.
    predictions : dict
        Per predictor, every tick's :class:`ThrowPredictions` of each case.
    outputs : dict
        Per ``predictor/controller``, :func:`oipp_ctrl.catching.run_controller`'s output.
    """

    result: dict
    cases: list[ThrowCase]
    trajs: list[Trajectory]
    starts: list[np.ndarray]
    predictions: dict[str, list[ThrowPredictions]]
    outputs: dict[str, dict]


def catch_cases(ds: Dataset, split: Split, groups: Mapping[str, Sequence[str]],
                config: CatchConfig) -> tuple[list[ThrowCase], list[Trajectory], list[np.ndarray]]:
    """The usable test throws (original copies) of the named objects per group, dealt their trials.

    Trials are dealt over all usable throws of an object; only the throws that got one are
    returned (cases, trajectories, start positions).
    """
    from oipp_est.data.split import subset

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
        return [], [], []
    starts = trial_starts(cases, config)
    used = [i for i, st in enumerate(starts) if st.shape[0]]
    return [cases[i] for i in used], [trajs[i] for i in used], [starts[i] for i in used]


def catch_benchmark(ds: Dataset, split: Split, groups: Mapping[str, Sequence[str]], names: Sequence[str],
                    controllers: Sequence[str], protocol: dict, robot: RobotConfig, config: CatchConfig,
                    ekf: EKFConfig, *, checkpoints: Mapping[str, str] | None = None, seed: int = 0, jobs: int = 1,
                    predictors: Mapping[str, Predictor] | None = None, progress: bool = True) -> CatchRun:
    """Closed-loop catching of the test throws of ``groups`` (``{"seen"|"unseen": objects}``).

    Parameters
    ----------
    ds, split : Dataset, Split
        The data and its split (the test throws of ``split`` are caught).
    groups : mapping
        Objects caught per group.
    names : sequence of str
        Predictors: ``"oracle"``, registry names, or keys of ``predictors``.
    controllers : sequence of str
        Controller names of :data:`oipp_ctrl.protocol.CONTROLLERS`.
    protocol, robot, config :
        Protocol tables, robot limits and catching protocol.
    ekf : EKFConfig
        Filter of the observations (and of the classical predictors built here).
    checkpoints : mapping, optional
        Checkpoint path per learned name, for the predictors built here.
    seed : int
        Seed of the predictors built here (the trial starts use ``config.seed``).
    jobs : int
        Worker processes; results do not depend on it.
    predictors : mapping of str to Predictor, optional
        Ready predictors used instead of building them by name (SVR fits, fold models,
        calibrated wrappers).

    Raises
    ------
    ValueError
        For an unknown controller; :class:`NoCatchCasesError` when no test throw is usable.
    """
    from oipp_ctrl.protocol import CONTROLLERS
    from oipp_est.data.split import augment, subset
    from oipp_est.ekf import observe_many

    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad:
        raise ValueError(f"unknown controller(s) {bad}; choose from {CONTROLLERS}")
    cases, trajs, starts = catch_cases(ds, split, groups, config)
    if not cases:
        raise NoCatchCasesError("no usable test throws for catching")
    observations = observe_many(trajs, ekf)
    checkpoints = dict(checkpoints or {})
    predictors = dict(predictors or {})
    train = val = None
    if any((n == "svr" or n in checkpoints) and n not in predictors for n in names):
        train = augment(subset(ds, split, "train", "seen"), rng=seed)
        val = subset(ds, split, "val", "seen")
    kwargs = {"train": train, "val": val, "checkpoints": checkpoints, "seed": seed, "ekf": ekf}
    t_run = time.perf_counter()
    predictions, pred_seconds, outputs = _schedule(
        names, controllers, (cases, observations, config, kwargs), (cases, starts, robot, protocol), jobs,
        predictors, progress)
    run_seconds = time.perf_counter() - t_run
    result = {
        "radii": list(config.radii),
        "results": {k: success_rates(cases, outputs[k]["miss"], config.radii) for k in outputs},
        "bound": bound_rates(cases, starts, robot, config.radii),
        "prediction_errors": {p: prediction_errors(cases, predictions[p]) for p in names},
        "details": {k: {"fallbacks": o["fallbacks"], "solves": o["solves"],
                        "mean_miss": float(np.mean(np.concatenate(o["miss"])))} for k, o in outputs.items()},
        "timing": {"predict_seconds": pred_seconds, "wall_seconds": run_seconds, "jobs": jobs,
                   "pair_seconds": {k: round(o["seconds"], 2) for k, o in outputs.items()}},
    }
    return CatchRun(result, cases, trajs, starts, predictions, outputs)


def run_catch(args) -> int:
    """The ``catch`` command."""
    from oipp_ctrl import report
    from oipp_ctrl.protocol import CONTROLLERS, load_protocol
    from oipp_est.data.loaders import DEFAULT_PLANE_HEIGHT, load
    from oipp_est.data.split import describe_split, make_split, similar_seen_first
    from oipp_est.ekf import EKFConfig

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
    ekf = EKFConfig.preset("sim" if args.format == "sim" else "real")
    checkpoints = parse_checkpoints(args.checkpoint)
    names = _names(args.predictors)
    try:
        run = catch_benchmark(ds, split, groups, names, controllers, protocol, robot, config, ekf,
                              checkpoints=checkpoints, seed=args.seed, jobs=args.jobs)
    except NoCatchCasesError as exc:
        raise SystemExit(str(exc)) from exc
    result, cases, starts, predictions, outputs = run.result, run.cases, run.starts, run.predictions, run.outputs
    run_config = {
        "data": args.data, "format": args.format, "protocol": args.protocol, "plane_height": h,
        "predictors": list(names), "controllers": list(controllers), "checkpoints": checkpoints,
        "seen": list(groups["seen"]), "unseen": list(groups["unseen"]), "seed": args.seed,
        "throws_with_trials": {g: sum(c.group == g for c in cases) for g in ("seen", "unseen")},
        "catch": dataclasses.asdict(config), "robot": dataclasses.asdict(robot), "controllers_config": protocol,
        "ekf": dataclasses.asdict(ekf),
    }
    result["config"] = run_config
    if args.json:
        report.write_json(args.json, result)
        report.write_json(Path(args.json).with_suffix(".config.json"), run_config)
    title = f"Catching success, {args.protocol} protocol, {args.format} data"
    matrix_radius = 0.10 if 0.10 in config.radii else config.radii[0]
    matrix = report.radius_matrix(result, matrix_radius)
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(report.markdown_table(result, title) + "\n" + matrix)
    if args.plot_dir:
        _plot_catch(Path(args.plot_dir), result, cases, starts, predictions, outputs, names, robot, protocol)
    print(report.markdown_table(result, title))
    return 0


def _plot_catch(plot_dir: Path, result, cases, starts, predictions, outputs, names, robot, protocol) -> None:
    """Success against radius, and one throw's paths per group, as PNGs in ``plot_dir``."""
    from oipp_ctrl import report
    from oipp_ctrl.protocol import make_controller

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
