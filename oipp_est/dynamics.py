"""Point-mass flight model: gravity + quadratic drag + lift, RK4-discretised, with exact Jacobians.

The estimator's augmented state is

.. math::

    x = [p(3),\\; v(3),\\; k_d,\\; c(3)] \\in \\mathbb{R}^{10},

with position p (m), velocity v (m/s), drag coefficient k_d (1/m) and lift vector c (1/m).
The continuous dynamics are

.. math::

    \\dot p = v, \\qquad
    \\dot v = a(v) = g - k_d \\lVert v \\rVert v + \\lVert v \\rVert (c \\times v), \\qquad
    \\dot k_d = 0, \\qquad \\dot c = 0,

so drag opposes the velocity with the quadratic law of a bluff body and lift acts across
it, its direction set by c (the part of c along v has no effect). k_d and c are modelled as
random walks in the filter (see :mod:`oipp_est.ekf`), which lets them follow an object's
changing attitude. The discrete step is classical RK4; its Jacobian is the exact derivative
of the RK4 map, obtained by the chain rule through the four stages from the analytic
Jacobian of the continuous dynamics (tests check both against finite differences).

Every function is vectorised: leading batch dimensions ``(...)`` are carried through.
:func:`rk4_step_jacobian_single` and :func:`output_state_single` are fast paths for one state
(the 120 Hz online filter): the same arithmetic in the same order, on Python floats for the
three-vectors and on dense (10, 10) numpy arrays for the Jacobian chain, so that their results
equal the vectorised functions' to round-off (tests hold them to 1e-12). The online rollouts
run compiled (casadi SX) forms of the same step (:mod:`oipp_est.baselines.physics`).
"""

from __future__ import annotations

import math

import numpy as np

from oipp_est.types import GRAVITY

AUG_DIM = 10
"""Dimension of the augmented filter state [p, v, k_d, c]."""

POS = slice(0, 3)
"""Position block of the augmented state, m."""

VEL = slice(3, 6)
"""Velocity block of the augmented state, m/s."""

DRAG = 6
"""Index of the drag coefficient k_d, 1/m."""

LIFT = slice(7, 10)
"""Lift vector block c, 1/m."""


def _skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrices ``[w]_x`` of shape (..., 3, 3) with ``[w]_x u = w x u``."""
    z = np.zeros(w.shape[:-1])
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    return np.stack([np.stack([z, -wz, wy], -1), np.stack([wz, z, -wx], -1), np.stack([-wy, wx, z], -1)], -2)


def acceleration(v: np.ndarray, kd: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Model acceleration ``a = g - k_d |v| v + |v| (c x v)``, m/s^2.

    Parameters
    ----------
    v : (..., 3) float
        Velocity, m/s.
    kd : (...) float
        Drag coefficient, 1/m.
    c : (..., 3) float
        Lift vector, 1/m.

    Returns
    -------
    (..., 3) float
    """
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    return GRAVITY - np.asarray(kd)[..., None] * speed * v + speed * np.cross(c, v)


def acceleration_jacobians(
    v: np.ndarray, kd: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Partial derivatives of :func:`acceleration`.

    Returns
    -------
    da_dv : (..., 3, 3) float
        ``-k_d (|v| I + v u^T) + (c x v) u^T + |v| [c]_x`` with ``u = v / |v|`` (0 at rest), 1/s.
    da_dkd : (..., 3) float
        ``-|v| v``, m^2/s^2.
    da_dc : (..., 3, 3) float
        ``-|v| [v]_x``, m^2/s^2.
    """
    kd = np.asarray(kd)[..., None, None]
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(speed > 0.0, v / speed, 0.0)
    eye = np.eye(3)
    cxv = np.cross(c, v)
    s = speed[..., None]
    da_dv = -kd * (s * eye + v[..., :, None] * u[..., None, :]) + cxv[..., :, None] * u[..., None, :]
    da_dv = da_dv + s * _skew(c)
    da_dkd = -speed * v
    da_dc = -s * _skew(v)
    return da_dv, da_dkd, da_dc


def derivative(x: np.ndarray) -> np.ndarray:
    """Time derivative of the augmented state, ``(..., 10) -> (..., 10)``."""
    dx = np.zeros_like(x)
    dx[..., POS] = x[..., VEL]
    dx[..., VEL] = acceleration(x[..., VEL], x[..., DRAG], x[..., LIFT])
    return dx


def derivative_jacobian(x: np.ndarray) -> np.ndarray:
    """Jacobian of :func:`derivative`, ``(..., 10) -> (..., 10, 10)``."""
    da_dv, da_dkd, da_dc = acceleration_jacobians(x[..., VEL], x[..., DRAG], x[..., LIFT])
    A = np.zeros(x.shape + (AUG_DIM,))
    A[..., POS, VEL] = np.eye(3)
    A[..., VEL, VEL] = da_dv
    A[..., VEL, DRAG] = da_dkd
    A[..., VEL, LIFT] = da_dc
    return A


def rk4_step(x: np.ndarray, dt: float | np.ndarray) -> np.ndarray:
    """One classical RK4 step of the augmented dynamics.

    Parameters
    ----------
    x : (..., 10) float
        Augmented state.
    dt : float or (...) float
        Step, s.
    """
    h = np.asarray(dt, dtype=float)[..., None]
    k1 = derivative(x)
    k2 = derivative(x + 0.5 * h * k1)
    k3 = derivative(x + 0.5 * h * k2)
    k4 = derivative(x + h * k3)
    return x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_step_jacobian(x: np.ndarray, dt: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RK4 step and its exact Jacobian ``F = d x_next / d x``.

    Parameters
    ----------
    x : (..., 10) float
        Augmented state.
    dt : float or (...) float
        Step, s.

    Returns
    -------
    x_next : (..., 10) float
    F : (..., 10, 10) float
    """
    h = np.asarray(dt, dtype=float)
    hv, hm = h[..., None], h[..., None, None]
    eye = np.eye(AUG_DIM)
    x1 = x
    k1 = derivative(x1)
    J1 = derivative_jacobian(x1)
    x2 = x + 0.5 * hv * k1
    k2 = derivative(x2)
    J2 = derivative_jacobian(x2) @ (eye + 0.5 * hm * J1)
    x3 = x + 0.5 * hv * k2
    k3 = derivative(x3)
    J3 = derivative_jacobian(x3) @ (eye + 0.5 * hm * J2)
    x4 = x + hv * k3
    k4 = derivative(x4)
    J4 = derivative_jacobian(x4) @ (eye + hm * J3)
    x_next = x + hv / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    F = eye + hm / 6.0 * (J1 + 2.0 * J2 + 2.0 * J3 + J4)
    return x_next, F


def output_state(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The estimator output s = [p, v, a(x)] and its Jacobian with respect to x.

    Parameters
    ----------
    x : (..., 10) float
        Augmented state.

    Returns
    -------
    s : (..., 9) float
        Position (m), velocity (m/s) and model acceleration (m/s^2).
    J : (..., 9, 10) float
        ``ds / dx``; the covariance of s is ``J P J^T``.
    """
    v, kd, c = x[..., VEL], x[..., DRAG], x[..., LIFT]
    s = np.concatenate([x[..., :6], acceleration(v, kd, c)], axis=-1)
    da_dv, da_dkd, da_dc = acceleration_jacobians(v, kd, c)
    J = np.zeros(x.shape[:-1] + (9, AUG_DIM))
    J[..., :6, :6] = np.eye(6)
    J[..., 6:, VEL] = da_dv
    J[..., 6:, DRAG] = da_dkd
    J[..., 6:, LIFT] = da_dc
    return s, J


_A_STAGES = np.zeros((4, AUG_DIM, AUG_DIM))
_A_STAGES[:, POS, VEL] = np.eye(3)
"""Constant part of the continuous Jacobian at the four RK4 stages: dp/dt = v."""

_EYE = np.eye(AUG_DIM)

_G = tuple(float(g) for g in GRAVITY)
"""Gravity as Python floats, m/s^2."""

_J_OUT = np.zeros((9, AUG_DIM))
_J_OUT[:6, :6] = np.eye(6)
"""Constant part of the output Jacobian ds/dx."""


def _accel_single(
    v0: float, v1: float, v2: float, kd: float, c0: float, c1: float, c2: float
) -> tuple[float, float, float, list[list[float]]]:
    """:func:`acceleration` and :func:`acceleration_jacobians` of one state on Python floats.

    Parameters
    ----------
    v0, v1, v2 : float
        Velocity, m/s.
    kd : float
        Drag coefficient, 1/m.
    c0, c1, c2 : float
        Lift vector, 1/m.

    Returns
    -------
    a0, a1, a2 : float
        Acceleration, m/s^2.
    rows : list of 3 lists of 7 float
        ``[da/dv (3) | da/dkd (1) | da/dc (3)]`` per acceleration component.
    """
    s = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    w0, w1, w2 = c1 * v2 - c2 * v1, c2 * v0 - c0 * v2, c0 * v1 - c1 * v0  # c x v
    ks = kd * s
    a0, a1, a2 = _G[0] - ks * v0 + s * w0, _G[1] - ks * v1 + s * w1, _G[2] - ks * v2 + s * w2
    u0, u1, u2 = (v0 / s, v1 / s, v2 / s) if s > 0.0 else (0.0, 0.0, 0.0)
    nk, ns = -kd, -s
    rows = [
        [nk * (s + v0 * u0) + w0 * u0, nk * (v0 * u1) + w0 * u1 - s * c2, nk * (v0 * u2) + w0 * u2 + s * c1,
         ns * v0, 0.0, ns * -v2, ns * v1],
        [nk * (v1 * u0) + w1 * u0 + s * c2, nk * (s + v1 * u1) + w1 * u1, nk * (v1 * u2) + w1 * u2 - s * c0,
         ns * v1, ns * v2, 0.0, ns * -v0],
        [nk * (v2 * u0) + w2 * u0 - s * c1, nk * (v2 * u1) + w2 * u1 + s * c0, nk * (s + v2 * u2) + w2 * u2,
         ns * v2, ns * -v1, ns * v0, 0.0],
    ]
    return a0, a1, a2, rows


def _stage_single(x: list[float]) -> tuple[list[float], list[list[float]]]:
    """Derivative (list of 10) at one augmented state (list of 10) and the velocity rows of its
    Jacobian over [v, k_d, c] (3 lists of 7)."""
    _, _, _, v0, v1, v2, kd, c0, c1, c2 = x
    a0, a1, a2, rows = _accel_single(v0, v1, v2, kd, c0, c1, c2)
    return [v0, v1, v2, a0, a1, a2, 0.0, 0.0, 0.0, 0.0], rows


def rk4_step_jacobian_single(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`rk4_step_jacobian` for one state (fast path, equal to round-off).

    Parameters
    ----------
    x : (10,) float
        Augmented state.
    dt : float
        Step, s.

    Returns
    -------
    x_next : (10,) float
    F : (10, 10) float
    """
    x0 = np.asarray(x, dtype=float).tolist()
    if len(x0) != AUG_DIM:
        raise ValueError(f"rk4_step_jacobian_single: state of length {AUG_DIM} expected, got {len(x0)}")
    h = float(dt)
    half = 0.5 * h
    k1, r1 = _stage_single(x0)  # the stage states do not depend on the Jacobians: all four first
    k2, r2 = _stage_single([xi + half * ki for xi, ki in zip(x0, k1, strict=True)])
    k3, r3 = _stage_single([xi + half * ki for xi, ki in zip(x0, k2, strict=True)])
    k4, r4 = _stage_single([xi + h * ki for xi, ki in zip(x0, k3, strict=True)])
    A = _A_STAGES.copy()  # (4, 10, 10): derivative_jacobian at the four stage states
    A[:, VEL, 3:] = (r1, r2, r3, r4)
    J1 = A[0]
    J2 = A[1] @ (_EYE + half * J1)
    J3 = A[2] @ (_EYE + half * J2)
    J4 = A[3] @ (_EYE + h * J3)
    sixth = h / 6.0
    x_next = np.array(
        [xi + sixth * (a + 2.0 * b + 2.0 * c + d) for xi, a, b, c, d in zip(x0, k1, k2, k3, k4, strict=True)]
    )
    F = _EYE + sixth * (J1 + 2.0 * J2 + 2.0 * J3 + J4)
    return x_next, F


def output_state_single(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`output_state` for one state (fast path, equal to round-off).

    Parameters
    ----------
    x : (10,) float
        Augmented state.

    Returns
    -------
    s : (9,) float
    J : (9, 10) float
    """
    xs = np.asarray(x, dtype=float).tolist()
    a0, a1, a2, rows = _accel_single(*xs[3:10])
    J = _J_OUT.copy()
    J[6:, 3:] = rows
    return np.array(xs[:6] + [a0, a1, a2]), J
