"""Synthetic throws for the estimation tests (closed-form parabolas, quadratic drag)."""

from __future__ import annotations

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.types import DT, GRAVITY, Observation, Trajectory

P0 = np.array([0.0, 0.0, 1.5])
V0 = np.array([3.0, 0.5, 3.5])
PLANE = 0.63


def parabola(n: int = 130, p0=P0, v0=V0) -> tuple[np.ndarray, np.ndarray]:
    """Noiseless ballistic positions (n, 3) at 120 Hz."""
    t = np.arange(n) * DT
    return t, p0 + v0 * t[:, None] + 0.5 * GRAVITY * t[:, None] ** 2


def parabola_impact(p0=P0, v0=V0, h: float = PLANE) -> tuple[np.ndarray, float]:
    """Closed-form descending crossing of z = h: point (3,), time s."""
    g = -GRAVITY[2]
    t = (v0[2] + np.sqrt(v0[2] ** 2 + 2 * g * (p0[2] - h))) / g
    return p0 + v0 * t + 0.5 * GRAVITY * t**2, float(t)


def drag_throw(kd: float, n: int = 140, v0=V0, p0=P0, lift=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) and velocities (n, 3) of a throw under the filter's own drag model (RK4)."""
    x = np.concatenate([p0, v0, [kd], lift])
    xs = [x]
    for _ in range(n - 1):
        xs.append(dyn.rk4_step(xs[-1], DT))
    xs = np.array(xs)
    return xs[:, :3], xs[:, 3:6]


def raw_observation(t: np.ndarray, p: np.ndarray, name: str = "obj") -> Observation:
    """An observation without filter states (for measurement-only predictors)."""
    return Observation(t, p, np.full((t.size, 9), np.nan), None, name)


def trajectory(t, p, name="obj", throw_id=0) -> Trajectory:
    """A Trajectory of measured positions."""
    return Trajectory(t, p, name, throw_id)
