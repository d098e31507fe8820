"""Lean online drag-plus-lift EKF: one throw, one sample at a time, for the 120 Hz loop.

:class:`OnlineEKF` is a thin driver of :class:`oipp_est.ekf_core.EKFCore` on one state
x (10,), P (10, 10): the same model, process and measurement noise, NIS gate, re-lock after
``max_rejects`` gated updates, missing frames skipped and time gaps bridged by RK4 substeps
of at most ``dt`` as :func:`oipp_est.ekf.run_filter`, without filterpy's per-call
bookkeeping. Each :meth:`OnlineEKF.step` is one predict + update and returns the posterior
s = [p (m), v (m/s), a (m/s^2)] (9,) with its covariance (9, 9). Tests hold it equal to
:func:`oipp_est.ekf.run_filter` to 1e-9 on throws with gaps, missing frames and outliers.

What makes it lean (implementation only, the equations are the core's): the RK4 step, its
exact Jacobian and the output map use the single-state fast paths
:func:`oipp_est.dynamics.rk4_step_jacobian_single` and
:func:`oipp_est.dynamics.output_state_single` (equal to the vectorised ones to round-off),
and the core caches the NIS threshold and the process noise per substep length.

:meth:`OnlineEKF.revise` takes the last step back and does it again with another sample: a
frame first stepped as missing (NaN) whose sample came late then gives the posterior it would
have given on time, to the bit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig
from oipp_est.ekf_core import EKFCore, FilterRun, check_inputs, initial_prior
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
        self.core = EKFCore(self.config)
        """The filter's equations (:class:`oipp_est.ekf_core.EKFCore`) for ``config``."""
        self._prior = prior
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
        self._before: tuple | None = None  # (x, P, rejects, t) before the last step (its arrays are never written)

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
        if self.steps == 0 and not np.isfinite(z).all():
            raise DataError("online EKF step 0: the first measurement must be present (finite)")
        if self.steps and not t > self._t:
            raise DataError(f"online EKF step {self.steps}: time {t} s is not after the previous {self._t} s")
        self._before = (self.x, self.P, self.rejects, self._t)
        if self.steps == 0:
            x0, P0 = self._prior if self._prior is not None else initial_prior(z, self.config)
            self.x, self.P, self.F = np.array(x0, dtype=float), np.array(P0, dtype=float), _EYE
        else:
            self.x, self.P, self.F = self.core.predict(self.x, self.P, t - self._t, dyn.rk4_step_jacobian_single)
        self.x_prior, self.P_prior = self.x, self.P
        upd = self.core.update(self.x, self.P, z, self.rejects)
        self.x, self.P, self.rejects = upd.x, upd.P, int(upd.rejects)
        self._t = t
        self.steps += 1
        s, J = dyn.output_state_single(self.x)
        return Posterior(t, s, J @ self.P @ J.T, self.x, self.P, upd.y, upd.S, float(upd.nis), bool(upd.accepted))

    def revise(self, t: float, z: np.ndarray) -> Posterior:
        """Take the last step back and step to ``t`` with ``z`` instead (a late sample of a frame
        stepped as missing): the same posterior as a :meth:`step` with them in the first place.

        Raises
        ------
        DataError
            Before a second step (the first one has nothing before it to return to), or on the
            inputs :meth:`step` rejects.
        """
        if self.steps < 2:
            raise DataError(f"online EKF revise at step {self.steps}: only a step after the first can be revised")
        t, z = float(t), np.asarray(z, dtype=float)
        previous = self._before[3]
        if z.shape != (3,) or not t > previous:
            raise DataError(f"online EKF revise of step {self.steps - 1}: a (3,) sample after {previous} s expected, "
                            f"got shape {z.shape} at {t} s")
        self.x, self.P, self.rejects, self._t = self._before
        self.steps -= 1
        return self.step(t, z)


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
    t, z = check_inputs(t, z)
    kf = OnlineEKF(config, prior)
    rows = []
    for tk, zk in zip(t, z, strict=True):
        post = kf.step(tk, zk)
        rows.append((post.x, post.P, kf.x_prior, kf.P_prior, kf.F, post.innovation, post.S, post.nis, post.accepted))
    cols = list(zip(*rows, strict=True))
    names = ("x", "P", "x_prior", "P_prior", "F", "innovation", "S", "nis", "accepted")
    return FilterRun(**{name: np.array(col) for name, col in zip(names, cols, strict=True)})
