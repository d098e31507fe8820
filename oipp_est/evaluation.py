"""Impact error (IE) against steps to impact k, per object and pooled, with Wilcoxon tests,
and the coverage of calibrated uncertainty ellipses.

For every test throw and every k the query is the history up to sample ``end = j - k``,
``j`` the index of the first sample at or below the plane (:mod:`oipp_est.impact`; truth
positions where the throw has them, measurements otherwise), kept only when at least
``history`` samples are observed. IE is the horizontal distance between the predicted and
the true impact point, m. EKF observations are computed once per throw and every predictor
answers all queries in one ``predict_many`` call (or one per slice of whole throws,
:func:`predict_all`, whose slices may run as tasks of an executor). Predictors are compared per k by the
paired Wilcoxon signed-rank test (``scipy.stats.wilcoxon``) on the same queries.

Coverage: given calibration queries (:func:`validation_queries`: the seen objects' validation
throws, queried exactly like the test throws), each predictor gets an
:class:`oipp_est.calibration.ErrorModel` fitted on its own validation predictions (binned by
each query's physics lead, :attr:`EvalConfig.calibration_lead`; scaled by
the queries' forecast residuals, :mod:`oipp_est.forecast`, where that fits them better; matched
within the validation objects for queries of those objects, out of object for queries of
others, :func:`calibrate`), and the share of test queries inside the 95 % ellipse of that
covariance is reported per group and per band of k (:data:`K_BANDS`); where the predictor
gives a covariance of its own, that one's coverage too. The time to impact's 95 % interval
is scored the same way, from the error model's time variance (fitted on the validation
queries' true times) and from the predictor's own where it gives one.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.stats import wilcoxon

from oipp_est.calibration import (
    ErrorModel,
    coverage,
    fit_error_model,
    gaussian_nll,
    interval_coverage,
    physics_leads,
    sigma_radius,
)
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.forecast import query_residuals
from oipp_est.impact import trajectory_impact
from oipp_est.types import LEADS, Dataset, ImpactBatch, Predictor, Query, Split, Trajectory

DEFAULT_KS = (1, 2, 3, *range(5, 81, 5))
"""Steps to impact of the IE curve."""

TABLE_KS = (60, 30, 10)
"""Steps to impact of the summary table."""

K_BANDS = (("1-10", 1, 10), ("11-30", 11, 30), ("31-60", 31, 60), ("61-80", 61, 80))
"""Bands of steps to impact (name, lowest k, highest k, inclusive) of the coverage report."""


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
    level: float = 0.95
    """Probability level of the coverage ellipses."""
    calibration_lead: str = "physics"
    """What the fitted error models are binned by (:data:`oipp_est.types.LEADS`): the EKF-physics
    rollout's predicted time to impact of each query, or the predictor's own."""

    def __post_init__(self) -> None:
        if self.calibration_lead not in LEADS:
            raise ValueError(f"EvalConfig.calibration_lead must be one of {LEADS}, got {self.calibration_lead!r}")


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
    throw : (Q,) str or None
        Label (``object#throw.copy``) of the throw each query comes from.
    truth_tti : (Q,) float or None
        True time from each query's last sample to the impact, s.
    """

    queries: list[Query]
    truth: np.ndarray
    k: np.ndarray
    obj: np.ndarray
    group: np.ndarray
    throw: np.ndarray | None = None
    truth_tti: np.ndarray | None = None


def build_queries(groups: Mapping[str, Sequence[Trajectory]], config: EvalConfig,
                  ekf: EKFConfig | None = None) -> QuerySet:
    """Filter every throw once and make its queries for each k in ``config.ks``."""
    queries, truth, ks, objs, grp, throws, ttis = [], [], [], [], [], [], []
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
                    throws.append(tr.label)
                    ttis.append(imp.time - tr.t[end])
    return QuerySet(queries, np.array(truth).reshape(-1, 3), np.array(ks, dtype=int), np.array(objs, dtype=str),
                    np.array(grp, dtype=str), np.array(throws, dtype=str), np.array(ttis, dtype=float))


def validation_queries(ds: Dataset, split: Split, config: EvalConfig, ekf: EKFConfig | None = None) -> QuerySet:
    """Queries of the seen objects' validation throws (group ``"val"``), made like the test
    queries (same ks, same history rule); empty when the split has no validation throw."""
    from oipp_est.data.split import subset

    val = list(subset(ds, split, "val", "seen"))
    return build_queries({"val": val} if val else {}, config, ekf)


def predict_queries(predictor: Predictor, qs: QuerySet, plane_height: float) -> ImpactBatch:
    """One ``predict_many`` call over all queries (an empty batch for no query)."""
    if not qs.queries:
        return ImpactBatch(np.zeros((0, 3)), np.zeros(0))
    return predictor.predict_many(qs.queries, plane_height)


def batch_errors(batch: ImpactBatch, qs: QuerySet) -> np.ndarray:
    """Horizontal impact error (Q,) m of a batch answering ``qs`` (NaN where it gave none)."""
    return np.linalg.norm(np.asarray(batch.points)[:, :2] - qs.truth[:, :2], axis=1)


def impact_errors(predictor: Predictor, qs: QuerySet, plane_height: float) -> np.ndarray:
    """Horizontal impact error (Q,) m of one predictor on all queries (NaN where it gave none)."""
    return batch_errors(predict_queries(predictor, qs, plane_height), qs)


def k_band(k: np.ndarray) -> np.ndarray:
    """The :data:`K_BANDS` name of each k (``""`` outside every band)."""
    k = np.asarray(k)
    out = np.full(k.shape, "", dtype=object)
    for name, lo, hi in K_BANDS:
        out[(k >= lo) & (k <= hi)] = name
    return out.astype(str)


def _finite_or_none(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _per_band(k: np.ndarray, mask: np.ndarray, score,
              spread) -> tuple[dict[str, float | None], dict[str, float | None]]:
    """``score(sel)`` and the mean of the finite ``spread(sel)`` per band of k among ``mask``
    (only bands with queries; None where not finite)."""
    bands = k_band(k)
    score_out: dict[str, float | None] = {}
    spread_out: dict[str, float | None] = {}
    for name, _, _ in K_BANDS:
        sel = mask & (bands == name)
        if not sel.any():
            continue
        score_out[name] = _finite_or_none(score(sel))
        with np.errstate(invalid="ignore"):
            values = spread(sel)
        spread_out[name] = _finite_or_none(np.nanmean(values)) if np.isfinite(values).any() else None
    return score_out, spread_out


def band_coverage(points: np.ndarray, cov: np.ndarray, truth: np.ndarray, k: np.ndarray, mask: np.ndarray,
                  level: float = 0.95) -> tuple[dict[str, float | None], dict[str, float | None]]:
    """Coverage of the ``level`` ellipse and mean 1-sigma radius (m) per band of k among ``mask``.

    Only bands with queries appear; a band whose covariances are all unusable gets None.
    """
    return _per_band(k, mask, lambda sel: coverage(points[sel], cov[sel], truth[sel], level),
                     lambda sel: sigma_radius(cov[sel]))


def band_nll(points: np.ndarray, cov: np.ndarray, truth: np.ndarray, k: np.ndarray,
             mask: np.ndarray) -> dict[str, float | None]:
    """Mean Gaussian negative log-likelihood (nats, :func:`oipp_est.calibration.gaussian_nll`)
    of the true impact points per band of k among ``mask`` (as :func:`band_coverage`)."""
    nll = gaussian_nll(points, cov, truth)
    return _per_band(k, mask, lambda sel: np.nanmean(nll[sel]) if np.isfinite(nll[sel]).any() else np.nan,
                     lambda sel: nll[sel])[0]


def band_tti_coverage(tti: np.ndarray, var: np.ndarray, truth_tti: np.ndarray, k: np.ndarray, mask: np.ndarray,
                      level: float = 0.95) -> tuple[dict[str, float | None], dict[str, float | None]]:
    """Coverage of the time to impact's ``level`` interval and its mean standard deviation (s)
    per band of k among ``mask`` (as :func:`band_coverage`)."""
    return _per_band(k, mask, lambda sel: interval_coverage(tti[sel], var[sel], truth_tti[sel], level),
                     lambda sel: np.sqrt(var[sel]))


def coverage_summary(batch: ImpactBatch, qs: QuerySet, cov: np.ndarray | None = None,
                     tti_var: np.ndarray | None = None, level: float = 0.95) -> dict:
    """Coverage entries of one predictor on ``qs`` per group and band of k.

    Returns ``{"coverage", "sigma"}`` of the calibrated covariance ``cov (Q, 2, 2)`` m^2 (only
    with one), ``{"tti_coverage", "tti_sigma"}`` of the calibrated time variance ``tti_var (Q,)``
    s^2 (only with one and true times), and the same with ``_native`` for the batch's own
    covariance and time variance where it has them, each ``{group: {band: value}}``.
    """
    out: dict = {}
    groups = list(dict.fromkeys(qs.group.tolist()))
    points = np.asarray(batch.points, dtype=float)
    covs = {}
    if cov is not None:
        covs[""] = np.asarray(cov, dtype=float).reshape(-1, 2, 2)
    if batch.cov is not None:
        covs["_native"] = np.asarray(batch.cov, dtype=float).reshape(-1, 2, 2)
    for suffix, c in covs.items():
        cov_g, sig_g = {}, {}
        for g in groups:
            cov_g[g], sig_g[g] = band_coverage(points, c, qs.truth, qs.k, qs.group == g, level)
        out["coverage" + suffix], out["sigma" + suffix] = cov_g, sig_g
    if qs.truth_tti is None:
        return out
    tti = np.asarray(batch.time_to_impact, dtype=float)
    variances = {}
    if tti_var is not None:
        variances[""] = np.asarray(tti_var, dtype=float)
    if batch.tti_var is not None:
        variances["_native"] = np.asarray(batch.tti_var, dtype=float)
    for suffix, var in variances.items():
        cov_g, sd_g = {}, {}
        for g in groups:
            cov_g[g], sd_g[g] = band_tti_coverage(tti, var, qs.truth_tti, qs.k, qs.group == g, level)
        out["tti_coverage" + suffix], out["tti_sigma" + suffix] = cov_g, sd_g
    return out


def calibrate(answers: ImpactBatch, calibration: QuerySet, residual: np.ndarray | None = None,
              lead: np.ndarray | None = None) -> tuple[ErrorModel, ErrorModel]:
    """Two error models of one predictor's ``answers`` to the ``calibration`` queries: matched
    within the calibration's objects (for queries of those objects) and out of object (for
    queries of any other object; :func:`oipp_est.calibration.fit_error_model` ``groups``).
    ``residual`` (Q,) m: the calibration queries' forecast residuals; ``lead`` (Q,) s: their
    physics lead (:func:`oipp_est.calibration.physics_leads`; None: the models are binned by
    the answers' own times). ValueError without a finite answer."""
    own = answers.time_to_impact
    fit = dict(truth_tti=calibration.truth_tti, residual=residual, predicted_tti=own,
               lead="own" if lead is None else "physics")
    at = own if lead is None else lead
    return (fit_error_model(answers.points, at, calibration.truth, **fit),
            fit_error_model(answers.points, at, calibration.truth, groups=calibration.obj, **fit))


def calibrated_uncertainty(models: tuple[ErrorModel, ErrorModel], batch: ImpactBatch, qs: QuerySet,
                           fit_objects, residual: np.ndarray | None = None,
                           lead: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Covariance ``(Q, 2, 2)`` and time variance ``(Q,)`` (None without true times in the
    fit) of ``batch`` from :func:`calibrate`'s models: the within-object one for the queries
    of ``fit_objects``, the out-of-object one for the others; read at the queries' physics
    ``lead`` (Q,) s where the models were fitted with one, else at the batch's own times."""
    tti = np.asarray(batch.time_to_impact if lead is None else lead, dtype=float)
    foreign = ~np.isin(qs.obj, np.asarray(list(fit_objects), dtype=str))
    res = np.full(tti.shape, np.nan) if residual is None else np.asarray(residual, dtype=float)
    cov = np.empty((tti.size, 2, 2))
    var = None if models[0].tti_var is None else np.empty(tti.size)
    for model, rows in zip(models, (~foreign, foreign), strict=True):
        if rows.any():
            cov[rows] = model.covariance(tti[rows], res[rows])
            if var is not None:
                var[rows] = model.time_variance(tti[rows], res[rows])
    return cov, var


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


def throw_slices(qs: QuerySet, throws_per_task: int = 0) -> list[slice]:
    """The queries of ``qs`` cut into consecutive slices of ``throws_per_task`` whole throws each
    (0: one slice of all; none for no query). A throw's queries share one observation and are
    consecutive (:func:`build_queries`), so a slice never splits a throw."""
    n = len(qs.queries)
    if n == 0:
        return []
    if throws_per_task <= 0:
        return [slice(0, n)]
    firsts = [0] + [i for i in range(1, n) if qs.queries[i][0] is not qs.queries[i - 1][0]]
    bounds = firsts[::throws_per_task] + [n]
    return [slice(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]


def _predict_chunk(predictor: Predictor, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
    """One ``predict_many`` call (module level so a worker process can run it)."""
    return predictor.predict_many(list(queries), plane_height)


def concat_batches(parts: Sequence[ImpactBatch]) -> ImpactBatch:
    """Consecutive batches as one, in order (a covariance or time variance only where every part has one)."""
    if len(parts) == 1:
        return parts[0]
    cov = None if any(b.cov is None for b in parts) else np.concatenate([np.asarray(b.cov) for b in parts])
    tti_var = None if any(b.tti_var is None for b in parts) else np.concatenate([np.asarray(b.tti_var) for b in parts])
    return ImpactBatch(np.concatenate([np.asarray(b.points) for b in parts]),
                       np.concatenate([np.asarray(b.time_to_impact) for b in parts]), cov, tti_var)


def predict_all(predictors: Mapping[str, Predictor], sets: Mapping[str, QuerySet], plane_height: float,
                executor=None, throws_per_task: int = 0, progress: bool = False) -> dict[str, dict[str, ImpactBatch]]:
    """Every predictor's answers to every query set: ``{set: {name: ImpactBatch}}``.

    Each predictor answers each slice of :func:`throw_slices` in one ``predict_many`` call; the
    slices are concatenated in order, so the answers depend on ``throws_per_task`` (in the last
    bits, for predictors whose arithmetic depends on the batch) but never on ``executor``. With an
    ``executor`` (``oipp_ctrl.parallel``'s: ``submit(fn, *args, task=...) -> Future`` and
    ``put(obj)``) the slices are its tasks, each predictor and each slice of queries put once;
    without, they run here one after the other.
    """
    slices = {key: throw_slices(qs, throws_per_task) for key, qs in sets.items()}
    out: dict[str, dict[str, list]] = {key: {name: [None] * len(slices[key]) for name in predictors} for key in sets}
    if executor is None:
        for key, qs in sets.items():
            for name, predictor in predictors.items():
                for j, sl in enumerate(slices[key]):
                    out[key][name][j] = _predict_chunk(predictor, qs.queries[sl], plane_height)
    else:
        from concurrent.futures import as_completed

        from oipp_est.progress import progress as progress_bar

        refs = {name: executor.put(p) for name, p in predictors.items()}
        futures = {}
        for key, qs in sets.items():
            for j, sl in enumerate(slices[key]):
                chunk = executor.put(qs.queries[sl])
                for name in predictors:
                    fut = executor.submit(_predict_chunk, refs[name], chunk, plane_height,
                                          task={"predictor": name, "queries": key,
                                                "slice": f"{sl.start}-{sl.stop - 1}"})
                    futures[fut] = (key, name, j)
        with progress_bar(total=len(futures), desc="predict", unit="task", enabled=progress) as bar:
            for fut in as_completed(futures):
                key, name, j = futures[fut]
                out[key][name][j] = fut.result()
                bar.update(1)
    empty = ImpactBatch(np.zeros((0, 3)), np.zeros(0))
    return {key: {name: concat_batches(parts) if parts else empty for name, parts in by_name.items()}
            for key, by_name in out.items()}


def evaluate(predictors: Mapping[str, Predictor], groups: Mapping[str, Sequence[Trajectory]],
             config: EvalConfig, ekf: EKFConfig | None = None, calibration: QuerySet | None = None, *,
             executor=None, throws_per_task: int = 0, progress: bool = False) -> dict:
    """Build the queries, run every predictor once over all of them, summarise.

    With ``calibration`` (e.g. :func:`validation_queries`) every predictor also answers those
    queries, two :class:`~oipp_est.calibration.ErrorModel` are fitted on its answers
    (:func:`calibrate`: for the calibration's objects and for any other) and
    ``result["predictors"][name]`` gets ``"coverage"`` and ``"sigma"`` per group and band of k
    (:func:`coverage_summary`), ``"error_model"`` and ``"error_model_unseen"`` (their
    ``as_dict``) and, where the predictor gives a covariance, ``"coverage_native"`` and
    ``"sigma_native"``. Without calibration queries only the native entries appear.

    ``executor`` and ``throws_per_task`` are :func:`predict_all`'s: the predictions are its
    tasks (per predictor and slice of throws); the result does not depend on the executor.
    """
    qs = build_queries(groups, config, ekf)
    if not qs.queries:
        raise ValueError("no evaluation queries: no test throw crosses the plane with enough history")
    sets = {"test": qs}
    if calibration is not None and calibration.queries:
        sets["calibration"] = calibration
    answers = predict_all(predictors, sets, config.plane_height, executor, throws_per_task, progress)
    batches = answers["test"]
    errors = {name: batch_errors(b, qs) for name, b in batches.items()}
    res = summarise(errors, qs, config)
    residual = cal_residual = lead = cal_lead = None
    if "calibration" in answers and config.calibration_lead == "physics":
        lead, residual = physics_leads(qs.queries, config.plane_height, ekf)
        cal_lead, cal_residual = physics_leads(calibration.queries, config.plane_height, ekf)
    elif "calibration" in answers:
        residual, cal_residual = query_residuals(qs.queries, ekf), query_residuals(calibration.queries, ekf)
    for name, batch in batches.items():
        entry = res["predictors"][name]
        cov = var = None
        if "calibration" in answers:
            try:
                models = calibrate(answers["calibration"][name], calibration, cal_residual, cal_lead)
            except ValueError:  # no finite validation answer: nothing to calibrate with
                models = None
            if models is not None:
                cov, var = calibrated_uncertainty(models, batch, qs, calibration.obj, residual, lead)
                entry["error_model"], entry["error_model_unseen"] = (m.as_dict() for m in models)
        entry.update(coverage_summary(batch, qs, cov, var, config.level))
    res["coverage_level"] = config.level
    res["calibration_queries"] = 0 if calibration is None else len(calibration.queries)
    return res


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


def coverage_table(result: dict) -> str:
    """A Markdown table of the ellipse coverage per group and band of k: ``calibrated / native``
    per cell (``-`` where missing); empty string when no predictor has any coverage."""
    groups = [g for g in ("seen", "unseen") if g in result["counts"]]
    bands = [name for name, _, _ in K_BANDS
             if any(name in e.get(key, {}).get(g, {}) for e in result["predictors"].values()
                    for key in ("coverage", "coverage_native") for g in groups)]
    if not bands:
        return ""
    level = result.get("coverage_level", 0.95)
    head = "| predictor | " + " | ".join(f"{g} k {b}" for g in groups for b in bands) + " |"
    lines = [f"Coverage of the {100 * level:g} % ellipse (calibrated on seen validation throws / "
             "the predictor's own covariance):", "", head, "|" + " --- |" * (1 + len(groups) * len(bands))]
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    for name, entry in result["predictors"].items():
        cells = [f"{fmt(entry.get('coverage', {}).get(g, {}).get(b))} / "
                 f"{fmt(entry.get('coverage_native', {}).get(g, {}).get(b))}" for g in groups for b in bands]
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
