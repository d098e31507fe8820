"""Online EKF step time: filterpy filter (reference) vs the lean online EKF vs the batched one.

One predict + update per sample on 120 Hz throws of the filter's own model with noise, a few
missing frames and one outlier. Each filterpy / lean step is timed on its own
(``perf_counter_ns``); the batched filter is timed per call and divided by the number of
throw-steps it did. Median and p99 with ratios against the filterpy reference, all in the
same run; the naive reference (filterpy with a finite-difference Jacobian) is included.

    taskset -c 0 python benchmarks/bench_ekf_online.py [--throws 20] [--batch 200] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig, ObjectEKF, initial_prior, process_noise, run_filter
from oipp_est.ekf_batch import run_filter_batch
from oipp_est.ekf_online import OnlineEKF, run_online
from oipp_est.types import DT

FD_EPS = 1e-6
"""Finite-difference step of the naive reference's Jacobian."""
STEPS = 120
"""Samples per throw (one second at 120 Hz)."""


class NumericJacobianEKF(ObjectEKF):
    """Naive reference: the filterpy filter with F by central finite differences of the RK4 step."""

    def predict(self, u: float = DT) -> None:
        x = self.x
        cols = []
        for i in range(dyn.AUG_DIM):
            d = np.zeros(dyn.AUG_DIM)
            d[i] = FD_EPS
            cols.append((dyn.rk4_step(x + d, u) - dyn.rk4_step(x - d, u)) / (2 * FD_EPS))
        F = np.stack(cols, axis=1)
        self.x = dyn.rk4_step(x, u)
        self.P = F @ self.P @ F.T + process_noise(self.config, u)
        self.F = F


def make_throw(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Time stamps (STEPS,) and measured positions (STEPS, 3) of one noisy drag-plus-lift throw."""
    x = np.concatenate([[0.0, 0.0, 1.5], rng.uniform([2, -1, 3], [4, 1, 5]), [0.1], rng.normal(0, 0.05, 3)])
    xs = [x]
    for _ in range(STEPS - 1):
        xs.append(dyn.rk4_step(xs[-1], DT))
    z = np.array(xs)[:, :3] + 0.002 * rng.standard_normal((STEPS, 3))
    z[rng.choice(np.arange(10, STEPS), 3, replace=False)] = np.nan
    z[60] += 0.3
    return np.arange(STEPS) * DT, z


def time_filterpy(cls: type[ObjectEKF], throws, cfg: EKFConfig) -> np.ndarray:
    """Per-step seconds of a filterpy filter class (predict + gated update), all throws."""
    out = []
    for t, z in throws:
        kf = cls(cfg, *initial_prior(z[0], cfg))
        kf.gated_update(z[0])
        for k in range(1, t.size):
            t0 = time.perf_counter_ns()
            kf.predict(t[k] - t[k - 1])
            kf.gated_update(z[k])
            out.append(time.perf_counter_ns() - t0)
    return np.array(out) * 1e-9


def time_online(throws, cfg: EKFConfig) -> np.ndarray:
    """Per-step seconds of :class:`OnlineEKF.step` (predict + update + outputs), all throws."""
    out = []
    kf = OnlineEKF(cfg)
    for t, z in throws:
        kf.reset()
        kf.step(t[0], z[0])
        for k in range(1, t.size):
            t0 = time.perf_counter_ns()
            kf.step(t[k], z[k])
            out.append(time.perf_counter_ns() - t0)
    return np.array(out) * 1e-9


def time_batch(throws, cfg: EKFConfig, reps: int) -> np.ndarray:
    """Seconds per throw-step of :func:`run_filter_batch` over all throws, one value per call."""
    ts, zs = [t for t, _ in throws], [z for _, z in throws]
    out = []
    for _ in range(reps):
        t0 = time.perf_counter_ns()
        run_filter_batch(ts, zs, cfg)
        out.append((time.perf_counter_ns() - t0) / (len(throws) * (STEPS - 1)))
    return np.array(out) * 1e-9


def machine() -> dict:
    """Where the numbers were taken: CPU, cores usable, load."""
    return {
        "cpu": platform.processor() or platform.machine(),
        "cores_total": os.cpu_count(),
        "cores_pinned": len(os.sched_getaffinity(0)),
        "loadavg_1min": os.getloadavg()[0],
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--throws", type=int, default=20, help="throws for the per-step timings")
    ap.add_argument("--naive-throws", type=int, default=3, help="throws for the finite-difference reference")
    ap.add_argument("--batch", type=int, default=200, help="throws filtered together by the batched filter")
    ap.add_argument("--batch-reps", type=int, default=3, help="calls of the batched filter")
    ap.add_argument("--preset", default="real", help="EKF preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write config, machine and results here")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    cfg = EKFConfig.preset(args.preset)
    throws = [make_throw(rng) for _ in range(max(args.throws, args.batch))]

    ref, lean = run_filter(*throws[0], cfg), run_online(*throws[0], cfg)
    max_diff = float(max(np.abs(ref.x - lean.x).max(), np.abs(ref.P - lean.P).max()))
    timings = {
        "filterpy, finite-difference Jacobian (naive)": time_filterpy(
            NumericJacobianEKF, throws[: args.naive_throws], cfg
        ),
        "filterpy, exact RK4 Jacobian (reference)": time_filterpy(ObjectEKF, throws[: args.throws], cfg),
        "lean online EKF step": time_online(throws[: args.throws], cfg),
        f"batched EKF, B={args.batch}, per throw-step": time_batch(throws[: args.batch], cfg, args.batch_reps),
    }
    ref_median = float(np.median(timings["filterpy, exact RK4 Jacobian (reference)"]))
    naive_median = float(np.median(timings["filterpy, finite-difference Jacobian (naive)"]))
    results = {}
    print(f"machine: {machine()}")
    print(f"lean vs filterpy on one throw: max |dx|, |dP| = {max_diff:.2e}")
    print(f"{'what':48s} {'median us':>10s} {'p99 us':>10s} {'vs reference':>13s} {'vs naive':>9s}")
    for name, sec in timings.items():
        med, p99 = float(np.median(sec)), float(np.percentile(sec, 99))
        results[name] = {
            "median_us": med * 1e6,
            "p99_us": p99 * 1e6,
            "speedup_vs_reference": ref_median / med,
            "speedup_vs_naive": naive_median / med,
        }
        print(f"{name:48s} {med * 1e6:10.1f} {p99 * 1e6:10.1f} {ref_median / med:12.1f}x {naive_median / med:8.1f}x")
    report = {"config": vars(args), "machine": machine(), "max_diff_lean_vs_filterpy": max_diff, "results": results}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)
    return report


if __name__ == "__main__":
    main()
