"""Tune the catching PID and P gains by grid search on training throws; prints a table.

Objective: the mean catching success over the basket radii (0.05-0.20 m) of the EKF-physics
predictor with the PID in the closed loop, on the *training* throws of the seen objects
(never the test split), under one protocol (``oipp_ctrl/configs/catch_<protocol>.toml``: start disc,
acceleration limit, latency). The grid is the same gain on both axes (the throws have no
preferred horizontal axis; the authors' 7 / 4 split is kept only in the ``pid-paper``
controller). The plain P controller is the ``ki = kd = 0`` slice of the same grid. Run on
demand, e.g.::

    PYTHONPATH=. python benchmarks/tune_pid.py --format sim --protocol quadruped \
        --per-object 8 --json /tmp/tune_pid_quadruped.json

The chosen gains go into the ``[pid]`` and ``[p]`` tables of the protocol TOML.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
import warnings

import numpy as np

from oipp_ctrl.catching import CatchConfig, predict_cases, prepare_case, run_controller, success_rates, trial_starts
from oipp_ctrl.pid import PIDConfig, PIDController
from oipp_ctrl.protocol import load_protocol
from oipp_ctrl.registry import make_predictor
from oipp_ctrl.robot import RobotConfig
from oipp_est.data.formats import plane_height
from oipp_est.data.loaders import load
from oipp_est.data.split import make_split, subset
from oipp_est.ekf import EKFConfig, observe_many

KP = (1.5, 2.0, 3.0, 4.0, 5.5, 7.0, 10.0, 14.0, 20.0, 28.0)
"""Proportional gains searched, 1/s."""
KI = (0.0, 0.01, 0.3, 1.0)
"""Integral gains searched, 1/s^2."""
KD = (0.0, 0.05, 0.15)
"""Derivative gains searched (on measurement), 1."""


def _cases(args, config: CatchConfig):
    ds = load(args.data, args.format, plane_height=config.plane_height).dataset
    split = make_split(ds, seed=args.seed)
    per_object: dict[str, int] = {}
    cases, trajs = [], []
    for tr in subset(ds, split, "train", "seen"):
        if tr.copy_id != 0 or per_object.get(tr.object_name, 0) >= args.per_object:
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            case = prepare_case(tr, "seen", config)
        if case is not None:
            per_object[tr.object_name] = per_object.get(tr.object_name, 0) + 1
            cases.append(case)
            trajs.append(tr)
    return cases, trajs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--format", default="sim")
    ap.add_argument("--protocol", default="quadruped")
    ap.add_argument("--per-object", type=int, default=8, help="training throws per seen object")
    ap.add_argument("--trials", type=int, default=40, help="trials per object")
    ap.add_argument("--seed", type=int, default=1, help="seed of the split and of the starts (not the test seed 0)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    protocol = load_protocol(args.protocol)
    rob = dict(protocol["robot"])
    rob["accel_limit"] = rob.get("accel_limit") or None
    robot = RobotConfig(**rob)
    cat = {k: v for k, v in protocol["catch"].items() if k != "objects_per_group"}
    cat["trials_per_object"] = args.trials
    config = CatchConfig(**cat, plane_height=plane_height(args.format), seed=args.seed)
    cases, trajs = _cases(args, config)
    ekf = EKFConfig.preset("sim" if args.format == "sim" else "real")
    preds = predict_cases(make_predictor("ekf-physics", ekf=ekf), cases, observe_many(trajs, ekf), config.plane_height)
    starts = trial_starts(cases, config)
    rows = []
    t0 = time.perf_counter()
    for kp, ki, kd in itertools.product(KP, KI, KD):
        gains = PIDConfig(kp=(kp, kp), ki=(ki, ki), kd=(kd, kd))
        res = run_controller(cases, preds, starts, lambda g=gains: PIDController(g, robot), robot)
        rates = success_rates(cases, res["miss"], config.radii)["seen"]
        rows.append({"kp": kp, "ki": ki, "kd": kd, "mean_success": float(np.mean(list(rates.values()))), **rates})
    best = max(rows, key=lambda r: r["mean_success"])
    best_p = max((r for r in rows if r["ki"] == 0 and r["kd"] == 0), key=lambda r: r["mean_success"])
    paper = PIDConfig()
    res = run_controller(cases, preds, starts, lambda: PIDController(paper, robot), robot)
    paper_rates = success_rates(cases, res["miss"], config.radii)["seen"]
    print(f"{len(cases)} training throws, {args.trials} trials per object, {len(rows)} gain sets, "
          f"{time.perf_counter() - t0:.0f} s")
    print("| kp | ki | kd | " + " | ".join(f"r={r:.2f}" for r in config.radii) + " | mean |")
    print("| --- | --- | --- | " + " | ".join("---" for _ in config.radii) + " | --- |")
    for r in sorted(rows, key=lambda r: -r["mean_success"])[:8] + [best_p]:
        print(f"| {r['kp']:g} | {r['ki']:g} | {r['kd']:g} | "
              + " | ".join(f"{r[f'{x:.2f}']:.2f}" for x in config.radii) + f" | {r['mean_success']:.3f} |")
    print("| paper 7/4 | 0.01 | 0.05 | " + " | ".join(f"{v:.2f}" for v in paper_rates.values())
          + f" | {np.mean(list(paper_rates.values())):.3f} |")
    print(f"best PID {best['kp']:g}/{best['ki']:g}/{best['kd']:g}; best P {best_p['kp']:g}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": rows, "best": best, "best_p": best_p, "paper": paper_rates}, fh,
                      indent=1)


if __name__ == "__main__":
    main()
