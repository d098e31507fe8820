"""Planar robot base of the catching simulation (paper Sec. IV-F).

The base moves in the horizontal plane at the catching height. The paper models it as a
single integrator at 120 Hz whose speed *norm* is at most 2.5 m/s. Two optional effects
bring it closer to a real legged base (the quadruped protocol):

* an acceleration limit: the velocity moves towards the commanded one by at most
  ``accel_limit * dt`` (norm) per tick;
* an actuation delay: a command issued at tick k is applied at tick k + d, with
  ``d = round(latency / dt)`` ticks (30 ms -> 4 ticks = 33 ms at 120 Hz).

Discrete model, per tick of length dt, with c the command taken out of the delay line:

.. math::

    v_{k+1} = v_k + \\operatorname{clip}_{a\\,dt}(\\operatorname{sat}_{v_{max}}(c) - v_k), \\qquad
    p_{k+1} = p_k + dt\\, v_{k+1}

where ``clip`` and ``sat`` scale a vector down to the given norm. Without an acceleration
limit ``v_{k+1} = sat(c)`` (the paper's single integrator). The robot is vectorised over a
batch of B independent trials: positions and velocities are ``(B, 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est.types import DT


@dataclass(frozen=True)
class RobotConfig:
    """Limits of the planar base."""

    max_speed: float = 2.5
    """Speed-norm limit, m/s (paper Sec. IV-F)."""
    accel_limit: float | None = None
    """Acceleration-norm limit, m/s^2; None for the paper's pure single integrator."""
    latency: float = 0.0
    """Observation-to-command latency modelled as an actuation delay, s (rounded to ticks)."""
    dt: float = DT
    """Control period, s (120 Hz)."""

    def __post_init__(self) -> None:
        if not self.max_speed > 0:
            raise ValueError(f"RobotConfig.max_speed must be > 0, got {self.max_speed}")
        if self.accel_limit is not None and not self.accel_limit > 0:
            raise ValueError(f"RobotConfig.accel_limit must be > 0 or None, got {self.accel_limit}")
        if self.latency < 0:
            raise ValueError(f"RobotConfig.latency must be >= 0, got {self.latency}")
        if not self.dt > 0:
            raise ValueError(f"RobotConfig.dt must be > 0, got {self.dt}")

    @property
    def delay_ticks(self) -> int:
        """Actuation delay in whole ticks, ``round(latency / dt)``."""
        return int(round(self.latency / self.dt))

    @property
    def max_dv(self) -> float:
        """Largest velocity change per tick, m/s (inf without an acceleration limit)."""
        return np.inf if self.accel_limit is None else self.accel_limit * self.dt


def saturate_norm(v: np.ndarray, limit: float) -> np.ndarray:
    """Scale each row of ``v (..., 2)`` down to norm ``limit`` where it is longer (direction kept)."""
    v = np.asarray(v, dtype=float)
    if not np.isfinite(limit):
        return v.copy()
    norm = np.linalg.norm(v, axis=-1, keepdims=True)
    scale = np.minimum(1.0, limit / np.maximum(norm, np.finfo(float).tiny))
    return v * scale


def next_velocity(config: RobotConfig, v: np.ndarray, cmd: np.ndarray) -> np.ndarray:
    """Velocity after one tick from ``v`` under command ``cmd`` (both ``(..., 2)`` m/s): the
    command saturated to the speed norm, approached by at most ``max_dv``."""
    target = saturate_norm(cmd, config.max_speed)
    return v + saturate_norm(target - v, config.max_dv)


def polygon_halfplanes(n_sides: int, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Half-planes ``G u <= h`` of the regular polygon inscribed in the disc of ``radius``.

    The vertices lie on the circle at angles ``2 pi i / n``; every point of the polygon is
    inside the disc, so a plan inside it never exceeds the norm limit. The polygon loses at
    most a factor ``cos(pi / n)`` of speed between two vertices.

    Returns
    -------
    G : (n_sides, 2) float
        Unit outward normals.
    h : (n_sides,) float
        Offsets, ``radius * cos(pi / n_sides)``.
    """
    if n_sides < 3:
        raise ValueError(f"an inscribed polygon needs >= 3 sides, got {n_sides}")
    angles = (2 * np.arange(n_sides) + 1) * np.pi / n_sides
    normals = np.column_stack([np.cos(angles), np.sin(angles)])
    return normals, np.full(n_sides, radius * np.cos(np.pi / n_sides))


class Robot:
    """A batch of B planar bases sharing one :class:`RobotConfig`.

    Parameters
    ----------
    config : RobotConfig
        Limits and delay.
    start : (B, 2) float
        Initial positions, m; the bases start at rest.
    """

    def __init__(self, config: RobotConfig, start: np.ndarray) -> None:
        start = np.asarray(start, dtype=float)
        if start.ndim != 2 or start.shape[1] != 2:
            raise ValueError(f"Robot start must have shape (B, 2), got {start.shape}")
        self.config = config
        self.position = start.copy()
        self.velocity = np.zeros_like(start)
        self._queue = np.zeros((config.delay_ticks,) + start.shape)

    @property
    def pending(self) -> np.ndarray:
        """Commands issued but not applied yet, oldest first, ``(d, B, 2)`` m/s."""
        return self._queue.copy()

    def preview_velocities(self) -> np.ndarray:
        """Velocities the pending commands will produce, oldest first, ``(d, B, 2)`` m/s."""
        v = self.velocity.copy()
        out = np.empty_like(self._queue)
        for i, cmd in enumerate(self._queue):
            v = next_velocity(self.config, v, cmd)
            out[i] = v
        return out


    def step(self, command: np.ndarray) -> np.ndarray:
        """Issue ``command (B, 2)`` m/s, advance one tick, return the new positions ``(B, 2)``."""
        command = np.asarray(command, dtype=float)
        if command.shape != self.position.shape:
            raise ValueError(f"command shape {command.shape} != robot batch {self.position.shape}")
        if self._queue.shape[0]:
            applied = self._queue[0]
            self._queue = np.concatenate([self._queue[1:], command[None]], axis=0)
        else:
            applied = command
        self.velocity = next_velocity(self.config, self.velocity, applied)
        self.position = self.position + self.config.dt * self.velocity
        return self.position.copy()


def max_travel(config: RobotConfig, n_ticks: int) -> np.ndarray:
    """Farthest straight-line distance from rest after 0..n_ticks ticks, ``(n_ticks + 1,)`` m.

    The base accelerates at the limit up to the top speed (after the actuation delay, during
    which it stands still); this is exact for the discrete model of this module.
    """
    ticks = np.arange(1, n_ticks + 1)
    moving = np.maximum(ticks - config.delay_ticks, 0)
    speed = np.minimum(config.max_speed, moving * config.max_dv)
    return np.concatenate([[0.0], np.cumsum(speed * config.dt)])


def reachable(config: RobotConfig, distance: np.ndarray, time_left: np.ndarray) -> np.ndarray:
    """Whether a base at rest can cover ``distance`` (m) within ``time_left`` (s), elementwise.

    Time is counted in whole ticks, ``floor(time_left / dt)`` plus the partial tick (the base
    moves at the speed of the next tick during it). This is the physical bound of a trial.
    """
    distance = np.asarray(distance, dtype=float)
    time_left = np.asarray(time_left, dtype=float)
    n_max = int(np.ceil(np.max(time_left, initial=0.0) / config.dt)) + 1
    travel = max_travel(config, n_max)
    whole = np.clip(np.floor(time_left / config.dt).astype(int), 0, n_max - 1)
    frac = np.clip(time_left / config.dt - whole, 0.0, 1.0)
    reach = travel[whole] + frac * (travel[whole + 1] - travel[whole])
    return distance <= reach + 1e-12
