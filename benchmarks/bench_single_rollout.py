"""One-state rollouts to the plane: the online fast paths against the batched rollouts at B = 1.

For every tick of a few simulated throws whose filtered state is above the plane (from the
first sample on: the early ticks roll out the longest), each predictor's rollout is timed
on its own (``perf_counter_ns``), the batched and the single path interleaved tick by tick:

- EKF-physics: ``rollout_to_plane(x[None], P[None])`` against ``rollout_single(x, P)``, and
  both without the covariance;
- SVR: ``SVRPredictor._rollout(s[None])`` against ``SVRPredictor.rollout_single(s)``, the
  model fitted on the training throws' samples (``max_samples = 1500``); plus the batched
  rollout with the field evaluated as before the merged field (three per-axis expansions
  through the sklearn scalers), for reference (its ratio against the same single timings).

States are the ``"sim"`` filter's posteriors. Median and p99 in ms, the batched/single ratio
of each, and the largest difference between the two paths' answers.

    PYTHONPATH=. taskset -c 0 python benchmarks/bench_single_rollout.py [--throws 3] [--train-throws 20]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from oipp_est.baselines.physics import PhysicsConfig, rollout_single, rollout_to_plane
from oipp_est.baselines.svr import SVRConfig, SVRPredictor
from oipp_est.data.loaders import load
from oipp_est.ekf import EKFConfig, run_filter
from oipp_est.types import Dataset

PLANE = 0.63
"""Catching plane of the simulated throws, m."""


class PerAxisSVR(SVRPredictor):
    """The SVR with its field evaluated per axis through the sklearn scalers (the reference)."""

    def acceleration(self, state: np.ndarray) -> np.ndarray:
        X = self.x_scaler.transform(state)
        out = np.empty((state.shape[0], 3))
        for k, ax in enumerate(self.axes):
            d2 = (X**2).sum(1)[:, None] - 2.0 * X @ ax.support.T + (ax.support**2).sum(1)[None, :]
            out[:, k] = np.exp(-ax.gamma * np.maximum(d2, 0.0)) @ ax.alpha + ax.intercept
        return self.y_scaler.inverse_transform(out)


def timed(fn, *args) -> tuple[float, object]:
    """Seconds one call takes, and its result."""
    t0 = time.perf_counter_ns()
    out = fn(*args)
    return (time.perf_counter_ns() - t0) * 1e-9, out


def summary(name: str, batched: list[float], single: list[float], diff: float) -> None:
    """Print median / p99 of both paths in ms and their ratios."""
    b, s = np.array(batched) * 1e3, np.array(single) * 1e3
    bm, bp, sm, sp = np.median(b), np.percentile(b, 99), np.median(s), np.percentile(s, 99)
    print(f"{name:<22} batched {bm:8.3f} / {bp:8.3f}   single {sm:7.3f} / {sp:7.3f}   "
          f"ratio {bm / sm:6.1f} / {bp / sp:6.1f}   max |diff| {diff:.1e}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--throws", type=int, default=3, help="timed throws (after the training ones)")
    ap.add_argument("--train-throws", type=int, default=20, help="throws whose samples fit the SVR")
    args = ap.parse_args(argv)
    ds = load(None, "sim", plane_height=PLANE).dataset
    ekf = EKFConfig.preset("sim")
    config = PhysicsConfig(ekf=ekf)
    train = Dataset(tuple(ds[i] for i in range(args.train_throws)))
    t0 = time.perf_counter()
    svr = SVRPredictor.fit(train, None, SVRConfig(max_samples=1500), ekf)
    print(f"machine: {platform.processor() or platform.machine()}, {len(os.sched_getaffinity(0))} core(s) "
          f"pinned of {os.cpu_count()}, load {os.getloadavg()[0]:.2f}, numpy {np.__version__}")
    print(f"SVR fitted in {time.perf_counter() - t0:.1f} s: {svr.field.support.shape[0]} distinct support "
          f"vectors ({sum(ax.support.shape[0] for ax in svr.axes)} over the three axes)")
    states = []
    for i in range(args.train_throws, args.train_throws + args.throws):
        run = run_filter(ds[i].t, ds[i].p, ekf)
        states += [(x, P) for x, P in zip(run.x, run.P, strict=True) if x[2] > PLANE]
    rollout_single(states[0][0], states[0][1], PLANE, config)  # build the casadi functions
    per_axis = PerAxisSVR(svr.x_scaler, svr.y_scaler, svr.axes, svr.config, ekf)
    names = ("physics (x, P)", "physics (x only)", "svr", "svr per-axis batched")
    times = {k: ([], []) for k in names}
    diff = dict.fromkeys(times, 0.0)
    for x, P in states:
        tb, batch = timed(rollout_to_plane, x[None], P[None], PLANE, config)
        ts, (point, tti, cov) = timed(rollout_single, x, P, PLANE, config)
        times["physics (x, P)"][0].append(tb)
        times["physics (x, P)"][1].append(ts)
        d = max(np.abs(point - batch.points[0]).max(), abs(tti - batch.time_to_impact[0]),
                np.nan_to_num(np.abs(cov - batch.cov[0])).max())
        diff["physics (x, P)"] = max(diff["physics (x, P)"], d)
        tb, batch = timed(rollout_to_plane, x[None], None, PLANE, config)
        ts, (point, tti, _) = timed(rollout_single, x, None, PLANE, config)
        times["physics (x only)"][0].append(tb)
        times["physics (x only)"][1].append(ts)
        d = max(np.abs(point - batch.points[0]).max(), abs(tti - batch.time_to_impact[0]))
        diff["physics (x only)"] = max(diff["physics (x only)"], d)
        s = x[:6]
        tb, (points, ttis) = timed(svr._rollout, s[None], PLANE)
        ts, (point, tti) = timed(svr.rollout_single, s, PLANE)
        times["svr"][0].append(tb)
        times["svr"][1].append(ts)
        diff["svr"] = max(diff["svr"], np.abs(point - points[0]).max(), abs(tti - ttis[0]))
        tb, (points, ttis) = timed(per_axis._rollout, s[None], PLANE)
        times["svr per-axis batched"][0].append(tb)
        times["svr per-axis batched"][1].append(ts)
        diff["svr per-axis batched"] = max(diff["svr per-axis batched"], np.abs(point - points[0]).max(),
                                           abs(tti - ttis[0]))
    print(f"{len(states)} ticks of {args.throws} throws; median / p99 ms (one rollout), batched at B = 1 vs single")
    for name, (b, s) in times.items():
        summary(name, b, s, diff[name])


if __name__ == "__main__":
    main()
