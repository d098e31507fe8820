"""The catching table: closed-loop catching of a dataset's test throws by every predictor/controller pair.

:func:`catch_benchmark` takes a dataset, its split and the objects to catch, computes every
tick's predictions once per predictor (one batched call per chunk of :data:`THROWS_PER_TASK`
throws that were dealt a trial), reuses them for every controller and trial, and returns the
success rates, the physical bound, the prediction errors and the raw outcomes. The tasks
(predictor builds, predictions per predictor and chunk, closed loops per pair and chunk) run
on an executor of :mod:`oipp_ctrl.parallel`: this process, a pool of ``jobs`` processes, or
Ray; the results are reduced over the chunks in order and do not depend on it. ``oipp catch``
and ``oipp cv --catch`` are its callers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import numpy as np

from oipp_ctrl.catching import (
    CatchConfig,
    ThrowCase,
    ThrowPredictions,
    bound_rates,
    oracle_predictions,
    predict_cases,
    prediction_errors,
    prepare_case,
    run_controller,
    smooth_predictions,
    success_rates,
    trial_starts,
)
from oipp_ctrl.parallel import THROWS_PER_TASK
from oipp_ctrl.robot import RobotConfig
from oipp_est.types import Dataset, Predictor, Split, Trajectory

if TYPE_CHECKING:
    from oipp_ctrl.parallel import Executor
    from oipp_est.ekf import EKFConfig


def build_predictor(name: str, predictor_kwargs: dict):
    """Task: build the predictor ``name`` once (an SVR fit, a checkpoint load) by
    :func:`oipp_ctrl.registry.make_predictor`; returns ``(predictor, seconds)``."""
    from oipp_ctrl.registry import make_predictor

    t0 = time.perf_counter()
    return make_predictor(name, **predictor_kwargs), time.perf_counter() - t0


def _predict_job(name: str, cases, observations, config: CatchConfig, predictor: Predictor | None):
    """Every tick's predictions of one predictor for some cases (the oracle's when ``predictor`` is None)."""
    t0 = time.perf_counter()
    if predictor is None:
        preds = [oracle_predictions(c) for c in cases]
    else:
        preds = predict_cases(predictor, cases, observations, config.plane_height)
    preds = [smooth_predictions(c, p, config.target_smoothing) for c, p in zip(cases, preds, strict=True)]
    return preds, time.perf_counter() - t0


def _catch_job(ctrl_name: str, cases, preds, starts, robot: RobotConfig, protocol: dict, keep_paths: int):
    """One predictor/controller pair over the trials of some cases (a fresh controller: its outcome
    does not depend on the throws before)."""
    from oipp_ctrl.registry import make_controller

    t0 = time.perf_counter()
    out = run_controller(cases, preds, starts, lambda: make_controller(ctrl_name, robot, protocol), robot,
                         keep_paths=keep_paths)
    out["seconds"] = time.perf_counter() - t0
    return out


def _merge_outputs(parts: Sequence[dict]) -> dict:
    """The closed-loop outputs of consecutive chunks of cases as one (misses in case order)."""
    return {"miss": [m for part in parts for m in part["miss"]], "paths": parts[0]["paths"],
            "fallbacks": sum(part["fallbacks"] for part in parts), "solves": sum(part["solves"] for part in parts),
            "seconds": sum(part["seconds"] for part in parts)}


def _schedule(names, controllers, cases, observations, starts, config: CatchConfig, kwargs: dict,
              robot: RobotConfig, protocol: dict, executor: Executor, prebuilt: Mapping[str, Predictor],
              progress: bool = True, throws_per_task: int = THROWS_PER_TASK):
    """Predictions of every predictor per chunk of throws, then each chunk's closed loops as
    soon as its predictions are ready.

    Every task goes to ``executor``; predictors are built once (a task each, ``prebuilt`` ones
    are used as given), the cases, observations and starts of each chunk and each chunk's
    predictions are put in the executor's store once and shared by the tasks that read them.
    The closed loops of a fast predictor run while a slow one (SVR fit, NAE rollouts) is still
    predicting. Returns ``(predictions, predict_seconds, outputs)``, reduced over the chunks in
    order: the content does not depend on the executor.
    """
    from oipp_ctrl import report
    from oipp_ctrl.parallel import Pipeline, chunks, span

    ex = executor
    parts = chunks(len(cases), throws_per_task)
    case_refs = [ex.put(cases[sl]) for sl in parts]
    obs_refs = [ex.put(observations[sl]) for sl in parts]
    start_refs = [ex.put(starts[sl]) for sl in parts]
    preds = {n: [None] * len(parts) for n in names}
    seconds = dict.fromkeys(names, 0.0)
    outs = {f"{n}/{c}": [None] * len(parts) for n in names for c in controllers}

    builds = sum(n not in prebuilt and n != "oracle" for n in names)
    total = builds + len(names) * len(parts) * (1 + len(controllers))
    with Pipeline(ex, desc="predict + catch", progress=progress, unit="job", total=total) as pipe:
        def predicted(name: str, j: int):
            def then(value) -> None:
                preds[name][j], sec = value
                seconds[name] += sec
                ref = ex.put(preds[name][j])
                for c in controllers:
                    key = f"{name}/{c}"
                    pipe.submit(_catch_job, c, case_refs[j], ref, start_refs[j], robot, protocol, int(j == 0),
                                task={"predictor": name, "controller": c, "throws": span(parts[j])},
                                then=lambda out, key=key: outs[key].__setitem__(j, out))
            return then

        def ready(name: str, predictor) -> None:
            for j, sl in enumerate(parts):
                pipe.submit(_predict_job, name, case_refs[j], obs_refs[j], config, predictor,
                            task={"predictor": name, "throws": span(sl)}, then=predicted(name, j))

        def built(name: str):
            def then(value) -> None:
                predictor, sec = value
                seconds[name] += sec
                ready(name, ex.put(predictor))
            return then

        kwargs_ref = ex.put(kwargs)
        for name in names:
            if name in prebuilt:
                ready(name, ex.put(prebuilt[name]))
            elif name == "oracle":
                ready(name, None)
            else:
                pipe.submit(build_predictor, name, kwargs_ref, task={"predictor": name, "build": "by name"},
                            then=built(name))
    predictions = {n: [p for part in preds[n] for p in part] for n in names}
    outputs = {k: _merge_outputs(outs[k]) for k in report.keys(names, controllers)}
    return predictions, {n: seconds[n] for n in names}, outputs


class NoCatchCasesError(ValueError):
    """No test throw of the named objects is usable for catching."""


@dataclasses.dataclass
class CatchRun:
    """What :func:`catch_benchmark` measured.

    Attributes
    ----------
    result : dict
        ``radii``, ``results`` (success per group and radius of each ``predictor/controller``),
        ``bound``, ``prediction_errors``, ``details`` and ``timing`` (the layout of
        :mod:`oipp_ctrl.report`).
    cases, trajs, starts : lists
        The throws that were dealt a trial (:class:`ThrowCase`, their trajectories, the trial
        start positions ``(B_i, 2)``), in one order.
    predictions : dict
        Per predictor, every tick's :class:`ThrowPredictions` of each case.
    outputs : dict
        Per ``predictor/controller``, :func:`oipp_ctrl.catching.run_controller`'s output.
    """

    result: dict
    cases: list[ThrowCase]
    trajs: list[Trajectory]
    starts: list[np.ndarray]
    predictions: dict[str, list[ThrowPredictions]]
    outputs: dict[str, dict]


def catch_cases(ds: Dataset, split: Split, groups: Mapping[str, Sequence[str]],
                config: CatchConfig) -> tuple[list[ThrowCase], list[Trajectory], list[np.ndarray]]:
    """The usable test throws (original copies) of the named objects per group, dealt their trials.

    Trials are dealt over all usable throws of an object; only the throws that got one are
    returned (cases, trajectories, start positions).
    """
    from oipp_est.data.split import subset

    cases, trajs = [], []
    for group, objs in groups.items():
        part = subset(ds, split, "test", group)
        for tr in part:
            if tr.object_name in objs and tr.copy_id == 0:
                case = prepare_case(tr, group, config)
                if case is not None:
                    cases.append(case)
                    trajs.append(tr)
    if not cases:
        return [], [], []
    starts = trial_starts(cases, config)
    used = [i for i, st in enumerate(starts) if st.shape[0]]
    return [cases[i] for i in used], [trajs[i] for i in used], [starts[i] for i in used]


def catch_benchmark(ds: Dataset, split: Split, groups: Mapping[str, Sequence[str]], names: Sequence[str],
                    controllers: Sequence[str], protocol: dict, robot: RobotConfig, config: CatchConfig,
                    ekf: EKFConfig, *, checkpoints: Mapping[str, str] | None = None, seed: int = 0, jobs: int = 1,
                    predictors: Mapping[str, Predictor] | None = None, progress: bool = True,
                    executor: Executor | None = None, throws_per_task: int = THROWS_PER_TASK) -> CatchRun:
    """Closed-loop catching of the test throws of ``groups`` (``{"seen"|"unseen": objects}``).

    Parameters
    ----------
    ds, split : Dataset, Split
        The data and its split (the test throws of ``split`` are caught).
    groups : mapping
        Objects caught per group.
    names : sequence of str
        Predictors: ``"oracle"``, registry names, or keys of ``predictors``.
    controllers : sequence of str
        Controller names of :mod:`oipp_ctrl.registry`.
    protocol, robot, config :
        Protocol tables, robot limits and catching protocol.
    ekf : EKFConfig
        Filter of the observations (and of the classical predictors built here).
    checkpoints : mapping, optional
        Checkpoint path per learned name, for the predictors built here.
    seed : int
        Seed of the predictors built here (the trial starts use ``config.seed``).
    jobs : int
        Worker processes of the local pool opened here when no ``executor`` is given; results
        do not depend on it.
    predictors : mapping of str to Predictor, optional
        Ready predictors used instead of building them by name (SVR fits, fold models,
        calibrated wrappers).
    executor : oipp_ctrl.parallel.Executor, optional
        Where the tasks run (a local pool or Ray, :func:`oipp_ctrl.parallel.open_executor`);
        results do not depend on it. Predictors named here are built by name in a worker: a
        name registered at run time must be known there too (or be passed in ``predictors``).
    throws_per_task : int
        Throws per prediction and per closed-loop task (:data:`THROWS_PER_TASK`; 0: one task per
        predictor and pair). Results depend on it only in the last bits of batch-dependent
        predictors (the SVR), never on the executor.

    Raises
    ------
    oipp_ctrl.registry.UnknownControllerError
        For an unknown controller; :class:`NoCatchCasesError` when no test throw is usable.
    """
    from oipp_ctrl.registry import check_controllers
    from oipp_est.data.split import augment, subset
    from oipp_est.ekf import observe_many

    check_controllers(controllers)
    cases, trajs, starts = catch_cases(ds, split, groups, config)
    if not cases:
        raise NoCatchCasesError("no usable test throws for catching")
    observations = observe_many(trajs, ekf)
    checkpoints = dict(checkpoints or {})
    predictors = dict(predictors or {})
    train = val = None
    if any((n == "svr" or n in checkpoints) and n not in predictors for n in names):
        train = augment(subset(ds, split, "train", "seen"), rng=seed)
        val = subset(ds, split, "val", "seen")
    kwargs = {"train": train, "val": val, "checkpoints": checkpoints, "seed": seed, "ekf": ekf}
    from oipp_ctrl.parallel import open_executor

    t_run = time.perf_counter()
    with contextlib.nullcontext(executor) if executor is not None else open_executor(jobs) as ex:
        predictions, pred_seconds, outputs = _schedule(
            names, controllers, cases, observations, starts, config, kwargs, robot, protocol, ex, predictors,
            progress, throws_per_task)
    run_seconds = time.perf_counter() - t_run
    result = {
        "radii": list(config.radii),
        "results": {k: success_rates(cases, outputs[k]["miss"], config.radii) for k in outputs},
        "bound": bound_rates(cases, starts, robot, config.radii),
        "prediction_errors": {p: prediction_errors(cases, predictions[p]) for p in names},
        "details": {k: {"fallbacks": o["fallbacks"], "solves": o["solves"],
                        "mean_miss": float(np.mean(np.concatenate(o["miss"])))} for k, o in outputs.items()},
        "timing": {"predict_seconds": pred_seconds, "wall_seconds": run_seconds, "executor": ex.kind,
                   "workers": ex.workers, "throws_per_task": throws_per_task,
                   "pair_seconds": {k: round(o["seconds"], 2) for k, o in outputs.items()}},
    }
    return CatchRun(result, cases, trajs, starts, predictions, outputs)
