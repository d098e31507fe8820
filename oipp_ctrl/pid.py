"""Per-axis PID that drives the base to the latest predicted impact point (paper Sec. IV-F).

The paper says only "a PID-controlled single integrator"; the open choices are fixed here
and in :class:`PIDConfig`:

* gains start from the authors' public catching-sim config (Kp = 7 on x and 4 on y,
  Ki = 0.01, Kd = 0.05 on both axes): :func:`paper_pid`;
* the output is a velocity command, saturated in *norm* (not per axis, which would allow
  3.54 m/s diagonally) to the robot's speed limit;
* derivative on measurement (the robot's own position), so a jump of the predicted target
  gives no derivative kick:

  .. math:: u_k = K_p e_k + K_i I_k - K_d (y_k - y_{k-1}) / dt, \\qquad e_k = r_k - y_k

* anti-windup by conditional integration (clamping): the integrator does not accumulate
  on a tick where the output is saturated and the error pushes further into saturation;
* a plain P controller (:func:`p_controller`, gain 20) is the same class with Ki = Kd = 0.

The controller is vectorised over a batch of B trials.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.robot import RobotConfig, saturate_norm


@dataclass(frozen=True)
class PIDConfig:
    """Gains and options of the per-axis PID (x, y)."""

    kp: tuple[float, float] = (7.0, 4.0)
    """Proportional gains on x and y, 1/s (velocity command per metre of error)."""
    ki: tuple[float, float] = (0.01, 0.01)
    """Integral gains on x and y, 1/s^2."""
    kd: tuple[float, float] = (0.05, 0.05)
    """Derivative gains on x and y (on measurement), dimensionless."""
    anti_windup: bool = True
    """Freeze the integrator while the output saturates in the error's direction."""

    def __post_init__(self) -> None:
        for name in ("kp", "ki", "kd"):
            gains = tuple(float(g) for g in getattr(self, name))
            if len(gains) != 2 or min(gains) < 0:
                raise ValueError(f"PIDConfig.{name} must be two gains >= 0, got {getattr(self, name)}")
            object.__setattr__(self, name, gains)


def paper_pid() -> PIDConfig:
    """The authors' public catching-sim gains (Kp = 7 / 4, Ki = 0.01, Kd = 0.05)."""
    return PIDConfig()


def p_controller(gain: float = 20.0) -> PIDConfig:
    """A plain proportional controller with the same gain on both axes (default 20 1/s)."""
    return PIDConfig(kp=(gain, gain), ki=(0.0, 0.0), kd=(0.0, 0.0))


class PIDController:
    """Per-axis PID with norm saturation, derivative on measurement and anti-windup.

    Parameters
    ----------
    config : PIDConfig
        Gains.
    robot : RobotConfig
        Gives the speed limit and the period.
    name : str
        Label used in reports.
    """

    def __init__(self, config: PIDConfig, robot: RobotConfig, name: str = "pid") -> None:
        self.config = config
        self.robot = robot
        self.name = name
        self._kp = np.asarray(config.kp)
        self._ki = np.asarray(config.ki)
        self._kd = np.asarray(config.kd)
        self.integral = np.zeros((0, 2))
        self._last_y: np.ndarray | None = None

    def reset(self, batch: int) -> None:
        """Start a new batch of B trials: zero integrator, no previous measurement."""
        self.integral = np.zeros((batch, 2))
        self._last_y = None

    def command(self, inp: ControlInput) -> np.ndarray:
        """Velocity commands ``(B, 2)`` m/s towards ``inp.target``; trials without target hold still."""
        y = inp.position
        dt = self.robot.dt
        error = np.where(inp.has_target[:, None], inp.target - y, 0.0)
        deriv = np.zeros_like(y) if self._last_y is None else (y - self._last_y) / dt
        integral = self.integral + error * dt
        raw = self._kp * error + self._ki * integral - self._kd * deriv
        if self.config.anti_windup:
            saturated = np.linalg.norm(raw, axis=1) > self.robot.max_speed
            pushing = np.sum(raw * error, axis=1) > 0
            freeze = (saturated & pushing)[:, None]
            integral = np.where(freeze, self.integral, integral)
            raw = self._kp * error + self._ki * integral - self._kd * deriv
        self.integral = integral
        self._last_y = y.copy()
        return np.where(inp.has_target[:, None], saturate_norm(raw, self.robot.max_speed), 0.0)
