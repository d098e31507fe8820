"""EKF-physics: the drag-plus-lift filter's current estimate rolled forward with its own model.

Not in the paper; the strong classical baseline. For a query ``(obs, end)`` the filter of
:mod:`oipp_est.ekf` is run (causally, once per observed throw, vectorised over throws) on
the measured positions ``obs.p``; its augmented posterior ``[p, v, k_d, c]`` at ``end`` is
then integrated with RK4 until the path crosses the plane z = h descending (linear
interpolation between steps, as :mod:`oipp_est.impact`). The state covariance is carried
along, ``P <- F P F^T + Q``, and mapped to the horizontal impact point by the first-order
crossing rule

.. math::

    \\delta x_{xy} = \\delta p_{xy} - \\frac{v_{xy}}{v_z} \\delta p_z ,

so ``cov = G P_pp G^T`` with ``G = [I_2, -v_{xy}/v_z]`` at the first step past the plane.
The filter's augmented states are needed (k_d and c are not in ``Observation.states``),
which is why the predictor re-runs the filter instead of reading ``obs.states``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.baselines.newton import parabola_impact
from oipp_est.ekf import EKFConfig, process_noise
from oipp_est.ekf_batch import run_filter_batch
from oipp_est.types import DT, ImpactBatch, ImpactEstimate, Observation, Query


@dataclass(frozen=True)
class PhysicsConfig:
    """Settings of the EKF-physics rollout."""

    ekf: EKFConfig = field(default_factory=EKFConfig)
    """Filter that supplies the state to roll forward."""
    step: float = DT
    """RK4 step of the rollout, s."""
    horizon: float = 3.0
    """Longest rollout, s; a path that has not crossed by then falls back to the ballistic
    parabola from the current position and velocity (its covariance stays NaN)."""
    chunk: int = 4096
    """Queries rolled out together (bounds memory: chunk x 10 x 10 covariances)."""
    max_drag: float = 2.0
    """The rolled-out drag coefficient is clipped to [0, max_drag], 1/m (a negative or huge
    filter estimate early in a throw would make the quadratic law explode)."""
    max_lift: float = 2.0
    """The rolled-out lift vector's norm is clipped to this, 1/m (same reason)."""


def clip_parameters(x: np.ndarray, config: PhysicsConfig) -> np.ndarray:
    """A copy of augmented states (B, 10) with k_d in [0, max_drag] and |c| <= max_lift."""
    x = x.copy()
    x[:, dyn.DRAG] = np.clip(x[:, dyn.DRAG], 0.0, config.max_drag)
    norm = np.linalg.norm(x[:, dyn.LIFT], axis=1, keepdims=True)
    x[:, dyn.LIFT] *= np.minimum(1.0, config.max_lift / np.maximum(norm, 1e-300))
    return x


def rollout_to_plane(
    x: np.ndarray, P: np.ndarray | None, plane_height: float, config: PhysicsConfig
) -> ImpactBatch:
    """Roll B augmented states forward to the plane.

    Parameters
    ----------
    x : (B, 10) float
        Augmented states [p, v, k_d, c].
    P : (B, 10, 10) float or None
        Their covariances; when given the impact covariance is returned.
    plane_height : float
        Plane height h, m.
    config : PhysicsConfig
        Step, horizon.

    Returns
    -------
    ImpactBatch
        Points (B, 3), times to impact (B,) s, and (B, 2, 2) covariances when P is given.
        A state already at or below the plane gives its own horizontal position, time 0.
    """
    x = clip_parameters(x, config)
    B = x.shape[0]
    points = np.full((B, 3), np.nan)
    tti = np.full(B, np.nan)
    cov = np.full((B, 2, 2), np.nan) if P is not None else None
    Q = process_noise(config.ekf, config.step)
    below = x[:, 2] <= plane_height
    points[below] = x[below, :3]
    points[below, 2] = plane_height
    tti[below] = 0.0
    todo = np.flatnonzero(~below)
    cur, Pc = x[todo].copy(), None if P is None else P[todo].copy()
    n_steps = int(np.ceil(config.horizon / config.step))
    for i in range(n_steps):
        if todo.size == 0:
            break
        if Pc is None:
            nxt = dyn.rk4_step(cur, config.step)
        else:
            nxt, F = dyn.rk4_step_jacobian(cur, config.step)
            Pc = F @ Pc @ np.swapaxes(F, -1, -2) + Q
        hit = nxt[:, 2] <= plane_height
        if hit.any():
            z0, z1 = cur[hit, 2], nxt[hit, 2]
            w = (z0 - plane_height) / (z0 - z1)
            rows = todo[hit]
            points[rows] = cur[hit, :3] + w[:, None] * (nxt[hit, :3] - cur[hit, :3])
            points[rows, 2] = plane_height
            tti[rows] = (i + w) * config.step
            if Pc is not None:
                v = nxt[hit, 3:6]
                G = np.zeros((rows.size, 2, 3))
                G[:, :, :2] = np.eye(2)
                G[:, :, 2] = -v[:, :2] / v[:, 2:3]
                cov[rows] = G @ Pc[hit][:, :3, :3] @ np.swapaxes(G, -1, -2)
        keep = ~hit
        todo, cur = todo[keep], nxt[keep]
        Pc = None if Pc is None else Pc[keep]
    if todo.size:
        points[todo], tti[todo] = parabola_impact(x[todo, :3], x[todo, 3:6], plane_height)
    return ImpactBatch(points, tti, cov)


class PhysicsPredictor:
    """EKF-physics predictor (see the module docstring).

    Parameters
    ----------
    config : PhysicsConfig, optional
        Filter and rollout settings.
    """

    name = "ekf-physics"

    def __init__(self, config: PhysicsConfig | None = None) -> None:
        self.config = config or PhysicsConfig()

    def filtered_states(self, queries: Sequence[Query]) -> tuple[np.ndarray, np.ndarray]:
        """Augmented posterior (B, 10) and covariance (B, 10, 10) at each query's last sample.

        The filter runs once per distinct observation, on the samples up to the latest
        ``end`` asked of it (the filter is causal, so shorter queries see the same states).
        """
        groups: dict[int, list[int]] = {}
        for b, (obs, _end) in enumerate(queries):
            groups.setdefault(id(obs), []).append(b)
        firsts = [queries[idx[0]][0] for idx in groups.values()]
        last = [max(queries[b][1] for b in idx) for idx in groups.values()]
        runs = run_filter_batch(
            [o.t[: e + 1] for o, e in zip(firsts, last, strict=True)],
            [o.p[: e + 1] for o, e in zip(firsts, last, strict=True)],
            self.config.ekf,
        )
        x = np.empty((len(queries), dyn.AUG_DIM))
        P = np.empty((len(queries), dyn.AUG_DIM, dyn.AUG_DIM))
        for run, idx in zip(runs, groups.values(), strict=True):
            for b in idx:
                x[b], P[b] = run.x[queries[b][1]], run.P[queries[b][1]]
        return x, P

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Impact estimates of many queries, with time to impact and covariance."""
        queries = list(queries)
        for obs, end in queries:
            if not 0 <= end < obs.t.size:
                raise IndexError(f"query end {end} outside the observation of {obs.t.size} samples")
        x, P = self.filtered_states(queries)
        parts = []
        for lo in range(0, len(queries), self.config.chunk):
            sl = slice(lo, lo + self.config.chunk)
            parts.append(rollout_to_plane(x[sl], P[sl], plane_height, self.config))
        if not parts:
            return ImpactBatch(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2, 2)))
        return ImpactBatch(
            np.concatenate([b.points for b in parts]),
            np.concatenate([b.time_to_impact for b in parts]),
            np.concatenate([b.cov for b in parts]),
        )

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """Impact estimate from samples ``0..end`` of ``obs``."""
        return self.predict_many([(obs, end)], plane_height)[0]
