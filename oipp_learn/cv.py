"""Leave-objects-out cross-validation: folds of whole objects, per-fold training with reuse,
bootstrap confidence intervals and cross-fitted calibration.

Folds: the dataset's objects sorted by name are permuted by a generator seeded with ``seed``
and dealt round-robin to ``K`` folds (:func:`make_folds`), so every object is unseen in
exactly one fold. Fold ``f``'s split (:func:`fold_split`) makes its objects unseen and all the
others seen, and splits each seen object's throws 80/10/10 by
:func:`oipp_est.data.split.make_split` (a per-object seeded shuffle).

Training (:func:`train_fold_model`): a fold's checkpoint that already exists is reused when
its stored split, training config, seed and model are the fold's; anything else raises
:class:`FoldMismatchError` (a checkpoint of another split is never reused silently).

Intervals (:func:`bootstrap_ci`): the percentile bootstrap of the mean over throws (at one k
each throw gives one query, so resampling queries resamples throws), seeded.

Cross-fitting (:func:`cross_fit_error_models`): the error model scoring fold ``f`` is fitted
on the unseen-object predictions of the *other* folds only, so a calibration never sees the
objects it is scored on. The few-shot adaptation (:func:`cross_fit_adaptation`,
:mod:`oipp_est.adaptation`) is cross-fitted the same way: fold ``f``'s prior comes from the other
folds' answers, and each of its objects is replayed throw by throw in recording order.

The module imports no torch at import time; training imports :mod:`oipp_learn.train` when called.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from oipp_est.adaptation import AdaptationPrior, fit_adaptation_prior, replay, track_errors
from oipp_est.calibration import TTI_EDGES, ErrorModel, fit_error_model
from oipp_est.drift import track_frame
from oipp_est.evaluation import K_BANDS
from oipp_est.types import Dataset, Split

DEFAULT_RESAMPLES = 2000
"""Bootstrap resamples of a confidence interval."""


class FoldMismatchError(ValueError):
    """A fold checkpoint on disk that belongs to another split, config, seed or model."""


def make_folds(objects: Sequence[str], folds: int, seed: int = 0) -> list[tuple[str, ...]]:
    """Deal whole objects to ``folds`` folds.

    The distinct names sorted alphabetically are permuted by ``np.random.default_rng(seed)``
    and dealt round-robin (fold sizes differ by at most one); each fold's names are returned
    sorted. Raises ValueError unless ``2 <= folds <= number of objects``.
    """
    names = sorted(set(objects))
    folds = int(folds)
    if folds < 2 or folds > len(names):
        raise ValueError(f"--folds must be between 2 and the number of objects ({len(names)}), got {folds}")
    order = np.random.default_rng(seed).permutation(len(names))
    return [tuple(sorted(names[i] for i in order[f::folds])) for f in range(folds)]


def fold_split(ds: Dataset, unseen: Sequence[str], seed: int = 0) -> Split:
    """The split of one fold: ``unseen`` held out whole, every other object seen (sorted)."""
    unseen = tuple(sorted(unseen))
    seen = tuple(sorted(o for o in ds.objects if o not in unseen))
    from oipp_est.data.split import make_split

    return make_split(ds, seen, unseen, seed=seed)


def fold_checkpoint(out_dir: str | Path, fold: int, name: str) -> Path:
    """Where fold ``fold``'s model ``name`` lives: ``OUT_DIR/fold<f>/<name>.pt``."""
    return Path(out_dir) / f"fold{fold}" / f"{name}.pt"


def check_checkpoint(path: str | Path, split: Split, cfg=None, seed: int | None = None,
                     model: str | None = None, filter_config=None) -> bool:
    """Whether ``path`` is a reusable checkpoint of this fold (False when it does not exist).

    Raises
    ------
    FoldMismatchError
        When the file exists but its stored split differs from ``split`` (or, where given, its
        training config from ``cfg``, its seed from ``seed``, its model from ``model``, the
        filter its training states came from from ``filter_config``, an ``EKFConfig``).
    oipp_est.types.CheckpointError
        When the file is not a readable checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        return False
    from oipp_learn.checkpoint import filter_config_of, load_checkpoint
    from oipp_learn.train import fields_read_by, split_to_dict, stored_config

    _, _, payload = load_checkpoint(path)
    hint = "delete it (or choose another --out-dir) to train this fold afresh"
    if payload.get("split") != split_to_dict(split):
        stored = payload.get("split") or {}
        raise FoldMismatchError(f"{path}: checkpoint of another split (unseen {stored.get('unseen')}, "
                                f"this fold's unseen {list(split.unseen)}, or other throw ids); {hint}")
    if model is not None and payload.get("model") != model:
        raise FoldMismatchError(f"{path}: checkpoint holds model {payload.get('model')!r}, expected {model!r}; {hint}")
    if cfg is not None:
        stored_model = payload.get("model", "")
        theirs = fields_read_by(stored_config(payload.get("train_config")), stored_model)
        ours = cfg.read_by(stored_model)
        if theirs != ours:
            diff = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
            raise FoldMismatchError(f"{path}: checkpoint trained with another config (differs in {diff}); {hint}")
    if seed is not None and payload.get("seed") != seed:
        raise FoldMismatchError(f"{path}: checkpoint trained with seed {payload.get('seed')}, expected {seed}; {hint}")
    if filter_config is not None and (stored := filter_config_of(payload, path)) != filter_config:
        raise FoldMismatchError(f"{path}: checkpoint trained on the states of another filter ({stored!r}), "
                                f"expected {filter_config!r}; {hint}")
    return True


def train_fold_model(data_fn, split: Split, name: str, cfg, out: str | Path, seed: int = 0,
                     progress: bool = True, expect_model: str | None = None, filter_config=None) -> dict:
    """Train ``name`` for one fold, or reuse its checkpoint (see :func:`check_checkpoint`).

    Parameters
    ----------
    data_fn : callable
        Returns the fold's :class:`oipp_learn.train.PreparedData` (called only when training
        is needed, so that a fully trained fold prepares no data).
    split : Split
        The fold's split (checked against a stored checkpoint).
    name : str
        Model name handed to :func:`oipp_learn.train.train_model`.
    cfg : TrainConfig
    out : path
        Checkpoint to write or reuse.
    seed : int
        Training seed.
    expect_model : str, optional
        Model name stored in the checkpoint (default ``name``; an alias stores its target).
    filter_config : EKFConfig, optional
        The filter of the fold's training states (checked against a stored checkpoint).

    Returns
    -------
    dict
        ``{"path", "reused", "summary"}`` (summary None when reused).
    """
    out = Path(out)
    if check_checkpoint(out, split, cfg, seed, expect_model or name, filter_config):
        return {"path": str(out), "reused": True, "summary": None}
    from oipp_learn.train import train_model

    out = Path(out)
    # an interrupted run (its resume state, or a fusion's member runs) is continued, not started again
    started = out.with_name(out.name + ".state.pt").exists() or out.with_name(out.stem + ".members").exists()
    summary = train_model(data_fn(), name, cfg, out, seed=seed, resume=started, progress=progress)
    return {"path": str(out), "reused": False, "summary": summary}


def _check_bootstrap(level: float, resamples: int) -> None:
    """ValueError unless ``0 < level < 1`` and ``resamples >= 1``."""
    if not 0.0 < level < 1.0 or resamples < 1:
        raise ValueError(f"bootstrap needs 0 < level < 1 and resamples >= 1, got {level}, {resamples}")


def bootstrap_ci(values, level: float = 0.95, resamples: int = DEFAULT_RESAMPLES,
                 seed: int | Sequence[int] = 0) -> dict:
    """Mean of the finite ``values`` with its percentile-bootstrap interval.

    Returns ``{"mean", "lo", "hi", "n"}`` (NaN bounds for fewer than 2 values, all NaN for none).
    """
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "n": 0}
    mean = float(v.mean())
    if n < 2:
        return {"mean": mean, "lo": float("nan"), "hi": float("nan"), "n": n}
    _check_bootstrap(level, resamples)
    rng = np.random.default_rng(seed)
    means = np.empty(resamples)
    step = max(1, 4_000_000 // n)  # bound the index array
    for lo in range(0, resamples, step):
        m = min(step, resamples - lo)
        means[lo:lo + m] = v[rng.integers(0, n, (m, n))].mean(axis=1)
    tail = 0.5 * (1.0 - level)
    lo_q, hi_q = np.quantile(means, [tail, 1.0 - tail])
    return {"mean": mean, "lo": float(min(lo_q, mean)), "hi": float(max(hi_q, mean)), "n": n}


def coverage_by_object_ci(inside: np.ndarray, k: np.ndarray, obj: np.ndarray,
                          bands: Sequence[tuple[str, int, int]] = K_BANDS, level: float = 0.95,
                          resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> dict:
    """Per band of k, the share of queries inside their region with a bootstrap interval over *objects*.

    ``inside (Q,)`` is 1 / 0 for a query inside / outside its ellipse (or interval) and NaN
    where it has none. The share is pooled over the band's queries; the interval resamples
    whole objects (as many as there are, with replacement) and pools again, so that it shows
    how much the share could move with other objects of the same kind, the unit the coverage
    of an unseen object varies by. Returns ``{band: {"mean", "lo", "hi", "objects"}}`` for
    the bands with a usable query (NaN bounds with one object); generators seeded by
    ``(seed, band index)``.
    """
    inside, k, obj = np.asarray(inside, dtype=float), np.asarray(k), np.asarray(obj)
    _check_bootstrap(level, resamples)
    out = {}
    for b, (name, lo, hi) in enumerate(bands):
        sel = (k >= lo) & (k <= hi) & np.isfinite(inside)
        names = np.unique(obj[sel])
        if not names.size:
            continue
        hits = np.array([inside[sel & (obj == o)].sum() for o in names])
        n = np.array([(sel & (obj == o)).sum() for o in names], dtype=float)
        mean = float(hits.sum() / n.sum())
        lo_q = hi_q = float("nan")
        if names.size > 1:
            pick = np.random.default_rng([seed, b]).integers(0, names.size, (resamples, names.size))
            shares = hits[pick].sum(axis=1) / n[pick].sum(axis=1)
            tail = 0.5 * (1.0 - level)
            lo_q, hi_q = (float(v) for v in np.quantile(shares, [tail, 1.0 - tail]))
        out[name] = {"mean": mean, "lo": lo_q, "hi": hi_q, "objects": int(names.size)}
    return out


def ie_by_k(err: np.ndarray, k: np.ndarray, ks: Sequence[int], mask: np.ndarray | None = None,
            level: float = 0.95, resamples: int = DEFAULT_RESAMPLES, seed: int = 0, tag: str = "") -> dict:
    """``{str(k): bootstrap_ci(err at k)}`` for the ks with queries among ``mask``.

    The generator of each k is seeded by ``(seed, k, crc32(tag))``: the same resamples for every
    predictor with the same number of finite errors.
    """
    mask = np.ones(k.shape, dtype=bool) if mask is None else mask
    out = {}
    for kk in ks:
        sel = mask & (k == kk)
        if sel.any():
            out[str(kk)] = bootstrap_ci(err[sel], level, resamples, [seed, int(kk), zlib.crc32(tag.encode())])
    return out


def cross_fit_error_models(points: np.ndarray, tti: np.ndarray, truth: np.ndarray, fold: np.ndarray,
                           edges: Sequence[float] = TTI_EDGES, min_count: int = 10,
                           truth_tti: np.ndarray | None = None,
                           residual: np.ndarray | None = None,
                           groups: np.ndarray | None = None, predicted_tti: np.ndarray | None = None,
                           lead: str = "own") -> dict[int, ErrorModel]:
    """One :class:`ErrorModel` per fold, each fitted on the rows of the *other* folds only (with
    their true times to impact, when given, for the time variance, their forecast residuals,
    when given, for the covariance's per-throw scale, and their labels ``groups (Q,)``, e.g.
    the objects, when given, for out-of-group matching).

    ``tti (Q,)`` is the rows' lead, s (``lead``, :data:`oipp_est.types.LEADS`); with the
    physics lead, ``predicted_tti (Q,)`` gives the predictor's own times, whose error the time
    variance describes (:func:`oipp_est.calibration.fit_error_model`).

    A fold whose other folds have no finite row gets no model (missing key).
    """
    fold = np.asarray(fold)
    models: dict[int, ErrorModel] = {}
    for f in np.unique(fold):
        other = fold != f
        true_t = None if truth_tti is None else np.asarray(truth_tti)[other]
        res = None if residual is None else np.asarray(residual)[other]
        labels = None if groups is None else np.asarray(groups)[other]
        own = None if predicted_tti is None else np.asarray(predicted_tti)[other]
        try:
            models[int(f)] = fit_error_model(points[other], tti[other], truth[other], edges, min_count,
                                             truth_tti=true_t, residual=res, groups=labels, predicted_tti=own,
                                             lead=lead)
        except ValueError:
            continue
    return models


def _from_own_fold(models: Mapping[int, ErrorModel], tti: np.ndarray, fold: np.ndarray, shape: tuple[int, ...],
                   read, residual: np.ndarray | None = None) -> np.ndarray:
    """``read(model, tti, residual)`` of each row's own fold's model on that fold's rows,
    ``(Q, *shape)`` (NaN without a model or where ``read`` gives None); ``residual`` (Q,) m, the
    rows' forecast residuals, or None."""
    tti = np.asarray(tti, dtype=float)
    fold = np.asarray(fold)
    res = None if residual is None else np.asarray(residual, dtype=float)
    out = np.full((tti.size, *shape), np.nan)
    for f, model in models.items():
        sel = fold == f
        if sel.any() and (value := read(model, tti[sel], None if res is None else res[sel])) is not None:
            out[sel] = value
    return out


def cross_fitted_covariance(models: Mapping[int, ErrorModel], tti: np.ndarray, fold: np.ndarray,
                            residual: np.ndarray | None = None) -> np.ndarray:
    """Covariance ``(Q, 2, 2)`` of each row from its own fold's model (NaN without a model),
    scaled by the rows' forecast residuals where the model reads them."""
    return _from_own_fold(models, tti, fold, (2, 2), ErrorModel.covariance, residual)


def cross_fitted_time_variance(models: Mapping[int, ErrorModel], tti: np.ndarray, fold: np.ndarray,
                               residual: np.ndarray | None = None) -> np.ndarray:
    """Time-to-impact variance ``(Q,)`` s^2 of each row from its own fold's model (NaN without
    a model or one fitted without true times), scaled by the rows' forecast residuals where
    the model reads them."""
    return _from_own_fold(models, tti, fold, (), ErrorModel.time_variance, residual)


def adaptation_prior(points: np.ndarray, tti: np.ndarray, truth: np.ndarray, truth_tti: np.ndarray,
                     velocity: np.ndarray, obj: np.ndarray, throw: np.ndarray, window: int = 0) -> AdaptationPrior:
    """:func:`oipp_est.adaptation.fit_adaptation_prior` of one predictor's answers (arguments as
    :func:`cross_fit_adaptation`'s), the predictor's time to impact as the lead."""
    errors = track_errors(points, tti, truth, truth_tti, track_frame(velocity))
    return fit_adaptation_prior(errors, tti, obj, throw, window=window)


def cross_fit_adaptation(points: np.ndarray, tti: np.ndarray, truth: np.ndarray, truth_tti: np.ndarray,
                         velocity: np.ndarray, fold: np.ndarray, obj: np.ndarray, throw: np.ndarray,
                         window: int = 0) -> tuple[dict[int, AdaptationPrior], dict[str, np.ndarray]]:
    """Few-shot adaptation of one predictor's cv answers, cross-fitted by fold.

    Fold ``f``'s :class:`~oipp_est.adaptation.AdaptationPrior` is fitted on the other folds'
    answers; every object of fold ``f`` is then replayed in ``throw`` order, each throw answered
    with the memory of the earlier ones (:func:`oipp_est.adaptation.replay`). A fold whose others
    hold fewer than two objects keeps its answers (and gets no covariance).

    Parameters
    ----------
    points, truth : (Q, 3) float
        Predicted and true impact points, m.
    tti, truth_tti : (Q,) float
        Predicted and true times to impact, s (the predicted one is the lead).
    velocity : (Q, >=2) float
        Velocity at each query, m/s (its horizontal direction sets the query's frame).
    fold, obj, throw : (Q,)
        Fold, object and recording order (:func:`oipp_est.adaptation.throw_numbers`) of each query.
    window : int
        Landed throws remembered per object (0: all).

    Returns
    -------
    priors : {fold: AdaptationPrior}
    adapted : dict
        ``points (Q, 3)``, ``tti (Q,)``, ``cov (Q, 2, 2)``, ``tti_var (Q,)`` and ``n (Q,)``: the
        corrected answers, their covariance and time variance, and the landed throws of the
        query's object before its throw; ``plain_points (Q, 3)``: the answers as given;
        ``posterior_mean (Q, B, 3)`` and ``posterior_cov (Q, B, 3, 3)``: the posterior of its
        throw (zero and NaN in a fold without a prior).
    """
    frame = track_frame(velocity)
    errors = track_errors(points, tti, truth, truth_tti, frame)
    out = {"points": np.array(points, dtype=float), "plain_points": np.array(points, dtype=float),
           "tti": np.array(tti, dtype=float),
           "cov": np.full((len(tti), 2, 2), np.nan), "tti_var": np.full(len(tti), np.nan),
           "n": np.zeros(len(tti), dtype=int)}
    n_bins = len(TTI_EDGES) - 1
    out["posterior_mean"] = np.zeros((len(tti), n_bins, 3))
    out["posterior_cov"] = np.full((len(tti), n_bins, 3, 3), np.nan)
    priors = {}
    for f in sorted(set(fold.tolist())):
        fit, mine = fold != f, fold == f
        if len(set(obj[fit].tolist())) < 2:
            continue
        prior = priors[int(f)] = fit_adaptation_prior(errors[fit], tti[fit], obj[fit], throw[fit], window=window)
        mean, cov, n = replay(prior, errors[mine], tti[mine], obj[mine], throw[mine], window)
        p, t, c, v = prior.apply(points[mine], tti[mine], frame[mine], mean, cov)
        out["points"][mine], out["tti"][mine], out["cov"][mine], out["tti_var"][mine], out["n"][mine] = p, t, c, v, n
        out["posterior_mean"][mine], out["posterior_cov"][mine] = mean, cov
    return priors, out


def best_per_k(ie: Mapping[str, Mapping[str, dict]]) -> dict:
    """Per k, the predictor with the lowest mean IE and whether its interval overlaps the runner-up's.

    ``ie`` is ``{name: {k: {"mean", "lo", "hi"}}}``; returns ``{k: {"predictor", "mean",
    "runner_up", "runner_up_mean", "overlap"}}`` (no runner-up entries with one predictor).
    """
    ks = sorted({k for entry in ie.values() for k in entry}, key=int)
    out = {}
    for k in ks:
        rows = [(e[k]["mean"], name) for name, e in ie.items() if k in e and np.isfinite(e[k]["mean"])]
        if not rows:
            continue
        rows.sort()
        (m0, best), rest = rows[0], rows[1:]
        cell: dict = {"predictor": best, "mean": m0}
        if rest:
            m1, second = rest[0]
            a, b = ie[best][k], ie[second][k]
            overlap = not (np.isfinite(a["hi"]) and np.isfinite(b["lo"]) and a["hi"] < b["lo"])
            cell.update(runner_up=second, runner_up_mean=m1, overlap=bool(overlap))
        out[k] = cell
    return out
