"""Impact error (IE) against steps to impact k, per object and pooled, with Wilcoxon tests.

For every test throw and every k the query is the history up to sample ``end = j - k``,
``j`` the index of the first sample at or below the plane (:mod:`oipp_est.impact`; truth
positions where the throw has them, measurements otherwise), kept only when at least
``history`` samples are observed. IE is the horizontal distance between the predicted and
the true impact point, m. EKF observations are computed once per throw and every predictor
answers all queries in one ``predict_many`` call. Predictors are compared per k by the
paired Wilcoxon signed-rank test (``scipy.stats.wilcoxon``) on the same queries.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import wilcoxon

from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.impact import trajectory_impact
from oipp_est.types import Predictor, Query, Trajectory

DEFAULT_KS = (1, 2, 3, *range(5, 81, 5))
"""Steps to impact of the IE curve."""

TABLE_KS = (60, 30, 10)
"""Steps to impact of the summary table."""


@dataclass(frozen=True)
class EvalConfig:
    """Settings of an IE evaluation."""

    plane_height: float
    """Catching plane height h, m."""
    ks: tuple[int, ...] = DEFAULT_KS
    """Steps to impact evaluated."""
    history: int = 15
    """Fewest observed samples of a query."""
    alpha: float = 0.05
    """Significance level of the Wilcoxon tests."""


@dataclass(frozen=True)
class QuerySet:
    """All queries of an evaluation with their ground truth.

    Attributes
    ----------
    queries : list of Query
    truth : (Q, 3) float
        True impact points, m.
    k : (Q,) int
        Steps to impact.
    obj : (Q,) str
        Object names.
    group : (Q,) str
        ``"seen"`` or ``"unseen"``.
    """

    queries: list[Query]
    truth: np.ndarray
    k: np.ndarray
    obj: np.ndarray
    group: np.ndarray


def build_queries(groups: Mapping[str, Sequence[Trajectory]], config: EvalConfig,
                  ekf: EKFConfig | None = None) -> QuerySet:
    """Filter every throw once and make its queries for each k in ``config.ks``."""
    queries, truth, ks, objs, grp = [], [], [], [], []
    for group, trajs in groups.items():
        trajs = list(trajs)
        for tr, obs in zip(trajs, observe_many(trajs, ekf), strict=True):
            imp = trajectory_impact(tr, config.plane_height, truth=tr.has_truth)
            if imp is None:
                continue
            for k in config.ks:
                end = imp.index - k
                if config.history - 1 <= end < tr.n:
                    queries.append((obs, end))
                    truth.append(imp.point)
                    ks.append(k)
                    objs.append(tr.object_name)
                    grp.append(group)
    return QuerySet(queries, np.array(truth).reshape(-1, 3), np.array(ks, dtype=int), np.array(objs, dtype=str),
                    np.array(grp, dtype=str))


def impact_errors(predictor: Predictor, qs: QuerySet, plane_height: float) -> np.ndarray:
    """Horizontal impact error (Q,) m of one predictor on all queries (NaN where it gave none)."""
    batch = predictor.predict_many(qs.queries, plane_height)
    return np.linalg.norm(batch.points[:, :2] - qs.truth[:, :2], axis=1)


def _mean_by_k(err: np.ndarray, k: np.ndarray, mask: np.ndarray, ks: Sequence[int]) -> dict[str, float]:
    out = {}
    for kk in ks:
        sel = mask & (k == kk)
        if sel.any():
            out[str(kk)] = float(np.nanmean(err[sel]))
    return out


def summarise(errors: Mapping[str, np.ndarray], qs: QuerySet, config: EvalConfig) -> dict:
    """The result dictionary (written as JSON by ``oipp evaluate``).

    Returns
    -------
    dict
        ``{"plane_height", "ks", "predictors": {name: {"seen": {k: ie}, "unseen": {k: ie},
        "objects": {obj: {k: ie}}, "failed": int}}, "counts": {group: {k: n}},
        "wilcoxon": {group: {"a|b": {k: p}}}, "best_significant": {group: {k: name}}}``.
    """
    res: dict = {"plane_height": config.plane_height, "ks": list(config.ks), "predictors": {}}
    groups = [g for g in ("seen", "unseen") if (qs.group == g).any()]
    everywhere = np.ones(qs.k.size, dtype=bool)
    for name, err in errors.items():
        entry = {g: _mean_by_k(err, qs.k, qs.group == g, config.ks) for g in ("seen", "unseen")}
        entry["all"] = _mean_by_k(err, qs.k, everywhere, config.ks)
        entry["objects"] = {o: _mean_by_k(err, qs.k, qs.obj == o, config.ks) for o in dict.fromkeys(qs.obj)}
        entry["failed"] = int(np.isnan(err).sum())
        res["predictors"][name] = entry
    res["counts"] = {g: {str(kk): int(((qs.group == g) & (qs.k == kk)).sum()) for kk in config.ks} for g in groups}
    res["wilcoxon"], res["best_significant"] = {}, {}
    for g in groups:
        tests: dict[str, dict[str, float]] = {}
        best: dict[str, str] = {}
        for kk in config.ks:
            sel = (qs.group == g) & (qs.k == kk)
            if not sel.any():
                continue
            pvals = {}
            for a, b in itertools.combinations(errors, 2):
                ea, eb = errors[a][sel], errors[b][sel]
                ok = np.isfinite(ea) & np.isfinite(eb)
                diff = ea[ok] - eb[ok]
                p = float(wilcoxon(ea[ok], eb[ok]).pvalue) if ok.sum() >= 2 and np.any(diff != 0) else 1.0
                pvals[(a, b)] = pvals[(b, a)] = p
                tests.setdefault(f"{a}|{b}", {})[str(kk)] = p
            means = {n: float(np.nanmean(errors[n][sel])) for n in errors}
            leader = min(means, key=means.get)
            if len(errors) > 1 and all(pvals[(leader, o)] < config.alpha for o in errors if o != leader):
                best[str(kk)] = leader
        res["wilcoxon"][g], res["best_significant"][g] = tests, best
    return res


def evaluate(predictors: Mapping[str, Predictor], groups: Mapping[str, Sequence[Trajectory]],
             config: EvalConfig, ekf: EKFConfig | None = None) -> dict:
    """Build the queries, run every predictor once over all of them, summarise."""
    qs = build_queries(groups, config, ekf)
    if not qs.queries:
        raise ValueError("no evaluation queries: no test throw crosses the plane with enough history")
    errors = {name: impact_errors(p, qs, config.plane_height) for name, p in predictors.items()}
    return summarise(errors, qs, config)


def table(result: dict, ks: Sequence[int] = TABLE_KS) -> str:
    """A Markdown table of mean IE (m) at ``ks`` for seen and unseen objects."""
    groups = [g for g in ("seen", "unseen") if g in result["counts"]]
    head = "| predictor | " + " | ".join(f"{g} k={k}" for g in groups for k in ks) + " |"
    lines = [head, "|" + " --- |" * (1 + len(groups) * len(ks))]
    for name, entry in result["predictors"].items():
        cells = []
        for g in groups:
            for k in ks:
                v = entry[g].get(str(k))
                star = "*" if result["best_significant"].get(g, {}).get(str(k)) == name else ""
                cells.append("n/a" if v is None else f"{v:.3f}{star}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(result: dict, path: str) -> None:
    """IE against k, one panel per group, like the paper's Fig. 4; a star marks the k where
    the best predictor is better than every other one (Wilcoxon p < alpha)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = [g for g in ("seen", "unseen") if g in result["counts"]]
    fig, axes = plt.subplots(1, len(groups), figsize=(6 * len(groups), 4), squeeze=False)
    for ax, g in zip(axes[0], groups, strict=True):
        for i, (name, entry) in enumerate(result["predictors"].items()):
            color = f"C{i}"
            ks = sorted(int(k) for k in entry[g])
            ax.plot(ks, [entry[g][str(k)] for k in ks], "-o", ms=3, color=color, label=name)
            sig = [k for k in ks if result["best_significant"][g].get(str(k)) == name]
            ax.plot(sig, [entry[g][str(k)] for k in sig], "*", ms=11, color=color, ls="none")
        ax.set_xlabel("steps to impact k")
        ax.set_ylabel("impact error (m)")
        ax.set_yscale("log")
        ax.invert_xaxis()
        ax.set_title(f"{g} objects (plane z = {result['plane_height']} m; * Wilcoxon p < 0.05)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
