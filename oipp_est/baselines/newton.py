"""Newton baseline (Forrai et al., ICRA 2023): RANSAC parabola with known gravity, then LS.

With gravity known the ballistic model is linear in its unknowns once the gravity term is
removed from the measurements:

.. math::

    q_i = z_i - \\tfrac12 g\\,\\tau_i^2 = p_0 + v_0 \\tau_i , \\qquad \\tau_i = t_i - t_{end},

so two samples fix ``(p_0, v_0)`` (the minimal solution). RANSAC draws sample pairs from
the last ``window`` measured samples, counts inliers (3-D residual below ``threshold``),
and stops adaptively after ``log(1 - confidence) / log(1 - w^2)`` draws (``w`` the best
inlier ratio so far), at most ``max_iterations``; least squares on the best hypothesis'
inliers gives the final ``(p_0, v_0)``, intersected in closed form with z = h (the
descending root). A parabola whose apex stays below h gives the apex point (the closest
approach), a documented fallback.

Vectorised over queries: all queries run the RANSAC iterations in lockstep, each one
freezing its best hypothesis once its adaptive count is reached. The random pairs of a
query come from ``numpy.random.default_rng((seed, end))``, so a query's answer does not
depend on the batch it is asked in.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from oipp_est.types import GRAVITY, ImpactBatch, ImpactEstimate, Observation, Query


@dataclass(frozen=True)
class NewtonConfig:
    """Settings of the RANSAC parabola fit."""

    window: int = 50
    """Most recent measured samples used, count."""
    threshold: float = 0.1
    """Inlier threshold on the 3-D residual, m."""
    confidence: float = 0.99
    """RANSAC confidence of drawing one all-inlier pair."""
    max_iterations: int = 100
    """Most RANSAC draws per query."""
    seed: int = 0
    """Seed of the pair draws (combined with the query's end index)."""

    def __post_init__(self) -> None:
        if self.window < 2 or self.max_iterations < 1:
            raise ValueError(f"NewtonConfig: window >= 2 and max_iterations >= 1 needed, got {self}")
        if not 0.0 < self.confidence < 1.0 or self.threshold <= 0:
            raise ValueError(f"NewtonConfig: confidence in (0, 1) and threshold > 0 needed, got {self}")


def _windows(queries: Sequence[Query], window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Relative times (B, W), gravity-free positions (B, W, 3) and validity (B, W) of each window."""
    B = len(queries)
    tau = np.zeros((B, window))
    q = np.zeros((B, window, 3))
    valid = np.zeros((B, window), dtype=bool)
    for b, (obs, end) in enumerate(queries):
        if not 0 <= end < obs.t.size:
            raise IndexError(f"query end {end} outside the observation of {obs.t.size} samples")
        lo = max(0, end + 1 - window)
        t = obs.t[lo : end + 1] - obs.t[end]
        p = obs.p[lo : end + 1]
        n = t.size
        tau[b, :n] = t
        q[b, :n] = p - 0.5 * GRAVITY * t[:, None] ** 2
        valid[b, :n] = np.isfinite(p).all(axis=1)
    q[~valid] = 0.0
    return tau, q, valid


def _fit(tau: np.ndarray, q: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares of ``q = p0 + v0 tau`` per query: p0 (B, 3), v0 (B, 3)."""
    s0 = w.sum(1)
    s1 = (w * tau).sum(1)
    s2 = (w * tau**2).sum(1)
    r0 = (w[..., None] * q).sum(1)
    r1 = (w[..., None] * tau[..., None] * q).sum(1)
    det = s0 * s2 - s1**2
    with np.errstate(invalid="ignore", divide="ignore"):
        p0 = (s2[:, None] * r0 - s1[:, None] * r1) / det[:, None]
        v0 = (s0[:, None] * r1 - s1[:, None] * r0) / det[:, None]
    return p0, v0


def ransac_parabola(queries: Sequence[Query], config: NewtonConfig) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity at each query's last sample, (B, 3) each, from RANSAC + LS."""
    tau, q, valid = _windows(queries, config.window)
    B = len(queries)
    rows = np.arange(B)
    idx_valid = [np.flatnonzero(v) for v in valid]
    n_valid = np.array([i.size for i in idx_valid])
    if (n_valid < 2).any():
        b = int(np.flatnonzero(n_valid < 2)[0])
        raise ValueError(f"query {b}: fewer than 2 measured samples in the window")
    draws = np.stack([np.random.default_rng((config.seed, int(end))).random((config.max_iterations, 2))
                      for _, end in queries]) if B else np.zeros((0, config.max_iterations, 2))
    best = np.full(B, -1)
    best_mask = np.zeros_like(valid)
    needed = np.full(B, config.max_iterations)
    log_fail = np.log(1.0 - config.confidence)
    for m in range(config.max_iterations):
        active = m < needed
        if not active.any():
            break
        i = np.floor(draws[:, m, 0] * n_valid).astype(int)
        j = np.floor(draws[:, m, 1] * (n_valid - 1)).astype(int)
        j = j + (j >= i)
        ia = np.array([iv[k] for iv, k in zip(idx_valid, i, strict=True)])
        ja = np.array([iv[k] for iv, k in zip(idx_valid, j, strict=True)])
        v0 = (q[rows, ja] - q[rows, ia]) / (tau[rows, ja] - tau[rows, ia])[:, None]
        p0 = q[rows, ia] - v0 * tau[rows, ia][:, None]
        resid = np.linalg.norm(q - p0[:, None] - v0[:, None] * tau[..., None], axis=-1)
        inl = (resid < config.threshold) & valid
        count = inl.sum(1)
        better = active & (count > best)
        best = np.where(better, count, best)
        best_mask[better] = inl[better]
        ratio = best / n_valid
        with np.errstate(divide="ignore"):
            n_req = np.where(ratio >= 1.0, 1.0, log_fail / np.log1p(-(ratio**2)))
        needed = np.minimum(needed, np.ceil(np.maximum(n_req, 1.0))).astype(int)
    return _fit(tau, q, best_mask.astype(float))


def parabola_impact(p0: np.ndarray, v0: np.ndarray, plane_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Descending crossing of z = h by ``p0 + v0 t + g t^2 / 2``: points (B, 3), times (B,) s.

    Where the apex stays below h the apex is returned (discriminant clipped at 0).
    """
    g = -GRAVITY[2]
    disc = np.maximum(v0[:, 2] ** 2 + 2.0 * g * (p0[:, 2] - plane_height), 0.0)
    t = (v0[:, 2] + np.sqrt(disc)) / g
    points = p0 + v0 * t[:, None] + 0.5 * GRAVITY * t[:, None] ** 2
    points[:, 2] = np.where(disc > 0, plane_height, points[:, 2])
    return points, t


class NewtonPredictor:
    """Newton baseline as a :class:`~oipp_est.types.Predictor` (measured positions only)."""

    name = "newton"

    def __init__(self, config: NewtonConfig | None = None) -> None:
        self.config = config or NewtonConfig()

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Impact estimates of many queries (no covariance)."""
        queries = list(queries)
        p0, v0 = ransac_parabola(queries, self.config)
        points, t = parabola_impact(p0, v0, plane_height)
        return ImpactBatch(points, t)

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """Impact estimate from samples ``0..end`` of ``obs``."""
        return self.predict_many([(obs, end)], plane_height)[0]
