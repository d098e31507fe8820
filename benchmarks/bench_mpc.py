"""MPC solve time: warm, set-up-once OSQP against a naive reference that rebuilds the QP per tick.

Run: ``PYTHONPATH=. python benchmarks/bench_mpc.py`` (one core). For the paper robot and the
quadruped robot (4 m/s^2, 30 ms), closed-loop approaches from random starts within 1 m of a
static target with a time to impact of 0.5-1.0 s (some targets are out of reach, as in the
quadruped protocol). Prints the median and p99 of the per-tick command time, OSQP's
iterations, the fallbacks, the final miss, and the ratio against building a fresh controller
(casadi expansion + OSQP setup) every tick. ``N = 40`` is the DESIGN reference problem
(40 one-tick stages) with the shipped polygons, ``N = 40, 16-gon`` with DESIGN's 16-gon speed
polygon; ``default`` is :class:`MPCConfig` as shipped (24 stages, 8-gons in the frame that
points at the target).
"""

from __future__ import annotations

import time

import numpy as np

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.robot import Robot, RobotConfig

RUNS = 12
"""Approaches per robot and configuration."""
NAIVE_RUNS = 2
"""Approaches of the rebuild-per-tick reference."""
START_SPREAD = 1.0
"""Starts uniform in the square of this half-width around the target, m."""
T_GO = (0.5, 1.0)
"""Range of the time to impact at the first tick, s."""


def _approach(cfg: MPCConfig, robot_cfg: RobotConfig, rng: np.random.Generator, rebuild: bool):
    ctrl = MPCController(cfg, robot_cfg)
    iters: list[int] = []
    solve = ctrl._solver.solve

    def counted(raise_error=False):
        res = solve(raise_error=raise_error)
        iters.append(res.info.iter)
        return res

    ctrl._solver.solve = counted
    robot = Robot(robot_cfg, rng.uniform(-START_SPREAD, START_SPREAD, (1, 2)))
    t_go = rng.uniform(*T_GO)
    times = []
    for k in range(int(t_go / robot_cfg.dt)):
        inp = ControlInput(robot.position, robot.velocity, robot.preview_velocities(), np.zeros((1, 2)),
                           np.array([t_go - k * robot_cfg.dt]), np.array([True]))
        t0 = time.perf_counter()
        if rebuild:
            ctrl = MPCController(cfg, robot_cfg)
        u = ctrl.command(inp)
        times.append(time.perf_counter() - t0)
        robot.step(u)
    return times, iters, ctrl.fallbacks, float(np.linalg.norm(robot.position[0]))


def main() -> None:
    robots = (("paper", RobotConfig()), ("quadruped", RobotConfig(accel_limit=4.0, latency=0.03)))
    configs = (("default", MPCConfig()), ("N = 40", MPCConfig(fine_stages=40, coarse_stages=0)),
               ("N = 40, 16-gon", MPCConfig(fine_stages=40, coarse_stages=0, n_sides=16)))
    for rname, rcfg in robots:
        for cname, cfg in configs:
            rng = np.random.default_rng(0)
            runs = [_approach(cfg, rcfg, rng, False) for _ in range(RUNS)]
            warm = np.concatenate([r[0] for r in runs]) * 1e3
            iters = np.concatenate([r[1] for r in runs])
            fallbacks = sum(r[2] for r in runs)
            miss = np.array([r[3] for r in runs]) * 1e3
            naive = np.concatenate([_approach(cfg, rcfg, rng, True)[0] for _ in range(NAIVE_RUNS)]) * 1e3
            print(f"{rname:9s} {cname:14s} warm median {np.median(warm):.3f} ms p99 {np.percentile(warm, 99):.2f} ms"
                  f" | iterations median {np.median(iters):.0f} p90 {np.percentile(iters, 90):.0f}"
                  f" | fallbacks {fallbacks}/{iters.size} | miss median {np.median(miss):.1f} mm"
                  f" | rebuild-per-tick median {np.median(naive):.2f} ms,"
                  f" ratio {np.median(naive) / np.median(warm):.0f}x")


if __name__ == "__main__":
    main()
