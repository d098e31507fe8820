"""The drag-plus-lift EKF of :mod:`oipp_est.ekf`, vectorised over many throws in numpy.

A thin driver of :func:`oipp_est.ekf_core.run_batch`: B throws of different lengths N_b
are padded to the longest and filtered at once, states (B, 10) and covariances
(B, 10, 10) per time step, with the core's predict (RK4 substeps of each throw's own gap),
NIS gate with re-lock and Joseph-form update; padding and missing frames skip the update.
It exists for evaluation speed; tests hold it equal to :func:`oipp_est.ekf.run_filter`
to 1e-9.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from oipp_est.ekf import EKFConfig
from oipp_est.ekf_core import FilterRun, run_batch


def run_filter_batch(
    ts: Sequence[np.ndarray],
    zs: Sequence[np.ndarray],
    config: EKFConfig | None = None,
    priors: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> list[FilterRun]:
    """Filter B throws at once.

    Parameters
    ----------
    ts : sequence of (N_b,) float
        Time stamps of each throw, s.
    zs : sequence of (N_b, 3) float
        Measured positions, m (NaN rows missing; the first must be present).
    config : EKFConfig, optional
        Defaults to ``EKFConfig()``.
    priors : sequence of (x0 (10,), P0 (10, 10)), optional
        Prior of each throw at its first sample; defaults to :func:`oipp_est.ekf.initial_prior`.

    Returns
    -------
    list of FilterRun
        One per throw, as :func:`oipp_est.ekf.run_filter` would give.
    """
    return run_batch(ts, zs, config or EKFConfig(), priors)
