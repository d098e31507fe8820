"""MPC tick time: warm, set-up-once OSQP against a naive reference that rebuilds the QP per tick.

Run pinned to one core: ``PYTHONPATH=. taskset -c 0 python benchmarks/bench_mpc.py``. For the
paper robot and the quadruped robot (4 m/s^2, 30 ms), closed-loop approaches from random
starts within 1 m of a static target with a time to impact of 0.5-1.0 s (some targets are out
of reach, as in the quadruped protocol), one trial per controller (batch 1, as on a robot).

Per robot and configuration it prints:

* the wall time of ``command`` over the ticks that solved: median and p99;
* OSQP's own ``solve_time`` over the same solves (median) and the ratio of the two medians:
  what the Python around the solver costs (the target is at most 1.5);
* OSQP's ``run_time`` (solve plus the updates of that tick, including the refactorisation when
  the Hessian changes with the impact node) and the ratio against it: the part of ``command``
  no Python change can remove is ``run_time``;
* OSQP's iterations, the fallbacks, the final miss, and the ratio against building a fresh
  controller (casadi expansion + OSQP setup) every tick.

``N = 40`` is the problem of 40 one-tick stages with the shipped polygons, ``N = 40, 16-gon``
the same with a 16-gon speed polygon; ``default`` is :class:`MPCConfig` as shipped (24 stages,
8-gons in the frame that points at the target).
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
TARGET_RATIO = 1.5
"""Largest acceptable median command time over median OSQP solve time."""


def _approach(cfg: MPCConfig, robot_cfg: RobotConfig, rng: np.random.Generator, rebuild: bool) -> dict:
    """One closed-loop approach; per solving tick: command wall time and OSQP's info."""
    ctrl = MPCController(cfg, robot_cfg)
    robot = Robot(robot_cfg, rng.uniform(-START_SPREAD, START_SPREAD, (1, 2)))
    t_go = rng.uniform(*T_GO)
    out: dict[str, list] = {"wall": [], "solve": [], "run": [], "iter": []}
    fallbacks = 0
    for k in range(int(t_go / robot_cfg.dt)):
        inp = ControlInput(robot.position, robot.velocity, robot.preview_velocities(), np.zeros((1, 2)),
                           np.array([t_go - k * robot_cfg.dt]), np.array([True]))
        solves = 0 if rebuild else ctrl.solves
        t0 = time.perf_counter()
        if rebuild:
            ctrl = MPCController(cfg, robot_cfg)
        u = ctrl.command(inp)
        wall = time.perf_counter() - t0
        if ctrl.solves > solves:
            info = ctrl.last_info
            out["wall"].append(wall)
            out["solve"].append(info.solve_time)
            out["run"].append(info.run_time)
            out["iter"].append(info.iter)
        fallbacks += ctrl.fallbacks if rebuild else 0
        robot.step(u)
    out["fallbacks"] = fallbacks if rebuild else ctrl.fallbacks
    out["miss"] = float(np.linalg.norm(robot.position[0]))
    return out


def _gather(runs: list[dict], key: str) -> np.ndarray:
    return np.concatenate([r[key] for r in runs])


def main() -> None:
    robots = (("paper", RobotConfig()), ("quadruped", RobotConfig(accel_limit=4.0, latency=0.03)))
    configs = (("default", MPCConfig()), ("N = 40", MPCConfig(fine_stages=40, coarse_stages=0)),
               ("N = 40, 16-gon", MPCConfig(fine_stages=40, coarse_stages=0, n_sides=16)))
    for rname, rcfg in robots:
        for cname, cfg in configs:
            rng = np.random.default_rng(0)
            runs = [_approach(cfg, rcfg, rng, False) for _ in range(RUNS)]
            wall, solve, run = (_gather(runs, k) * 1e3 for k in ("wall", "solve", "run"))
            iters = _gather(runs, "iter")
            fallbacks = sum(r["fallbacks"] for r in runs)
            miss = np.array([r["miss"] for r in runs]) * 1e3
            naive = _gather([_approach(cfg, rcfg, rng, True) for _ in range(NAIVE_RUNS)], "wall") * 1e3
            ratio = np.median(wall) / np.median(solve)
            verdict = "ok" if ratio <= TARGET_RATIO else f"above {TARGET_RATIO}"
            print(f"{rname:9s} {cname:14s} command median {np.median(wall):.3f} ms p99 {np.percentile(wall, 99):.2f} ms"
                  f" | OSQP solve_time median {np.median(solve):.3f} ms, ratio {ratio:.2f} ({verdict})"
                  f" | OSQP run_time median {np.median(run):.3f} ms, ratio {np.median(wall) / np.median(run):.2f}")
            print(f"{'':24s} iterations median {np.median(iters):.0f} p90 {np.percentile(iters, 90):.0f}"
                  f" | fallbacks {fallbacks}/{iters.size} | miss median {np.median(miss):.1f} mm"
                  f" | rebuild-per-tick median {np.median(naive):.2f} ms,"
                  f" ratio {np.median(naive) / np.median(wall):.0f}x")


if __name__ == "__main__":
    main()
