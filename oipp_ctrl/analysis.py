"""Linear loop analysis of the per-axis PID on the sampled single integrator (python-control).

Per axis, at the control period dt with an actuation delay of d ticks (ZOH plant of the
robot in :mod:`oipp_ctrl.robot`, speed limit and acceleration limit ignored: linear):

.. math::

    G(z) = \\frac{dt}{z - 1} z^{-d}, \\qquad
    C(z) = K_p + K_i \\frac{dt\\, z}{z - 1} + K_d \\frac{z - 1}{dt\\, z}

The loop gain is ``L = C G``. With the derivative on the measurement the reference reaches
the plant through ``C_r = K_p + K_i dt z / (z - 1)`` only, so the closed loop from target to
position is ``T = C_r G / (1 + C G)``. Reported: ``control.step_info`` of T, the gain and
phase margins of L (``control.stability_margins``) and a Bode plot of L with the step of T.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from oipp_ctrl.pid import PIDConfig  # noqa: E402
from oipp_ctrl.robot import RobotConfig  # noqa: E402

MINREAL_TOL = 1e-6
"""Pole-zero cancellation tolerance of the closed loop (exact z = 1 cancellations only)."""

STEP_HORIZON = 3.0
"""Length of the simulated step response, s (the paper PID settles in well under 1 s)."""


@dataclass(frozen=True)
class LoopReport:
    """Margins and step information of one axis.

    Attributes
    ----------
    gain_margin : float
        Gain margin of L (inf when the phase never crosses -180 deg).
    phase_margin_deg : float
        Phase margin of L, degrees.
    crossover_hz : float
        Gain crossover frequency, Hz.
    step : dict
        ``control.step_info`` of the closed loop (rise time, settling time in s, overshoot %...).
    """

    gain_margin: float
    phase_margin_deg: float
    crossover_hz: float
    step: dict


def loop_transfer(pid: PIDConfig, robot: RobotConfig, axis: int = 0):
    """Discrete transfer functions ``(L, T)`` of one axis (see the module docstring)."""
    dt, d = robot.dt, robot.delay_ticks
    z = control.tf([1, 0], [1], dt)
    plant = control.tf([dt], [1, -1], dt) * control.tf([1], [1] + [0] * d, dt)
    kp, ki, kd = pid.kp[axis], pid.ki[axis], pid.kd[axis]
    c_ref = kp + ki * dt * z / (z - 1)
    c_all = c_ref + kd * (z - 1) / (dt * z)
    loop = c_all * plant
    closed = control.minreal(c_ref * control.feedback(plant, c_all), tol=MINREAL_TOL, verbose=False)
    return loop, closed


def analyse(pid: PIDConfig, robot: RobotConfig, axis: int = 0) -> LoopReport:
    """Margins of the loop and step information of the closed loop for one axis."""
    loop, closed = loop_transfer(pid, robot, axis)
    gm, pm, _, _, wcp, _ = control.stability_margins(loop)
    info = control.step_info(closed, T=np.arange(0.0, STEP_HORIZON, robot.dt))
    return LoopReport(float(gm), float(pm), float(wcp) / (2 * np.pi), {k: float(v) for k, v in info.items()})


def plot_loop(pid: PIDConfig, robot: RobotConfig, out: str, axis: int = 0) -> None:
    """Bode plot of L and step response of T for one axis, saved as PNG."""
    loop, closed = loop_transfer(pid, robot, axis)
    omega = np.logspace(-1, np.log10(np.pi / robot.dt) - 1e-3, 400)
    mag, phase, w = control.frequency_response(loop, omega)
    t, y = control.step_response(closed, T=np.arange(0.0, STEP_HORIZON, robot.dt))
    fig, axes = plt.subplots(3, 1, figsize=(6, 8))
    axes[0].semilogx(w / (2 * np.pi), 20 * np.log10(np.abs(mag)))
    axes[0].set_ylabel("|L| (dB)")
    axes[1].semilogx(w / (2 * np.pi), np.degrees(np.unwrap(phase)))
    axes[1].set_ylabel("phase L (deg)")
    axes[1].set_xlabel("frequency (Hz)")
    axes[2].plot(t, np.squeeze(y))
    axes[2].set_xlabel("time (s)")
    axes[2].set_ylabel("position / target step")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"PID axis {axis}: Kp={pid.kp[axis]}, Ki={pid.ki[axis]}, Kd={pid.kd[axis]}, "
                 f"delay {robot.delay_ticks} ticks")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def register_loop(subparsers) -> None:
    """Add the ``loop`` command: margins and step info of the PID, plus a PNG."""
    p = subparsers.add_parser("loop", help="PID loop analysis (python-control): margins, step info, Bode")
    p.add_argument("--kp", type=float, nargs=2, default=(7.0, 4.0))
    p.add_argument("--ki", type=float, nargs=2, default=(0.01, 0.01))
    p.add_argument("--kd", type=float, nargs=2, default=(0.05, 0.05))
    p.add_argument("--latency", type=float, default=0.0, help="actuation delay, s")
    p.add_argument("--plot", required=True, help="output PNG (axis x; axis y beside it)")
    p.set_defaults(func=_run_loop)


def _run_loop(args) -> int:
    pid = PIDConfig(tuple(args.kp), tuple(args.ki), tuple(args.kd))
    robot = RobotConfig(latency=args.latency)
    for axis, name in enumerate("xy"):
        rep = analyse(pid, robot, axis)
        print(f"axis {name}: gain margin {rep.gain_margin:.2f}, phase margin {rep.phase_margin_deg:.1f} deg, "
              f"crossover {rep.crossover_hz:.2f} Hz, rise {rep.step['RiseTime']:.3f} s, "
              f"settling {rep.step['SettlingTime']:.3f} s, overshoot {rep.step['Overshoot']:.1f} %")
        out = args.plot if axis == 0 else args.plot.replace(".png", f"_{name}.png")
        plot_loop(pid, robot, out, axis)
    return 0
