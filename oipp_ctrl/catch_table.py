"""The catching table: closed-loop catching of a dataset's test throws by every predictor/controller pair.

:func:`catch_benchmark` takes a dataset, its split and the objects to catch, computes every
tick's predictions once per predictor (one batched call for every tick of every throw that was
dealt a trial), reuses them for every controller and trial, and returns the success rates, the
physical bound, the prediction errors and the raw outcomes. With ``jobs > 1`` predictions and
closed loops share one pool of worker processes; the results do not depend on it. ``oipp catch``
and ``oipp cv --catch`` are its callers.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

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
from oipp_ctrl.robot import RobotConfig
from oipp_est.types import Dataset, Predictor, Split, Trajectory

if TYPE_CHECKING:
    from oipp_est.ekf import EKFConfig


def _catch_job(key: str, ctrl_name: str, cases, preds, starts, robot: RobotConfig, protocol: dict):
    """One predictor/controller pair over every trial (module level so a worker can run it)."""
    from oipp_ctrl.registry import make_controller

    t0 = time.perf_counter()
    out = run_controller(cases, preds, starts, lambda: make_controller(ctrl_name, robot, protocol), robot)
    out["seconds"] = time.perf_counter() - t0
    return key, out


def _predict_job(name: str, cases, observations, config: CatchConfig, predictor_kwargs: dict,
                 predictor: Predictor | None = None):
    """Every tick's predictions of one predictor (module level so a worker can run it); the
    predictor is ``predictor`` when given, else built by name from ``predictor_kwargs``."""
    from oipp_ctrl.registry import make_predictor

    t0 = time.perf_counter()
    if name == "oracle" and predictor is None:
        preds = [oracle_predictions(c) for c in cases]
    else:
        if predictor is None:
            predictor = make_predictor(name, **predictor_kwargs)
        preds = predict_cases(predictor, cases, observations, config.plane_height)
    preds = [smooth_predictions(c, p, config.target_smoothing) for c, p in zip(cases, preds, strict=True)]
    return name, preds, time.perf_counter() - t0


def _one_thread() -> None:
    """Worker initialiser: one math thread per process (the pool provides the parallelism)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _schedule(names, controllers, predict_args, catch_args, jobs: int, prebuilt: Mapping[str, Predictor] | None = None,
              progress: bool = True):
    """Predictions of every predictor, then its controller pairs as soon as they are ready.

    With ``jobs > 1`` both kinds of work share one process pool, so the closed loops of a fast
    predictor run while a slow one (SVR fit, NAE rollouts) is still predicting. Returns
    ``(predictions, predict_seconds, outputs)``; the content does not depend on ``jobs``.
    ``prebuilt`` maps names to ready predictors (the others are built by name).
    """
    from oipp_ctrl import report

    prebuilt = dict(prebuilt or {})
    predictions, seconds, outputs = {}, {}, {}
    bar = tqdm(total=len(names) * (1 + len(controllers)), desc="predict + catch", unit="job", disable=not progress)
    if jobs <= 1:
        for name in names:
            _, predictions[name], seconds[name] = _predict_job(name, *predict_args, prebuilt.get(name))
            bar.update(1)
            for c in controllers:
                key, outputs[key] = _catch_job(f"{name}/{c}", c, catch_args[0], predictions[name], *catch_args[1:])
                bar.update(1)
    else:
        with ProcessPoolExecutor(jobs, initializer=_one_thread) as pool:
            predicting = {pool.submit(_predict_job, name, *predict_args, prebuilt.get(name)) for name in names}
            pending = set(predicting)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    bar.update(1)
                    if fut in predicting:  # a predictor finished: queue its controller pairs
                        name, predictions[name], seconds[name] = fut.result()
                        pending |= {pool.submit(_catch_job, f"{name}/{c}", c, catch_args[0], predictions[name],
                                                *catch_args[1:]) for c in controllers}
                    else:
                        key, outputs[key] = fut.result()
    bar.close()
    return ({n: predictions[n] for n in names}, {n: seconds[n] for n in names},
            {k: outputs[k] for k in report.keys(names, controllers)})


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
                    predictors: Mapping[str, Predictor] | None = None, progress: bool = True) -> CatchRun:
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
        Worker processes; results do not depend on it.
    predictors : mapping of str to Predictor, optional
        Ready predictors used instead of building them by name (SVR fits, fold models,
        calibrated wrappers).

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
    t_run = time.perf_counter()
    predictions, pred_seconds, outputs = _schedule(
        names, controllers, (cases, observations, config, kwargs), (cases, starts, robot, protocol), jobs,
        predictors, progress)
    run_seconds = time.perf_counter() - t_run
    result = {
        "radii": list(config.radii),
        "results": {k: success_rates(cases, outputs[k]["miss"], config.radii) for k in outputs},
        "bound": bound_rates(cases, starts, robot, config.radii),
        "prediction_errors": {p: prediction_errors(cases, predictions[p]) for p in names},
        "details": {k: {"fallbacks": o["fallbacks"], "solves": o["solves"],
                        "mean_miss": float(np.mean(np.concatenate(o["miss"])))} for k, o in outputs.items()},
        "timing": {"predict_seconds": pred_seconds, "wall_seconds": run_seconds, "jobs": jobs,
                   "pair_seconds": {k: round(o["seconds"], 2) for k, o in outputs.items()}},
    }
    return CatchRun(result, cases, trajs, starts, predictions, outputs)
