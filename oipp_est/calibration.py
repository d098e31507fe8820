"""Calibrated impact uncertainty: an empirical error model and the coverage of its ellipses.

A point predictor says where the object will cross the plane but not how sure it is. An
:class:`ErrorModel` fills that in from data: the residuals ``truth - point`` (horizontal,
m) of held-out queries are binned by a predicted time to impact, the *lead* (:data:`LEADS`:
the predictor's own, or the EKF-physics rollout's of the same history, which is the closer
one for most predictors: on the real recordings' unseen objects its mean error at k = 30 is
20 ms, a DPE network's 73, Newton's 60), and each bin keeps their second moment about
zero (the mean residual is not removed, so a bias widens the ellipse instead of being
forgotten), scaled so that its ``level`` ellipse holds that share of the bin's residuals
(:data:`MATCHED_LEVEL`; ``level=None`` keeps the plain second moment). The scaling matters
because the residuals are no Gaussian: pooled over objects of different error scales they
are a scale mixture, whose second moment gives a 95 % ellipse that holds less than 95 % (on
the real recordings, left-out objects, EKF-physics at k 31-60: 0.89 with the second moment,
0.93 matched). Given a label per row (its object), the matching is done *out of group*: each
object's residuals are scored against the moment of the others, so that an ellipse is sized
for an object the fit never saw. Given the true times to impact too, each bin also keeps the
variance of the time-to-impact residual, matched the same way to its ``level`` interval.
:class:`CalibratedPredictor` answers with the base predictor's points and times and the
model's covariance and time variance at the query's lead.

Coverage of the level-``alpha`` ellipse is the share of queries whose squared Mahalanobis
distance ``r^T Sigma^-1 r`` is at most the chi-square(2) quantile, which has the closed form
``-2 ln(1 - alpha)`` (:data:`CHI2_95_2D` for 95 %). A calibrated predictor covers about
``alpha``; an over-confident one (covariance too small) covers less. The time to impact's
interval ``tti +- z sqrt(var)`` is scored the same way (:func:`interval_coverage`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import erfinv

from oipp_est.forecast import FORECAST_LAG, FORECAST_START, answers_with_residuals, query_residuals
from oipp_est.types import LEADS, ImpactBatch, ImpactEstimate, Observation, Predictor, Query

CHI2_95_2D: float = 5.991464547107979
"""95 % quantile of the chi-square distribution with 2 degrees of freedom, ``-2 ln 0.05``."""

TTI_EDGES: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.45, 0.6, 0.8, float("inf"))
"""Bin edges of the lead (a predicted time to impact), s."""
MATCHED_LEVEL: float = 0.95
"""Coverage the fitted ellipses are matched to on their fit rows."""
SCALE_EXPONENTS: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
"""Exponents gamma of the forecast-residual scale tried by :func:`fit_error_model`."""
SCALE_CLIP: float = 4.0
"""The residual ratio ``e / e_ref`` is clipped to ``[1 / SCALE_CLIP, SCALE_CLIP]``."""


def chi2_quantile_2d(level: float) -> float:
    """Quantile of chi-square(2) at ``level`` (0 < level < 1): ``-2 ln(1 - level)``."""
    level = float(level)
    if not 0.0 < level < 1.0:
        raise ValueError(f"coverage level must lie in (0, 1), got {level}")
    return -2.0 * math.log1p(-level)


def chi2_quantile_1d(level: float) -> float:
    """Quantile of chi-square(1) at ``level`` (0 < level < 1): ``2 erfinv(level)^2``."""
    chi2_quantile_2d(level)  # the same check of the level
    return 2.0 * float(erfinv(float(level))) ** 2


def _check_edges(edges: Sequence[float], where: str) -> tuple[float, ...]:
    try:
        out = tuple(float(e) for e in edges)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: edges must be numbers (or 'inf'), got {edges!r}") from exc
    if len(out) < 2:
        raise ValueError(f"{where}: edges need at least 2 values, got {len(out)}")
    if any(math.isnan(e) for e in out) or any(b <= a for a, b in zip(out, out[1:], strict=False)):
        raise ValueError(f"{where}: edges must be strictly increasing, got {out}")
    return out


def _bin_index(edges: tuple[float, ...], tti: np.ndarray) -> np.ndarray:
    """Bin of each time (NaN or below the first edge -> 0, beyond the last edge -> the last bin)."""
    tti = np.asarray(tti, dtype=float)
    n = len(edges) - 1
    idx = np.searchsorted(np.asarray(edges), tti, side="right") - 1
    idx = np.clip(idx, 0, n - 1)
    return np.where(np.isnan(tti), 0, idx)


def _scale_factor(residual: np.ndarray, exponent: float, reference: float) -> np.ndarray:
    """``clip(e / e_ref, 1 / SCALE_CLIP, SCALE_CLIP)^gamma`` per row, 1 where ``e`` is NaN or there is no scale."""
    if exponent <= 0 or reference <= 0:
        return np.ones(residual.shape)
    with np.errstate(invalid="ignore"):
        ratio = np.clip(residual / reference, 1.0 / SCALE_CLIP, SCALE_CLIP)
    return np.where(np.isfinite(ratio), ratio, 1.0) ** exponent


@dataclass(frozen=True, eq=False)
class ErrorModel:
    """Horizontal impact-error covariance as a function of predicted time to impact.

    Attributes
    ----------
    edges : (n + 1,) float
        Bin edges of the lead, s (strictly increasing; the last may be inf).
    cov : (n, 2, 2) float
        Residual covariance (truth - point) per bin, m^2: the second moment about zero (the mean
        residual is not removed), matched to its coverage where fitted so, with the fit's floor added.
    counts : (n,) int
        Fit queries that fell into each bin (before any borrowing from neighbouring bins).
    tti_var : (n,) float or None
        Variance of the time-to-impact residual (true - predicted) per bin, s^2 (None: fitted
        without the true times).
    """

    edges: tuple[float, ...]
    cov: np.ndarray
    counts: tuple[int, ...]
    tti_var: np.ndarray | None = None
    scale_exponent: float = 0.0
    """gamma: the covariance at a query is ``cov[bin] * clip(e / e_ref)^gamma`` with ``e`` the
    query's forecast residual (:mod:`oipp_est.forecast`); 0: no scale."""
    scale_reference: float = 0.0
    """e_ref, m: the fit rows' median forecast residual (0 with no scale)."""
    tti_scale_exponent: float = 0.0
    """The same for the time-to-impact variance: ``tti_var[bin] * clip(e / e_ref)^gamma_t``; 0: none."""
    scale_lag: int = FORECAST_LAG
    """Samples of the forecast residual the model was fitted with."""
    scale_start: int = FORECAST_START
    """Earliest start sample of those forecasts."""
    lead: str = "own"
    """The time to impact the bins are read at (:data:`LEADS`): ``"own"``, the predictor's;
    ``"physics"``, the EKF-physics rollout's of the same query."""

    def __post_init__(self) -> None:
        edges = _check_edges(self.edges, "ErrorModel.edges")
        n = len(edges) - 1
        cov = np.asarray(self.cov, dtype=float)
        if cov.shape != (n, 2, 2):
            raise ValueError(f"ErrorModel.cov: expected shape ({n}, 2, 2) for {n} bins, got {cov.shape}")
        if not np.isfinite(cov).all():
            raise ValueError("ErrorModel.cov: non-finite entries")
        counts = tuple(int(c) for c in self.counts)
        if len(counts) != n or min(counts) < 0:
            raise ValueError(f"ErrorModel.counts: expected {n} non-negative counts, got {self.counts!r}")
        if self.tti_var is not None:
            var = np.asarray(self.tti_var, dtype=float)
            if var.shape != (n,) or not np.isfinite(var).all() or (var <= 0).any():
                raise ValueError(f"ErrorModel.tti_var: expected {n} finite positive variances, got {self.tti_var!r}")
            object.__setattr__(self, "tti_var", var)
        gamma, gamma_t, ref = float(self.scale_exponent), float(self.tti_scale_exponent), float(self.scale_reference)
        finite = all(math.isfinite(v) and v >= 0 for v in (gamma, gamma_t, ref))
        if not finite or (gamma > 0 or gamma_t > 0) != (ref > 0):
            raise ValueError(f"ErrorModel scale: exponents {self.scale_exponent!r}, {self.tti_scale_exponent!r} and "
                             f"reference {self.scale_reference!r} must be finite and >= 0, the reference positive "
                             "exactly when an exponent is (all 0: no scale)")
        if int(self.scale_lag) < 1 or int(self.scale_start) < 0:
            raise ValueError(f"ErrorModel scale: lag {self.scale_lag!r} must be >= 1 and start "
                             f"{self.scale_start!r} >= 0")
        if self.lead not in LEADS:
            raise ValueError(f"ErrorModel.lead must be one of {LEADS}, got {self.lead!r}")
        object.__setattr__(self, "edges", edges)
        object.__setattr__(self, "cov", cov)
        object.__setattr__(self, "counts", counts)
        object.__setattr__(self, "scale_exponent", gamma)
        object.__setattr__(self, "tti_scale_exponent", gamma_t)
        object.__setattr__(self, "scale_reference", ref)
        object.__setattr__(self, "scale_lag", int(self.scale_lag))
        object.__setattr__(self, "scale_start", int(self.scale_start))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ErrorModel):
            return NotImplemented
        same_var = (self.tti_var is None and other.tti_var is None) or (
            self.tti_var is not None and other.tti_var is not None and np.array_equal(self.tti_var, other.tti_var))
        return (self.edges == other.edges and self.counts == other.counts and np.array_equal(self.cov, other.cov)
                and same_var and self.scale_exponent == other.scale_exponent
                and self.tti_scale_exponent == other.tti_scale_exponent
                and self.scale_reference == other.scale_reference and self.scale_lag == other.scale_lag
                and self.scale_start == other.scale_start and self.lead == other.lead)

    __hash__ = None  # mutable array inside

    @property
    def n_bins(self) -> int:
        """Number of time-to-impact bins."""
        return len(self.edges) - 1

    @property
    def scaled(self) -> bool:
        """Whether the covariance or the time variance reads the query's forecast residual."""
        return self.scale_exponent > 0 or self.tti_scale_exponent > 0

    def scale(self, residual) -> np.ndarray:
        """Covariance factor ``(Q,)`` at forecast residuals ``residual (Q,)`` m:
        ``clip(e / e_ref, 1 / SCALE_CLIP, SCALE_CLIP)^gamma``; 1 where the residual is NaN or
        the model has no scale."""
        return _scale_factor(np.atleast_1d(np.asarray(residual, dtype=float)), self.scale_exponent,
                             self.scale_reference)

    def covariance(self, tti: np.ndarray, residual=None) -> np.ndarray:
        """Covariance ``(Q, 2, 2)`` m^2 at leads ``tti (Q,)`` s (see :attr:`lead`), scaled by
        :meth:`scale` of the queries' forecast residuals ``residual (Q,)`` m where the model
        reads them (None: unscaled).

        A NaN or negative time gets the first bin, one beyond the last edge the last bin.
        """
        cov = self.cov[_bin_index(self.edges, np.atleast_1d(tti))].copy()
        if residual is not None:  # a factor of 1 without a point exponent
            cov *= self.scale(residual).reshape(-1)[:, None, None]
        return cov

    def time_variance(self, tti: np.ndarray, residual=None) -> np.ndarray | None:
        """Time-to-impact variance ``(Q,)`` s^2 at leads ``tti (Q,)`` s (bins as
        :meth:`covariance`), scaled by the forecast residuals ``residual (Q,)`` m with the
        exponent ``tti_scale_exponent`` (None: unscaled); None for a model fitted without the
        true times."""
        if self.tti_var is None:
            return None
        var = self.tti_var[_bin_index(self.edges, np.atleast_1d(tti))].copy()
        if residual is not None:  # a factor of 1 without a time exponent
            var *= _scale_factor(np.asarray(residual, dtype=float).reshape(-1), self.tti_scale_exponent,
                                 self.scale_reference)
        return var

    def as_dict(self) -> dict:
        """JSON-able form (an infinite edge is written as the string ``"inf"``)."""
        out = {"edges": [e if math.isfinite(e) else ("inf" if e > 0 else "-inf") for e in self.edges],
               "cov": self.cov.tolist(), "counts": list(self.counts)}
        if self.tti_var is not None:
            out["tti_var"] = self.tti_var.tolist()
        if self.scaled:
            out["scale"] = {"exponent": self.scale_exponent, "tti_exponent": self.tti_scale_exponent,
                            "reference": self.scale_reference, "lag": self.scale_lag, "start": self.scale_start}
        if self.lead != "own":
            out["lead"] = self.lead
        return out

    @classmethod
    def from_dict(cls, d: dict) -> ErrorModel:
        """Inverse of :meth:`as_dict`; raises ValueError naming the missing or malformed field."""
        if not isinstance(d, dict):
            raise ValueError(f"ErrorModel.from_dict expects a dict, got {type(d).__name__}")
        for key in ("edges", "cov", "counts"):
            if key not in d:
                raise ValueError(f"ErrorModel.from_dict: missing field {key!r}")
        edges = _check_edges(d["edges"], "ErrorModel.edges")
        try:
            cov = np.asarray(d["cov"], dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"ErrorModel.cov: not a numeric (n, 2, 2) array ({exc})") from exc
        counts = d["counts"]
        if not isinstance(counts, list | tuple) or not all(isinstance(c, int | np.integer) for c in counts):
            raise ValueError(f"ErrorModel.counts: expected a list of integers, got {counts!r}")
        tti_var = d.get("tti_var")
        if tti_var is not None:
            try:
                tti_var = np.asarray(tti_var, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"ErrorModel.tti_var: not a numeric (n,) array ({exc})") from exc
        scale = d.get("scale") or {}
        try:
            gamma, gamma_t = float(scale.get("exponent", 0.0)), float(scale.get("tti_exponent", 0.0))
            ref = float(scale.get("reference", 0.0))
            lag, start = int(scale.get("lag", FORECAST_LAG)), int(scale.get("start", FORECAST_START))
        except (AttributeError, TypeError, ValueError) as exc:
            raise ValueError(f"ErrorModel.scale: expected {{exponent, tti_exponent, reference, lag, start}} "
                             f"numbers, got {scale!r}") from exc
        return cls(edges, cov, tuple(counts), tti_var, gamma, ref, gamma_t, lag, start, d.get("lead", "own"))


def _rows(name: str, values, q: int | None = None) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise ValueError(f"{name}: expected shape (Q, 2) or (Q, 3), got {arr.shape}")
    if q is not None and arr.shape[0] != q:
        raise ValueError(f"{name}: {arr.shape[0]} rows, expected {q}")
    return arr[:, :2]


def _rows_of_bin(idx: np.ndarray, n: int, b: int, min_count: int) -> np.ndarray:
    """Rows of bin ``b``, with its nearest bins' rows borrowed until there are ``min_count``."""
    rows, dist = idx == b, 1
    while rows.sum() < min_count and dist < n:
        rows = rows | (idx == b - dist) | (idx == b + dist)
        dist += 1
    return rows


def _out_of_group(rows: np.ndarray, groups: np.ndarray | None):
    """``(scored, fit)`` row masks for out-of-group matching: each group among ``rows`` scored
    against the other groups' rows; ``(rows, rows)`` alone without groups or with one group."""
    present = () if groups is None else np.unique(groups[rows])
    if len(present) < 2:
        yield rows, rows
        return
    for g in present:
        yield rows & (groups == g), rows & (groups != g)


def _bin_covariances(res: np.ndarray, idx: np.ndarray, n: int, min_count: int, floor: float,
                     level: float | None, groups: np.ndarray | None = None) -> np.ndarray:
    """Per-bin second moments ``(n, 2, 2)`` of residuals ``res (R, 2)``, matched to ``level``
    (out of group where ``groups (R,)`` labels the rows), plus the floor."""
    outer = res[:, :, None] * res[:, None, :]  # (R, 2, 2)
    cov = np.empty((n, 2, 2))
    for b in range(n):
        rows = _rows_of_bin(idx, n, b, min_count)
        moment = outer[rows].mean(axis=0)
        if level is not None:
            d2 = np.concatenate([mahalanobis2(np.zeros((int(scored.sum()), 2)),
                                              outer[fit].mean(axis=0) + floor * np.eye(2), res[scored])
                                 for scored, fit in _out_of_group(rows, groups)])
            scale = float(np.nanquantile(d2, level)) if np.isfinite(d2).any() else math.nan
            if scale > 0:  # a degenerate bin (no spread, or no usable distance) keeps its moment
                moment = moment * scale / chi2_quantile_2d(level)
        cov[b] = moment + floor * np.eye(2)
    return cov


def _mean_nll(res: np.ndarray, cov: np.ndarray) -> float:
    """Mean Gaussian negative log-likelihood of residuals ``(R, 2)`` under ``(R, 2, 2)`` (inf: none usable)."""
    nll = gaussian_nll(np.zeros_like(res), cov, res)
    return float(np.nanmean(nll)) if np.isfinite(nll).any() else math.inf


def fit_error_model(points, tti, truth, edges: Sequence[float] = TTI_EDGES, min_count: int = 10,
                    floor: float = 1e-6, level: float | None = MATCHED_LEVEL, truth_tti=None,
                    predicted_tti=None, residual=None, exponents: Sequence[float] = SCALE_EXPONENTS,
                    lag: int = FORECAST_LAG, start: int = FORECAST_START, groups=None,
                    lead: str = "own") -> ErrorModel:
    """Fit an :class:`ErrorModel` to held-out predictions.

    Parameters
    ----------
    points : (Q, 2) or (Q, 3) float
        Predicted impact points, m (only x, y are used).
    tti : (Q,) float
        The rows' leads, s: the predictor's own predicted times to impact, or the EKF-physics
        rollout's (then ``lead="physics"`` and ``predicted_tti`` the predictor's own).
    truth : (Q, 2) or (Q, 3) float
        True impact points, m.
    edges : (n + 1,) float
        Time-to-impact bin edges, s.
    min_count : int
        Fewest rows per bin: a bin with fewer borrows the rows of its nearest bins (both
        neighbours at the same distance together, then the next ones) until it has
        ``min_count`` (all rows if fewer exist).
    floor : float
        Added to every covariance as ``floor * I``, m^2, so that each is positive definite.
    level : float or None
        Each bin's second moment ``S`` is scaled to ``s S`` with ``s`` the ``level`` quantile of
        its rows' ``r^T S^-1 r`` over the chi-square(2) quantile: the ``level`` ellipse then
        holds that share of the bin's rows (None: ``s = 1``).
    truth_tti : (Q,) float, optional
        True times to impact, s: each bin then also keeps the second moment of ``truth_tti -
        predicted_tti`` (over the same rows, those with a finite true time), scaled the same
        way with the chi-square(1) quantile, plus ``floor`` s^2.
    predicted_tti : (Q,) float, optional
        The predicted times whose error is kept, s (default: ``tti``, the times the rows are
        binned by; a blend binned by one member's time passes its own).
    residual : (Q,) float, optional
        The rows' forecast residuals, m (:func:`oipp_est.forecast.query_residuals` with
        ``lag``; NaN: unknown). The covariance is then scaled per row by
        ``clip(e / e_ref)^gamma`` (``e_ref`` the median residual): each bin's moment is taken
        of the residuals divided by the square root of their scale and matched as above, and
        of ``exponents`` the gamma with the least mean Gaussian negative log-likelihood on the
        rows is kept (0 among them: no scale when it fits best).
    lag, start : int
        Samples and earliest start of those forecast residuals (stored in the model).
    groups : (Q,) array, optional
        A label per row, e.g. its object's name. Each bin is then matched *out of group*: its
        scale ``s`` is the ``level`` quantile of every group's distances under the moment of
        the bin's rows of the *other* groups (time residuals the same way), so that the
        ellipses are sized for a group that is not among the fit rows, as an unseen object is
        not (a bin holding one group only is matched within it). The moment itself is still
        that of all the bin's rows.
    lead : str
        What ``tti`` is (:data:`LEADS`), stored in the model for its users.

    Rows with a non-finite point, time or truth are ignored; ValueError when none is left.
    """
    edges = _check_edges(edges, "fit_error_model edges")
    if lead not in LEADS:
        raise ValueError(f"fit_error_model: lead must be one of {LEADS}, got {lead!r}")
    if int(min_count) < 1:
        raise ValueError(f"min_count must be >= 1, got {min_count}")
    if not floor >= 0.0:
        raise ValueError(f"floor must be >= 0, got {floor}")
    if level is not None:
        chi2_quantile_2d(level)  # a level outside (0, 1) is refused here
    pts = _rows("points", points)
    tt = np.asarray(tti, dtype=float).reshape(-1)
    if tt.size != pts.shape[0]:
        raise ValueError(f"tti: {tt.size} values for {pts.shape[0]} points")
    tru = _rows("truth", truth, pts.shape[0])
    ok = np.isfinite(pts).all(axis=1) & np.isfinite(tru).all(axis=1) & np.isfinite(tt)
    if not ok.any():
        raise ValueError(f"fit_error_model: no finite row among {pts.shape[0]} (points, tti, truth)")
    labels = None
    if groups is not None:
        labels = np.asarray(groups).reshape(-1)
        if labels.size != pts.shape[0]:
            raise ValueError(f"groups: {labels.size} labels for {pts.shape[0]} points")
        labels = labels[ok]
    res = tru[ok] - pts[ok]
    idx = _bin_index(edges, tt[ok])
    n = len(edges) - 1
    counts = np.bincount(idx, minlength=n)
    e, median = np.full(len(res), np.nan), 0.0
    if residual is not None:
        e = np.asarray(residual, dtype=float).reshape(-1)
        if e.size != pts.shape[0]:
            raise ValueError(f"residual: {e.size} values for {pts.shape[0]} points")
        e = e[ok]
        known = np.isfinite(e) & (e > 0)
        median = float(np.median(e[known])) if known.any() else 0.0
    trials = [float(g) for g in exponents] if median > 0 else [0.0]
    if any(not (math.isfinite(g) and g >= 0) for g in trials):
        raise ValueError(f"scale exponents must be finite and >= 0, got {list(exponents)}")

    def point_fit(g: float) -> tuple[float, np.ndarray]:
        f = _scale_factor(e, g, median)
        cov = _bin_covariances(res / np.sqrt(f)[:, None], idx, n, int(min_count), floor, level, labels)
        return _mean_nll(res, cov[idx] * f[:, None, None]), cov

    gamma, cov = _least(trials, point_fit)
    t_res = None
    if truth_tti is not None:
        true_t = np.asarray(truth_tti, dtype=float).reshape(-1)
        pred_t = tt if predicted_tti is None else np.asarray(predicted_tti, dtype=float).reshape(-1)
        for name, values in (("truth_tti", true_t), ("predicted_tti", pred_t)):
            if values.size != pts.shape[0]:
                raise ValueError(f"{name}: {values.size} values for {pts.shape[0]} points")
        t_res = true_t[ok] - pred_t[ok]
        if not np.isfinite(t_res).any():
            t_res = None
    gamma_t, t_var = 0.0, None
    if t_res is not None:
        def time_fit(g: float) -> tuple[float, np.ndarray]:
            f = _scale_factor(e, g, median)
            var = _bin_variances(t_res / np.sqrt(f), idx, n, int(min_count), floor, level, labels)
            v = var[idx] * f
            with np.errstate(invalid="ignore"):
                nll = 0.5 * t_res ** 2 / v + 0.5 * np.log(2.0 * math.pi * v)
            return (float(np.nanmean(nll)) if np.isfinite(nll).any() else math.inf), var

        gamma_t, t_var = _least(trials, time_fit)
    ref = median if (gamma > 0 or gamma_t > 0) else 0.0
    return ErrorModel(edges, cov, tuple(int(c) for c in counts), t_var, gamma, ref, gamma_t, int(lag), int(start),
                      lead)


def _least(exponents: Sequence[float], fit) -> tuple[float, np.ndarray]:
    """The exponent whose ``fit(g) -> (nll, value)`` has the least NLL (the first on ties), and its value."""
    best, chosen, value = math.inf, 0.0, None
    for g in exponents:
        nll, v = fit(g)
        if value is None or nll < best - 1e-12:
            best, chosen, value = nll, g, v
    return chosen, value


def _bin_variances(t_res: np.ndarray, idx: np.ndarray, n: int, min_count: int, floor: float,
                   level: float | None, groups: np.ndarray | None = None) -> np.ndarray:
    """Per-bin second moments ``(n,)`` of time residuals (rows of a bin without a finite one
    use all of them), matched to ``level`` with the chi-square(1) quantile (out of group where
    ``groups`` labels the rows), plus the floor."""
    finite = np.isfinite(t_res)
    out = np.empty(n)
    for b in range(n):
        rows = _rows_of_bin(idx, n, b, min_count) & finite
        rows = rows if rows.any() else finite  # no true time in the bin: all of them
        var = float(np.mean(t_res[rows] ** 2))
        if level is not None and var > 0:
            with np.errstate(divide="ignore", invalid="ignore"):
                z = np.concatenate([t_res[scored] ** 2 / np.mean(t_res[fit] ** 2)
                                    for scored, fit in _out_of_group(rows, groups)])
            scale = float(np.nanquantile(z, level)) if np.isfinite(z).any() else math.nan
            if math.isfinite(scale) and scale > 0:  # a degenerate bin keeps its moment
                var *= scale / chi2_quantile_1d(level)
        out[b] = var + floor
    return out


def mahalanobis2(points, cov, truth) -> np.ndarray:
    """Squared Mahalanobis distance ``(Q,)`` of ``truth - point`` (horizontal) under ``cov``.

    ``cov`` is ``(Q, 2, 2)`` or one ``(2, 2)`` for all rows (symmetrised before use). NaN where
    the point, the truth or the covariance is non-finite, or the covariance is not positive
    definite (singular included).
    """
    pts = _rows("points", points)
    tru = _rows("truth", truth, pts.shape[0])
    c = np.asarray(cov, dtype=float)
    if c.shape == (2, 2):
        c = np.broadcast_to(c, (pts.shape[0], 2, 2))
    if c.shape != (pts.shape[0], 2, 2):
        raise ValueError(f"cov: expected shape ({pts.shape[0]}, 2, 2) or (2, 2), got {c.shape}")
    r = tru - pts
    a, d = c[:, 0, 0], c[:, 1, 1]
    b = 0.5 * (c[:, 0, 1] + c[:, 1, 0])
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        det = a * d - b * b
        d2 = (d * r[:, 0] ** 2 - 2.0 * b * r[:, 0] * r[:, 1] + a * r[:, 1] ** 2) / det
    good = np.isfinite(r).all(axis=1) & np.isfinite(c).all(axis=(1, 2)) & (a > 0) & (det > 0) & np.isfinite(d2)
    return np.where(good, d2, np.nan)


def gaussian_nll(points, cov, truth) -> np.ndarray:
    """Negative log-likelihood (nats) of each horizontal ``truth`` under ``N(point, cov)``,
    ``d^2 / 2 + ln det(cov) / 2 + ln(2 pi)`` with ``d^2`` the :func:`mahalanobis2` distance;
    NaN where that is. Lower is better: it rewards ellipses that are both right and tight."""
    d2 = mahalanobis2(points, cov, truth)
    c = np.asarray(cov, dtype=float)
    if c.shape == (2, 2):
        c = np.broadcast_to(c, (d2.size, 2, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        det = c[:, 0, 0] * c[:, 1, 1] - 0.25 * (c[:, 0, 1] + c[:, 1, 0]) ** 2
        return np.where(np.isfinite(d2), 0.5 * d2 + 0.5 * np.log(det) + math.log(2.0 * math.pi), np.nan)


def inside_ellipse(points, cov, truth, level: float = 0.95) -> np.ndarray:
    """Per row ``(Q,)``: 1 where ``mahalanobis2 <= -2 ln(1 - level)``, 0 where it is larger,
    NaN where the distance is."""
    q = chi2_quantile_2d(level)
    d2 = mahalanobis2(points, cov, truth)
    with np.errstate(invalid="ignore"):
        return np.where(np.isfinite(d2), (d2 <= q).astype(float), np.nan)


def coverage(points, cov, truth, level: float = 0.95) -> float:
    """Share of the rows with a finite distance whose ``mahalanobis2 <= -2 ln(1 - level)``
    (:func:`inside_ellipse`); NaN when no row has one."""
    return _share(inside_ellipse(points, cov, truth, level))


def inside_interval(tti, var, truth_tti, level: float = 0.95) -> np.ndarray:
    """Per row ``(Q,)``: 1 where the true time to impact lies in ``tti +- sqrt(q var)`` (``q``
    the chi-square(1) quantile of ``level``: 3.841 for 95 %), 0 outside, NaN where the time,
    the true time or the variance is non-finite or the variance is not positive."""
    tti, var, true_t = (np.asarray(a, dtype=float).reshape(-1) for a in (tti, var, truth_tti))
    if not tti.size == var.size == true_t.size:
        raise ValueError(f"interval_coverage: {tti.size} times, {var.size} variances, {true_t.size} true times")
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(tti) & np.isfinite(var) & (var > 0) & np.isfinite(true_t)
        return np.where(ok, ((true_t - tti) ** 2 <= chi2_quantile_1d(level) * var).astype(float), np.nan)


def interval_coverage(tti, var, truth_tti, level: float = 0.95) -> float:
    """Share of the rows with a finite, positive variance whose true time to impact lies in
    their interval (:func:`inside_interval`); NaN when no row has one."""
    return _share(inside_interval(tti, var, truth_tti, level))


def _share(inside: np.ndarray) -> float:
    """Mean of the finite entries of a 1 / 0 / NaN array; NaN when none is finite."""
    ok = np.isfinite(inside)
    return float(np.mean(inside[ok])) if ok.any() else float("nan")


def sigma_radius(cov) -> np.ndarray:
    """The 1-sigma radius ``sqrt(trace / 2)`` (m) of covariances ``(Q, 2, 2)``; NaN where non-finite."""
    c = np.asarray(cov, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.sqrt(0.5 * (c[..., 0, 0] + c[..., 1, 1]))


def physics_leads(queries: Sequence[Query], plane_height: float, ekf=None, lag: int = FORECAST_LAG,
                  start: int = FORECAST_START) -> tuple[np.ndarray, np.ndarray]:
    """The physics lead and the forecast residual of every query, from one filter run:
    ``(tti (Q,) s, residual (Q,) m)``, the EKF-physics rollout's predicted time to impact
    under ``ekf`` (default ``EKFConfig()``) and :func:`oipp_est.forecast.query_residuals`."""
    from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor
    from oipp_est.ekf import EKFConfig

    batch, residual = PhysicsPredictor(PhysicsConfig(ekf=ekf or EKFConfig())).predict_with_residuals(
        queries, plane_height, lag, start)
    return np.asarray(batch.time_to_impact, dtype=float), residual


class CalibratedPredictor:
    """A Predictor whose covariance comes from an ErrorModel evaluated at each query's lead
    (its own predicted time to impact, or the EKF-physics rollout's for a model with
    ``lead="physics"``) and, for a model that reads it, at the query's forecast residual.

    Points and times to impact (and a predicted path, where the base gives one) are the base
    predictor's; its own covariance, if any, is replaced.

    Parameters
    ----------
    base : Predictor
        The point predictor.
    model : ErrorModel
        Fitted on predictions of ``base`` that it is not scored on.
    name : str, optional
        Predictor name (default: the base's name with ``+cal``).
    ekf : EKFConfig, optional
        Filter of the forecast residuals and of the physics lead (default ``EKFConfig()``,
        the one the residuals of the fit rows are computed with by ``oipp cv``).
    """

    def __init__(self, base: Predictor, model: ErrorModel, name: str | None = None, ekf=None) -> None:
        if not isinstance(model, ErrorModel):
            raise TypeError(f"model must be an ErrorModel, got {type(model).__name__}")
        self.base = base
        self.model = model
        self.name = name or f"{getattr(base, 'name', type(base).__name__)}+cal"
        self.ekf = ekf
        self._physics = self._lead_predictor() if model.lead == "physics" else None

    def _lead_predictor(self):
        """The EKF-physics predictor of the lead: the base itself where it is one on this filter."""
        from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor
        from oipp_est.ekf import EKFConfig

        ekf = self.ekf or EKFConfig()
        if isinstance(self.base, PhysicsPredictor) and self.base.config.ekf == ekf:
            return self.base
        return PhysicsPredictor(PhysicsConfig(ekf=ekf))

    def _residuals(self, queries: Sequence[Query]) -> np.ndarray | None:
        if not self.model.scaled:
            return None
        return query_residuals(queries, self.ekf, self.model.scale_lag, self.model.scale_start)

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """The base's points and times, the model's covariance and time variance at each lead."""
        model, residual, phys = self.model, None, None
        if self._physics is not None:
            phys, residual = self._physics.predict_with_residuals(queries, plane_height, model.scale_lag,
                                                                  model.scale_start)
            batch = phys if self._physics is self.base else self.base.predict_many(queries, plane_height)
        elif model.scaled:
            batch, residual = answers_with_residuals(self.base, queries, plane_height, self.ekf,
                                                     model.scale_lag, model.scale_start)
        else:
            batch = self.base.predict_many(queries, plane_height)
        tti = np.asarray(batch.time_to_impact, dtype=float)
        lead = tti if phys is None else np.asarray(phys.time_to_impact, dtype=float)
        residual = residual if model.scaled else None
        return ImpactBatch(batch.points, tti, model.covariance(lead, residual).reshape(-1, 2, 2),
                           model.time_variance(lead, residual))

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """The base's estimate of one query with the model's covariance and time variance."""
        est = self.base.predict(obs, end, plane_height)
        lead_est = est if self._physics is None else self._physics.predict(obs, end, plane_height)
        lead = np.array([lead_est.time_to_impact])
        residual = self._residuals([(obs, end)])
        var = self.model.time_variance(lead, residual)
        return replace(est, cov=self.model.covariance(lead, residual)[0],
                       tti_var=None if var is None else float(var[0]))
