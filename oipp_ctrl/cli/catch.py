"""``oipp catch``: the catching table of RQ3 (paper Table I).

Example::

    oipp catch --format sim --protocol paper --predictors oracle,ekf-physics \\
        --controllers pid,p,mpc --json out/catch.json --table out/catch.md --plot-dir out/plots

The protocol TOML (``oipp_ctrl/configs/catch_<protocol>.toml``) gives the defaults; flags override
them. The run's full configuration is written beside the JSON (``<json>.config.json``) and
under its ``"config"`` key. The work is :func:`oipp_ctrl.catch_table.catch_benchmark`; with
``--jobs N`` predictions and closed loops share one pool of N processes, with ``--ray [ADDRESS]``
they run on Ray (:mod:`oipp_ctrl.parallel`); the results are the same.

With ``--adapt JSON`` every predictor is also caught as ``<name>+adapted``: each object's caught
throws in recording order, every one corrected by what the earlier ones taught, learned from
their ticks' answers as the online catcher learns (:func:`oipp_ctrl.catching.tick_posteriors`),
under the predictor's prior from the JSON of ``oipp cv --adapt`` (or a prior's own dict, with one
predictor besides the oracle). The first throw of each object keeps its point (its covariance is
the prior's).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from oipp_ctrl.cli.common import (
    add_checkpoint_flag,
    add_handover_flag,
    add_parallel_flags,
    count,
    name_list,
    names,
    open_executor,
    parse_checkpoints,
    positive_int,
)
from oipp_ctrl.parallel import THROWS_PER_TASK

# the controllers (casadi, osqp), the catching code and the report (matplotlib) are imported where
# the command runs, so that building the parser (``oipp --help``) does not load them


def register(subparsers) -> None:
    """Add the ``catch`` command."""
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
    add_handover_flag(p)
    p.add_argument("--adapt", default=None, metavar="JSON",
                   help="also catch every predictor as <name>+adapted, corrected throw by throw by its object's "
                        "earlier throws (oipp_est.adaptation): the predictors' priors, the JSON of oipp cv --adapt")
    p.add_argument("--adapt-window", type=count, default=0, metavar="N",
                   help="landed throws --adapt remembers per object (default 0: all)")
    add_checkpoint_flag(p)
    p.add_argument("--seed", type=int, default=0, help="seed of split, predictors and start positions")
    add_parallel_flags(p, "the predictions and closed loops", THROWS_PER_TASK)
    p.add_argument("--json", default=None, help="result JSON (its config beside it as .config.json)")
    p.add_argument("--table", default=None, help="Markdown table file (the table is printed in any case)")
    p.add_argument("--plot-dir", default=None, help="folder for the success and path plots")
    p.set_defaults(func=run_catch)


def _robot_and_config(args, protocol: dict, plane_height: float):
    from oipp_ctrl.protocol import catch_config, robot_config

    robot = robot_config(protocol, accel_limit=args.accel_limit, latency=args.latency)
    config, per_group = catch_config(protocol, plane_height, args.seed, start_radius=args.start_radius,
                                     trials_per_object=args.trials, target_smoothing=args.target_smoothing)
    if args.objects_per_group is not None:
        per_group = args.objects_per_group
    return robot, config, per_group


def run_catch(args) -> int:
    """The ``catch`` command."""
    from oipp_ctrl import report
    from oipp_ctrl.catch_table import NoCatchCasesError, catch_benchmark
    from oipp_ctrl.protocol import load_protocol
    from oipp_ctrl.registry import check_controllers
    from oipp_est.data.formats import ekf_config, plane_height
    from oipp_est.data.loaders import load
    from oipp_est.data.split import describe_split, make_split, similar_seen_first

    protocol = load_protocol(args.protocol)
    h = plane_height(args.format, args.plane_height)
    robot, config, per_group = _robot_and_config(args, protocol, h)
    controllers = names(args.controllers)
    check_controllers(controllers)
    ds = load(args.data, args.format, plane_height=h).dataset
    split = make_split(ds, names(args.seen), names(args.unseen), seed=args.seed)
    print(describe_split(ds, split, names(args.seen), names(args.unseen)))
    groups = {"seen": similar_seen_first(split), "unseen": split.unseen}
    if per_group > 0:
        groups = {g: objs[:per_group] for g, objs in groups.items()}
    ekf = ekf_config(args.format)
    checkpoints = parse_checkpoints(args.checkpoint)
    chosen = names(args.predictors)
    adaptations = _adaptations(args.adapt, chosen)
    try:
        with open_executor(args) as executor:
            run = catch_benchmark(ds, split, groups, chosen, controllers, protocol, robot, config, ekf,
                                  checkpoints=checkpoints, seed=args.seed, executor=executor,
                                  throws_per_task=args.throws_per_task, handovers=args.handover,
                                  adaptations=adaptations, adapt_window=args.adapt_window)
    except NoCatchCasesError as exc:
        raise SystemExit(str(exc)) from exc
    result, cases, starts, predictions, outputs = run.result, run.cases, run.starts, run.predictions, run.outputs
    run_config = {
        "data": args.data, "format": args.format, "protocol": args.protocol, "plane_height": h,
        "predictors": list(chosen), "controllers": list(controllers), "checkpoints": checkpoints,
        "seen": list(groups["seen"]), "unseen": list(groups["unseen"]), "seed": args.seed,
        "throws_per_task": args.throws_per_task, "handover": list(args.handover),
        "adapt": args.adapt, "adapt_window": args.adapt_window,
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
        _plot_catch(Path(args.plot_dir), result, cases, starts, predictions, outputs, chosen, robot, protocol)
    print(report.markdown_table(result, title))
    return 0


def _adaptations(path: str | None, chosen) -> dict:
    """``catch_benchmark``'s ``adaptations`` for ``--adapt``: each predictor but the oracle with
    its prior, the posteriors learned from the run's own answers. SystemExit naming what is missing."""
    import json

    from oipp_ctrl.cli.catcher_args import load_adaptation_prior

    if path is None:
        return {}
    adapted = [n for n in chosen if n != "oracle"]
    if not adapted:
        raise SystemExit("--adapt: no predictor to adapt besides the oracle")
    try:
        per_predictor = "predictors" in json.loads(Path(path).read_text())
    except (OSError, ValueError, TypeError):
        per_predictor = True  # load_adaptation_prior names the problem
    if not per_predictor and len(adapted) > 1:
        raise SystemExit(f"--adapt {path} holds one prior, for one predictor, but {len(adapted)} are caught "
                         f"({', '.join(adapted)}): give the JSON of oipp cv --adapt, which has one per predictor")
    return {n: (load_adaptation_prior(path, n), None) for n in adapted}


def _plot_catch(plot_dir: Path, result, cases, starts, predictions, outputs, chosen, robot, protocol) -> None:
    """Success against radius, and one throw's paths per group, as PNGs in ``plot_dir``."""
    from oipp_ctrl import report
    from oipp_ctrl.catching import run_controller
    from oipp_ctrl.registry import make_controller

    plot_dir.mkdir(parents=True, exist_ok=True)
    report.plot_success(result, plot_dir / "success_vs_radius.png")
    for group in ("seen", "unseen"):
        idx = next((i for i, c in enumerate(cases) if c.group == group), None)
        if idx is None:
            continue
        case = cases[idx]
        targets = {p: predictions[p][idx].points for p in chosen}
        paths = {k: outputs[k]["paths"][0] for k in outputs if idx == 0 and outputs[k]["paths"]}
        if not paths:
            paths = {k: run_controller([case], [predictions[k.rsplit("/", 1)[0]][idx]], [starts[idx][:1]],
                                       lambda k=k: make_controller(k.rsplit("/", 1)[1], robot, protocol),
                                       robot)["paths"][0] for k in outputs}
        report.plot_paths(case.label, case.impact, targets, paths, plot_dir / f"paths_{group}.png")
        report.paths_over_time(case.t_ticks, case.impact, targets, paths, plot_dir / f"error_vs_time_{group}.png",
                               case.t_impact)
