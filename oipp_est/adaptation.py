"""Few-shot object adaptation: a per-object correction of any predictor, learned from the object's landed throws.

On objects no model was trained on, most of a predictor's early error is the object's own:
an object that curves to one side does so on every throw (on the real recordings'
leave-objects-out folds, EKF-physics at k = 60 errs by 0.30 m on average, and by 0.16 m once
each object's mean error in the throw's frame is taken off). A robot that has watched a few
throws of a new object land knows that error. This module learns it, one landed throw at a time,
with a random-effects model per bin ``b`` of the lead (the predictor's own time to impact, s;
:data:`oipp_est.calibration.TTI_EDGES`). A query's error ``e = [along, cross, time]`` (m, m, s;
``along`` the horizontal velocity's direction at the query, ``cross`` 90 degrees to its left,
``time`` the true minus the predicted time to impact) is

.. math::

    e = \\beta_o + \\eta_j + \\zeta, \\qquad \\beta_o \\sim N(0, T_b), \\quad
    \\bar e_j = \\beta_o + \\eta_j, \\; \\eta_j \\sim N(0, S_b),

the object's bias ``beta``, the throw's deviation ``eta`` (``bar e_j`` the throw's mean error
in the bin) and the query's ``zeta``. After ``n`` landed throws of the object the posterior of
its bias is

.. math::

    C_b = (T_b^{-1} + n S_b^{-1})^{-1}, \\qquad m_b = C_b S_b^{-1} \\sum_j \\bar e_j ,

so the correction is nil before the first throw and grows with the evidence, fastest where
objects differ much and throws little (early), least where they do not (late). The corrected
answer adds ``m`` at the query's lead (interpolated linearly between the bins' mean leads and
zero at a zero lead, where no error is left) to the point (in the query's frame) and the time;
its covariance is ``(V_b + C_b)`` scaled per bin (``V_b`` the spread of queries about their
object's bias), the point block turned into the world frame.

:class:`AdaptationPrior` (``T``, ``S``, ``V`` and the scales) is fitted on the answers of
objects other than the ones it adapts to (:func:`fit_adaptation_prior`); its scales are matched
out of object: each fit object is replayed throw by throw (:func:`replay`) under the prior of
the others, and the ellipse and interval are scaled so that ``level`` of those replayed
residuals fall inside. :class:`ObjectMemory` is the per-object record a robot keeps between
throws. This is a different protocol from leave-objects-out: the corrected predictor has seen
earlier throws of the object land.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from oipp_est.calibration import (
    MATCHED_LEVEL,
    TTI_EDGES,
    _bin_index,
    _check_edges,
    chi2_quantile_1d,
    chi2_quantile_2d,
    mahalanobis2,
)
from oipp_est.drift import track_frame

ERROR_DIM = 3
"""Components of an adaptation error: along-track (m), cross-track to the left (m), time to impact (s)."""

MIN_OBJECTS = 2
"""Fewest objects with answers in a lead bin for it to get its own matrices (else the nearest bin's)."""

MIN_QUERIES = 10
"""Fewest fit queries in a lead bin for it to get its own matrices and scales (else the nearest bin's)."""

_JITTER = 1e-10
"""Added to the diagonal of every fitted matrix, so that each is invertible."""


def track_errors(points, tti, truth, truth_tti, frame: np.ndarray) -> np.ndarray:
    """Errors ``(Q, 3)`` = [along, cross, time]: ``truth - point`` in each query's frame and ``truth_tti - tti``.

    Parameters
    ----------
    points, truth : (Q, >=2) float
        Predicted and true impact points, m (x, y read).
    tti, truth_tti : (Q,) float
        Predicted and true times to impact, s.
    frame : (Q, 2, 2) float
        :func:`oipp_est.drift.track_frame` of the queries.
    """
    d = np.asarray(truth, dtype=float)[:, :2] - np.asarray(points, dtype=float)[:, :2]
    xy = np.einsum("qij,qi->qj", frame, d)
    return np.column_stack([xy, np.asarray(truth_tti, dtype=float) - np.asarray(tti, dtype=float)])


def throw_numbers(labels: Sequence[str]) -> np.ndarray:
    """Recording order ``(Q,)`` float of throw labels ``object#throw.copy`` (``12.0`` for ``ball#12.0``).

    Raises ValueError naming the first label that is not of that form.
    """
    out = np.empty(len(labels))
    for i, label in enumerate(labels):
        try:
            out[i] = float(str(label).rsplit("#", 1)[1])
        except (IndexError, ValueError):
            raise ValueError(f"throw label {i} ({label!r}) is not of the form object#throw.copy") from None
    return out


def _psd(m: np.ndarray) -> np.ndarray:
    """The nearest positive semi-definite matrix (eigenvalues clipped at zero) plus jitter."""
    w, q = np.linalg.eigh(0.5 * (m + m.T))
    return (q * np.maximum(w, 0.0)) @ q.T + _JITTER * np.eye(len(m))


@dataclass(frozen=True)
class AdaptationPrior:
    """How object biases, throws and queries spread, per lead bin (see module docstring).

    Attributes
    ----------
    edges : (B+1,) float
        Lead bin edges, s.
    centres : (B,) float
        Mean lead of the fit queries per bin, s (where the posterior mean is anchored).
    counts : (B,) int
        Fit queries of each bin's own matrices; 0 for a bin with too few (``MIN_QUERIES``, or
        answers of fewer than ``MIN_OBJECTS`` objects), which borrows the nearest bin's matrices
        and scales and is left out of the interpolation of the posterior mean.
    between, within, query : (B, 3, 3) float
        ``T`` (object biases), ``S`` (throw means about their object's bias) and ``V`` (queries
        about their object's bias), in [m, m, s] units squared.
    point_scale, time_scale : (B,) float
        Factors on the point covariance and the time variance, matched out of object.
    level : float
        Coverage the scales were matched to.
    """

    edges: tuple[float, ...]
    centres: np.ndarray
    counts: np.ndarray
    between: np.ndarray
    within: np.ndarray
    query: np.ndarray
    point_scale: np.ndarray
    time_scale: np.ndarray
    level: float = MATCHED_LEVEL

    @property
    def n_bins(self) -> int:
        return len(self.edges) - 1

    def posterior(self, throw_means: Sequence[dict[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Posterior of an object's bias from the bin means of its landed throws.

        Parameters
        ----------
        throw_means : sequence of {bin: (3,) float}
            One dict per landed throw: its mean error in each bin it had queries in.

        Returns
        -------
        mean : (B, 3) float
        cov : (B, 3, 3) float
        n : (B,) int
            Throws that informed each bin.
        """
        mean = np.zeros((self.n_bins, ERROR_DIM))
        cov = self.between.copy()
        n = np.zeros(self.n_bins, dtype=int)
        for b in range(self.n_bins):
            seen = [m[b] for m in throw_means if b in m]
            n[b] = len(seen)
            if not seen:
                continue
            s_inv = np.linalg.inv(self.within[b])
            cov[b] = np.linalg.inv(np.linalg.inv(self.between[b]) + n[b] * s_inv)
            mean[b] = cov[b] @ s_inv @ np.sum(seen, axis=0)
        return mean, cov, n

    def apply(self, points, tti, frame: np.ndarray, mean: np.ndarray, cov: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Answers corrected by an object's posterior.

        Parameters
        ----------
        points : (Q, 2 or 3) float
            The predictor's points, m.
        tti : (Q,) float
            Its times to impact, s: the lead of each query.
        frame : (Q, 2, 2) float
            :func:`oipp_est.drift.track_frame` of the queries.
        mean, cov : (B, 3) and (B, 3, 3), or (Q, B, 3) and (Q, B, 3, 3) float
            The posterior (:meth:`posterior`), one for all queries or one per query (:func:`replay`).

        Returns
        -------
        points : (Q, 2 or 3) float
            Corrected points (a third column is kept as given).
        tti : (Q,) float
            Corrected times to impact, s.
        point_cov : (Q, 2, 2) float
            Covariance of the corrected points in the world frame, m^2 (NaN where ``tti`` is).
        tti_var : (Q,) float
            Variance of the corrected times, s^2 (NaN where ``tti`` is).
        """
        points = np.array(points, dtype=float)
        tti = np.asarray(tti, dtype=float)
        q = len(tti)
        mean = np.broadcast_to(mean, (q, self.n_bins, ERROR_DIM))
        cov = np.broadcast_to(cov, (q, self.n_bins, ERROR_DIM, ERROR_DIM))
        known = np.isfinite(tti)
        shift = np.where(known[:, None], self.shift(tti, mean), 0.0)
        points[:, :2] += np.einsum("qij,qj->qi", frame, shift[:, :2])
        b = _bin_index(self.edges, tti)
        total = self.query[b] + cov[np.arange(q), b]
        point_cov = frame @ total[:, :2, :2] @ frame.transpose(0, 2, 1) * self.point_scale[b, None, None]
        point_cov[~known] = np.nan
        tti_var = np.where(known, total[:, 2, 2] * self.time_scale[b], np.nan)
        return points, tti + shift[:, 2], point_cov, tti_var

    def shift(self, lead: np.ndarray, mean: np.ndarray) -> np.ndarray:
        """Posterior means ``(Q, B, 3)`` read at each query's lead ``(Q,)`` s: linear between the
        mean leads of the bins with fit queries, zero at a zero lead, the last one's beyond its
        centre; ``(Q, 3)``."""
        lead = np.clip(np.nan_to_num(np.asarray(lead, dtype=float), nan=0.0), 0.0, None)
        used = np.flatnonzero(self.counts > 0)
        anchors = np.concatenate([[0.0], self.centres[used]])
        values = np.concatenate([np.zeros((len(lead), 1, ERROR_DIM)), mean[:, used]], axis=1)
        x = np.minimum(lead, anchors[-1])
        i = np.clip(np.searchsorted(anchors, x, side="right") - 1, 0, len(used) - 1)
        width = anchors[i + 1] - anchors[i]
        w = np.where(width > 0, (x - anchors[i]) / np.where(width > 0, width, 1.0), 1.0)[:, None]
        rows = np.arange(len(lead))
        return values[rows, i] * (1.0 - w) + values[rows, i + 1] * w

    def as_dict(self) -> dict:
        """Plain lists (strict JSON: an infinite edge is the string ``"inf"``)."""
        return {"edges": [e if math.isfinite(e) else "inf" for e in self.edges], "centres": self.centres.tolist(),
                "counts": self.counts.tolist(), "between": self.between.tolist(),
                "within": self.within.tolist(), "query": self.query.tolist(),
                "point_scale": self.point_scale.tolist(), "time_scale": self.time_scale.tolist(), "level": self.level}

    @classmethod
    def from_dict(cls, d: dict) -> AdaptationPrior:
        """Inverse of :meth:`as_dict`; ValueError naming the missing or malformed field."""
        if not isinstance(d, dict):
            raise ValueError(f"AdaptationPrior.from_dict expects a dict, got {type(d).__name__}")
        for key in ("edges", "centres", "counts", "between", "within", "query", "point_scale", "time_scale"):
            if key not in d:
                raise ValueError(f"AdaptationPrior.from_dict: missing field {key!r}")
        edges = _check_edges(d["edges"], "AdaptationPrior.edges")
        n = len(edges) - 1
        shapes = {"centres": (n,), "counts": (n,), "between": (n, 3, 3), "within": (n, 3, 3), "query": (n, 3, 3),
                  "point_scale": (n,), "time_scale": (n,)}
        arrays = {}
        for key, shape in shapes.items():
            try:
                a = np.asarray(d[key], dtype=float)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"AdaptationPrior.{key}: not numeric ({exc})") from exc
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise ValueError(f"AdaptationPrior.{key}: expected finite values of shape {shape}, got {a.shape}")
            arrays[key] = a
        counts = arrays["counts"]
        if (counts < 0).any() or (counts != np.round(counts)).any() or not (counts > 0).any():
            raise ValueError(f"AdaptationPrior.counts: expected counts >= 0, one at least > 0, got {counts.tolist()}")
        arrays["counts"] = counts.astype(int)
        return cls(edges, level=float(d.get("level", MATCHED_LEVEL)), **arrays)


class ObjectMemory:
    """The landed throws of each object a catcher has seen, as the bin means the prior reads.

    Parameters
    ----------
    prior : AdaptationPrior
    window : int
        Keep only the latest ``window`` throws per object (0: all).
    """

    def __init__(self, prior: AdaptationPrior, window: int = 0) -> None:
        if int(window) < 0:
            raise ValueError(f"ObjectMemory.window must be >= 0, got {window}")
        self.prior = prior
        self.window = int(window)
        self._throws: dict[str, list[dict[int, np.ndarray]]] = {}

    def n_throws(self, obj: str) -> int:
        """Landed throws of ``obj`` in memory."""
        return len(self._throws.get(obj, ()))

    @property
    def objects(self) -> dict[str, int]:
        """Landed throws in memory per object, sorted by name."""
        return {o: len(ts) for o, ts in sorted(self._throws.items())}

    def throw_means(self, obj: str) -> list[dict[int, np.ndarray]]:
        """``obj``'s landed throws in memory, oldest first: each its mean error ``(3,)`` per lead bin
        it had queries in."""
        return [dict(m) for m in self._throws.get(obj, ())]

    def record(self, obj: str, errors: np.ndarray, lead: np.ndarray) -> None:
        """Add one landed throw of ``obj``: its queries' :func:`track_errors` ``(Q, 3)`` and leads ``(Q,)`` s.

        Rows with a non-finite error or lead are left out; a throw with none adds nothing.
        """
        errors = np.asarray(errors, dtype=float).reshape(-1, ERROR_DIM)
        lead = np.asarray(lead, dtype=float).reshape(-1)
        if len(errors) != len(lead):
            raise ValueError(f"ObjectMemory.record: {len(errors)} errors but {len(lead)} leads")
        ok = np.isfinite(errors).all(axis=1) & np.isfinite(lead)
        if not ok.any():
            return
        b = _bin_index(self.prior.edges, lead[ok])
        means = {int(i): errors[ok][b == i].mean(axis=0) for i in np.unique(b)}
        throws = self._throws.setdefault(obj, [])
        throws.append(means)
        if self.window and len(throws) > self.window:
            del throws[: len(throws) - self.window]

    def record_answers(self, obj: str, points: np.ndarray, tti: np.ndarray, velocity: np.ndarray,
                       landed: np.ndarray, to_landed: np.ndarray) -> None:
        """:meth:`record` one landed throw of ``obj`` from its answers: predicted points ``(Q, >=2)``
        m and times to impact ``(Q,)`` s, the filter's velocities at the answers ``(Q, 3)`` m/s
        (their track frames), the point measured at the plane (shaped like one of ``points``) m,
        and the time from each answer to that crossing ``(Q,)`` s."""
        points = np.asarray(points, dtype=float)
        errors = track_errors(points, tti, np.broadcast_to(landed, points.shape), to_landed, track_frame(velocity))
        self.record(obj, errors, tti)

    def posterior(self, obj: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`AdaptationPrior.posterior` of ``obj``'s throws in memory (the prior for a new object)."""
        return self.prior.posterior(self._throws.get(obj, ()))

    def as_dict(self) -> dict:
        """The prior, the window and every object's throws as plain lists (strict JSON)."""
        throws = {o: [{str(b): m.tolist() for b, m in t.items()} for t in ts] for o, ts in self._throws.items()}
        return {"prior": self.prior.as_dict(), "window": self.window, "throws": throws}

    @classmethod
    def from_dict(cls, d: dict) -> ObjectMemory:
        """Inverse of :meth:`as_dict`; ValueError naming the malformed field (object, throw, bin)."""
        if not isinstance(d, dict) or not {"prior", "throws"} <= set(d):
            raise ValueError("ObjectMemory.from_dict: expected a dict with 'prior' and 'throws'")
        window = d.get("window", 0)
        if not isinstance(window, int) or window < 0:
            raise ValueError(f"ObjectMemory.window: expected an integer >= 0, got {window!r}")
        memory = cls(AdaptationPrior.from_dict(d["prior"]), window)
        if not isinstance(d["throws"], dict):
            raise ValueError("ObjectMemory.throws: expected {object: [throw, ...]}")
        for obj, throws in d["throws"].items():
            kept = []
            for i, t in enumerate(throws if isinstance(throws, list) else [None]):
                where = f"ObjectMemory.throws[{obj!r}][{i}]"
                if not isinstance(t, dict) or not t:
                    raise ValueError(f"{where}: expected {{bin: [along, cross, time]}}")
                means = {}
                for b, m in t.items():
                    try:
                        b_i, m_a = int(b), np.asarray(m, dtype=float)
                    except (TypeError, ValueError):
                        raise ValueError(f"{where}[{b!r}]: not a bin index and three numbers") from None
                    if not 0 <= b_i < memory.prior.n_bins or m_a.shape != (ERROR_DIM,) or not np.isfinite(m_a).all():
                        raise ValueError(f"{where}[{b!r}]: expected a bin below {memory.prior.n_bins} and three "
                                         f"finite numbers, got {m!r}")
                    means[b_i] = m_a
                kept.append(means)
            memory._throws[str(obj)] = kept[-memory.window:] if memory.window else kept
        return memory


def _groups(obj: np.ndarray, throw: np.ndarray) -> list[tuple[str, list[np.ndarray]]]:
    """Per object (sorted), the row indices of each of its throws in throw order."""
    out = []
    for o in sorted(set(obj.tolist())):
        rows = np.flatnonzero(obj == o)
        order = sorted(set(throw[rows].tolist()))
        out.append((o, [rows[throw[rows] == t] for t in order]))
    return out


def replay(prior: AdaptationPrior, errors: np.ndarray, lead: np.ndarray, obj: Sequence[str], throw: Sequence,
           window: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each query's posterior when its throw was thrown: every object's throws in ``throw`` order,
    each answered with the memory of the earlier ones and then recorded.

    Parameters
    ----------
    errors : (Q, 3) float
        :func:`track_errors` of the queries.
    lead : (Q,) float
        Their leads, s.
    obj : (Q,) str
        Object of each query.
    throw : (Q,) sortable
        Throw of each query (its position in the object's sequence: e.g. the throw number).
    window : int
        :class:`ObjectMemory` window.

    Returns
    -------
    mean : (Q, B, 3), cov : (Q, B, 3, 3) float
        The posterior every query's throw had.
    n : (Q,) int
        Landed throws of its object before it.
    """
    errors, lead = np.asarray(errors, dtype=float), np.asarray(lead, dtype=float)
    obj, throw = np.asarray(obj), np.asarray(throw)
    q, nb = len(errors), prior.n_bins
    mean, cov = np.zeros((q, nb, ERROR_DIM)), np.zeros((q, nb, ERROR_DIM, ERROR_DIM))
    n = np.zeros(q, dtype=int)
    for o, throws in _groups(obj, throw):
        memory = ObjectMemory(prior, window)
        for rows in throws:
            m, c, _ = memory.posterior(o)
            mean[rows], cov[rows], n[rows] = m, c, memory.n_throws(o)
            memory.record(o, errors[rows], lead[rows])
    return mean, cov, n


def _moments(errors: np.ndarray, bins: np.ndarray, obj: np.ndarray, throw: np.ndarray, b: int):
    """``(T, S, V)`` of bin ``b`` by the method of moments, or None with fewer than ``MIN_QUERIES``
    rows or ``MIN_OBJECTS`` objects."""
    if np.sum(bins == b) < MIN_QUERIES:
        return None
    biases, inv_n = [], []
    s_sum, s_dof, v_sum, v_dof = np.zeros((3, 3)), 0, np.zeros((3, 3)), 0
    for o in sorted(set(obj[bins == b].tolist())):
        rows = np.flatnonzero((bins == b) & (obj == o))
        ids = sorted(set(throw[rows].tolist()))
        means = np.array([errors[rows[throw[rows] == t]].mean(axis=0) for t in ids])
        bias = means.mean(axis=0)
        biases.append(bias)
        inv_n.append(1.0 / len(ids))
        s_sum += (means - bias).T @ (means - bias)
        s_dof += len(ids) - 1
        v_sum += (errors[rows] - bias).T @ (errors[rows] - bias)
        v_dof += len(rows) - 1
    if len(biases) < MIN_OBJECTS:
        return None
    biases = np.array(biases)
    within = s_sum / max(s_dof, 1)
    between = biases.T @ biases / len(biases) - within * float(np.mean(inv_n))
    return _psd(between), _psd(within), _psd(v_sum / max(v_dof, 1))


def _lender(own: Sequence[int], b: int) -> int:
    """The bin among ``own`` nearest to ``b`` (the lower one on a tie)."""
    return min(own, key=lambda h: (abs(h - b), h))


def _fit_moments(errors, lead, obj, throw, edges) -> AdaptationPrior:
    """The prior's matrices and centres (scales 1)."""
    n = len(edges) - 1
    bins = _bin_index(edges, lead)
    fitted = [_moments(errors, bins, obj, throw, b) for b in range(n)]
    have = [b for b in range(n) if fitted[b] is not None]
    if not have:
        raise ValueError(f"fit_adaptation_prior: no lead bin has {MIN_QUERIES} answers from {MIN_OBJECTS} objects")
    mats = [fitted[_lender(have, b)] for b in range(n)]
    counts = np.array([int(np.sum(bins == b)) if fitted[b] is not None else 0 for b in range(n)])
    finite_edges = np.array([e if np.isfinite(e) else edges[-2] + 1.0 for e in edges])
    mids = 0.5 * (finite_edges[:-1] + finite_edges[1:])
    centres = np.array([float(np.mean(lead[bins == b])) if counts[b] else mids[b] for b in range(n)])
    between, within, query = (np.array([m[i] for m in mats]) for i in range(3))
    return AdaptationPrior(tuple(edges), centres, counts, between, within, query, np.ones(n), np.ones(n))


def fit_adaptation_prior(errors, lead, obj, throw, edges: Sequence[float] = TTI_EDGES,
                         level: float | None = MATCHED_LEVEL, window: int = 0) -> AdaptationPrior:
    """Fit :class:`AdaptationPrior` on the answers of several objects' throws.

    Parameters
    ----------
    errors : (Q, 3) float
        :func:`track_errors` of the queries (rows with a non-finite value are left out).
    lead : (Q,) float
        The predictor's time to impact at each query, s.
    obj : (Q,) str
        Object of each query (at least ``MIN_OBJECTS`` distinct ones per bin).
    throw : (Q,) sortable
        Throw of each query, in each object's throw order.
    edges : sequence of float
        Lead bin edges, s.
    level : float or None
        Coverage the point ellipses and time intervals are matched to out of object (each
        object replayed under the prior of the others); None keeps the Gaussian scales.
    window : int
        :class:`ObjectMemory` window of the replay.
    """
    errors = np.asarray(errors, dtype=float).reshape(-1, ERROR_DIM)
    lead, obj, throw = np.asarray(lead, dtype=float), np.asarray(obj), np.asarray(throw)
    if not (len(lead) == len(obj) == len(throw) == len(errors)):
        raise ValueError("fit_adaptation_prior: errors, lead, obj and throw need one row per query")
    ok = np.isfinite(errors).all(axis=1) & np.isfinite(lead)
    errors, lead, obj, throw = errors[ok], lead[ok], obj[ok], throw[ok]
    edges = _check_edges(edges, "fit_adaptation_prior edges")
    prior = _fit_moments(errors, lead, obj, throw, edges)
    if level is None:
        return prior
    d2p, d2t = np.full(len(lead), np.nan), np.full(len(lead), np.nan)
    for o in sorted(set(obj.tolist())):
        mine = obj == o
        if len(set(obj[~mine].tolist())) < MIN_OBJECTS:
            continue
        others = _fit_moments(errors[~mine], lead[~mine], obj[~mine], throw[~mine], edges)
        mean, cov, _ = replay(others, errors[mine], lead[mine], obj[mine], throw[mine], window)
        # the replayed answers in the track frame itself (points at the origin, unit scales)
        frame = np.broadcast_to(np.eye(2), (int(mine.sum()), 2, 2))
        shift, tti, point_cov, tti_var = others.apply(np.zeros((int(mine.sum()), 2)), lead[mine], frame, mean, cov)
        d2p[mine] = mahalanobis2(shift, point_cov, errors[mine, :2])
        d2t[mine] = (lead[mine] + errors[mine, 2] - tti) ** 2 / tti_var
    own = [int(b) for b in np.flatnonzero(prior.counts > 0)]
    lender = np.array([_lender(own, b) for b in range(prior.n_bins)])[_bin_index(edges, lead)]
    point_scale, time_scale = np.ones(prior.n_bins), np.ones(prior.n_bins)
    for b in own:  # a bin's scale from the rows its matrices describe (its own and its borrowers')
        p, t = d2p[(lender == b) & np.isfinite(d2p)], d2t[(lender == b) & np.isfinite(d2t)]
        if len(p):
            point_scale[b] = max(float(np.quantile(p, level)) / chi2_quantile_2d(level), _JITTER)
            time_scale[b] = max(float(np.quantile(t, level)) / chi2_quantile_1d(level), _JITTER)
    borrowed = [_lender(own, b) for b in range(prior.n_bins)]
    point_scale, time_scale = point_scale[borrowed], time_scale[borrowed]
    return AdaptationPrior(prior.edges, prior.centres, prior.counts, prior.between, prior.within, prior.query,
                           point_scale, time_scale, float(level))
