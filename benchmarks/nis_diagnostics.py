"""NIS diagnostics of the EKF on a dataset: a plot per object and a table of mean NIS.

    python benchmarks/nis_diagnostics.py --data ../shared/data/oipp-real --format oipp-csv \
        --preset real --plot docs/figures/nis_real.png
"""

from __future__ import annotations

import argparse
import json
import warnings

import numpy as np

from oipp_est.consistency import nis_plot
from oipp_est.data.formats import plane_height
from oipp_est.data.loaders import load
from oipp_est.ekf import EKFConfig
from oipp_est.ekf_batch import run_filter_batch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--format", default="oipp-csv")
    ap.add_argument("--preset", default="real")
    ap.add_argument("--per-object", type=int, default=100)
    ap.add_argument("--plot", required=True)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = load(args.data, args.format, plane_height=plane_height(args.format)).dataset
    cfg = EKFConfig.preset(args.preset)
    runs = {}
    for name, trajs in ds.by_object().items():
        trajs = trajs[: args.per_object]
        runs[name] = run_filter_batch([t.t for t in trajs], [t.p for t in trajs], cfg)
    means = nis_plot(runs, args.plot)
    gated = {n: float(np.mean([1 - r.accepted[1:].mean() for r in rs])) for n, rs in runs.items()}
    print("| object | mean NIS (3 if consistent) | gated share |")
    print("| --- | --- | --- |")
    for n in means:
        print(f"| {n} | {means[n]:.2f} | {gated[n]:.3f} |")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "config": cfg.__dict__, "mean_nis": means, "gated": gated}, fh, indent=1)


if __name__ == "__main__":
    main()
