"""The drag-plus-lift EKF of :mod:`oipp_est.ekf`, vectorised over many throws in numpy.

Same equations, same order of operations as the online filterpy filter (RK4 substeps,
Joseph-form update, NIS gate with re-lock, missing frames skipped), applied to B throws of
different lengths at once: throws are padded to the longest and masked. It exists for
evaluation speed; tests hold it equal to :func:`oipp_est.ekf.run_filter` to 1e-9.
"""

from __future__ import annotations

from collections.abc import Sequence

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


def _pad(values: Sequence[np.ndarray], n: int, width: int | None) -> np.ndarray:
    shape = (len(values), n) if width is None else (len(values), n, width)
    out = np.full(shape, np.nan)
    for i, v in enumerate(values):
        out[i, : len(v)] = v
    return out


def _predict(x: np.ndarray, P: np.ndarray, gaps: np.ndarray, config: EKFConfig):
    """Propagate B states over their gaps (B,), s; masked rows (gap NaN) are left unchanged."""
    B = x.shape[0]
    active = np.isfinite(gaps)
    plan = [substeps(g, config) if a else (0, 0.0) for g, a in zip(gaps, active, strict=True)]
    n_sub = np.array([p[0] for p in plan])
    h = np.array([p[1] for p in plan])
    F_total = np.broadcast_to(np.eye(dyn.AUG_DIM), (B, dyn.AUG_DIM, dyn.AUG_DIM)).copy()
    cache = {hi: process_noise(config, hi) for hi in set(h[active].tolist())}
    Q = np.zeros((B, dyn.AUG_DIM, dyn.AUG_DIM))
    for hi, Qi in cache.items():
        Q[active & (h == hi)] = Qi
    for i in range(int(n_sub.max(initial=0))):
        on = n_sub > i
        xn, F = dyn.rk4_step_jacobian(x[on], h[on])
        x[on] = xn
        P[on] = F @ P[on] @ np.swapaxes(F, -1, -2) + Q[on]
        F_total[on] = F @ F_total[on]
    return x, P, F_total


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
    config = config or EKFConfig()
    checked = [_check_inputs(t, z) for t, z in zip(ts, zs, strict=True)]
    if not checked:
        return []
    lengths = np.array([t.size for t, _ in checked])
    B, N, D = len(checked), int(lengths.max()), dyn.AUG_DIM
    T = _pad([t for t, _ in checked], N, None)
    Z = _pad([z for _, z in checked], N, 3)
    if priors is None:
        priors = [initial_prior(z[0], config) for _, z in checked]
    x = np.stack([p[0] for p in priors])
    P = np.stack([p[1] for p in priors])
    rejects = np.zeros(B, dtype=int)
    gate = config.gate
    eye = np.eye(D)
    H = np.hstack([np.eye(3), np.zeros((3, D - 3))])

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
        alive = lengths > k
        if k > 0:
            gaps = np.where(alive, T[:, k] - T[:, k - 1], np.nan)
            x, P, F = _predict(x, P, gaps, config)
            out["F"][:, k] = F
        else:
            out["F"][:, k] = eye
        out["x_prior"][:, k], out["P_prior"][:, k] = x, P
        R = measurement_noise(config, x[:, dyn.VEL])
        S = P[:, :3, :3] + R
        z = Z[:, k]
        present = alive & np.isfinite(z).all(axis=1)
        y = innovation = z - x[:, :3]
        Sinv = np.linalg.inv(S)
        nis = np.einsum("bi,bij,bj->b", y, Sinv, y)
        gated = present & (nis > gate) & (rejects < config.max_rejects)
        accept = present & ~gated
        rejects = np.where(gated, rejects + 1, np.where(accept, 0, rejects))
        for b in np.flatnonzero(accept & (nis > gate)):
            x[b], P[b] = relock_prior(x[b], z[b], config)
        R = measurement_noise(config, x[:, dyn.VEL])
        Sinv = np.linalg.inv(P[:, :3, :3] + R)
        y = z - x[:, :3]
        K = P[:, :, :3] @ Sinv
        x_upd = x + np.einsum("bij,bj->bi", K, np.where(present[:, None], y, 0.0))
        I_KH = eye - K @ H
        P_upd = I_KH @ P @ np.swapaxes(I_KH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
        x = np.where(accept[:, None], x_upd, x)
        P = np.where(accept[:, None, None], P_upd, P)
        out["innovation"][:, k] = np.where(present[:, None], innovation, np.nan)
        out["S"][:, k] = S
        out["nis"][:, k] = np.where(present, nis, np.nan)
        out["accepted"][:, k] = accept
        out["x"][:, k], out["P"][:, k] = x, P
    return [FilterRun(**{key: val[b, : lengths[b]] for key, val in out.items()}) for b in range(B)]
