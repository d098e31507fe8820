"""Linear loop analysis of the per-axis PID on the sampled single integrator (python-control).

Per axis, at the control period dt with an actuation delay of d ticks (ZOH plant of the
robot in :mod:`oipp_ctrl.robot`, speed limit and acceleration limit ignored: linear):

.. math::

    G(z) = \\frac{dt}{z - 1} z^{-d}, \\qquad
    C(z) = K_p + K_i \\frac{dt\\, z}{z - 1} + K_d \\frac{z - 1}{dt\\, z}

The loop gain is ``L = C G``. With the derivative on the measurement the reference reaches
the plant through ``C_r = K_p + K_i dt z / (z - 1)`` only, so the closed loop from target to
position is ``T = C_r G / (1 + C G)``. Reported: ``control.step_info`` of T, the gain and
phase margins of L (``control.stability_margins`` on L's frequency response up to the Nyquist
frequency, see :func:`analyse`) and a Bode plot of L with the step of T.

python-control and matplotlib are imported inside the functions (``oipp --help`` stays fast).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from oipp_ctrl.pid import PIDConfig
from oipp_ctrl.robot import RobotConfig

MINREAL_TOL = 1e-6
"""Pole-zero cancellation tolerance of the closed loop (exact z = 1 cancellations only)."""

STEP_HORIZON = 3.0
"""Length of the simulated step response, s (the paper PID settles in well under 1 s)."""

MARGIN_FREQUENCIES = (1e-3, 2000)
"""Lowest frequency (rad/s) and number of log-spaced points of the frequency response on which
the margins are found; the grid ends at the Nyquist frequency pi / dt."""


@dataclass(frozen=True)
class LoopReport:
    """Margins and step information of one axis.

    Attributes
    ----------
    gain_margin : float
        Gain margin of L: the factor by which the loop gain can grow before the closed loop
        goes unstable (``inf`` when the phase of L never reaches -180 deg up to the Nyquist
        frequency: no gain limit).
    gain_margin_hz : float
        Frequency at which the phase of L crosses -180 deg for ``gain_margin``, Hz (``nan`` if none).
    lower_gain_margin : float or None
        Where the phase also crosses -180 deg with |L| > 1: the factor below 1 by which the
        loop gain may shrink before instability (``None``: no such crossing).
    phase_margin_deg : float
        Phase margin of L, degrees.
    crossover_hz : float
        Gain crossover frequency, Hz.
    step : dict
        ``control.step_info`` of the closed loop (rise time, settling time in s, overshoot %...).
    """

    gain_margin: float
    gain_margin_hz: float
    lower_gain_margin: float | None
    phase_margin_deg: float
    crossover_hz: float
    step: dict

    def describe(self) -> str:
        """The margins on one line, the gain margin as a factor and in dB (see :data:`GAIN_MARGIN_NOTE`)."""
        if np.isinf(self.gain_margin):
            text = "gain margin inf"
        else:
            text = (f"gain margin {self.gain_margin:.2f} ({20 * np.log10(self.gain_margin):+.1f} dB "
                    f"at {self.gain_margin_hz:.2f} Hz)")
        if self.lower_gain_margin is not None:
            text += f", lower gain margin {self.lower_gain_margin:.3g}"
        return f"{text}, phase margin {self.phase_margin_deg:.1f} deg, crossover {self.crossover_hz:.2f} Hz"


GAIN_MARGIN_NOTE = ("gain margin: the factor by which the loop gain can grow before the closed loop goes unstable "
                    "(inf: the phase of L never reaches -180 deg up to the Nyquist frequency, no limit); a lower "
                    "gain margin, where shown, is the factor below 1 to which it may shrink")
"""Printed under the table of ``oipp loop``."""


def loop_transfer(pid: PIDConfig, robot: RobotConfig, axis: int = 0):
    """Discrete transfer functions ``(L, T)`` of one axis (see the module docstring)."""
    import control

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
    """Margins of the loop and step information of the closed loop for one axis.

    The margins come from ``control.stability_margins`` applied to the frequency response of L
    on :data:`MARGIN_FREQUENCIES`, not to L's polynomials: with the double pole at z = 1 (the
    base's integrator and the PID's integral) the polynomial method reports a spurious -180 deg
    crossing near the integral's zero (a "gain margin" of 0.0002, while the loop stays stable for
    every smaller gain). The frequency response stops just below the Nyquist frequency, where
    python-control's crossing search cannot look; there L(-1) is real, and a negative L(-1) is
    one more -180 deg crossing, with gain margin 1 / |L(-1)|.
    """
    import control

    loop, closed = loop_transfer(pid, robot, axis)
    low, points = MARGIN_FREQUENCIES
    nyquist = np.pi / robot.dt
    response = control.frd(loop, np.logspace(np.log10(low), np.log10(nyquist), points)[:-1])
    _, pm, _, _, wcp, _ = control.stability_margins(response)
    gms, _, _, w180, _, _ = control.stability_margins(response, returnall=True)
    gms, w180 = list(np.atleast_1d(gms)), list(np.atleast_1d(w180))
    at_nyquist = complex(loop(-1.0))
    if at_nyquist.real < 0:
        gms.append(1.0 / abs(at_nyquist))
        w180.append(nyquist)
    upper = [(g, w) for g, w in zip(gms, w180, strict=True) if g >= 1]
    lower = [g for g in gms if g < 1]
    gm, wgm = min(upper) if upper else (np.inf, np.nan)
    info = control.step_info(closed, T=np.arange(0.0, STEP_HORIZON, robot.dt))
    return LoopReport(float(gm), float(wgm) / (2 * np.pi), float(max(lower)) if lower else None, float(pm),
                      float(wcp) / (2 * np.pi), {k: float(v) for k, v in info.items()})


def plot_loop(pid: PIDConfig, robot: RobotConfig, out: str | Path, axis: int = 0) -> None:
    """Bode plot of L and step response of T for one axis, saved as PNG."""
    import control
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
