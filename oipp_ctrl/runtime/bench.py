"""Per-tick cost of the online catcher, beside the naive per-tick reference, in one run.

For each predictor, every tick of a few throws runs through a :class:`Catcher` (online EKF step,
online predictor, controller) with a simulated base, and the tick's own timing split is kept.
The naive reference times, on the first ``naive_throws`` throws and on the same ticks, what a
user wiring the offline pieces by hand gets: the filterpy EKF's predict + gated update, the
offline ``predict(obs, k, h)`` of the same predictor on the observation so far (EKF-physics
re-runs its filter from the first sample, the learned models step torch), and the same
controller. Used by ``oipp bench tick``; a benchmark, never a timed test.
"""

from __future__ import annotations

import os
import platform
import time
from dataclasses import dataclass

import numpy as np

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.runtime.catcher import CATCHING, DONE, Catcher, CatcherConfig
from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig, ObjectEKF, initial_prior
from oipp_est.progress import progress
from oipp_est.types import Observation, Trajectory

TICK_MEDIAN_MS = 2.5
"""Target: median tick, ms."""
TICK_P99_MS = 8.3
"""Target: p99 tick (one 120 Hz period), ms."""


@dataclass(frozen=True)
class TickStats:
    """Tick times of one predictor, ms (medians unless named)."""

    median_ms: float
    p99_ms: float
    filter_ms: float
    predict_ms: float
    control_ms: float
    reference: str
    reference_median_ms: float
    ratio: float
    ticks: int
    met: bool


def machine() -> dict:
    """Where the numbers were taken: CPU, usable cores, load."""
    return {"cpu": platform.processor() or platform.machine(), "cores_total": os.cpu_count(),
            "cores_usable": len(os.sched_getaffinity(0)), "loadavg_1min": round(os.getloadavg()[0], 2),
            "python": platform.python_version(), "numpy": np.__version__}


def _catcher_ticks(make_catcher, traj: Trajectory, start: np.ndarray) -> list:
    catcher = make_catcher()
    catcher.reset(base_position=start)
    out = []
    for t, p in zip(traj.t, traj.p, strict=True):
        cmd = catcher.step(t, p)
        if cmd.status == CATCHING:
            out.append(cmd)
        elif cmd.status == DONE:
            break
    return out


def _naive_ticks(predictor, controller, ekf: EKFConfig, traj: Trajectory, start: np.ndarray,
                 config: CatcherConfig, robot) -> list[float]:
    """Tick times (ms) of the naive wiring: filterpy EKF + offline predict from sample 0 + controller."""
    from oipp_ctrl.robot import Robot

    ref = ObjectEKF(ekf, *initial_prior(traj.p[0], ekf))
    states = np.zeros((traj.n, 9))
    base = Robot(robot, start[None])
    controller.reset(1)
    out = []
    for k in range(traj.n):
        t0 = time.perf_counter()
        if k:
            ref.predict(traj.t[k] - traj.t[k - 1])
        ref.gated_update(traj.p[k])
        states[k] = dyn.output_state(ref.x)[0]
        if traj.p[k, 2] <= config.plane_height and k >= config.history:
            break
        if k < config.history - 1:
            continue
        obs = Observation(traj.t[: k + 1], traj.p[: k + 1], states[: k + 1], None, traj.object_name, ekf)
        est = predictor.predict(obs, k, config.plane_height)
        inp = ControlInput(base.position, base.velocity, base.preview_velocities(), est.point[None, :2],
                           np.array([est.time_to_impact]), np.ones(1, dtype=bool), None)
        u = controller.command(inp)
        out.append((time.perf_counter() - t0) * 1e3)
        base.step(u)
    return out


def bench_predictor(name: str, predictor, make_controller, robot, config: CatcherConfig, throws: list[Trajectory],
                    naive_throws: int, seed: int = 0) -> TickStats:
    """Time every tick of ``throws`` through the catcher, and the naive reference on the first ones."""
    rng = np.random.default_rng(seed)
    starts = [tr.p[-1, :2] + rng.uniform(-0.5, 0.5, 2) for tr in throws]
    ekf = config.ekf or EKFConfig()

    def make():
        return Catcher(predictor, make_controller(), robot, config)

    ticks = []
    for tr, st in progress(list(zip(throws, starts, strict=True)), desc=f"tick {name}", unit="throw", leave=False):
        ticks += _catcher_ticks(make, tr, st)
    naive = []
    for tr, st in zip(throws[:naive_throws], starts, strict=False):
        naive += _naive_ticks(predictor, make_controller(), ekf, tr, st, config, robot)
    total = np.array([c.timing.total_ms for c in ticks])
    med = float(np.median(total))
    p99 = float(np.percentile(total, 99))
    ref_med = float(np.median(naive)) if naive else float("nan")
    return TickStats(
        med, p99, float(np.median([c.timing.filter_ms for c in ticks])),
        float(np.median([c.timing.predict_ms for c in ticks])), float(np.median([c.timing.control_ms for c in ticks])),
        "filterpy EKF step + offline predict(obs, k) from the first sample + the same controller", ref_med,
        ref_med / med, len(ticks), med <= TICK_MEDIAN_MS and p99 <= TICK_P99_MS,
    )
