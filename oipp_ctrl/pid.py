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

Faults: the PID reads the measured position of every trial and the target of those that have
one (the velocity only for the safe stop below; the time to go, the pending commands and the
covariance not at all). A trial whose position, or target where it has one, is not finite
counts in ``faults`` and, for that tick:

* commands a safe stop: towards zero velocity by at most one acceleration step from the
  velocity the base will have when the command applies (the last pending one, else the
  measured one, else the trial's previous command), so exactly zero, like a trial without
  target, on the paper's robot;
* does not integrate: its integrator is left as it was (a bad target is a tick without
  target for the integrator);
* with a bad position, keeps its previous (finite) measurement, and its next good tick has no
  derivative term, as the first tick after :meth:`PIDController.reset`.

The faults of one tick thus leave no trace but the integrator's missing tick (bad target: none
at all, a tick without target has the same effect) and one derivative-free tick.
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
        self.faults = 0
        """Trial ticks with a non-finite position, or target where the trial has one."""
        self.reset(0)

    def reset(self, batch: int) -> None:
        """Start a new batch of B trials: zero integrator, no previous measurement."""
        self.integral = np.zeros((batch, 2))
        self._last_y: np.ndarray | None = None
        self._fresh = np.zeros(batch, dtype=bool)  # trials whose previous measurement was bad
        self._last_u = np.zeros((batch, 2))

    def command(self, inp: ControlInput) -> np.ndarray:
        """Velocity commands ``(B, 2)`` m/s towards ``inp.target``; trials without target hold still."""
        y = inp.position
        dt = self.robot.dt
        has = inp.has_target
        position_ok = np.isfinite(y).all(axis=1)
        fault = ~position_ok | (has & ~np.isfinite(inp.target).all(axis=1))
        if fault.any():
            self.faults += int(fault.sum())
            # a tick without target (zero error: nothing integrated), on the previous measurement
            y = np.where(position_ok[:, None], y, 0.0 if self._last_y is None else self._last_y)
            has = has & ~fault
        error = np.where(has[:, None], inp.target - y, 0.0)
        deriv = np.zeros_like(y) if self._last_y is None else (y - self._last_y) / dt
        if self._fresh.any():
            deriv = np.where(self._fresh[:, None], 0.0, deriv)
        integral = self.integral + error * dt
        raw = self._kp * error + self._ki * integral - self._kd * deriv
        if self.config.anti_windup:
            saturated = np.linalg.norm(raw, axis=1) > self.robot.max_speed
            pushing = np.sum(raw * error, axis=1) > 0
            freeze = (saturated & pushing)[:, None]
            integral = np.where(freeze, self.integral, integral)
            raw = self._kp * error + self._ki * integral - self._kd * deriv
        self.integral = integral
        self._last_y = np.array(y, dtype=float)
        self._fresh = ~position_ok
        out = np.where(has[:, None], saturate_norm(raw, self.robot.max_speed), 0.0)
        if fault.any():
            out[fault] = self._safe_stop(inp)[fault]
        self._last_u = out.copy()
        return out

    def _safe_stop(self, inp: ControlInput) -> np.ndarray:
        """Commands ``(B, 2)`` towards zero velocity by at most one acceleration step each."""
        v = inp.pending[-1] if inp.pending.shape[0] else inp.velocity
        v = np.where(np.isfinite(v).all(axis=1)[:, None], v, self._last_u)
        return saturate_norm(v + saturate_norm(-v, self.robot.max_dv), self.robot.max_speed)
