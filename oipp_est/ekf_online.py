"""Lean online drag-plus-lift EKF: one throw, one sample at a time, for the 120 Hz loop.

:class:`OnlineEKF` is the filter of :mod:`oipp_est.ekf` (same model, process and
measurement noise, NIS gate, re-lock after ``max_rejects`` gated updates, missing frames
skipped, time gaps bridged by RK4 substeps of at most ``dt``) without filterpy's per-call
bookkeeping. Each :meth:`OnlineEKF.step` is one predict + update and returns the posterior
s = [p, v, a] with its covariance. Tests hold it equal to :func:`oipp_est.ekf.run_filter`
to 1e-9 on throws with gaps, missing frames and outliers.

What makes it lean (implementation only, the equations are unchanged):

- the RK4 step, its exact Jacobian and the output map use the single-state fast paths
  :func:`oipp_est.dynamics.rk4_step_jacobian_single` and
  :func:`oipp_est.dynamics.output_state_single`;
- the process noise Q is built once per substep length and the NIS threshold once per
  filter (the filterpy filter recomputes both every sample);
- filterpy's Joseph-form update is written out for ``H = [I_3 0]``, where ``P H^T`` is
  ``P[:, :3]`` and ``I - K H`` differs from I only in its first three columns (both exact);
- one 3x3 inverse of ``S`` serves the gate and the gain. The NIS is therefore
  ``y^T S^{-1} y`` rather than filterpy's ``solve``: equal to round-off, so a gate decision
  could differ only for an NIS within ~1e-15 of the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.ekf import (
    EKFConfig,
    FilterRun,
    _check_inputs,
    initial_prior,
    measurement_noise,
    process_noise,
    relock_prior,
    substeps,
)
from oipp_est.types import DataError

_EYE = np.eye(dyn.AUG_DIM)


@dataclass(frozen=True)
class Posterior:
    """The filter's result after one sample.

    Attributes
    ----------
    t : float
        Time stamp of the sample, s.
    s : (9,) float
        Posterior state [p (m), v (m/s), a (m/s^2)].
    cov : (9, 9) float
        Covariance of s.
    x : (10,) float
        Posterior augmented state [p, v, k_d, c].
    P : (10, 10) float
        Its covariance.
    innovation : (3,) float
        Prior innovation, m (NaN on a missing frame).
    S : (3, 3) float
        Innovation covariance, m^2.
    nis : float
        Normalised innovation squared (NaN on a missing frame).
    accepted : bool
        Whether the update was applied.
    """

    t: float
    s: np.ndarray
    cov: np.ndarray
    x: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    nis: float
    accepted: bool


class OnlineEKF:
    """Step-by-step drag-plus-lift EKF of one throw (see the module docstring).

    Parameters
    ----------
    config : EKFConfig, optional
        Noise parameters; defaults to ``EKFConfig()``.
    prior : (x0 (10,), P0 (10, 10)), optional
        Prior at the first sample; defaults to :func:`oipp_est.ekf.initial_prior` there.
    """

    def __init__(self, config: EKFConfig | None = None, prior: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        self.config = config or EKFConfig()
        self._prior = prior
        self._gate = self.config.gate
        self._q_cache: dict[float, np.ndarray] = {}
        self.reset()

    def reset(self) -> None:
        """Forget the throw: the next :meth:`step` starts a new one from the prior."""
        self.x: np.ndarray | None = None
        """Posterior augmented state (10,) after the last step (None before the first)."""
        self.P: np.ndarray | None = None
        """Its covariance (10, 10)."""
        self.x_prior: np.ndarray | None = None
        """Prior state (10,) before the last update."""
        self.P_prior: np.ndarray | None = None
        """Prior covariance (10, 10) before the last update."""
        self.F: np.ndarray = _EYE
        """Jacobian (10, 10) of the last transition (identity at the first sample)."""
        self.rejects = 0
        """Gated updates in a row."""
        self.steps = 0
        """Samples seen since the last reset."""
        self._t = 0.0

    def _process_noise(self, h: float) -> np.ndarray:
        Q = self._q_cache.get(h)
        if Q is None:
            Q = self._q_cache[h] = process_noise(self.config, h)
        return Q

    def _predict(self, gap: float) -> None:
        n, h = substeps(gap, self.config)
        Q = self._process_noise(h)
        x, P, F_total = self.x, self.P, None
        for _ in range(n):
            x, F = dyn.rk4_step_jacobian_single(x, h)
            P = F @ P @ F.T + Q
            F_total = F if F_total is None else F @ F_total
        self.x, self.P, self.F = x, P, F_total

    def _update(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool]:
        cfg, x, P = self.config, self.x, self.P
        R = measurement_noise(cfg, x[dyn.VEL])
        S = P[:3, :3] + R
        if not np.isfinite(z).all():
            return np.full(3, np.nan), S, float("nan"), False
        y = z - x[:3]
        SI = np.linalg.inv(S)
        nis = float(y @ SI @ y)
        if nis > self._gate:
            if self.rejects < cfg.max_rejects:
                self.rejects += 1
                return y, S, nis, False
            x, P = relock_prior(x, z, cfg)
            SI = np.linalg.inv(P[:3, :3] + R)
        self.rejects = 0
        K = P[:, :3] @ SI
        I_KH = _EYE.copy()
        I_KH[:, :3] -= K
        self.x = x + K @ (z - x[:3])
        self.P = I_KH @ P @ I_KH.T + K @ R @ K.T
        return y, S, nis, True

    def step(self, t: float, z: np.ndarray) -> Posterior:
        """Predict to time ``t`` and update with the measured position ``z``.

        Parameters
        ----------
        t : float
            Time stamp, s; strictly after the previous step's.
        z : (3,) float
            Measured position, m; NaN for a missing frame (the first sample must be present).

        Returns
        -------
        Posterior
        """
        t = float(t)
        z = np.asarray(z, dtype=float)
        if z.shape != (3,):
            raise DataError(f"online EKF step {self.steps}: z of shape (3,) expected, got {z.shape}")
        if self.steps == 0:
            if not np.isfinite(z).all():
                raise DataError("online EKF step 0: the first measurement must be present (finite)")
            x0, P0 = self._prior if self._prior is not None else initial_prior(z, self.config)
            self.x, self.P, self.F = np.array(x0, dtype=float), np.array(P0, dtype=float), _EYE
        else:
            if not t > self._t:
                raise DataError(f"online EKF step {self.steps}: time {t} s is not after the previous {self._t} s")
            self._predict(t - self._t)
        self.x_prior, self.P_prior = self.x, self.P
        y, S, nis, accepted = self._update(z)
        self._t = t
        self.steps += 1
        s, J = dyn.output_state_single(self.x)
        return Posterior(t, s, J @ self.P @ J.T, self.x, self.P, y, S, nis, accepted)


def run_online(
    t: np.ndarray,
    z: np.ndarray,
    config: EKFConfig | None = None,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> FilterRun:
    """:func:`oipp_est.ekf.run_filter` through :class:`OnlineEKF` (same inputs, same FilterRun).

    Parameters
    ----------
    t : (N,) float
        Time stamps, s, strictly increasing.
    z : (N, 3) float
        Measured positions, m; NaN rows are missing frames (the first must be present).
    config : EKFConfig, optional
        Defaults to ``EKFConfig()``.
    prior : (x0 (10,), P0 (10, 10)), optional
        Prior at the first sample.
    """
    t, z = _check_inputs(t, z)
    kf = OnlineEKF(config, prior)
    rows = []
    for tk, zk in zip(t, z, strict=True):
        post = kf.step(tk, zk)
        rows.append((post.x, post.P, kf.x_prior, kf.P_prior, kf.F, post.innovation, post.S, post.nis, post.accepted))
    cols = list(zip(*rows, strict=True))
    names = ("x", "P", "x_prior", "P_prior", "F", "innovation", "S", "nis", "accepted")
    return FilterRun(**{name: np.array(col) for name, col in zip(names, cols, strict=True)})
