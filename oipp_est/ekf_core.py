"""The drag-plus-lift EKF written once: its model and its equations, over any leading batch shape.

The filter tracks the augmented state ``x = [p (m), v (m/s), k_d (1/m), c (1/m, 3)]`` (10,)
of :mod:`oipp_est.dynamics` from position measurements ``z`` (3,), m. This module holds
what the three drivers share, so that they cannot drift apart:

- the model: process noise :func:`process_noise`, measurement noise
  :func:`measurement_noise`, the priors :func:`initial_prior` and :func:`relock_prior`, the
  substep plan :func:`substeps` (all parameters from an ``oipp_est.ekf.EKFConfig``);
- the equations, in :class:`EKFCore`, over states ``(..., 10)``, covariances
  ``(..., 10, 10)``, measurements ``(..., 3)`` and time gaps ``(...)`` with any leading
  shape ``(...)`` (none for one throw, ``(B,)`` for B throws at once):

  .. math::

      x_k^- = \\Phi(x_{k-1}^+), \\quad P_k^- = F P_{k-1}^+ F^T + Q, \\qquad
      y_k = z_k - p_k^-, \\quad S_k = P_{pp,k}^- + R_k, \\quad
      \\epsilon_k = y_k^T S_k^{-1} y_k ,

  :meth:`EKFCore.predict` (RK4 substeps of at most ``dt`` with the exact step Jacobian),
  :meth:`EKFCore.innovate` (innovation, its covariance and the NIS),
  :meth:`EKFCore.decide` (NIS gate and re-lock decision), :func:`joseph_update` and
  :meth:`EKFCore.update` (the whole gated update);
- :class:`FilterRun` (what a filter gives on one throw), the input check, and
  :func:`run_batch`, the filter of B throws at once (padded to the longest, masked).

Gate and re-lock: a present measurement whose NIS exceeds the chi-square quantile
``gate_prob`` (3 dof) is skipped, unless ``max_rejects`` updates in a row were already
skipped; then the track is re-locked (the state restarts from :func:`relock_prior` at that
measurement) and updated. A missing measurement (any NaN) skips the update and leaves the
count of skipped updates as it is.

The drivers: :class:`oipp_est.ekf.ObjectEKF` / :func:`oipp_est.ekf.run_filter` (filterpy,
the reference: its Joseph update, this module's predict and gate),
:func:`oipp_est.ekf_batch.run_filter_batch` (:func:`run_batch`) and
:class:`oipp_est.ekf_online.OnlineEKF` (one sample at a time, single-state RK4 kernel).
This module imports no other EKF module; ``EKFConfig`` stays in :mod:`oipp_est.ekf`, which
imports this one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from filterpy.common import Q_discrete_white_noise

from oipp_est import dynamics as dyn
from oipp_est.types import DataError

if TYPE_CHECKING:
    from oipp_est.ekf import EKFConfig

D = dyn.AUG_DIM
"""Augmented state dimension (10)."""

H = np.hstack([np.eye(3), np.zeros((3, D - 3))])
"""Measurement Jacobian (3, 10): the measurement is the position, ``h(x) = x[:3]``."""

_EYE = np.eye(D)
_EYE3 = np.eye(3)

Kernel = Callable[[np.ndarray, "float | np.ndarray"], tuple[np.ndarray, np.ndarray]]
"""One RK4 step and its Jacobian: ``(x (..., 10), h (...) s) -> (x_next (..., 10), F (..., 10, 10))``."""


# --- the model ------------------------------------------------------------------------------


def process_noise(config: EKFConfig, h: float) -> np.ndarray:
    """Process noise covariance Q (10, 10) of one step of length ``h`` seconds.

    Piecewise-constant white acceleration (std ``accel_std``, m/s^2) on [p, v] plus random
    walks on k_d and c (intensities ``drag_rw_std``, ``lift_rw_std``, 1/m per sqrt(s)).
    """
    Q = np.zeros((D, D))
    Q[:6, :6] = Q_discrete_white_noise(2, dt=h, var=config.accel_std**2, block_size=3, order_by_dim=False)
    Q[dyn.DRAG, dyn.DRAG] = config.drag_rw_std**2 * h
    Q[dyn.LIFT, dyn.LIFT] = config.lift_rw_std**2 * h
    return Q


def measurement_noise(config: EKFConfig, v: np.ndarray) -> np.ndarray:
    """Measurement noise ``R = pos_std^2 I + timing_std^2 v v^T``, (..., 3, 3), m^2, for velocity v (..., 3), m/s."""
    outer = v[..., :, None] * v[..., None, :]
    return config.pos_std**2 * _EYE3 + config.timing_std**2 * outer


def initial_prior(z0: np.ndarray, config: EKFConfig) -> tuple[np.ndarray, np.ndarray]:
    """Prior mean (..., 10) and covariance (..., 10, 10) at the first sample ``z0`` (..., 3), m.

    Position at the measurement, zero velocity with a diffuse std, k_d at its prior mean,
    zero lift; independent components with the ``init_*`` stds.
    """
    z0 = np.asarray(z0, dtype=float)
    lead = z0.shape[:-1]
    x0 = np.zeros(lead + (D,))
    x0[..., dyn.POS] = z0
    x0[..., dyn.DRAG] = config.init_drag
    std = np.concatenate(
        [
            np.full(3, config.init_pos_std),
            np.full(3, config.init_vel_std),
            [config.init_drag_std],
            np.full(3, config.init_lift_std),
        ]
    )
    return x0, np.broadcast_to(np.diag(std**2), lead + (D, D)).copy()


def relock_prior(x: np.ndarray, z: np.ndarray, config: EKFConfig) -> tuple[np.ndarray, np.ndarray]:
    """Prior that re-locks a lost track at measurement ``z`` (..., 3): :func:`initial_prior` at z
    with the current velocity estimate of ``x`` (..., 10) kept as the mean (its covariance
    diffuse again)."""
    x0, P0 = initial_prior(z, config)
    x0[..., dyn.VEL] = np.asarray(x)[..., dyn.VEL]
    return x0, P0


def substeps(gap: float, config: EKFConfig) -> tuple[int, float]:
    """Number of RK4 substeps and their length (s) for a time gap (s): ``ceil(gap / dt)`` equal steps."""
    n = max(1, int(np.ceil(gap / config.dt - 1e-6)))
    return n, gap / n


def joseph_update(
    x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray, S_inv: np.ndarray, mask: np.ndarray | bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Kalman update in Joseph form with ``H = [I_3 0]``, applied where ``mask`` is true.

    ``K = P H^T S^{-1}``, ``x + K (z - H x)``, ``(I - K H) P (I - K H)^T + K R K^T``; for
    this H, ``P H^T`` is ``P[..., :, :3]`` and ``I - K H`` differs from I only in its first
    three columns (both exact).

    Parameters
    ----------
    x : (..., 10) float
        Prior state.
    P : (..., 10, 10) float
        Prior covariance.
    z : (..., 3) float
        Measurement, m (ignored where ``mask`` is false, may be NaN there).
    R : (..., 3, 3) float
        Measurement noise, m^2.
    S_inv : (..., 3, 3) float
        Inverse of the innovation covariance ``P[..., :3, :3] + R``.
    mask : (...) bool
        Where to update; elsewhere x and P are returned unchanged.

    Returns
    -------
    x, P : (..., 10), (..., 10, 10) float
        Posterior state and covariance.
    """
    mask = np.asarray(mask, dtype=bool)
    everywhere = _all(mask)
    K = P[..., :, :3] @ S_inv
    y = z - x[..., :3]
    if not everywhere:
        y = np.where(mask[..., None], y, 0.0)
    x_upd = x + (K @ y[..., None])[..., 0]
    I_KH = _EYE.copy() if P.ndim == 2 else np.broadcast_to(_EYE, P.shape).copy()
    I_KH[..., :, :3] -= K
    P_upd = I_KH @ P @ I_KH.swapaxes(-1, -2) + K @ R @ K.swapaxes(-1, -2)
    if everywhere:
        return x_upd, P_upd
    return np.where(mask[..., None], x_upd, x), np.where(mask[..., None, None], P_upd, P)


# --- the equations ----------------------------------------------------------------------------


class Innovation(NamedTuple):
    """Innovation of prior states (..., 10) against measurements (..., 3)."""

    y: np.ndarray
    """(..., 3) float: ``z - p^-``, m (NaN where the measurement is missing)."""
    S: np.ndarray
    """(..., 3, 3) float: innovation covariance ``P_pp + R``, m^2."""
    S_inv: np.ndarray
    """(..., 3, 3) float: its inverse."""
    R: np.ndarray
    """(..., 3, 3) float: measurement noise at the prior velocity, m^2."""
    nis: np.ndarray
    """(...) float: normalised innovation squared ``y^T S^{-1} y`` (NaN where missing)."""
    present: np.ndarray
    """(...) bool: whether the measurement is present (all three coordinates finite)."""


class Update(NamedTuple):
    """Result of :meth:`EKFCore.update`."""

    x: np.ndarray
    """(..., 10) float: posterior state (the prior where not accepted)."""
    P: np.ndarray
    """(..., 10, 10) float: posterior covariance."""
    y: np.ndarray
    """(..., 3) float: prior innovation, m (NaN where missing)."""
    S: np.ndarray
    """(..., 3, 3) float: prior innovation covariance, m^2."""
    nis: np.ndarray
    """(...) float: NIS of the prior innovation (NaN where missing)."""
    accepted: np.ndarray
    """(...) bool: whether the update was applied."""
    relocked: np.ndarray
    """(...) bool: whether the track was re-locked before the update."""
    rejects: np.ndarray
    """(...) int: gated updates in a row after this one."""


class EKFCore:
    """The filter's equations for one configuration, over any leading batch shape ``(...)``.

    Holds what the configuration fixes: the NIS threshold ``gate`` (chi-square ``gate_prob``
    quantile, 3 dof), ``max_rejects`` and the process noise per substep length (cached).

    Parameters
    ----------
    config : EKFConfig
        Noise, gate and initialisation parameters.
    """

    def __init__(self, config: EKFConfig) -> None:
        self.config = config
        self.gate = config.gate
        """NIS threshold."""
        self.max_rejects = config.max_rejects
        """Gated updates in a row after which the next gated one re-locks instead."""
        self._q: dict[float, np.ndarray] = {}

    def process_noise(self, h: float) -> np.ndarray:
        """:func:`process_noise` (10, 10) of a substep of ``h`` seconds, cached per h."""
        Q = self._q.get(h)
        if Q is None:
            Q = self._q[h] = process_noise(self.config, h)
        return Q

    def predict(
        self, x: np.ndarray, P: np.ndarray, gap: float | np.ndarray, kernel: Kernel = dyn.rk4_step_jacobian
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Propagate over ``gap`` seconds in :func:`substeps`: ``x <- Phi_h(x)``,
        ``P <- F P F^T + Q_h`` per substep; F of the whole gap is the product of the steps'.

        Parameters
        ----------
        x : (..., 10) float
            Posterior state.
        P : (..., 10, 10) float
            Its covariance.
        gap : float or (...) float
            Time to propagate over, s; NaN leaves that entry unchanged (F = I).
        kernel : callable
            RK4 step with Jacobian; :func:`oipp_est.dynamics.rk4_step_jacobian` (any shape), or
            :func:`oipp_est.dynamics.rk4_step_jacobian_single` for one state (equal to round-off).

        Returns
        -------
        x, P, F : (..., 10), (..., 10, 10), (..., 10, 10) float
            Prior state, its covariance and the Jacobian of the transition.
        """
        x, P = np.asarray(x, dtype=float), np.asarray(P, dtype=float)
        if x.ndim == 1:
            if not math.isfinite(gap):
                return x, P, _EYE.copy()
            n, h = substeps(float(gap), self.config)
            Q = self.process_noise(h)
            F_total = None
            for _ in range(n):
                x, P, F_total = _substep(x, P, F_total, h, Q, kernel)
            return x, P, F_total
        lead = x.shape[:-1]
        x, P = x.reshape(-1, D).copy(), P.reshape(-1, D, D).copy()
        gaps = np.broadcast_to(np.asarray(gap, dtype=float), lead).reshape(-1)
        active = np.isfinite(gaps)
        plan = [substeps(g, self.config) if a else (0, 0.0) for g, a in zip(gaps.tolist(), active, strict=True)]
        n_sub = np.array([p[0] for p in plan], dtype=int)
        h = np.array([p[1] for p in plan])
        Q = np.zeros_like(P)
        for hi in set(h[active].tolist()):
            Q[active & (h == hi)] = self.process_noise(hi)
        F_total = np.broadcast_to(_EYE, P.shape).copy()
        for i in range(int(n_sub.max(initial=0))):
            on = n_sub > i
            x[on], P[on], F_total[on] = _substep(x[on], P[on], F_total[on], h[on], Q[on], kernel)
        return x.reshape(lead + (D,)), P.reshape(lead + (D, D)), F_total.reshape(lead + (D, D))

    def innovate(self, x: np.ndarray, P: np.ndarray, z: np.ndarray) -> Innovation:
        """Innovation of prior ``x`` (..., 10), ``P`` (..., 10, 10) against ``z`` (..., 3), m."""
        z = np.asarray(z, dtype=float)
        R = measurement_noise(self.config, x[..., dyn.VEL])
        S = P[..., :3, :3] + R
        S_inv = np.linalg.inv(S)
        present = np.isfinite(z).all(axis=-1)
        y = z - x[..., :3]
        if not _all(present):
            y = np.where(present[..., None], y, np.nan)
        nis = (y[..., None, :] @ S_inv @ y[..., :, None])[..., 0, 0]
        return Innovation(y, S, S_inv, R, nis, present)

    def decide(
        self, nis: np.ndarray, present: np.ndarray, rejects: int | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The gate and re-lock decision.

        Parameters
        ----------
        nis : (...) float
            NIS of the prior innovation (NaN where missing).
        present : (...) bool
            Whether the measurement is present.
        rejects : int or (...) int
            Gated updates in a row before this one.

        Returns
        -------
        accept : (...) bool
            Apply the update: present and under the gate, or present after ``max_rejects``
            gated updates in a row.
        relock : (...) bool
            Re-lock before the update: accepted although over the gate.
        rejects : (...) int
            Gated updates in a row after this one (+1 when gated, 0 when accepted, kept when missing).
        """
        over = np.greater(nis, self.gate)  # numpy bools for any input; false for NaN (missing)
        gated = present & over & (rejects < self.max_rejects)
        accept = present & ~gated
        relock = accept & over
        kept = np.logical_not(present) * rejects  # missing: kept; accepted: 0
        return accept, relock, gated * (rejects + 1) + kept

    def update(self, x: np.ndarray, P: np.ndarray, z: np.ndarray, rejects: int | np.ndarray = 0) -> Update:
        """The gated update: innovation, gate and re-lock decision, re-lock, Joseph-form update.

        Parameters
        ----------
        x : (..., 10) float
            Prior state.
        P : (..., 10, 10) float
            Prior covariance.
        z : (..., 3) float
            Measurement, m; NaN for a missing one.
        rejects : int or (...) int
            Gated updates in a row before this one.
        """
        z = np.asarray(z, dtype=float)
        inn = self.innovate(x, P, z)
        accept, relock, rejects = self.decide(inn.nis, inn.present, rejects)
        S_inv = inn.S_inv
        if _any(relock):
            xr, Pr = relock_prior(x, z, self.config)  # R is unchanged: the velocity is kept
            x = np.where(relock[..., None], xr, x)
            P = np.where(relock[..., None, None], Pr, P)
            S_inv = np.where(relock[..., None, None], np.linalg.inv(P[..., :3, :3] + inn.R), S_inv)
        if _any(accept):
            x, P = joseph_update(x, P, z, inn.R, S_inv, accept)
        return Update(x, P, inn.y, inn.S, inn.nis, accept, relock, rejects)


def _all(mask: np.ndarray) -> bool:
    """``mask.all()``, without the reduction for a single entry (the one-state drivers)."""
    return bool(mask) if mask.ndim == 0 else bool(mask.all())


def _any(mask: np.ndarray) -> bool:
    """``mask.any()``, without the reduction for a single entry."""
    return bool(mask) if mask.ndim == 0 else bool(mask.any())


def _substep(x, P, F_total, h, Q, kernel: Kernel):
    """One RK4 substep of state (..., 10), covariance and accumulated Jacobian (..., 10, 10)."""
    x, F = kernel(x, h)
    return x, F @ P @ F.swapaxes(-1, -2) + Q, F if F_total is None else F @ F_total


# --- what a filter gives, and B throws at once --------------------------------------------------


@dataclass(frozen=True)
class FilterRun:
    """Everything the filter produced on one throw of N samples.

    Attributes
    ----------
    x, P : (N, 10), (N, 10, 10) float
        Posterior augmented state and covariance after each sample.
    x_prior, P_prior : (N, 10), (N, 10, 10) float
        Prior before each sample's update (row 0: the initial prior).
    F : (N, 10, 10) float
        Jacobian of the transition into each sample (row 0: identity).
    innovation : (N, 3) float
        Prior innovations, m (NaN on missing frames).
    S : (N, 3, 3) float
        Innovation covariances, m^2.
    nis : (N,) float
        Normalised innovation squared (NaN on missing frames).
    accepted : (N,) bool
        Whether each update was applied.
    """

    x: np.ndarray
    P: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    F: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: np.ndarray
    accepted: np.ndarray

    def outputs(self) -> tuple[np.ndarray, np.ndarray]:
        """States s = [p, v, a] (N, 9) and their covariances (N, 9, 9)."""
        s, J = dyn.output_state(self.x)
        return s, J @ self.P @ np.swapaxes(J, -1, -2)

    def states(self) -> np.ndarray:
        """States s = [p, v, a] (N, 9), those of :meth:`outputs`."""
        return dyn.output_state(self.x)[0]


def check_inputs(t: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Time stamps (N,) s and measurements (N, 3) m of one throw as float arrays, or ``DataError``.

    The first measurement must be present and time strictly increasing.
    """
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    if t.ndim != 1 or z.shape != (t.size, 3):
        raise DataError(f"filter input: t (N,) and z (N, 3) expected, got {t.shape} and {z.shape}")
    if t.size == 0 or not np.isfinite(z[0]).all():
        raise DataError("filter input: the first measurement must be present (finite)")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise DataError(f"filter input: time not strictly increasing at index {bad[0] + 1}")
    return t, z


def _pad(values: Sequence[np.ndarray], n: int, width: int | None) -> np.ndarray:
    shape = (len(values), n) if width is None else (len(values), n, width)
    out = np.full(shape, np.nan)
    for i, v in enumerate(values):
        out[i, : len(v)] = v
    return out


def run_batch(
    ts: Sequence[np.ndarray],
    zs: Sequence[np.ndarray],
    config: EKFConfig,
    priors: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> list[FilterRun]:
    """Filter B throws of lengths N_b at once: padded to the longest N, shape (B, ...), masked.

    Parameters
    ----------
    ts : sequence of (N_b,) float
        Time stamps of each throw, s, strictly increasing.
    zs : sequence of (N_b, 3) float
        Measured positions, m (NaN rows missing; the first must be present).
    config : EKFConfig
        Filter parameters.
    priors : sequence of (x0 (10,), P0 (10, 10)), optional
        Prior of each throw at its first sample; defaults to :func:`initial_prior` there.

    Returns
    -------
    list of FilterRun
        One per throw.
    """
    checked = [check_inputs(t, z) for t, z in zip(ts, zs, strict=True)]
    if not checked:
        return []
    core = EKFCore(config)
    lengths = np.array([t.size for t, _ in checked])
    B, N = len(checked), int(lengths.max())
    T = _pad([t for t, _ in checked], N, None)
    Z = _pad([z for _, z in checked], N, 3)
    if priors is None:
        x, P = initial_prior(Z[:, 0], config)
    else:
        x = np.stack([np.asarray(p[0], dtype=float) for p in priors])
        P = np.stack([np.asarray(p[1], dtype=float) for p in priors])
    rejects = np.zeros(B, dtype=int)
    out = {
        "x": np.full((B, N, D), np.nan),
        "P": np.full((B, N, D, D), np.nan),
        "x_prior": np.full((B, N, D), np.nan),
        "P_prior": np.full((B, N, D, D), np.nan),
        "F": np.full((B, N, D, D), np.nan),
        "innovation": np.full((B, N, 3), np.nan),
        "S": np.full((B, N, 3, 3), np.nan),
        "nis": np.full((B, N), np.nan),
        "accepted": np.zeros((B, N), dtype=bool),
    }
    for k in range(N):
        if k > 0:
            gaps = np.where(lengths > k, T[:, k] - T[:, k - 1], np.nan)  # ended throws stay put
            x, P, out["F"][:, k] = core.predict(x, P, gaps)
        else:
            out["F"][:, k] = _EYE
        out["x_prior"][:, k], out["P_prior"][:, k] = x, P
        upd = core.update(x, P, Z[:, k], rejects)  # padding is NaN: a missing frame
        x, P, rejects = upd.x, upd.P, upd.rejects
        out["innovation"][:, k], out["S"][:, k], out["nis"][:, k] = upd.y, upd.S, upd.nis
        out["accepted"][:, k] = upd.accepted
        out["x"][:, k], out["P"][:, k] = x, P
    return [FilterRun(**{key: val[b, : lengths[b]] for key, val in out.items()}) for b in range(B)]
