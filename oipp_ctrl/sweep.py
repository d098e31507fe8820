"""Parameter sweeps (``oipp sweep``): a grid over the filter's noise, the controllers' gains and
weights, the MPC's horizon and the catch protocol, each point scored on one split of a dataset.

A sweep file (TOML; packaged ones in ``oipp_ctrl/configs/sweeps/``, e.g. ``tune_pid``) has two
tables::

    [sweep]                      # what is scored, on which throws (every key optional)
    format = "sim"               # the data: --format of the other commands (and data = "DIR")
    protocol = "quadruped"       # the catch protocol the grid starts from (paper | quadruped | a TOML)
    predictor = "ekf-physics"    # the predictor (a registry name, "oracle", or a learned one's)
    controller = "pid"           # score "success": the controller in the loop
    score = "success"            # "success": catching success (mean over `radius`, higher is better)
                                 # "ie": mean impact error over `k` steps to impact, m (lower is better)
    radius = [0.10]              # basket radii, m (default: the protocol's radii)
    k = [60, 30, 10]             # steps to impact of score "ie"
    split = "train"              # train | val | test (of the seen objects) | unseen (their test throws)
    per_object = 5               # the first N usable throws per object (0: all)
    trials = 30                  # trials per object (default: the protocol's)
    seed = 1                     # seed of the split, the predictor and the trial starts

    [grid.pid]                   # one table per section; each key lists the values to try
    kp = [2.0, 4.0, 8.0]         # a pair parameter (kp, ki, kd) takes one number for both axes
    ki = [0.0, 0.3]

Sections of the grid: ``ekf`` (:class:`oipp_est.ekf.EKFConfig`: the filter of the observations
and of the classical predictors, from the format's preset or ``ekf_preset``), and the protocol's
``catch`` (history, trials_per_object, start_radius, target_smoothing), ``robot`` (max_speed,
accel_limit, latency), ``pid``, ``p``, ``mpc`` (weights, horizon ``fine_stages`` /
``coarse_stages`` / ``coarse_ticks``, solver settings) and ``mpc-hedge``. The grid is the
product of all listed values, in file order. Score ``ie`` depends on ``[grid.ekf]`` only.
An unknown table or key, a value of the wrong type or one a config rejects raises
:class:`oipp_est.config.ConfigError` (an :class:`oipp_est.types.DataError`) naming the file,
the table and the key, before anything runs.

Work: with score ``success`` the throws' cases, trial starts and predictions are computed once
per distinct filter and catch setting (a task each), then each grid point's closed loop is a task;
with score ``ie`` each grid point (filter, queries, predictions) is a task. Tasks run on an
executor of :mod:`oipp_ctrl.parallel`; each point's score is computed inside its task, so the
result does not depend on where tasks ran. :func:`markdown` and :func:`plot` lay out the result
(a table; a line over one parameter, a heatmap over two, the best over the others beyond two).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from oipp_est.types import DataError

CONFIG_DIR = Path(__file__).resolve().parent / "configs" / "sweeps"
"""Folder of the packaged sweep files (``--config NAME`` finds ``NAME.toml`` here)."""

SCORES = ("success", "ie")
"""Scores: catching success rate (higher is better), impact error in m (lower is better)."""

SPLITS = ("train", "val", "test", "unseen")
"""Throws scored: the seen objects' train / val / test throws, or the unseen objects' (test) throws."""

EXCLUDED_KEYS = {"catch": ("plane_height", "seed", "radii"), "robot": ("dt",)}
"""Protocol keys a grid may not vary (the format's plane, the sweep's seed, the scored radii, the tick)."""

CONTROLLER_SECTIONS = {"pid": ("pid",), "pid-paper": (), "p": ("p",), "mpc": ("mpc",),
                       "mpc-hedge": ("mpc", "mpc-hedge")}
"""Controller -> the grid sections that change it (``catch``, ``robot`` and ``ekf`` change every one)."""


@dataclass(frozen=True)
class SweepSettings:
    """The ``[sweep]`` table: what is scored, on which throws."""

    format: str = "sim"
    """Data format (as ``--format``)."""
    data: str | None = None
    """Dataset folder (unused for ``sim``)."""
    protocol: str = "paper"
    """Catch protocol the grid starts from."""
    predictor: str = "ekf-physics"
    """Predictor scored (or driving the loop)."""
    controller: str = "pid"
    """Controller in the loop (score ``success``)."""
    score: str = "success"
    """``"success"`` or ``"ie"``."""
    radius: tuple[float, ...] = ()
    """Radii of the success rate, m; its mean is the score (empty: the protocol's radii)."""
    k: tuple[int, ...] = (60, 30, 10)
    """Steps to impact of the IE; its mean over them is the score."""
    split: str = "train"
    """Throws scored (:data:`SPLITS`)."""
    seen: tuple[str, ...] | None = None
    """Seen objects (default: the documented split)."""
    unseen: tuple[str, ...] | None = None
    """Unseen objects (or ``["all"]``)."""
    per_object: int = 0
    """The first N usable throws of each object (0: all)."""
    trials: int | None = None
    """Trials per object (default: the protocol's)."""
    seed: int = 0
    """Seed of the split, the predictor's random parts and the trial starts."""
    ekf_preset: str | None = None
    """Filter preset the ``ekf`` grid starts from (default: the format's)."""
    history: int = 15
    """Fewest observed samples of an IE query."""
    plane_height: float | None = None
    """Catching plane, m (default: the format's)."""
    checkpoints: dict = field(default_factory=dict)
    """Checkpoint path per learned predictor name."""

    def __post_init__(self) -> None:
        if self.score not in SCORES:
            raise ValueError(f"score must be one of {SCORES}, got {self.score!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")
        if self.per_object < 0 or self.history < 2 or (self.trials is not None and self.trials < 1):
            raise ValueError("per_object must be >= 0, history >= 2 and trials >= 1")
        if any(r < 0 for r in self.radius) or not self.k or min(self.k) < 1:
            raise ValueError("radius must be >= 0 and k a non-empty list of steps >= 1")
        if not all(isinstance(k, str) and isinstance(v, str) for k, v in self.checkpoints.items()):
            raise ValueError("checkpoints must map predictor names to paths")


@dataclass(frozen=True)
class Parameter:
    """One grid axis: ``section.key`` and the values to try (as written, and as the config takes them)."""

    section: str
    key: str
    values: tuple
    """The values as written in the file (what tables, JSON and plots show)."""
    settings: tuple
    """The values as the config takes them (a number for a pair field becomes the pair)."""

    @property
    def name(self) -> str:
        return f"{self.section}.{self.key}"


@dataclass(frozen=True)
class Sweep:
    """A checked sweep file: its settings, its grid axes and the protocol it starts from."""

    file: str
    settings: SweepSettings
    parameters: tuple[Parameter, ...]
    protocol: dict

    def points(self) -> list[dict[str, dict[str, Any]]]:
        """Every grid point as ``{section: {key: setting}}``, in file order (the last axis fastest)."""
        out = []
        for combo in itertools.product(*(range(len(p.values)) for p in self.parameters)):
            point: dict[str, dict[str, Any]] = {}
            for p, i in zip(self.parameters, combo, strict=True):
                point.setdefault(p.section, {})[p.key] = p.settings[i]
            out.append(point)
        return out

    def labels(self) -> list[dict[str, Any]]:
        """Every grid point as ``{"section.key": value as written}``, in the order of :meth:`points`."""
        return [{p.name: p.values[i] for p, i in zip(self.parameters, combo, strict=True)}
                for combo in itertools.product(*(range(len(p.values)) for p in self.parameters))]


def sweep_path(name_or_path: str) -> Path:
    """A packaged sweep (``tune_pid``) or a path to a TOML file."""
    path = Path(name_or_path)
    if path.suffix:
        return path
    packaged = CONFIG_DIR / f"{name_or_path}.toml"
    if not packaged.is_file():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))
        raise FileNotFoundError(f"sweep config {packaged} not found (packaged sweeps: {', '.join(known)})")
    return packaged


def _grid_classes() -> dict[str, type]:
    from oipp_ctrl.protocol import SECTIONS
    from oipp_est.ekf import EKFConfig

    return {"ekf": EKFConfig, **SECTIONS}


def _pair_fields(cls: type) -> set[str]:
    """Fields of ``cls`` that hold one value per horizontal axis (a 2-tuple default)."""
    return {f.name for f in dataclasses.fields(cls)
            if isinstance(f.default, tuple) and len(f.default) == 2}


def _parameters(grid: Any, file: str) -> tuple[Parameter, ...]:
    from oipp_est.config import ConfigError

    classes = _grid_classes()
    if not isinstance(grid, Mapping) or not grid:
        raise ConfigError(f"{file}: no [grid] table with parameters to sweep", file=file, section="grid")
    params = []
    for section, table in grid.items():
        where = f"grid.{section}"
        if section not in classes or not isinstance(table, Mapping):
            raise ConfigError(f"{file}: unknown section [{where}]; known: "
                              f"{[f'grid.{s}' for s in classes]}", file=file, section=where)
        cls = classes[section]
        known = [f.name for f in dataclasses.fields(cls) if f.name not in EXCLUDED_KEYS.get(section, ())]
        pairs = _pair_fields(cls)
        for key, values in table.items():
            if key not in known:
                raise ConfigError(f"{file} [{where}]: unknown key {key!r}; known: {known}", file=file,
                                  section=where, key=key)
            if not isinstance(values, list) or not values:
                raise ConfigError(f"{file} [{where}] {key}: expected a non-empty array of values to try, got "
                                  f"{values!r}", file=file, section=where, key=key)
            settings = tuple([v, v] if key in pairs and isinstance(v, int | float) and not isinstance(v, bool)
                             else v for v in values)
            params.append(Parameter(section, key, tuple(values), settings))
    return tuple(params)


def load_sweep(name_or_path: str, **overrides) -> Sweep:
    """Read and check a sweep file (``overrides`` replace ``[sweep]`` keys, e.g. ``data``, ``format``).

    Every grid point's configs are built once here, so a bad value fails before anything runs.

    Raises
    ------
    oipp_est.config.ConfigError
        An unknown table or key (naming the file, the table and the key), a wrong type, a value
        a config rejects, or a grid axis that cannot change the score.
    FileNotFoundError
        No such file (or packaged sweep).
    """
    from oipp_ctrl.protocol import check_protocol, load_protocol
    from oipp_est.config import ConfigError, build, check_values, read_toml

    path = sweep_path(name_or_path)
    file = str(path)
    data = read_toml(path)
    unknown = [k for k in data if k not in ("sweep", "grid")]
    if unknown:
        raise ConfigError(f"{file}: unknown table or key {unknown[0]!r}; known: ['sweep', 'grid']", file=file,
                          section=unknown[0] if isinstance(data[unknown[0]], Mapping) else None,
                          key=None if isinstance(data[unknown[0]], Mapping) else unknown[0])
    table = dict(data.get("sweep", {}))
    for key in ("radius", "k"):  # one number is a list of one
        if isinstance(table.get(key), int | float) and not isinstance(table.get(key), bool):
            table[key] = [table[key]]
    for key in ("seen", "unseen"):  # a comma-separated string is a list
        if isinstance(table.get(key), str):
            table[key] = [s.strip() for s in table[key].split(",") if s.strip()]
    table.update({k: v for k, v in overrides.items() if v is not None})
    settings = build(SweepSettings, check_values(SweepSettings, table, file, "sweep"), file, "sweep")
    params = _parameters(data.get("grid"), file)
    sections = {p.section for p in params}
    if settings.score == "ie" and sections - {"ekf"}:
        bad = sorted(sections - {"ekf"})[0]
        raise ConfigError(f"{file} [grid.{bad}]: score 'ie' depends on the filter only ([grid.ekf])", file=file,
                          section=f"grid.{bad}")
    if settings.score == "success":
        moot = sections - {"ekf", "catch", "robot", *CONTROLLER_SECTIONS.get(settings.controller, ())}
        if moot:
            bad = sorted(moot)[0]
            raise ConfigError(f"{file} [grid.{bad}]: does not change controller {settings.controller!r}", file=file,
                              section=f"grid.{bad}")
    _check_names(settings, file)
    protocol = load_protocol(settings.protocol)
    sweep = Sweep(file, settings, params, protocol)
    base_ekf = _base_ekf(settings)
    for point, label in zip(sweep.points(), sweep.labels(), strict=True):
        where = f"{file} [grid] point {_label_text(label)}"
        build(type(base_ekf), {**dataclasses.asdict(base_ekf), **point.get("ekf", {})}, where, "grid.ekf")
        check_protocol(point_protocol(protocol, point), where)
    return sweep


def _check_names(settings: SweepSettings, file: str) -> None:
    """The predictor and the controller of ``[sweep]`` exist (a one-line error naming the key otherwise)."""
    from oipp_ctrl import registry
    from oipp_est.config import ConfigError

    name = settings.predictor
    if name != "oracle" and name not in registry.predictor_names() and name not in settings.checkpoints \
            and not Path(name).is_file():
        raise ConfigError(f"{file} [sweep] predictor: unknown predictor {name!r}; known: "
                          f"{', '.join(('oracle', *registry.predictor_names()))}", file=file, section="sweep",
                          key="predictor")
    if settings.score == "success":
        try:
            registry.check_controllers([settings.controller])
        except ValueError as exc:
            raise ConfigError(f"{file} [sweep] controller: {exc}", file=file, section="sweep",
                              key="controller") from exc


def _base_ekf(settings: SweepSettings):
    from oipp_est.data.formats import ekf_config

    return ekf_config(settings.format, settings.ekf_preset)


def point_protocol(protocol: dict, point: Mapping[str, Mapping]) -> dict:
    """The protocol with a grid point's protocol sections merged in (a new dict)."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in protocol.items()}
    for section, values in point.items():
        if section != "ekf":
            out[section] = {**out.get(section, {}), **values}
    return out


def _label_text(label: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in label.items())


def _fmt(v: Any) -> str:
    if isinstance(v, list | tuple):
        return "/".join(_fmt(x) for x in v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


# -- tasks (module level: worker processes run them) ---------------------------------------------------
def _predictor(name: str, kwargs: Mapping, ekf):
    from oipp_ctrl.registry import make_predictor

    return make_predictor(name, **{**kwargs, "ekf": ekf})


def _catch_inputs(trajs, groups, config, ekf, predictor: str, kwargs: Mapping):
    """Task: the cases of ``trajs`` with trials, their starts and every tick's predictions."""
    from oipp_ctrl.catching import (
        oracle_predictions,
        predict_cases,
        prepare_case,
        smooth_predictions,
        trial_starts,
    )
    from oipp_est.ekf import observe_many

    cases, used = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # throws too short for the history were left out when chosen
        for tr, group in zip(trajs, groups, strict=True):
            case = prepare_case(tr, group, config)
            if case is not None:
                cases.append(case)
                used.append(tr)
    starts = trial_starts(cases, config)
    keep = [i for i, st in enumerate(starts) if st.shape[0]]
    cases, used, starts = [cases[i] for i in keep], [used[i] for i in keep], [starts[i] for i in keep]
    if predictor == "oracle":
        preds = [oracle_predictions(c) for c in cases]
    else:
        preds = predict_cases(_predictor(predictor, kwargs, ekf), cases, observe_many(used, ekf), config.plane_height)
    preds = [smooth_predictions(c, p, config.target_smoothing) for c, p in zip(cases, preds, strict=True)]
    return cases, starts, preds


def _catch_point(inputs, controller: str, robot, protocol: dict, radii: Sequence[float]) -> dict:
    """Task: one grid point's closed loops and its success per radius (pooled over the throws)."""
    from oipp_ctrl.catching import radius_rates, run_controller
    from oipp_ctrl.registry import make_controller

    cases, starts, preds = inputs
    t0 = time.perf_counter()
    out = run_controller(cases, preds, starts, lambda: make_controller(controller, robot, protocol), robot,
                         keep_paths=0)
    miss = np.concatenate(out["miss"]) if out["miss"] else np.zeros(0)
    detail = radius_rates(miss, radii)
    return {"score": float(np.mean(list(detail.values()))), "detail": detail, "trials": int(miss.size),
            "throws": len(cases), "fallbacks": out["fallbacks"], "seconds": time.perf_counter() - t0}


def _ie_point(trajs, group: str, eval_config, ekf, predictor: str, kwargs: Mapping) -> dict:
    """Task: one grid point's impact error per k and their mean."""
    from oipp_est.evaluation import batch_errors, build_queries, predict_queries

    t0 = time.perf_counter()
    qs = build_queries({group: trajs}, eval_config, ekf)
    err = batch_errors(predict_queries(_predictor(predictor, kwargs, ekf), qs, eval_config.plane_height), qs)
    detail = {}
    for k in eval_config.ks:
        sel = (qs.k == k) & np.isfinite(err)
        detail[str(k)] = float(err[sel].mean()) if sel.any() else float("nan")
    return {"score": float(np.mean(list(detail.values()))), "detail": detail, "queries": len(qs.queries),
            "failed": int(np.isnan(err).sum()), "seconds": time.perf_counter() - t0}


# -- the run ----------------------------------------------------------------------------------------------
def select_throws(sweep: Sweep, ds, history: int, plane_height: float) -> tuple[list, list[str], Any]:
    """The scored throws: the first ``per_object`` (original copies) of each object in the chosen
    split that reach the plane after ``history`` samples; their groups and the split."""
    from oipp_est.data.split import make_split, subset
    from oipp_est.impact import trajectory_impact

    s = sweep.settings
    split = make_split(ds, s.seen, s.unseen, seed=s.seed)
    group = "unseen" if s.split == "unseen" else "seen"
    part = subset(ds, split, "test" if s.split == "unseen" else s.split, group)
    trajs, count = [], {}
    for tr in part:
        if tr.copy_id != 0 or (s.per_object and count.get(tr.object_name, 0) >= s.per_object):
            continue
        imp = trajectory_impact(tr, plane_height, truth=tr.has_truth)
        if imp is None or imp.index < history:
            continue
        count[tr.object_name] = count.get(tr.object_name, 0) + 1
        trajs.append(tr)
    return trajs, [group] * len(trajs), split


def run_sweep(sweep: Sweep, executor, progress: bool = True) -> dict:
    """Score every grid point of ``sweep`` with the tasks on ``executor``; the result dict.

    Returns
    -------
    dict
        ``score`` (name, radii or ks, which way is better), ``parameters`` (``section.key`` in
        grid order), ``points`` (per point: ``params`` as written, ``score``, ``detail`` per
        radius or k, and counts), ``best`` (its index, params and score), ``throws``,
        ``objects``, ``timing``; the caller adds ``config``.
    """
    from oipp_ctrl.catch_table import training_throws
    from oipp_ctrl.parallel import Pipeline
    from oipp_ctrl.protocol import catch_config, robot_config
    from oipp_ctrl.registry import needs_training
    from oipp_est.data.formats import plane_height
    from oipp_est.data.loaders import load
    from oipp_est.evaluation import EvalConfig

    t0 = time.perf_counter()
    s = sweep.settings
    h = plane_height(s.format, s.plane_height)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = load(s.data, s.format, plane_height=h).dataset
    base_catch, _ = catch_config(sweep.protocol, h, s.seed, trials_per_object=s.trials)
    history = s.history if s.score == "ie" else base_catch.history
    trajs, groups, split = select_throws(sweep, ds, history, h)
    if not trajs:
        raise DataError(f"{sweep.file}: no throw of split {s.split!r} reaches the plane after {history} samples")
    train = val = None
    if needs_training(s.predictor):
        train, val = training_throws(ds, split, s.seed)
    ex = executor
    kwargs = ex.put({"train": train, "val": val, "checkpoints": dict(s.checkpoints), "seed": s.seed})
    trajs_ref = ex.put(trajs)
    base_ekf = _base_ekf(s)
    points, labels = sweep.points(), sweep.labels()
    scores: dict[int, dict] = {}
    radii = tuple(s.radius) or tuple(base_catch.radii)

    def store(i: int):
        return lambda value: scores.__setitem__(i, value)

    def ekf_of(point):
        return dataclasses.replace(base_ekf, **point.get("ekf", {}))

    if s.score == "ie":
        eval_config = EvalConfig(plane_height=h, ks=tuple(s.k), history=s.history)
        with Pipeline(ex, desc="sweep", unit="point", total=len(points), progress=progress) as pipe:
            for i, point in enumerate(points):
                pipe.submit(_ie_point, trajs_ref, groups[0], eval_config, ekf_of(point), s.predictor, kwargs,
                            task={"point": _label_text(labels[i])}, then=store(i))
    else:
        keys = [json.dumps({sec: point.get(sec, {}) for sec in ("ekf", "catch")}, sort_keys=True) for point in points]
        distinct = list(dict.fromkeys(keys))
        with Pipeline(ex, desc="sweep", unit="task", total=len(distinct) + len(points), progress=progress) as pipe:
            def inputs_ready(key: str):
                def then(value) -> None:
                    ref = ex.put(value)
                    for i, point in enumerate(points):
                        if keys[i] == key:
                            protocol = point_protocol(sweep.protocol, point)
                            pipe.submit(_catch_point, ref, s.controller, robot_config(protocol), protocol, radii,
                                        task={"point": _label_text(labels[i]), "controller": s.controller},
                                        then=store(i))
                return then

            for key in distinct:
                point = points[keys.index(key)]
                protocol = point_protocol(sweep.protocol, point)
                trials = None if "trials_per_object" in point.get("catch", {}) else s.trials
                config, _ = catch_config(protocol, h, s.seed, trials_per_object=trials)
                where = ", ".join(f"{k}={_fmt(v)}" for k, v in labels[keys.index(key)].items()
                                  if k.split(".")[0] in ("ekf", "catch")) or "base"
                pipe.submit(_catch_inputs, trajs_ref, groups, config, ekf_of(point), s.predictor, kwargs,
                            task={"predictions": where, "predictor": s.predictor}, then=inputs_ready(key))
    rows = [{"params": labels[i], **{k: v for k, v in scores[i].items() if k != "seconds"}}
            for i in range(len(points))]
    sign = 1.0 if s.score == "success" else -1.0
    finite = [i for i, r in enumerate(rows) if np.isfinite(r["score"])]
    best = max(finite, key=lambda i: (sign * rows[i]["score"], -i)) if finite else None
    return {
        "score": {"name": s.score, "better": "higher" if s.score == "success" else "lower",
                  **({"radii": list(radii), "controller": s.controller} if s.score == "success" else {"ks": list(s.k)}),
                  "predictor": s.predictor, "split": s.split},
        "parameters": [p.name for p in sweep.parameters],
        "points": rows,
        "best": None if best is None else {"index": best, "params": rows[best]["params"], "score": rows[best]["score"]},
        "throws": len(trajs), "objects": sorted({tr.object_name for tr in trajs}),
        "timing": {"seconds": round(time.perf_counter() - t0, 2), "executor": ex.kind, "workers": ex.workers,
                   "point_seconds": [round(scores[i]["seconds"], 3) for i in range(len(points))]},
    }


def run_config(sweep: Sweep) -> dict:
    """The sweep's configuration as JSON data (file, settings, grid, the protocol it starts from)."""
    return {"file": sweep.file, "sweep": dataclasses.asdict(sweep.settings),
            "grid": {p.name: list(p.values) for p in sweep.parameters}, "protocol": sweep.protocol,
            "ekf": dataclasses.asdict(_base_ekf(sweep.settings))}


def markdown(result: dict, title: str = "") -> str:
    """The sweep as a Markdown table: one row per grid point (in grid order), the best one marked."""
    sc = result["score"]
    what = (f"catching success of {sc['predictor']} + {sc['controller']} (mean over r = "
            f"{', '.join(f'{r:g}' for r in sc['radii'])} m)" if sc["name"] == "success"
            else f"mean IE (m) of {sc['predictor']} over k = {', '.join(map(str, sc['ks']))}")
    detail_keys = list(result["points"][0]["detail"]) if result["points"] else []
    head = [*result["parameters"], "score", *(f"r={k}" if sc["name"] == "success" else f"k={k}" for k in detail_keys)]
    lines = ([f"**{title}**", ""] if title else []) + [
        f"Score: {what}, {sc['better']} is better; {result['throws']} {sc['split']} throws of "
        f"{len(result['objects'])} objects.", "", "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    best = result["best"]["index"] if result["best"] else None
    for i, row in enumerate(result["points"]):
        mark = "**" if i == best else ""
        cells = [_fmt(row["params"][p]) for p in result["parameters"]]
        cells += [f"{mark}{row['score']:.4f}{mark}", *(f"{row['detail'][k]:.3f}" for k in detail_keys)]
        lines.append("| " + " | ".join(cells) + " |")
    if best is not None:
        lines += ["", f"Best: {_label_text(result['best']['params'])} (score {result['best']['score']:.4f})."]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: str | Path) -> None:
    """The score surface as a PNG: a line over one parameter, a heatmap over two (the best over
    the other parameters beyond two)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    params, rows, sc = result["parameters"], result["points"], result["score"]
    label = "success rate" if sc["name"] == "success" else "mean IE (m)"
    axes_values = [list(dict.fromkeys(_fmt(r["params"][p]) for r in rows)) for p in params[:2]]
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    if len(params) == 1:
        ax.plot(range(len(rows)), [r["score"] for r in rows], "-o")
        ax.set_xticks(range(len(rows)), axes_values[0])
        ax.set_xlabel(params[0])
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    else:
        better = np.nanmax if sc["name"] == "success" else np.nanmin
        grid = np.full((len(axes_values[1]), len(axes_values[0])), np.nan)
        for r in rows:
            i = axes_values[1].index(_fmt(r["params"][params[1]]))
            j = axes_values[0].index(_fmt(r["params"][params[0]]))
            grid[i, j] = r["score"] if np.isnan(grid[i, j]) else better([grid[i, j], r["score"]])
        cmap = "viridis" if sc["name"] == "success" else "viridis_r"
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap=cmap)
        for (i, j), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=8, color="w")
        ax.set_xticks(range(len(axes_values[0])), axes_values[0])
        ax.set_yticks(range(len(axes_values[1])), axes_values[1])
        ax.set_xlabel(params[0])
        ax.set_ylabel(params[1])
        fig.colorbar(im, ax=ax, label=label)
        if len(params) > 2:
            ax.set_title(f"best over {', '.join(params[2:])}", fontsize=9)
    fig.suptitle(f"sweep: {label}, {sc['better']} is better", fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
