"""MPC solve time: warm, set-up-once OSQP against a naive reference that rebuilds the QP per tick.

Run: ``python benchmarks/bench_mpc.py`` (one core). Prints the median and p99 of the
per-tick command time for the paper robot and the quadruped robot, and the ratio against
building a fresh controller (casadi expansion + OSQP setup) every tick.
"""

from __future__ import annotations

import time

import numpy as np

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.robot import Robot, RobotConfig

TICKS = 90
"""Ticks per simulated approach (0.75 s)."""
RUNS = 10
"""Approaches per robot."""


def _approach(robot_cfg: RobotConfig, rng: np.random.Generator, rebuild: bool) -> list[float]:
    ctrl = MPCController(MPCConfig(), robot_cfg)
    robot = Robot(robot_cfg, rng.uniform(-0.5, 0.5, (1, 2)))
    ctrl.reset(1)
    times = []
    for k in range(TICKS):
        inp = ControlInput(robot.position, robot.velocity, robot.preview_velocities(), np.zeros((1, 2)),
                           np.array([0.8 - k * robot_cfg.dt]), np.array([True]))
        t0 = time.perf_counter()
        if rebuild:
            ctrl = MPCController(MPCConfig(), robot_cfg)
        u = ctrl.command(inp)
        times.append(time.perf_counter() - t0)
        robot.step(u)
    return times


def main() -> None:
    rng = np.random.default_rng(0)
    for name, cfg in (("paper", RobotConfig()), ("quadruped", RobotConfig(accel_limit=4.0, latency=0.03))):
        warm = np.concatenate([_approach(cfg, rng, False) for _ in range(RUNS)]) * 1e3
        naive = np.concatenate([_approach(cfg, rng, True) for _ in range(2)]) * 1e3
        print(f"{name:10s} warm median {np.median(warm):.3f} ms  p99 {np.percentile(warm, 99):.3f} ms | "
              f"rebuild-per-tick median {np.median(naive):.3f} ms | ratio {np.median(naive) / np.median(warm):.1f}x")


if __name__ == "__main__":
    main()
