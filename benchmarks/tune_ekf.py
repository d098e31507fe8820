"""Tune the EKF noise parameters by coordinate search on held-in throws; prints a table.

Objective: mean EKF-physics impact error (m) over k = 60, 30, 10 steps to impact, on the
*training* throws of the seen objects (never the test split), each parameter scaled by
factors of 2 around the current best until no change helps. Run on demand, e.g.::

    python benchmarks/tune_ekf.py --data ../shared/data/oipp-real --format oipp-csv \
        --base real --per-object 20 --json /tmp/tune_real.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import warnings

import numpy as np

from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor
from oipp_est.data.formats import plane_height
from oipp_est.data.loaders import load
from oipp_est.data.split import make_split, subset
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.impact import trajectory_impact

TUNED = ("pos_std", "timing_std", "accel_std", "drag_rw_std", "lift_rw_std", "init_drag_std", "init_lift_std")
"""Parameters searched (each multiplied or divided by ``--factor``)."""
KS = (60, 30, 10)
"""Steps to impact the objective averages over."""
HISTORY = 15
"""Fewest samples before a query."""


def build_queries(trajs, h):
    """Queries at k in KS with their true impact points."""
    obs = observe_many(trajs)
    queries, truth, ks = [], [], []
    for tr, ob in zip(trajs, obs, strict=True):
        imp = trajectory_impact(tr, h, truth=tr.has_truth)
        for k in KS:
            end = imp.index - k
            if end >= HISTORY - 1:
                queries.append((ob, end))
                truth.append(imp.point[:2])
                ks.append(k)
    return queries, np.array(truth), np.array(ks)


def objective(cfg, queries, truth, ks, h):
    """Per-k mean IE (m) and their mean."""
    batch = PhysicsPredictor(PhysicsConfig(ekf=cfg)).predict_many(queries, h)
    err = np.linalg.norm(batch.points[:, :2] - truth, axis=1)
    per_k = [float(np.mean(err[ks == k])) for k in KS]
    return float(np.mean(per_k)), per_k


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--format", default="oipp-csv")
    ap.add_argument("--base", default="real", help="starting preset")
    ap.add_argument("--per-object", type=int, default=20, help="training throws per object")
    ap.add_argument("--factor", type=float, default=2.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    h = plane_height(args.format)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = load(args.data, args.format, plane_height=h).dataset
    train = subset(ds, make_split(ds), "train", "seen")
    trajs = [tr for trs in train.by_object().values() for tr in trs[: args.per_object]]
    queries, truth, ks = build_queries(trajs, h)
    best = EKFConfig.preset(args.base)
    score, per_k = objective(best, queries, truth, ks, h)
    log = [{"config": dataclasses.asdict(best), "score": score, "per_k": per_k}]
    print(f"start {score:.4f} {per_k}")
    for _ in range(args.rounds):
        improved = False
        for name in TUNED:
            for f in (args.factor, 1.0 / args.factor):
                cand = dataclasses.replace(best, **{name: getattr(best, name) * f})
                s, pk = objective(cand, queries, truth, ks, h)
                log.append({"config": dataclasses.asdict(cand), "score": s, "per_k": pk})
                if s < score - 1e-4:
                    best, score, per_k, improved = cand, s, pk, True
                    print(f"{name} x{f:g} -> {s:.4f} {[round(v, 3) for v in pk]}")
        if not improved:
            break
    print("best", dataclasses.asdict(best), score, per_k)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "best": dataclasses.asdict(best), "score": score,
                       "per_k": dict(zip(map(str, KS), per_k, strict=True)), "log": log}, fh, indent=1)


if __name__ == "__main__":
    main()
