"""Force model of the simulated objects: the right-hand side of the batched flight ODE.

State per throw (stored component-major, ``y (9, B)``, for speed): position p (3, m),
velocity v (3, m/s), pitch theta (rad), pitch rate (rad/s), flutter phase (rad).
With the air velocity w (OU gust), the relative
velocity is :math:`v_r = v - w`, :math:`s = |v_r|`, :math:`\\hat v = v_r / s`, and with
:math:`k = \\rho A / (2 m)`

.. math::

    \\dot v = g + k s^2 \\left[-C_D(\\alpha) \\hat v + (C_L(\\alpha) + C_F \\sin\\phi) \\hat l
              + C_M(S) \\widehat{\\omega \\times \\hat v}\\right]

- body normal n from heading psi (fixed per throw), pitch theta (state) and bank
  :math:`\\varphi(t) = \\varphi_0 + \\dot\\varphi t` (lift direction rotating in time);
- angle of attack :math:`\\alpha = \\arcsin(-n \\cdot \\hat v)`; lift direction
  :math:`\\hat l`, the part of n perpendicular to the flow (lift is perpendicular to velocity);
- :math:`C_L = C_{L0} + C_{L\\alpha} \\sin\\alpha\\cos\\alpha`,
  :math:`C_D = C_{D0} + C_{D\\alpha} \\sin^2(\\alpha - \\alpha_0)` (Hummel's fits at small angle,
  flat-plate shape at large angle);
- Magnus: spin :math:`\\omega(t) = \\omega_0 e^{-t/\\tau}`, spin parameter :math:`S = r|\\omega|/s`,
  :math:`C_M = C_{M,max} \\tanh(C_{M,S} S / C_{M,max})`; the force :math:`\\propto \\omega \\times v`
  (right-hand rule: backspin lifts);
- pitch dynamics :math:`\\ddot\\theta = -\\kappa s^2 \\sin(\\alpha - \\alpha_{trim}) - c \\dot\\theta`
  (weathercock stability of gliders, giving the phugoid; free tumbling when kappa = 0);
- flutter phase :math:`\\dot\\phi = 2\\pi\\, St\\, s / L`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est.types import GRAVITY

STATE_SIZE = 9
"""Width of the simulator state: p(3), v(3), pitch, pitch rate, flutter phase."""

_EPS = 1e-9
"""Guard for divisions by speeds and vector norms (m/s or -)."""


@dataclass(frozen=True)
class ForceParams:
    """Per-throw coefficients of the force model, every field of shape (B,) unless stated.

    Built by :func:`oipp_est.world.sampler.sample_throws` from the catalogue and the throw's
    random draws; concatenate batches with :meth:`concat`.
    """

    k: np.ndarray
    """Ballistic factor rho A / (2 m), 1/m."""
    cd0: np.ndarray
    """Minimum drag coefficient, -."""
    cd_alpha: np.ndarray
    """Drag growth with sin^2(alpha - alpha0), -."""
    alpha0: np.ndarray
    """Angle of minimum drag, rad."""
    cl0: np.ndarray
    """Lift coefficient at zero angle of attack, -."""
    cl_alpha: np.ndarray
    """Lift slope with sin(alpha)cos(alpha), -."""
    magnus_slope: np.ndarray
    """Magnus lift per unit spin parameter, -."""
    magnus_max: np.ndarray
    """Magnus lift saturation, -."""
    spin_radius: np.ndarray
    """Radius of the spin parameter, m."""
    spin0: np.ndarray
    """Initial spin vector, (B, 3), rad/s."""
    spin_decay: np.ndarray
    """Spin decay time constant, s."""
    heading: np.ndarray
    """Heading of the body axes (yaw), rad."""
    bank0: np.ndarray
    """Initial bank angle, rad."""
    bank_rate: np.ndarray
    """Bank rate, rad/s."""
    pitch_stiffness: np.ndarray
    """Pitch stiffness, 1/m^2."""
    pitch_damping: np.ndarray
    """Pitch damping, 1/s."""
    alpha_trim: np.ndarray
    """Trim angle of attack, rad."""
    flutter: np.ndarray
    """Flutter force coefficient, -."""
    flutter_rate: np.ndarray
    """Flutter phase rate per metre of flow, 2 pi St / L, rad/m."""

    @property
    def size(self) -> int:
        """Number of throws B."""
        return int(self.k.shape[0])

    @staticmethod
    def concat(parts: list[ForceParams]) -> ForceParams:
        """Concatenate batches along the throw axis."""
        names = ForceParams.__dataclass_fields__
        return ForceParams(**{n: np.concatenate([getattr(p, n) for p in parts]) for n in names})


@dataclass(frozen=True)
class PreparedParams:
    """Per-throw constants of the right-hand side, precomputed once per batch, each (B,).

    The spin direction is fixed (its magnitude decays), so the Magnus direction is
    ``spin_axis x v_hat``; trigonometric functions of fixed angles are precomputed.
    """

    params: ForceParams
    """The coefficients they come from."""
    cos_heading: np.ndarray
    sin_heading: np.ndarray
    cos_alpha0: np.ndarray
    sin_alpha0: np.ndarray
    cos_trim: np.ndarray
    sin_trim: np.ndarray
    spin_axis: np.ndarray
    """Unit spin axes, (3, B) (zero where there is no spin)."""
    spin_param0: np.ndarray
    """r |w0|, m/s: spin parameter numerator at release."""
    inv_spin_decay: np.ndarray
    """1 / spin decay time, 1/s."""
    magnus_on: np.ndarray
    """Whether the throw has a Magnus term, bool."""

    @staticmethod
    def of(params: ForceParams) -> PreparedParams:
        """Precompute the constants of ``params``."""
        w = np.linalg.norm(params.spin0, axis=1)
        axis = (params.spin0 / np.maximum(w, _EPS)[:, None]).T.copy()
        return PreparedParams(
            params, np.cos(params.heading), np.sin(params.heading), np.cos(params.alpha0),
            np.sin(params.alpha0), np.cos(params.alpha_trim), np.sin(params.alpha_trim), axis,
            params.spin_radius * w, 1.0 / params.spin_decay, (params.magnus_max > 0) & (w > 0),
        )


def body_normal(prep: PreparedParams, pitch: np.ndarray, t: float) -> np.ndarray:
    """Unit body normal n, (3, B): the up-vector pitched about the left axis, then banked.

    Parameters
    ----------
    prep : PreparedParams
        Heading, bank and bank rate of each throw.
    pitch : (B,) float
        Pitch angle theta, rad (nose up positive).
    t : float
        Time since release, s.
    """
    par = prep.params
    cth, sth = np.cos(pitch), np.sin(pitch)
    bank = par.bank0 + par.bank_rate * t
    cph, sph = np.cos(bank), np.sin(bank)
    # pitched normal: -sin(theta) forward + cos(theta) up; the bank turns it about the pitched
    # forward axis towards the right (-left = (sin psi, -cos psi, 0)).
    a = sth * cph
    return np.stack([sph * prep.sin_heading - a * prep.cos_heading,
                     -a * prep.sin_heading - sph * prep.cos_heading,
                     cth * cph])


def aero_terms(t: float, y: np.ndarray, prep: PreparedParams, wind: np.ndarray | None) -> dict[str, np.ndarray]:
    """Flow quantities and the separate aerodynamic accelerations (component-major).

    Parameters
    ----------
    t : float
        Time since release, s.
    y : (9, B) float
        States, one row per state component.
    prep : PreparedParams
        Coefficients of the B throws.
    wind : (3, B) float or None
        Air velocity, m/s (None: still air).

    Returns
    -------
    dict
        ``sin_alpha``, ``cos_alpha`` (B,); ``speed`` (B,) m/s of the flow; ``drag``, ``lift``,
        ``flutter``, ``magnus`` (3, B) m/s^2.
    """
    par = prep.params
    vr = y[3:6] if wind is None else y[3:6] - wind
    s = np.sqrt(vr[0] * vr[0] + vr[1] * vr[1] + vr[2] * vr[2])
    vhat = vr * (1.0 / np.maximum(s, _EPS))
    n = body_normal(prep, y[6], t)
    cos_n = n[0] * vhat[0] + n[1] * vhat[1] + n[2] * vhat[2]
    sin_a = -cos_n
    cos_a = np.sqrt(np.maximum(1.0 - cos_n * cos_n, 0.0))
    lhat = (n - cos_n * vhat) * (1.0 / np.maximum(cos_a, 1e-6))
    q = par.k * s * s
    sin_da = sin_a * prep.cos_alpha0 - cos_a * prep.sin_alpha0
    cd = par.cd0 + par.cd_alpha * sin_da * sin_da
    cl = par.cl0 + par.cl_alpha * sin_a * cos_a
    axis = prep.spin_axis
    cross = np.stack([axis[1] * vhat[2] - axis[2] * vhat[1],
                      axis[2] * vhat[0] - axis[0] * vhat[2],
                      axis[0] * vhat[1] - axis[1] * vhat[0]])
    cross_norm = np.sqrt(cross[0] * cross[0] + cross[1] * cross[1] + cross[2] * cross[2])
    spin_par = prep.spin_param0 * np.exp(-t * prep.inv_spin_decay) / np.maximum(s, _EPS)
    cm_max = np.maximum(par.magnus_max, _EPS)
    cm = np.where(prep.magnus_on, cm_max * np.tanh(par.magnus_slope * spin_par / cm_max), 0.0)
    return {
        "sin_alpha": sin_a,
        "cos_alpha": cos_a,
        "speed": s,
        "drag": -(q * cd) * vhat,
        "lift": (q * cl) * lhat,
        "flutter": (q * par.flutter * np.sin(y[8])) * lhat,
        "magnus": (q * cm / np.maximum(cross_norm, _EPS)) * cross,
    }


def state_derivative(t: float, y: np.ndarray, prep: PreparedParams, wind: np.ndarray | None) -> np.ndarray:
    """Time derivative of the states, (9, B) component-major (the RK4 right-hand side).

    Parameters are as in :func:`aero_terms`. The pitch moment uses
    :math:`\\sin(\\alpha - \\alpha_{trim})`, equal to the linear law near trim and bounded
    at large angles.
    """
    par = prep.params
    terms = aero_terms(t, y, prep, wind)
    dy = np.empty_like(y)
    dy[0:3] = y[3:6]
    dy[3:6] = terms["drag"] + terms["lift"] + terms["flutter"] + terms["magnus"]
    dy[5] += GRAVITY[2]
    s = terms["speed"]
    sin_err = terms["sin_alpha"] * prep.cos_trim - terms["cos_alpha"] * prep.sin_trim
    dy[6] = y[7]
    dy[7] = -par.pitch_stiffness * s * s * sin_err - par.pitch_damping * y[7]
    dy[8] = par.flutter_rate * s
    return dy
