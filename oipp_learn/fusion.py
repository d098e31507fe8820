"""OIPP-fusion: a learned early predictor and the physics rollout, blended by time to impact.

The late member is EKF-physics or EKF-drift (the rollout with a fitted side drift,
:mod:`oipp_est.drift`; the training config's default) or a network (``fusion_late``).

Neither kind of predictor is best at every horizon on objects it has not seen: a DPE-type
network is the best early (it has learned how thrown objects of many kinds drift), the
physics rollout of the filtered state is the best late (the remaining flight is short and
the state is known well). The fusion answers every query with both and blends them,

.. math::

    \\hat r = w(\\tau) \\, r_{net} + (1 - w(\\tau)) \\, r_{phys}, \\qquad
    w = \\arg\\min_{0 \\le w \\le 1} \\; \\frac{1}{Q} \\sum_q \\lVert w \\, e_{n,q} + (1 - w) \\, e_{p,q} \\rVert

the weight that minimises the mean error of the blend over the fitting queries (the mean IE
that the project scores; ``e`` the members' errors), fitted per
bin of the physics rollout's predicted time to impact ``tau`` (:data:`FUSION_EDGES`) and
interpolated linearly between bin centres. The time to impact is blended the same way with its own
weights, which minimise the mean *within-object* error instead where the fitting queries are
labelled with their objects (:func:`within_group`): each object's mean time error of each member is
taken out first. The members' time errors are mostly per-object biases (the rollout's time is too
short for every glider, the network's too short or too long by object), and a weight fitted to them pooled learns to
cancel the biases of the fitting objects, which a new object does not share: on the real
recordings' leave-objects-out folds the pooled time weights made the blend's time worse than the
rollout's alone at 10-45 steps to impact (25.0 against 19.9 ms at k = 30), the within-object ones
21.6 ms, and still better at k = 60 (50.7 against 52.8 ms). For the points both objectives give
the same error there (within 2 mm at every k), and the pooled one is kept. The
covariance of the blended point and the variance of the blended time are the
:class:`~oipp_est.calibration.ErrorModel` of the blended residuals, evaluated at ``tau``; both
are scaled per query by fitted powers of its forecast residual (:mod:`oipp_est.forecast`: how
well the flight model forecast the throw's latest samples), so that a throw the model explains
poorly gets a wider ellipse and interval.

Weights and covariances are fitted on *out-of-object* predictions, so that they describe
objects the network has not seen: the seen objects are dealt into ``fusion_groups`` groups,
and for each group a network trained without it predicts every train and validation throw of
that group (inner leave-objects-out). The shipped network is then trained on all seen objects
as usual. Both members read the states of the filter the network was trained on (the
checkpoint's stored ``filter_config``; the simulator's ``sim`` preset for the shipped model).
The error model is matched out of object: each held-out object's residuals are measured
against the moment of the other objects' (:func:`oipp_est.calibration.fit_error_model`
``groups``).

A checkpoint of this model is a normal checkpoint of its network whose ``model`` is
``"oipp-fusion"`` and which carries the fitted table under ``"fusion"``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

from oipp_est.baselines.physics import DRIFT_NAME, PhysicsConfig, PhysicsPredictor
from oipp_est.calibration import ErrorModel, fit_error_model
from oipp_est.ekf import EKFConfig
from oipp_est.forecast import ForecastResidualOnline, answers_with_residuals
from oipp_est.impact import trajectory_impact
from oipp_est.types import CheckpointError, ImpactBatch, ImpactEstimate, Observation, Query, Split, Trajectory

FUSION_NAME = "oipp-fusion"
"""Registered name of the fused predictor."""

RECOMMENDED = "recommended"
"""Alias of the predictor this project recommends for objects it has not seen (the fusion)."""

FIT_KS = (1, 2, 3, 4, 5, 7, 10, 13, 16, 20, 25, 30, 35, 40, 45, 50, 55, 60, 70, 80, 90, 100)
"""Steps to impact of the fitting queries (every throw is asked at each of them)."""

FUSION_EDGES = (0.0, 0.04, 0.08, 0.12, 0.16, 0.2, 0.3, 0.45, 0.6, 0.8, float("inf"))
"""Bins of the late member's predicted time to impact for the blend, s: finer near the impact,
where the weight falls to zero within a few ticks."""

MIN_BIN = 30
"""Fewest fitting queries per time-to-impact bin; smaller bins borrow their neighbours' queries."""


def _borrowed(bins: np.ndarray, n_bins: int, b: int, min_count: int) -> np.ndarray:
    """Rows of bin ``b``, widened to the neighbouring bins until at least ``min_count`` rows."""
    lo = hi = b
    sel = bins == b
    while sel.sum() < min_count and (lo > 0 or hi < n_bins - 1):
        lo, hi = max(lo - 1, 0), min(hi + 1, n_bins - 1)
        sel = (bins >= lo) & (bins <= hi)
    return sel


def within_group(errors: np.ndarray, groups: np.ndarray | None) -> np.ndarray:
    """``errors (Q,) or (Q, d)`` less each group's mean error (its rows' mean; ``groups (Q,)``
    labels the rows, e.g. by object); a copy of them unchanged without labels."""
    out = np.array(errors, dtype=float, copy=True)
    if groups is None:
        return out
    groups = np.asarray(groups)
    for g in np.unique(groups):
        rows = groups == g
        out[rows] -= out[rows].mean(axis=0)
    return out


def blend_weight(e_net: np.ndarray, e_phys: np.ndarray) -> float:
    """Weight ``w`` in [0, 1] of the first of two estimates that minimises the mean norm of the
    blended error ``w e_net + (1 - w) e_phys`` (see module docstring).

    The mean norm, not the mean square: pooled over objects whose errors differ in scale, the
    square lets the few objects with the largest errors choose the weight for all (on the real
    recordings' leave-objects-out folds its weights made the pooled IE worse than the physics
    member's alone at 0.01-0.2 s to impact). The objective is convex in ``w``; it is minimised
    by bounded scalar search to ``1e-6``.

    Parameters
    ----------
    e_net, e_phys : (Q, d) or (Q,) float
        Errors of the two estimates on the same queries.
    """
    e_net, e_phys = np.reshape(e_net, (len(e_net), -1)), np.reshape(e_phys, (len(e_phys), -1))
    gap = e_net - e_phys
    if not np.any(gap):  # identical errors: either will do
        return 0.5

    def mean_error(w: float) -> float:
        return float(np.mean(np.linalg.norm(e_phys + w * gap, axis=1)))

    best = minimize_scalar(mean_error, bounds=(0.0, 1.0), method="bounded", options={"xatol": 1e-6})
    w = float(best.x)
    for end in (0.0, 1.0):  # the bounded search never returns an end exactly
        if mean_error(end) <= mean_error(w):
            w = end
    return w


@dataclass(frozen=True)
class FusionTable:
    """Blend weights and error covariance per bin of the physics rollout's time to impact.

    Attributes
    ----------
    edges : (n+1,) float
        Bin edges, s.
    point_weight, tti_weight : (n,) float
        Weight of the network on the point and on the time to impact, per bin.
    error : ErrorModel
        Covariance of the blended point's error, m^2, by the same time to impact.
    counts : (n,) int
        Fitting queries per bin.
    """

    edges: tuple[float, ...]
    point_weight: np.ndarray
    tti_weight: np.ndarray
    error: ErrorModel
    counts: tuple[int, ...]

    def centres(self) -> np.ndarray:
        """Bin centres, s (the last, open bin at its lower edge plus the width of the one before)."""
        e = np.asarray(self.edges, dtype=float)
        hi = np.where(np.isfinite(e[1:]), e[1:], e[:-1] + (e[-2] - e[-3] if e.size > 2 else 1.0))
        return 0.5 * (e[:-1] + hi)

    def weights(self, tti: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network weights ``(point (Q,), tti (Q,))`` at physics times to impact ``tti`` (s),
        interpolated between bin centres and flat beyond them (NaN tti: the first bin)."""
        tau = np.nan_to_num(np.asarray(tti, dtype=float), nan=0.0)
        c = self.centres()
        return np.interp(tau, c, self.point_weight), np.interp(tau, c, self.tti_weight)

    def as_dict(self) -> dict:
        """Plain lists (checkpoint / JSON)."""
        return {"edges": [float(e) for e in self.edges], "point_weight": self.point_weight.tolist(),
                "tti_weight": self.tti_weight.tolist(), "error": self.error.as_dict(), "counts": list(self.counts)}

    @classmethod
    def from_dict(cls, d: dict) -> FusionTable:
        """Inverse of :meth:`as_dict`; raises ValueError naming a bad field."""
        try:
            edges = tuple(float(e) for e in d["edges"])
            pw, tw = np.asarray(d["point_weight"], dtype=float), np.asarray(d["tti_weight"], dtype=float)
            error, counts = ErrorModel.from_dict(d["error"]), tuple(int(c) for c in d["counts"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"fusion table: missing or malformed field ({exc})") from exc
        n = len(edges) - 1
        for field, value in (("point_weight", pw), ("tti_weight", tw)):
            if value.shape != (n,) or not np.all((value >= 0) & (value <= 1)):
                raise ValueError(f"fusion table: {field} must be {n} weights in [0, 1], got {value.tolist()}")
        return cls(edges, pw, tw, error, counts)


def fit_table(net: ImpactBatch, phys: ImpactBatch, truth: np.ndarray, truth_tti: np.ndarray,
              edges: Sequence[float] = FUSION_EDGES, min_count: int = MIN_BIN,
              residual: np.ndarray | None = None, groups: np.ndarray | None = None) -> FusionTable:
    """Fit the blend on queries answered by both members.

    Parameters
    ----------
    net, phys : ImpactBatch
        The network's and the physics rollout's answers to the same Q queries.
    truth : (Q, 2|3) float
        True impact points, m.
    truth_tti : (Q,) float
        True times to impact, s.
    residual : (Q,) float, optional
        The queries' forecast residuals, m (:func:`oipp_est.forecast.query_residuals`): the
        error model then scales its covariance and time variance by them (fitted exponents,
        possibly 0).
    groups : (Q,) str, optional
        The queries' objects: the time weights then minimise the within-object error
        (:func:`within_group`, module docstring), and the error model is matched out of object
        (:func:`oipp_est.calibration.fit_error_model`).
    """
    truth = np.asarray(truth, dtype=float)[:, :2]
    ok = (np.all(np.isfinite(net.points[:, :2]), axis=1) & np.all(np.isfinite(phys.points[:, :2]), axis=1)
          & np.isfinite(phys.time_to_impact) & np.isfinite(net.time_to_impact) & np.isfinite(truth_tti))
    if not ok.any():
        raise ValueError("fusion: no query answered by both members")
    e_n, e_p = net.points[ok, :2] - truth[ok], phys.points[ok, :2] - truth[ok]
    t_n, t_p = net.time_to_impact[ok] - truth_tti[ok], phys.time_to_impact[ok] - truth_tti[ok]
    tau = phys.time_to_impact[ok]
    labels = None if groups is None else np.asarray(groups)[ok]
    edges = tuple(float(e) for e in edges)
    n_bins = len(edges) - 1
    bins = np.clip(np.searchsorted(edges, tau, side="right") - 1, 0, n_bins - 1)
    pw, tw = np.empty(n_bins), np.empty(n_bins)
    for b in range(n_bins):
        sel = _borrowed(bins, n_bins, b, min_count)
        rows = None if labels is None else labels[sel]
        pw[b] = blend_weight(e_n[sel], e_p[sel])
        tw[b] = blend_weight(within_group(t_n[sel], rows), within_group(t_p[sel], rows))
    table = FusionTable(edges, pw, tw, ErrorModel(edges, np.zeros((n_bins, 2, 2)), (0,) * n_bins),
                        tuple(int((bins == b).sum()) for b in range(n_bins)))
    w_pt, w_t = table.weights(tau)
    fused = w_pt[:, None] * net.points[ok, :2] + (1 - w_pt[:, None]) * phys.points[ok, :2]
    fused_tti = w_t * net.time_to_impact[ok] + (1 - w_t) * phys.time_to_impact[ok]
    error = fit_error_model(fused, tau, truth[ok], edges=edges, truth_tti=truth_tti[ok], predicted_tti=fused_tti,
                            residual=None if residual is None else np.asarray(residual, dtype=float)[ok],
                            groups=labels)
    return replace(table, error=error)


def combine(net: ImpactBatch, phys: ImpactBatch, table: FusionTable, plane_height: float,
            residual: np.ndarray | None = None) -> ImpactBatch:
    """The blended answers; where one member gave no finite answer the other one is used alone.
    ``residual`` (Q,) m: the queries' forecast residuals, for an error model that reads them."""
    w_pt, w_tt = table.weights(phys.time_to_impact)
    net_ok = np.all(np.isfinite(net.points[:, :2]), axis=1) & np.isfinite(net.time_to_impact)
    phys_ok = np.all(np.isfinite(phys.points[:, :2]), axis=1) & np.isfinite(phys.time_to_impact)
    w_pt = np.where(phys_ok, np.where(net_ok, w_pt, 0.0), 1.0)
    w_tt = np.where(phys_ok, np.where(net_ok, w_tt, 0.0), 1.0)
    n_pts, p_pts = np.where(net_ok[:, None], net.points, 0.0), np.where(phys_ok[:, None], phys.points, 0.0)
    n_tt, p_tt = np.where(net_ok, net.time_to_impact, 0.0), np.where(phys_ok, phys.time_to_impact, 0.0)
    points = w_pt[:, None] * n_pts + (1 - w_pt[:, None]) * p_pts
    tti = w_tt * n_tt + (1 - w_tt) * p_tt
    dead = ~(net_ok | phys_ok)
    points[dead], tti[dead] = np.nan, np.nan
    points[:, 2] = plane_height
    tau = np.where(phys_ok, phys.time_to_impact, tti)
    return ImpactBatch(points, tti, table.error.covariance(tau, residual), table.error.time_variance(tau, residual))


def combine_one(net: ImpactEstimate, phys: ImpactEstimate, table: FusionTable, plane_height: float,
                residual: float | None = None) -> ImpactEstimate:
    """:func:`combine` of one query, on Python floats (the online form's path: the same
    arithmetic, without the batch's array passes)."""
    c = table.centres()
    (nx, ny), n_tt = np.asarray(net.point, dtype=float)[:2].tolist(), float(net.time_to_impact)
    (px, py), p_tt = np.asarray(phys.point, dtype=float)[:2].tolist(), float(phys.time_to_impact)
    net_ok = math.isfinite(nx) and math.isfinite(ny) and math.isfinite(n_tt)
    phys_ok = math.isfinite(px) and math.isfinite(py) and math.isfinite(p_tt)
    w_pt = w_tt = 1.0  # without the late member the network answers alone
    if phys_ok:
        w_pt = float(np.interp(p_tt, c, table.point_weight)) if net_ok else 0.0
        w_tt = float(np.interp(p_tt, c, table.tti_weight)) if net_ok else 0.0
    if not net_ok:
        nx = ny = n_tt = 0.0
    if not phys_ok:
        px = py = p_tt = 0.0
    point, tti = [math.nan, math.nan, plane_height], math.nan
    if net_ok or phys_ok:
        point = [w_pt * nx + (1 - w_pt) * px, w_pt * ny + (1 - w_pt) * py, plane_height]
        tti = w_tt * n_tt + (1 - w_tt) * p_tt
    lead = np.array([p_tt if phys_ok else tti])
    scale = None if residual is None else np.array([residual], dtype=float)
    var = table.error.time_variance(lead, scale)
    return ImpactEstimate(np.array(point), tti, None, table.error.covariance(lead, scale)[0],
                          None if var is None else float(var[0]))


class FusionPredictor:
    """The fused predictor behind the ``Predictor`` protocol (see the module docstring).

    Parameters
    ----------
    net : LearnedPredictor
        The early member (a DPE-type network by default).
    table : FusionTable
        Fitted blend weights and error covariance.
    physics : Predictor, optional
        The late member (default: EKF-physics on ``filter_config``; EKF-drift or the
        physics-residual network where the fusion was trained with ``fusion_late = "ekf-drift"``
        or ``"residual"``).
    filter_config : EKFConfig, optional
        The filter both members read (default: the network's ``filter_config``, else ``EKFConfig()``).
    """

    name = FUSION_NAME

    def __init__(self, net, table: FusionTable, physics=None, filter_config: EKFConfig | None = None) -> None:
        self.net = net
        self.table = table
        if filter_config is None:
            filter_config = getattr(net, "filter_config", None) or EKFConfig()
        self.filter_config = filter_config
        self.physics = physics or PhysicsPredictor(PhysicsConfig(ekf=self.filter_config))

    def members(self, queries: Sequence[Query], plane_height: float) -> tuple[ImpactBatch, ImpactBatch]:
        """The two members' answers to the same queries."""
        return self.net.predict_many(queries, plane_height), self.physics.predict_many(queries, plane_height)

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Blended estimates of all queries, with their calibrated covariance."""
        if len(queries) == 0:
            return ImpactBatch(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2, 2)))
        error = self.table.error
        if not error.scaled:
            return combine(*self.members(queries, plane_height), self.table, plane_height)
        phys, residual = answers_with_residuals(self.physics, queries, plane_height, self.filter_config,
                                                error.scale_lag, error.scale_start)
        return combine(self.net.predict_many(queries, plane_height), phys, self.table, plane_height, residual)

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """One blended estimate."""
        return self.predict_many([(obs, end)], plane_height)[0]

    def online(self) -> FusionOnline:
        """The online form: both members' online forms fed by the same filter."""
        from oipp_est.online import PhysicsOnline, online_form

        # the blend reads the late member's point and time only: its own covariance is not rolled out
        physics = (PhysicsOnline(self.physics, covariance=False) if isinstance(self.physics, PhysicsPredictor)
                   else online_form(self.physics))
        return FusionOnline(online_form(self.net), physics, self.table, self.filter_config)


class FusionOnline:
    """Online form of :class:`FusionPredictor`: one posterior in per sample, to both members."""

    name = FUSION_NAME

    def __init__(self, net, physics, table: FusionTable, filter_config: EKFConfig | None = None) -> None:
        self.net, self.physics, self.table = net, physics, table
        self.filter_config = EKFConfig() if filter_config is None else filter_config
        error = table.error
        self.forecast = ForecastResidualOnline(error.scale_lag, error.scale_start) if error.scaled else None

    def reset(self) -> None:
        """Forget the throw."""
        self.net.reset()
        self.physics.reset()
        if self.forecast is not None:
            self.forecast.reset()

    def update(self, t: float, z: np.ndarray, post) -> None:
        """Feed one sample and its posterior to both members (and to the forecast residual)."""
        self.net.update(t, z, post)
        self.physics.update(t, z, post)
        if self.forecast is not None:
            self.forecast.update(t, z, post.x)

    def revise(self, t: float, z: np.ndarray, post) -> None:
        """Replace the last sample in both members."""
        self.net.revise(t, z, post)
        self.physics.revise(t, z, post)
        if self.forecast is not None:
            self.forecast.revise(t, z, post.x)

    def predict(self, plane_height: float) -> ImpactEstimate:
        """The blend of the members' current estimates."""
        residual = None if self.forecast is None else self.forecast.residual()
        return combine_one(self.net.predict(plane_height), self.physics.predict(plane_height), self.table,
                           plane_height, residual)


def fit_queries(trajs: Sequence[Trajectory], observations: Sequence[Observation], plane_height: float,
                history: int, ks: Sequence[int] = FIT_KS) -> tuple[list[Query], np.ndarray, np.ndarray]:
    """Queries at ``ks`` steps to impact of every throw, with true impact points (Q, 3) and times (Q,)."""
    queries, truth, tti = [], [], []
    for tr, obs in zip(trajs, observations, strict=True):
        imp = trajectory_impact(tr, plane_height, truth=tr.has_truth)
        if imp is None:
            continue
        for k in ks:
            end = imp.index - k
            if history - 1 <= end < tr.n:
                queries.append((obs, end))
                truth.append(imp.point)
                tti.append(imp.time - tr.t[end])
    return queries, np.array(truth, dtype=float).reshape(-1, 3), np.array(tti, dtype=float)


def inner_groups(objects: Sequence[str], groups: int, seed: int) -> list[tuple[str, ...]]:
    """The seen objects dealt into ``groups`` groups (sorted names, seeded permutation)."""
    names = sorted(objects)
    if groups < 2 or groups > len(names):
        raise ValueError(f"fusion needs 2 <= fusion_groups <= {len(names)} seen objects, got {groups}")
    order = np.random.default_rng([seed, 7]).permutation(len(names))
    return [tuple(sorted(names[i] for i in order[g::groups])) for g in range(groups)]


def inner_split(split: Split, held_out: Sequence[str]) -> Split:
    """``split`` with the objects ``held_out`` removed from the seen objects (their throws unused)."""
    keep = tuple(o for o in split.seen if o not in held_out)
    part = {name: {o: getattr(split, name)[o] for o in keep} for name in ("train", "val", "test")}
    return Split(keep, tuple(held_out), part["train"], part["val"], part["test"])


def load_fusion(path: str | Path, payload: dict, net, late=None) -> FusionPredictor:
    """The :class:`FusionPredictor` of a checkpoint already read (``net`` its LearnedPredictor,
    ``late`` the late member when it is a network, else EKF-physics on the network's filter, with
    the checkpoint's fitted side drift ``fusion_side_drift`` where it has one)."""
    try:
        table = FusionTable.from_dict(payload["fusion"])
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f"{path}: malformed fusion table ({exc})") from exc
    filter_config = getattr(net, "filter_config", None) or EKFConfig()
    drift = payload.get("fusion_side_drift")
    if late is None and drift is not None:
        if isinstance(drift, bool) or not isinstance(drift, int | float) or not np.isfinite(drift):
            raise CheckpointError(f"{path}: fusion_side_drift must be a finite number, got {drift!r}")
        late = PhysicsPredictor(PhysicsConfig(ekf=filter_config, side_drift=float(drift)), name=DRIFT_NAME)
    return FusionPredictor(net, table, late, filter_config)
