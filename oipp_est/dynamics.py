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
"""

from __future__ import annotations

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
