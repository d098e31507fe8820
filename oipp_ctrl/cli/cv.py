"""``oipp cv``: leave-objects-out cross-validation of impact predictors (and, optionally, catching).

Every object is unseen in exactly one of ``--folds`` folds (:mod:`oipp_learn.cv`). Per fold the
learned predictors are trained on the fold's seen objects (checkpoints ``OUT_DIR/fold<f>/<name>.pt``,
reused when their stored split matches the fold's), the classical ones built as ``oipp evaluate``
builds them, and every predictor answers every throw of the fold's unseen objects at every k.
Pooled over folds: mean IE per k with a 95 % bootstrap interval over throws, per object too, the
coverage of the 95 % ellipse of a cross-fitted error model (fitted on the other folds' unseen
predictions) and of the predictor's own covariance, and the best predictor per k. With
``--catch PROTOCOL`` the closed loop catches each fold's unseen objects with the fold's
predictors (wrapped in their cross-fitted error model unless ``--no-calibrated``). The work runs
as tasks (one per fold and model, a fold's training data prepared once; the catching per
predictor, pair and chunk of throws) in this process, in ``--jobs N`` processes or on Ray
(``--ray [ADDRESS]``, :mod:`oipp_ctrl.parallel`), with the same results. On a Ray cluster of
several machines ``--out-dir`` must be a folder every machine sees. Example::

    oipp cv --data ../shared/data/oipp-real --format oipp-csv --folds 4 \\
        --predictors ekf-physics,svr,dpe,oipp-nae --out-dir runs/cv --json runs/cv/cv.json

The cross-fitted error models scale their covariance by each query's forecast residual
(:mod:`oipp_est.forecast`) where that fits the other folds better (``--no-forecast-scale``:
by lead time only). They are binned by the EKF-physics rollout's time to impact of each query
(``--calibration-lead physics``, the default) or by the predictor's own (``own``). Per
predictor the JSON has, per band of k, the coverage, the mean 1-sigma radius (``sigma``), the
mean Gaussian negative log-likelihood of the true points (``nll``) and the coverage per object
(``coverage_objects``), each also with ``_native`` for the predictor's own covariance.

With ``--adapt`` every predictor is also scored with the few-shot object adaptation
(:func:`oipp_learn.cv.cross_fit_adaptation`: each unseen object's throws in recording order,
each corrected by the errors of the earlier ones; the JSON's ``adapted`` per predictor) and,
with ``--catch``, caught as ``<name>+adapted``.

Writes the JSON (run config under ``"config"`` and beside it as ``<json>.config.json``), the
per-query arrays ``<json>.queries.npz`` (``fold, k, obj, label, truth, truth_tti, residual,
velocity``, ``lead`` with the physics lead, and per predictor ``<name>__points, __tti, __err,
__cov_cv, __tti_var_cv``, where it has one ``__cov_native``, and with ``--adapt``
``__adapted_points, __adapted_tti, __adapted_cov, __adapted_tti_var, __adapted_n``), the
IE-vs-k plot ``<json>.png``, the coverage plot ``<json>.coverage.png``, with ``--adapt`` the
plot of the adapted IE against the landed throws before ``<json>.adapt.png``, and the Markdown
table ``<json>.md`` (also printed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from oipp_ctrl.cli.common import (
    add_handover_flag,
    add_kernels_flag,
    add_lead_flag,
    add_parallel_flags,
    load_reporting_exclusions,
    name_list,
    open_executor,
    parse_ks,
    positive_int,
)
from oipp_ctrl.cli.common import names as name_tuple
from oipp_ctrl.parallel import THROWS_PER_TASK
from oipp_est.data.formats import FORMATS, ekf_config, format_profile, plane_height

# torch, casadi, sklearn, scipy and matplotlib are imported by run() only (``oipp --help`` stays fast)

TABLE_KS = (60, 30, 10)
"""Steps to impact of the printed table."""


def register(subparsers) -> None:
    """Add the ``cv`` command."""
    p = subparsers.add_parser("cv", help="leave-objects-out cross-validation of impact predictors",
                              description="Leave-objects-out cross-validation of impact predictors: IE with "
                                          "bootstrap intervals, cross-fitted coverage and, with --catch, catching "
                                          "success on unseen objects.")
    p.add_argument("--data", default=None, help="dataset folder (unused for --format sim)")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--folds", type=int, required=True, help="number of folds of whole objects (>= 2)")
    p.add_argument("--predictors", type=name_list, default="ekf-physics",
                   help="comma-separated: classical and learned names")
    p.add_argument("--out-dir", required=True, help="fold checkpoints (fold<f>/<name>.pt) and the EKF cache")
    p.add_argument("--json", required=True, help="output JSON (plot, table, arrays and config beside it)")
    p.add_argument("--config", default="cpu", help="training config: cpu, paper or a TOML path")
    p.add_argument("--ks", type=parse_ks, default=None, help="steps to impact (default 1,2,3,5,10,...,80)")
    p.add_argument("--history", type=int, default=15, help="fewest observed samples per query")
    p.add_argument("--plane-height", type=float, default=None, help="catching plane, m (default per format)")
    p.add_argument("--ekf-preset", default=None, help="EKF preset of queries (default: sim for sim data, else real)")
    p.add_argument("--seed", type=int, default=0, help="seed of folds, splits, training, bootstrap and trials")
    p.add_argument("--resamples", type=positive_int, default=2000, help="bootstrap resamples of each interval")
    p.add_argument("--catch", default=None, metavar="PROTOCOL",
                   help="also catch each fold's unseen objects (paper | quadruped | a TOML path)")
    p.add_argument("--controllers", type=name_list, default="mpc", help="controllers of --catch, comma-separated")
    p.add_argument("--trials", type=positive_int, default=None,
                   help="catching trials per object (default: the protocol's)")
    add_handover_flag(p)
    p.add_argument("--calibrated", action=argparse.BooleanOptionalAction, default=True,
                   help="catch with every predictor wrapped in its fold's cross-fitted error model (default on)")
    p.add_argument("--forecast-scale", action=argparse.BooleanOptionalAction, default=True,
                   help="scale the cross-fitted covariances by each query's forecast residual "
                        "(oipp_est.forecast; default on; --no-forecast-scale: by lead time only)")
    add_lead_flag(p)
    p.add_argument("--adapt", action="store_true",
                   help="also score every predictor with the few-shot object adaptation (oipp_est.adaptation): each "
                        "unseen object's throws in recording order, each corrected by the errors of the earlier ones "
                        "once they landed; with --catch also caught as <name>+adapted")
    p.add_argument("--adapt-window", type=int, default=0, metavar="N",
                   help="landed throws the adaptation remembers per object (default 0: all)")
    add_kernels_flag(p)
    add_parallel_flags(p, "the fold trainings, predictions and catching", THROWS_PER_TASK)
    p.set_defaults(func=run)


def _json_default(o):
    if isinstance(o, np.floating | np.integer):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _clean(x):
    """NaN -> None, recursively (strict JSON)."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def _mean(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def _fmt_ci(c: dict | None) -> str:
    if not c or c.get("mean") is None or not np.isfinite(c["mean"]):
        return "n/a"
    if c.get("lo") is None or not np.isfinite(c["lo"]):
        return f"{c['mean']:.3f}"
    return f"{c['mean']:.3f} [{c['lo']:.3f}, {c['hi']:.3f}]"


def markdown(result: dict) -> str:
    """IE at k = 60 / 30 / 10 with intervals and the coverage per band (cross-fitted / native)."""
    from oipp_est.evaluation import K_BANDS

    ks = [k for k in TABLE_KS if any(str(k) in e["ie"] for e in result["predictors"].values())]
    bands = [b for b, _, _ in K_BANDS if any(b in e.get("coverage", {}) or b in e.get("coverage_native", {})
                                             for e in result["predictors"].values())]
    level = result["ci"]["level"]
    lines = [f"Leave-objects-out CV, {result['config']['folds']} folds: mean IE (m) on unseen objects with "
             f"{100 * level:g} % bootstrap intervals; coverage of the {100 * result['coverage_level']:g} % ellipse "
             "(cross-fitted error model / own covariance)", "",
             "| predictor | " + " | ".join([f"k={k}" for k in ks] + [f"cov k {b}" for b in bands]) + " |",
             "|" + " --- |" * (1 + len(ks) + len(bands))]
    fmt = lambda v: "-" if v is None or not np.isfinite(v) else f"{v:.2f}"  # noqa: E731
    for name, e in result["predictors"].items():
        cells = [_fmt_ci(e["ie"].get(str(k))) for k in ks]
        cells += [f"{fmt(e.get('coverage', {}).get(b))} / {fmt(e.get('coverage_native', {}).get(b))}" for b in bands]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    tti_bands = [b for b in bands if any(b in e.get("tti_coverage", {}) for e in result["predictors"].values())]
    if tti_bands:
        lines += ["", f"Time to impact: coverage of the {100 * result['coverage_level']:g} % interval "
                  "(cross-fitted error model / own variance)", "",
                  "| predictor | " + " | ".join(f"k {b}" for b in tti_bands) + " |",
                  "|" + " --- |" * (1 + len(tti_bands))]
        for name, e in result["predictors"].items():
            cells = [f"{fmt(e.get('tti_coverage', {}).get(b))} / {fmt(e.get('tti_coverage_native', {}).get(b))}"
                     for b in tti_bands]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    adapted = {n: e["adapted"] for n, e in result["predictors"].items() if "adapted" in e}
    if adapted:
        after = max(ADAPT_AFTER)
        lines += ["", "Few-shot adaptation (each unseen object's throws in recording order, corrected by the earlier "
                  f"ones): mean IE (m) over all throws / over those after {after} landed ones; coverage of the "
                  f"{100 * result['coverage_level']:g} % ellipse / interval", "",
                  "| predictor | " + " | ".join([f"k={k}" for k in ks] + [f"cov k {b}" for b in bands]) + " |",
                  "|" + " --- |" * (1 + len(ks) + len(bands))]
        for name, a in adapted.items():
            cells = [f"{_fmt_ci(a['ie'].get(str(k)))} / {_fmt_ci(a['ie_after'][str(after)].get(str(k)))}" for k in ks]
            cells += [f"{fmt(a['coverage'].get(b))} / {fmt(a['tti_coverage'].get(b))}" for b in bands]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    for k in ks:
        b = result["best"].get(str(k))
        if b:
            extra = ""
            if "runner_up" in b:
                extra = (f", runner-up {b['runner_up']} {b['runner_up_mean']:.3f} "
                         f"({'intervals overlap' if b['overlap'] else 'intervals apart'})")
            lines.append(f"- best at k={k}: {b['predictor']} {b['mean']:.3f}{extra}")
    text = "\n".join(lines) + "\n"
    if result.get("catch"):
        from oipp_ctrl import report

        c = result["catch"]
        title = (f"Catching success on unseen objects, {c['protocol']} protocol, pooled over folds"
                 f"{' (predictors with cross-fitted covariance)' if c['calibrated'] else ''}")
        text += "\n" + report.markdown_table({"radii": c["radii"], "results": c["results"], "bound": c["bound"]},
                                             title)
    return text


ADAPT_AFTER = (1, 3, 10)
"""Landed throws of the object before the scored ones in the adapted IE's ``ie_after`` (each a subset)."""

LANDED_GROUPS = ((0, 0), (1, 1), (2, 2), (3, 4), (5, 9), (10, 19), (20, None))
"""Groups of landed throws before a scored one (first, last; None: no last) in the adapted ``by_landed``."""

LANDED_KS = (60, 30)
"""Steps to impact of the adapted ``by_landed`` table and its plot."""


def _adapted_entry(adapted: dict, truth, truth_tti, k, obj, eval_cfg, level: float, resamples: int, seed: int) -> dict:
    """The ``adapted`` section of a predictor: IE over all throws and after n landed ones, coverage."""
    from oipp_learn import cv

    err = np.linalg.norm(adapted["points"][:, :2] - truth[:, :2], axis=1)
    plain = np.linalg.norm(adapted["plain_points"][:, :2] - truth[:, :2], axis=1)
    by_landed = {}
    for kk in LANDED_KS:
        rows = {}
        for lo, hi in LANDED_GROUPS:
            sel = (k == kk) & (adapted["n"] >= lo) & (adapted["n"] <= (np.inf if hi is None else hi))
            if sel.any():
                group = f"{lo}+" if hi is None else f"{lo}-{hi}"
                rows[group] = {"plain": _mean(plain[sel]), "adapted": _mean(err[sel]), "queries": int(sel.sum())}
        by_landed[str(kk)] = rows
    entry = {"ie": cv.ie_by_k(err, k, eval_cfg.ks, None, level, resamples, seed),
             "ie_after": {str(n): cv.ie_by_k(err, k, eval_cfg.ks, adapted["n"] >= n, level, resamples, seed)
                          for n in ADAPT_AFTER},
             "tti_mae": {str(kk): _mean(np.abs(adapted["tti"] - truth_tti)[k == kk]) for kk in eval_cfg.ks},
             "by_landed": by_landed}
    entry["coverage"], entry["sigma"], entry["coverage_ci"] = _ellipse_coverage(
        adapted["points"], adapted["cov"], truth, k, obj, eval_cfg.level, level, resamples, seed)
    entry["tti_coverage"], entry["tti_sigma"], entry["tti_coverage_ci"] = _interval_coverage(
        adapted["tti"], adapted["tti_var"], truth_tti, k, obj, eval_cfg.level, level, resamples, seed)
    return entry


def _ellipse_coverage(points, cov, truth, k, obj, coverage_level: float, level: float, resamples: int,
                      seed: int) -> tuple[dict, dict, dict]:
    """Per band of k: the share of true points in the ``coverage_level`` ellipses, the mean 1-sigma
    radius, and the share with its ``level`` interval over objects."""
    from oipp_est.calibration import inside_ellipse
    from oipp_est.evaluation import band_coverage
    from oipp_learn import cv

    shares, sigma = band_coverage(points, cov, truth, k, np.ones(k.shape, dtype=bool), coverage_level)
    ci = cv.coverage_by_object_ci(inside_ellipse(points, cov, truth, coverage_level), k, obj, level=level,
                                  resamples=resamples, seed=seed)
    return shares, sigma, ci


def _interval_coverage(tti, var, truth_tti, k, obj, coverage_level: float, level: float, resamples: int,
                       seed: int) -> tuple[dict, dict, dict]:
    """:func:`_ellipse_coverage` of the time to impact's ``coverage_level`` intervals."""
    from oipp_est.calibration import inside_interval
    from oipp_est.evaluation import band_tti_coverage
    from oipp_learn import cv

    shares, sigma = band_tti_coverage(tti, var, truth_tti, k, np.ones(k.shape, dtype=bool), coverage_level)
    ci = cv.coverage_by_object_ci(inside_interval(tti, var, truth_tti, coverage_level), k, obj, level=level,
                                  resamples=resamples, seed=seed)
    return shares, sigma, ci


def _fold_posteriors(adaptations: dict, f: int, fold: np.ndarray, labels: np.ndarray) -> dict:
    """``catch_benchmark``'s ``adaptations`` for fold ``f``: per predictor its prior and each throw's posterior."""
    out = {}
    mine = np.flatnonzero(fold == f)
    for name, (priors, adapted) in adaptations.items():
        if f not in priors:
            continue
        posteriors = {}
        for i in mine:
            posteriors.setdefault(str(labels[i]), (adapted["posterior_mean"][i], adapted["posterior_cov"][i]))
        out[name] = (priors[f], posteriors)
    return out


def plot(result: dict, path: str | Path) -> None:
    """Mean IE against k with the bootstrap interval as a band, one line per predictor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (name, e) in enumerate(result["predictors"].items()):
        ks = sorted(int(k) for k in e["ie"] if e["ie"][k]["mean"] is not None)
        mean = np.array([e["ie"][str(k)]["mean"] for k in ks], dtype=float)
        lo = np.array([np.nan if e["ie"][str(k)]["lo"] is None else e["ie"][str(k)]["lo"] for k in ks], dtype=float)
        hi = np.array([np.nan if e["ie"][str(k)]["hi"] is None else e["ie"][str(k)]["hi"] for k in ks], dtype=float)
        ax.plot(ks, mean, "-o", ms=3, color=f"C{i}", label=name)
        ax.fill_between(ks, lo, hi, color=f"C{i}", alpha=0.2, lw=0)
    ax.set_xlabel("steps to impact k")
    ax.set_ylabel("impact error (m)")
    ax.set_yscale("log")
    ax.invert_xaxis()
    ax.set_title(f"unseen objects, {result['config']['folds']}-fold leave-objects-out CV "
                 f"({100 * result['ci']['level']:g} % bootstrap band)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_adaptation(result: dict, path: str | Path) -> None:
    """Mean IE against the landed throws of the object before the scored one, plain (dashed) and
    adapted (solid), one colour per predictor, one panel per k of :data:`LANDED_KS`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    predictors = [(n, e["adapted"]["by_landed"]) for n, e in result["predictors"].items() if "adapted" in e]
    fig, axes = plt.subplots(1, len(LANDED_KS), figsize=(5 * len(LANDED_KS), 4), squeeze=False)
    for ax, kk in zip(axes[0], LANDED_KS, strict=True):
        for i, (name, table) in enumerate(predictors):
            groups = list(table.get(str(kk), {}))
            x = np.arange(len(groups))
            colour = f"C{i}"
            ax.plot(x, [table[str(kk)][g]["plain"] for g in groups], "--", color=colour, alpha=0.6)
            ax.plot(x, [table[str(kk)][g]["adapted"] for g in groups], "o-", color=colour, label=name)
            ax.set_xticks(x, groups)
        ax.set_xlabel("landed throws of the object before")
        ax.set_ylabel(f"mean IE at k = {kk} (m)")
        ax.set_title(f"k = {kk}: adapted (solid) and plain (dashed)")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_coverage(result: dict, path: str | Path) -> None:
    """Cross-fitted ellipse coverage per band of k, one marker per predictor, with the bootstrap
    interval over objects as an error bar and the ellipses' level as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    predictors = [(n, e) for n, e in result["predictors"].items() if e.get("coverage_ci")]
    bands = [b for b in ("1-10", "11-30", "31-60", "61-80") if any(b in e["coverage_ci"] for _, e in predictors)]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    width = 0.8 / max(len(predictors), 1)
    for i, (name, e) in enumerate(predictors):
        xs, mean, lo, hi = [], [], [], []
        for j, band in enumerate(bands):
            c = e["coverage_ci"].get(band)
            if c is None or c["mean"] is None:
                continue
            xs.append(j - 0.4 + (i + 0.5) * width)
            mean.append(c["mean"])
            lo.append(c["mean"] - (c["mean"] if c["lo"] is None else c["lo"]))
            hi.append((c["mean"] if c["hi"] is None else c["hi"]) - c["mean"])
        ax.errorbar(xs, mean, yerr=[lo, hi], fmt="o", ms=4, capsize=2, color=f"C{i}", label=name)
    level = result["coverage_level"]
    ax.axhline(level, color="k", lw=1, ls="--", label=f"level {level:g}")
    ax.set_xticks(range(len(bands)), [f"k {b}" for b in bands])
    ax.set_ylabel(f"share inside the {100 * level:g} % ellipse")
    ax.set_title(f"cross-fitted coverage on unseen objects ({100 * result['ci']['level']:g} % interval over objects)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.08))
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _prepare_fold(ds, split, cfg, seed: int, observe, observe_key: str, cache, source: dict):
    """Task: one fold's training data (:func:`oipp_learn.train.prepare_data`) and its seconds."""
    from oipp_learn.train import prepare_data

    t0 = time.perf_counter()
    data = prepare_data(ds, split, cfg, seed, observe, observe_key, cache)
    data.source.update(source)
    return data, time.perf_counter() - t0


def _fold_model(name: str, kind: str, fold: int, split, qs, plane: float, ds, cfg, seed: int, ekf, path,
                expect_model: str, data, progress: bool):
    """Task: one fold's predictor ``name`` and its answers to the fold's queries ``qs``.

    ``kind`` ``"learned"``: trained on ``data`` into ``path`` (a checkpoint found reusable by the
    caller when ``data`` is None) and loaded; ``"fitted"``: fitted on the fold's seen training
    throws (SVR, EKF-drift); else built by name. Returns ``(predictor, batch, training info or None, seconds)``.
    """
    from oipp_ctrl import registry
    from oipp_ctrl.catch_table import training_throws
    from oipp_est.evaluation import predict_queries
    from oipp_learn import cv

    t0 = time.perf_counter()
    info = None
    if kind == "learned":
        if data is None:
            info = {"path": str(path), "reused": True, "summary": None}
        else:
            info = cv.train_fold_model(lambda: data, split, name, cfg, path, seed=seed, progress=progress,
                                       expect_model=expect_model, filter_config=data.filter_config)
        predictor = registry.make_predictor(name, checkpoints={name: str(path)})
    elif kind == "fitted":
        train, val = training_throws(ds, split, seed)
        predictor = registry.make_predictor(name, train=train, val=val, seed=seed, ekf=ekf)
    else:
        predictor = registry.make_predictor(name, seed=seed, ekf=ekf)
    return predictor, predict_queries(predictor, qs, plane), info, time.perf_counter() - t0


def _side_drift(predictor) -> float | None:
    """The side drift (:mod:`oipp_est.drift`) a fold's predictor rolls out with: EKF-drift's own or
    its late member's (the fusion); None where it has none."""
    for part in (predictor, getattr(predictor, "physics", None)):
        drift = getattr(getattr(part, "config", None), "side_drift", None)
        if isinstance(drift, float) and drift:
            return drift
    return None


def run(args: argparse.Namespace) -> int:
    """Execute ``oipp cv`` (its tasks on the executor of ``--jobs`` / ``--ray``)."""
    from oipp_learn.kernels import request_portable

    request_portable(args.kernels)  # before the first torch operation, here and in the workers
    with open_executor(args) as executor:
        return _run(args, executor)


def _run(args: argparse.Namespace, executor) -> int:
    from oipp_ctrl import registry
    from oipp_ctrl.parallel import Pipeline
    from oipp_est.calibration import CalibratedPredictor, physics_leads
    from oipp_est.data.split import subset
    from oipp_est.evaluation import (
        DEFAULT_KS,
        EvalConfig,
        band_coverage,
        band_nll,
        batch_errors,
        build_queries,
    )
    from oipp_est.forecast import query_residuals
    from oipp_est.progress import progress
    from oipp_learn import cv
    from oipp_learn.train import TrainConfig, default_observe, split_to_dict

    start = time.perf_counter()
    names = name_tuple(args.predictors) or ()
    if not names:
        raise SystemExit("--predictors names no predictor")
    learned_names = set(registry.LEARNED_PREDICTORS)
    aliases = registry.ALIASES
    unknown = [n for n in names if n not in registry.PREDICTORS and n not in learned_names and n != "oracle"]
    if unknown:
        raise SystemExit(f"unknown predictor(s) {unknown}; built without training data or fitted here "
                         f"{tuple(registry.PREDICTORS)}, learned {registry.LEARNED_PREDICTORS} (trained per fold), "
                         "'oracle' (catching only)")
    if args.adapt_window < 0:
        raise SystemExit(f"--adapt-window must be >= 0, got {args.adapt_window}")
    ie_names = [n for n in names if n != "oracle"]
    if not ie_names:
        raise SystemExit("'oracle' is a catching reference only; name at least one predictor")
    controllers = name_tuple(args.controllers) or ()
    protocol = robot = catch_cfg = None
    if args.catch:
        from oipp_ctrl.protocol import catch_config, load_protocol, robot_config
        from oipp_ctrl.registry import check_controllers

        if not controllers:
            raise SystemExit("--catch needs at least one controller (--controllers)")
        check_controllers(controllers)
        protocol = load_protocol(args.catch)
    h = plane_height(args.format, args.plane_height)
    cfg = dataclasses.replace(TrainConfig.named(args.config), plane_height=h)
    if args.catch:
        robot = robot_config(protocol)
        catch_cfg, _ = catch_config(protocol, h, args.seed, trials_per_object=args.trials)
    loaded = load_reporting_exclusions(args.data, args.format, h)
    ds = loaded.dataset
    folds = cv.make_folds(ds.objects, args.folds, args.seed)
    for f, objs in enumerate(folds):
        print(f"fold {f}: unseen {', '.join(objs)}")
    preset = args.ekf_preset or format_profile(args.format).ekf_preset
    ekf = ekf_config(args.format, preset)
    eval_cfg = EvalConfig(plane_height=h, ks=tuple(args.ks or DEFAULT_KS), history=args.history,
                          calibration_lead=args.calibration_lead)
    out_dir = Path(args.out_dir)
    cache = out_dir / "cache"
    observe, observe_key = default_observe(args.format)

    # phase 1: per fold and model, train / reuse / fit / build and predict every unseen throw at every k:
    # one task each (a fold's training data prepared once, by a task of its own, when a model needs it)
    ex = executor
    ds_ref = ex.put(ds)
    specs = []
    for unseen in folds:
        split = cv.fold_split(ds, unseen, args.seed)
        qs = build_queries({"unseen": list(subset(ds, split, "test", "unseen"))}, eval_cfg, ekf)
        specs.append((split, qs, ex.put(qs)))
    to_train: dict[int, list[str]] = {}
    for f, (split, _, _) in enumerate(specs):
        for name in ie_names:
            if name in learned_names:
                try:  # a stale --out-dir is a user error (one line) before anything runs
                    reusable = cv.check_checkpoint(cv.fold_checkpoint(out_dir, f, name), split, cfg, args.seed,
                                                   aliases.get(name, name), observe.config)
                except cv.FoldMismatchError as exc:
                    raise SystemExit(str(exc)) from exc
                if not reusable:
                    to_train.setdefault(f, []).append(name)
    done: dict[tuple[int, str], tuple] = {}
    fold_seconds = [0.0] * len(folds)
    train_progress = ex.kind == "inline"
    source = {"path": str(args.data), "format": args.format, "loader_excluded": loaded.excluded,
              "split_seed": args.seed}

    def finished(f: int, name: str):
        def then(value) -> None:
            done[(f, name)] = value
            fold_seconds[f] += value[3]
        return then

    with Pipeline(ex, desc="cv folds x models", unit="task", total=len(folds) * len(ie_names) + len(to_train)) as pipe:
        def submit(f: int, name: str, data) -> None:
            split, _, qs_ref = specs[f]
            kind = "learned" if name in learned_names else "fitted" if registry.needs_training(name) else name
            pipe.submit(_fold_model, name, kind, f, split, qs_ref, h, ds_ref, cfg, args.seed, ekf,
                        cv.fold_checkpoint(out_dir, f, name), aliases.get(name, name), data, train_progress,
                        task={"fold": f, "model": name, "work": "train" if f in to_train and name in to_train[f]
                              else "predict"}, then=finished(f, name))

        def prepared(f: int):
            def then(value) -> None:
                data, seconds = value
                fold_seconds[f] += seconds
                ref = ex.put(data)
                for name in to_train[f]:
                    submit(f, name, ref)
            return then

        for f, (split, _, _) in enumerate(specs):
            for name in ie_names:
                if name not in to_train.get(f, ()):
                    submit(f, name, None)
            if f in to_train:
                pipe.submit(_prepare_fold, ds_ref, split, cfg, args.seed, observe, observe_key, cache, source,
                            task={"fold": f, "work": "prepare training data"}, then=prepared(f))

    # in fold and model order: the same arrays and JSON wherever the tasks ran
    meta = {"fold": [], "k": [], "obj": [], "label": [], "truth": [], "truth_tti": [], "residual": [], "lead": [],
            "velocity": []}
    physics_lead = args.calibration_lead == "physics"
    preds = {n: {"points": [], "tti": [], "cov": [], "err": []} for n in ie_names}
    fold_predictors: list[dict] = []
    fold_info, training = [], {}
    for f, (split, qs, _) in enumerate(specs):
        built = {}
        for name in ie_names:
            built[name], batch, info, _ = done[(f, name)]
            if info is not None:
                training.setdefault(name, {})[str(f)] = {
                    "checkpoint": info["path"], "reused": info["reused"],
                    **({k: info["summary"][k] for k in ("epochs", "stop_reason", "best_val_ie", "minutes", "kernels")
                        if k in info["summary"]} if info["summary"] else {})}
            if (drift := _side_drift(built[name])) is not None:
                training.setdefault(name, {}).setdefault(str(f), {})["side_drift"] = drift
            q = len(qs.queries)
            preds[name]["points"].append(np.asarray(batch.points, dtype=float).reshape(q, 3))
            preds[name]["tti"].append(np.asarray(batch.time_to_impact, dtype=float).reshape(q))
            preds[name]["cov"].append(np.full((q, 2, 2), np.nan) if batch.cov is None
                                      else np.asarray(batch.cov, dtype=float).reshape(q, 2, 2))
            preds[name].setdefault("tti_var", []).append(np.full(q, np.nan) if batch.tti_var is None
                                                         else np.asarray(batch.tti_var, dtype=float).reshape(q))
            preds[name]["err"].append(batch_errors(batch, qs))
            preds[name].setdefault("native", []).append(batch.cov is not None)
        meta["fold"].append(np.full(len(qs.queries), f))
        meta["k"].append(qs.k)
        meta["obj"].append(qs.obj)
        meta["label"].append(qs.throw)
        meta["truth"].append(qs.truth)
        meta["truth_tti"].append(qs.truth_tti)
        meta["velocity"].append(np.array([o.states[e, 3:6] for o, e in qs.queries]).reshape(-1, 3))
        fold_lead, fold_residual = (physics_leads(qs.queries, h, ekf) if physics_lead
                                    else (np.full(len(qs.queries), np.nan), query_residuals(qs.queries, ekf)))
        meta["lead"].append(fold_lead)
        meta["residual"].append(fold_residual if args.forecast_scale else np.full(len(qs.queries), np.nan))
        fold_predictors.append(built)
        fold_info.append({"fold": f, "unseen": list(split.unseen), "seen": list(split.seen),
                          "unseen_throws": len(subset(ds, split, "test", "unseen")), "queries": len(qs.queries),
                          "split": split_to_dict(split), "seconds": round(fold_seconds[f], 1)})
    fold = np.concatenate(meta["fold"])
    k = np.concatenate(meta["k"])
    obj = np.concatenate(meta["obj"])
    truth = np.concatenate(meta["truth"]).reshape(-1, 3)
    truth_tti = np.concatenate(meta["truth_tti"])
    residuals = np.concatenate(meta["residual"])
    residual = residuals if args.forecast_scale else None
    physics_tti = np.concatenate(meta["lead"])
    velocity = np.concatenate(meta["velocity"])
    labels = np.concatenate(meta["label"])
    if fold.size == 0:
        raise SystemExit("no query (no unseen throw crosses the plane with enough history)")

    # phase 2: pooled IE with intervals, cross-fitted coverage
    level, resamples = 0.95, int(args.resamples)
    result: dict = {"plane_height": h, "ks": list(eval_cfg.ks), "coverage_level": eval_cfg.level,
                    "ci": {"method": "percentile bootstrap of the mean over throws (one query per throw and k)",
                           "level": level, "resamples": resamples, "seed": args.seed},
                    "folds": [{k_: v for k_, v in fi.items() if k_ != "split"} for fi in fold_info],
                    "predictors": {}}
    error_models: dict[str, dict[int, object]] = {}
    everywhere = np.ones(fold.size, dtype=bool)
    arrays = {"fold": fold, "k": k, "obj": obj, "label": labels, "truth": truth, "truth_tti": truth_tti,
              "residual": residuals, "velocity": velocity, **({"lead": physics_tti} if physics_lead else {})}
    from oipp_est.adaptation import throw_numbers

    adaptations: dict[str, tuple] = {}
    throws = throw_numbers(labels) if args.adapt else None
    for name in ie_names:
        pts = np.concatenate(preds[name]["points"])
        tti = np.concatenate(preds[name]["tti"])
        cov_native = np.concatenate(preds[name]["cov"])
        err = np.concatenate(preds[name]["err"])
        lead = physics_tti if physics_lead else tti
        models = cv.cross_fit_error_models(pts, lead, truth, fold, truth_tti=truth_tti, residual=residual,
                                           groups=obj, predicted_tti=tti, lead=args.calibration_lead)
        error_models[name] = models
        cov_cf = cv.cross_fitted_covariance(models, lead, fold, residual)
        var_cf = cv.cross_fitted_time_variance(models, lead, fold, residual)
        var_native = np.concatenate(preds[name]["tti_var"])
        entry = {"ie": cv.ie_by_k(err, k, eval_cfg.ks, None, level, resamples, args.seed),
                 "objects": {o: cv.ie_by_k(err, k, eval_cfg.ks, obj == o, level, resamples, args.seed, o)
                             for o in sorted(set(obj.tolist()))},
                 "folds": {str(f): {str(kk): _mean(err[(fold == f) & (k == kk)])
                                    for kk in eval_cfg.ks if ((fold == f) & (k == kk)).any()}
                           for f in range(len(folds))},
                 "failed": int(np.isnan(err).sum())}
        covs = {"": cov_cf, **({"_native": cov_native} if all(preds[name]["native"]) else {})}
        for suffix, cov in covs.items():
            shares, sigma, ci = _ellipse_coverage(pts, cov, truth, k, obj, eval_cfg.level, level, resamples, args.seed)
            entry["coverage" + suffix], entry["sigma" + suffix] = shares, sigma
            entry["nll" + suffix] = band_nll(pts, cov, truth, k, everywhere)
            entry["coverage_objects" + suffix] = {o: band_coverage(pts, cov, truth, k, obj == o, eval_cfg.level)[0]
                                                  for o in sorted(set(obj.tolist()))}
            entry["coverage_ci" + suffix] = ci
        variances = {"": var_cf, **({"_native": var_native} if np.isfinite(var_native).any() else {})}
        for suffix, var in variances.items():
            (entry["tti_coverage" + suffix], entry["tti_sigma" + suffix],
             entry["tti_coverage_ci" + suffix]) = _interval_coverage(tti, var, truth_tti, k, obj, eval_cfg.level,
                                                                     level, resamples, args.seed)
        entry["error_models"] = {str(f): m.as_dict() for f, m in models.items()}
        if name in training:
            entry["training"] = training[name]
        result["predictors"][name] = entry
        arrays.update({f"{name}__points": pts, f"{name}__tti": tti, f"{name}__err": err, f"{name}__cov_cv": cov_cf,
                       f"{name}__tti_var_cv": var_cf})
        if all(preds[name]["native"]):
            arrays[f"{name}__cov_native"] = cov_native
        if args.adapt:
            priors, adapted = cv.cross_fit_adaptation(pts, tti, truth, truth_tti, velocity, fold, obj, throws,
                                                      args.adapt_window)
            entry["adapted"] = _adapted_entry(adapted, truth, truth_tti, k, obj, eval_cfg, level, resamples, args.seed)
            entry["adapted"]["priors"] = {str(f): p.as_dict() for f, p in priors.items()}
            entry["adapted"]["prior"] = cv.adaptation_prior(pts, tti, truth, truth_tti, velocity, obj, throws,
                                                            args.adapt_window).as_dict()
            adaptations[name] = (priors, adapted)
            arrays.update({f"{name}__adapted_points": adapted["points"], f"{name}__adapted_tti": adapted["tti"],
                           f"{name}__adapted_cov": adapted["cov"], f"{name}__adapted_tti_var": adapted["tti_var"],
                           f"{name}__adapted_n": adapted["n"]})
    result["best"] = cv.best_per_k({n: e["ie"] for n, e in result["predictors"].items()})

    # phase 3: closed-loop catching of each fold's unseen objects
    if args.catch:
        from oipp_ctrl.catch_table import NoCatchCasesError, catch_benchmark
        from oipp_ctrl.catching import bound_rates, object_success_rates, success_rates

        all_cases, all_starts, misses = [], [], {}
        per_fold, catch_names = {}, list(names)
        for f, unseen in enumerate(progress(folds, desc="cv catching", unit="fold")):
            split = cv.fold_split(ds, unseen, args.seed)
            ready = {}
            for name in ie_names:
                base = fold_predictors[f][name]
                model = error_models[name].get(f)
                use = args.calibrated and model
                ready[name] = CalibratedPredictor(base, model, name=name, ekf=ekf) if use else base
            try:
                run_f = catch_benchmark(ds, split, {"unseen": unseen}, catch_names, controllers, protocol, robot,
                                        catch_cfg, ekf, seed=args.seed, predictors=ready, progress=False,
                                        executor=ex, throws_per_task=args.throws_per_task,
                                        handovers=args.handover,
                                        adaptations=_fold_posteriors(adaptations, f, fold, labels))
            except NoCatchCasesError:
                print(f"fold {f}: no throw usable for catching")
                continue
            per_fold[str(f)] = {"results": run_f.result["results"], "bound": run_f.result["bound"],
                                "prediction_errors": run_f.result["prediction_errors"]}
            all_cases += run_f.cases
            all_starts += run_f.starts
            for key, out in run_f.outputs.items():
                misses.setdefault(key, []).extend(out["miss"])
        if all_cases:
            result["catch"] = {
                "protocol": args.catch, "controllers": list(controllers), "calibrated": bool(args.calibrated),
                "radii": list(catch_cfg.radii),
                "results": {key: success_rates(all_cases, m, catch_cfg.radii) for key, m in misses.items()},
                "objects": {key: object_success_rates(all_cases, m, catch_cfg.radii) for key, m in misses.items()},
                "bound": bound_rates(all_cases, all_starts, robot, catch_cfg.radii),
                "throws": len(all_cases), "trials": int(sum(s.shape[0] for s in all_starts)),
                "folds": per_fold,
                "catch_config": dataclasses.asdict(catch_cfg), "robot": dataclasses.asdict(robot),
            }

    run_config = {
        "data": args.data, "format": args.format, "plane_height": h, "folds": len(folds),
        "objects_per_fold": [list(o) for o in folds], "predictors": list(names), "ks": list(eval_cfg.ks),
        "history": eval_cfg.history, "seed": args.seed, "fold_seed": args.seed, "split_seed": args.seed,
        "train_seed": args.seed, "bootstrap_seed": args.seed, "resamples": resamples,
        "train_config_name": args.config, "train_config": dataclasses.asdict(cfg), "out_dir": str(out_dir),
        "ekf_preset": preset, "ekf": dataclasses.asdict(ekf), "observe": observe_key,
        "catch": args.catch, "controllers": list(controllers) if args.catch else [], "trials": args.trials,
        "calibrated": bool(args.calibrated), "forecast_scale": bool(args.forecast_scale),
        "calibration_lead": args.calibration_lead,
        "throws_per_task": args.throws_per_task, "handover": list(args.handover),
        "adapt": bool(args.adapt), "adapt_window": args.adapt_window,
        "splits": [fi["split"] for fi in fold_info],
        "excluded": [list(e) for e in loaded.excluded], "seconds": round(time.perf_counter() - start, 1),
    }
    result["config"] = run_config
    result = _clean(result)
    js = Path(args.json)
    js.parent.mkdir(parents=True, exist_ok=True)
    js.write_text(json.dumps(result, indent=1, default=_json_default, allow_nan=False) + "\n")
    js.with_suffix(".config.json").write_text(json.dumps(result["config"], indent=1, default=_json_default) + "\n")
    np.savez_compressed(js.with_suffix(".queries.npz"), **arrays)
    plot(result, js.with_suffix(".png"))
    plot_coverage(result, js.with_suffix(".coverage.png"))
    if args.adapt:
        plot_adaptation(result, js.with_suffix(".adapt.png"))
    text = markdown(result)
    js.with_suffix(".md").write_text(text)
    print(text)
    print(f"wrote {js}, {js.with_suffix('.png')}, {js.with_suffix('.coverage.png')}, {js.with_suffix('.md')} "
          f"({run_config['seconds']} s)")
    return 0
