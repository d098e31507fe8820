"""``oipp evaluate``: impact error against steps to impact for several predictors.

Loads a dataset, splits it (seen objects: train/val/test by throw; unseen objects: every
throw is a test throw), trains what needs training on the augmented training throws of the
seen objects (SVR, EKF-drift), evaluates every predictor on the test throws and prints a
Markdown table of mean IE and one of the coverage of the 95 % uncertainty ellipse (an error model per
predictor fitted on the seen objects' validation throws, and the predictor's own covariance
where it has one); ``--json`` writes the result (with the run's configuration under
``"config"``), ``--plot`` a Fig.-4-like plot. Example::

    oipp evaluate --data ../shared/data/oipp-real --format oipp-csv \\
        --predictors newton,svr,ekf-physics --json ie.json --plot ie.png
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

from oipp_ctrl.cli.common import (
    add_checkpoint_flag,
    add_lead_flag,
    add_parallel_flags,
    load_reporting_exclusions,
    name_list,
    names,
    open_executor,
    parse_checkpoints,
    parse_ks,
    positive_int,
)
from oipp_ctrl.parallel import THROWS_PER_TASK
from oipp_est.data.formats import FORMATS, ekf_config, format_profile, plane_height

# the predictors, the filter and the evaluation (scipy, casadi, sklearn, matplotlib) are imported
# by run() only, so that ``oipp --help`` does not load them


def register(subparsers) -> None:
    """Add the ``evaluate`` command."""
    p = subparsers.add_parser("evaluate", help="impact error vs steps to impact (seen/unseen objects)",
                              description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="dataset folder (unused for --format sim)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--predictors", type=name_list, default="newton,svr,ekf-physics", help="comma-separated names")
    add_checkpoint_flag(p)
    p.add_argument("--plane-height", type=float, default=None,
                   help="catching plane z = h, m (default: the format's, 0.63 or 1.5 for nae-npz)")
    p.add_argument("--seen", default=None, help="seen objects A,B (default: the documented split; '' for none)")
    p.add_argument("--unseen", default=None, help="unseen objects C,D or 'all' (all objects not seen)")
    p.add_argument("--ks", type=parse_ks, default=None,
                   help="steps to impact, e.g. 60,30,10 or 1:80 (default 1,2,3,5,10,...,80)")
    p.add_argument("--history", type=positive_int, default=15, help="fewest observed samples per query")
    p.add_argument("--ekf-preset", default=None,
                   help="EKF preset of observations and classical predictors (default: sim for sim data, else real)")
    p.add_argument("--seed", type=int, default=0, help="seed of split, augmentation and predictors")
    add_lead_flag(p)
    add_parallel_flags(p, "the predictor builds and predictions", THROWS_PER_TASK)
    p.add_argument("--json", default=None, help="output JSON (optional)")
    p.add_argument("--plot", default=None, help="output PNG (optional)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Execute ``oipp evaluate``."""
    from oipp_ctrl.catch_table import build_predictor, training_throws
    from oipp_ctrl.registry import needs_training
    from oipp_est.data.split import describe_split, make_split, subset
    from oipp_est.evaluation import DEFAULT_KS, EvalConfig, coverage_table, evaluate, plot, table, validation_queries

    start = time.perf_counter()
    h = plane_height(args.format, args.plane_height)
    loaded = load_reporting_exclusions(args.data, args.format, h)
    ds = loaded.dataset
    seen, unseen = names(args.seen), names(args.unseen)
    split = make_split(ds, seen, unseen, seed=args.seed)
    print(describe_split(ds, split, seen, unseen))
    chosen = names(args.predictors) or ()
    checkpoints = parse_checkpoints(args.checkpoint)
    train = val = None
    if any(needs_training(n) for n in chosen):
        train, val = training_throws(ds, split, args.seed)
    preset = args.ekf_preset or format_profile(args.format).ekf_preset
    ekf = ekf_config(args.format, preset)
    groups = {"seen": list(subset(ds, split, "test", "seen")), "unseen": list(subset(ds, split, "test", "unseen"))}
    groups = {g: trs for g, trs in groups.items() if trs}
    config = EvalConfig(plane_height=h, ks=tuple(args.ks or DEFAULT_KS), history=args.history,
                        calibration_lead=args.calibration_lead)
    calib = validation_queries(ds, split, config, ekf)
    if not calib.queries:
        print("no validation throws of seen objects: coverage only for predictors with their own covariance")
    with open_executor(args) as executor:
        kwargs = executor.put({"train": train, "val": val, "checkpoints": checkpoints, "seed": args.seed, "ekf": ekf})
        built = executor.map(build_predictor, [(n, kwargs) for n in chosen], [{"predictor": n} for n in chosen],
                             desc="build predictors", progress=executor.kind != "inline")
        predictors = {n: predictor for n, (predictor, _) in zip(chosen, built, strict=True)}
        result = evaluate(predictors, groups, config, ekf, calibration=calib, executor=executor,
                          throws_per_task=args.throws_per_task, progress=executor.kind != "inline")
    result["config"] = {
        "data": args.data, "format": args.format, "plane_height": h, "predictors": list(chosen),
        "checkpoints": checkpoints, "seen": list(split.seen), "unseen": list(split.unseen),
        "ks": list(config.ks), "history": config.history, "seed": args.seed, "throws_per_task": args.throws_per_task,
        "ekf_preset": preset, "ekf": dataclasses.asdict(ekf),
        "test_throws": {g: len(trs) for g, trs in groups.items()},
        "calibration": {"throws": "seen objects' validation throws", "queries": len(calib.queries),
                        "level": config.level, "lead": config.calibration_lead},
        "excluded": [list(e) for e in loaded.excluded], "seconds": round(time.perf_counter() - start, 1),
    }
    written = []
    if args.json:
        from oipp_ctrl.report import write_json

        write_json(args.json, result, default=lambda o: float(o) if isinstance(o, np.floating) else str(o))
        written.append(args.json)
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot(result, args.plot)
        written.append(args.plot)
    print(table(result))
    cov = coverage_table(result)
    if cov:
        print()
        print(cov)
    print(f"wrote {' and '.join(written) or 'nothing (no --json / --plot)'} ({result['config']['seconds']} s)")
    return 0
