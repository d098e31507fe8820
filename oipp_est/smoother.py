"""Rauch-Tung-Striebel smoother for the drag-plus-lift EKF (offline analysis only).

filterpy has no EKF smoother, so this runs the RTS recursion on a
:class:`~oipp_est.ekf.FilterRun`, which stores the priors and the linearised transitions:

.. math::

    C_k = P_k F_{k+1}^T (P_{k+1}^-)^{-1}, \\quad
    x_k^s = x_k + C_k (x_{k+1}^s - x_{k+1}^-), \\quad
    P_k^s = P_k + C_k (P_{k+1}^s - P_{k+1}^-) C_k^T .

The prior covariance is inverted by pseudo-inverse, so that states held fixed (zero
variance, e.g. a drag coefficient pinned to 0) are handled. A track re-lock of the filter
(see :mod:`oipp_est.ekf`) is a reset, not a model transition; the recursion smooths across
it as if it were one. The result is not causal: never feed it to a predictor at query time.
"""

from __future__ import annotations

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.ekf import FilterRun


def rts_smooth(run: FilterRun) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed augmented states (N, 10) and covariances (N, 10, 10) of one filter run."""
    x, P = run.x.copy(), run.P.copy()
    for k in range(x.shape[0] - 2, -1, -1):
        F = run.F[k + 1]
        C = run.P[k] @ F.T @ np.linalg.pinv(run.P_prior[k + 1], hermitian=True)
        x[k] = run.x[k] + C @ (x[k + 1] - run.x_prior[k + 1])
        P[k] = run.P[k] + C @ (P[k + 1] - run.P_prior[k + 1]) @ C.T
    return x, P


def smoothed_outputs(run: FilterRun) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed s = [p, v, a] (N, 9) and their covariances (N, 9, 9)."""
    x, P = rts_smooth(run)
    s, J = dyn.output_state(x)
    return s, J @ P @ np.swapaxes(J, -1, -2)
