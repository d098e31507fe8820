"""The catching table: closed-loop catching of a dataset's test throws by every predictor/controller pair.

:func:`catch_benchmark` takes a dataset, its split and the objects to catch, computes every
tick's predictions once per predictor (one batched call per chunk of :data:`THROWS_PER_TASK`
throws that were dealt a trial), reuses them for every controller and trial, and returns the
success rates, the physical bound, the prediction errors and the raw outcomes. The tasks
(predictor builds, predictions per predictor and chunk, closed loops per pair and chunk) run
on an executor of :mod:`oipp_ctrl.parallel`: this process, a pool of ``jobs`` processes, or
Ray; the results are reduced over the chunks in order and do not depend on it. ``oipp catch``
and ``oipp cv --catch`` are its callers.

What the schedule does not repeat: a predictor loaded from a checkpoint stays in the worker
processes (:class:`ByName`, built once per run in each), so neither its weights nor torch travel
through this process; the training throws go only to the builds that read them (the SVR fit),
and are let go of when those are done; observations that a predictor re-filters with its own
filter (the learned models) are re-filtered here once per filter, not in each of its tasks; the
SVR of the built-in simulated dataset is read from its shipped fit (:func:`know_shipped_fits`).
Observations carry no covariances (no predictor reads them).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
import typing
import uuid
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from oipp_ctrl.catching import (
    ADAPTED_SUFFIX,
    CatchConfig,
    ThrowCase,
    ThrowPredictions,
    adapted_predictions,
    bound_rates,
    check_handover_time,
    handover_name,
    handover_predictions,
    oracle_predictions,
    predict_cases,
    prediction_errors,
    prepare_case,
    run_controller,
    smooth_predictions,
    success_rates,
    tick_posteriors,
    trial_starts,
)
from oipp_ctrl.parallel import THROWS_PER_TASK
from oipp_ctrl.robot import RobotConfig
from oipp_est.types import Dataset, Predictor, Split, Trajectory

if TYPE_CHECKING:
    from oipp_ctrl.parallel import Executor
    from oipp_est.adaptation import AdaptationPrior
    from oipp_est.ekf import EKFConfig


def build_predictor(name: str, predictor_kwargs: dict, keep: str | None = None):
    """Task: build the predictor ``name`` once (an SVR fit, a checkpoint load) by
    :func:`oipp_ctrl.registry.make_predictor`; returns ``(predictor, seconds)``.

    With ``keep`` (a run's token) the predictor stays in this process (:class:`ByName`) and a
    :class:`ByName` recipe is returned in its place: a checkpoint load is checked here, and
    the predictor itself (and torch) never travels to the caller."""
    from oipp_ctrl.registry import make_predictor

    t0 = time.perf_counter()
    if name == "svr":
        know_shipped_fits()
    predictor = make_predictor(name, **predictor_kwargs)
    if keep is not None:
        recipe = ByName(name, predictor_kwargs, keep, getattr(predictor, "filter_config", None))
        recipe.keep(predictor)
        predictor = recipe
    return predictor, time.perf_counter() - t0


SHIPPED_SVR_FIT = "svr-sim.json"
"""The SVR fit of the built-in simulated dataset's default split (the training throws of ``oipp catch
--format sim`` and ``oipp evaluate --format sim`` with seed 0), beside the shipped checkpoints."""


def shipped_svr_fit() -> Path:
    """Path of the shipped SVR fit (``oipp_learn/checkpoints/svr-sim.json``)."""
    return Path(str(resources.files("oipp_learn").joinpath("checkpoints", SHIPPED_SVR_FIT)))


def know_shipped_fits() -> None:
    """Name the shipped SVR fit in :data:`oipp_est.baselines.svr.KNOWN_FITS`: an SVR fit on exactly
    its inputs (checked by their key) is read from it instead of fitted (~20 CPU-s)."""
    from oipp_est.baselines import svr

    path = shipped_svr_fit()
    if path.is_file() and path not in svr.KNOWN_FITS:
        svr.KNOWN_FITS.append(path)


@dataclasses.dataclass(frozen=True)
class ByName:
    """A predictor handed to the tasks by name: each process builds it once per run (``token``)
    and reuses it for every chunk, instead of receiving a copy of it with each task.

    For the predictors loaded from a checkpoint, which are the same wherever they are loaded.
    ``filter_config`` is the predictor's own filter (a learned model's training filter), if any."""

    name: str
    kwargs: dict
    token: str
    filter_config: object | None = None

    _built: typing.ClassVar[dict[tuple[str, str], Predictor]] = {}

    def keep(self, predictor: Predictor) -> None:
        """Remember ``predictor`` in this process (forgetting the predictors of other runs)."""
        for key in [k for k in ByName._built if k[0] != self.token]:
            del ByName._built[key]
        ByName._built[(self.token, self.name)] = predictor

    def get(self) -> Predictor:
        """The predictor, built here on first use in this run."""
        from oipp_ctrl.registry import make_predictor

        predictor = ByName._built.get((self.token, self.name))
        if predictor is None:
            predictor = make_predictor(self.name, **self.kwargs)
            self.keep(predictor)
        return predictor


def _loaded_by_name(name: str, checkpoints: Mapping[str, str]) -> bool:
    """Whether :func:`oipp_ctrl.registry.make_predictor` loads ``name`` from a checkpoint (no fit)."""
    from oipp_ctrl.registry import PREDICTORS

    return name not in PREDICTORS or name in checkpoints


def _predict_job(name: str, cases, observations, config: CatchConfig, predictor: Predictor | ByName | None):
    """Every tick's predictions of one predictor for some cases (the oracle's when ``predictor`` is None)."""
    t0 = time.perf_counter()
    if isinstance(predictor, ByName):
        predictor = predictor.get()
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


_NO_TRAINING_DATA = frozenset({"newton", "ekf-physics"})
"""Built-in predictors whose builders read no training throws (the SVR's fit does)."""


def _schedule(names, controllers, cases, observations, starts, config: CatchConfig, kwargs: dict,
              robot: RobotConfig, protocol: dict, executor: Executor, prebuilt: Mapping[str, Predictor],
              progress: bool = True, throws_per_task: int = THROWS_PER_TASK, handovers: Sequence[float] = (),
              adaptations: Mapping[str, tuple] | None = None, adapt_window: int = 0):
    """Predictions of every predictor per chunk of throws, then each chunk's closed loops as
    soon as its predictions are ready.

    Every task goes to ``executor``; predictors are built once (a task each, ``prebuilt`` ones
    are used as given; checkpoint loads are kept in the workers, :class:`ByName`), the cases,
    observations and starts of each chunk and each chunk's predictions are put in the
    executor's store once and shared by the tasks that read them.
    The closed loops of a fast predictor run while a slow one (SVR fit, NAE rollouts) is still
    predicting. Each predictor's handover variants (:func:`oipp_ctrl.catching.handover_predictions`,
    one per time in ``handovers`` and side) are made from its chunk's predictions here and caught
    like a predictor of their own, and so is its few-shot correction (``<name>+adapted``,
    :func:`oipp_ctrl.catching.adapted_predictions`) where ``adaptations`` holds its prior and
    posteriors (None: learned from its own answers once all are in, :func:`oipp_ctrl.catching.tick_posteriors`
    with ``adapt_window``). Returns ``(predictions, predict_seconds, outputs)``, reduced
    over the chunks in order: the content does not depend on the executor.
    """
    from oipp_ctrl import report
    from oipp_ctrl.parallel import Pipeline, chunks, release_freed_memory, span

    ex = executor
    parts = chunks(len(cases), throws_per_task)
    case_refs = [ex.put(cases[sl]) for sl in parts]
    obs_refs = [ex.put(observations[sl]) for sl in parts]
    start_refs = [ex.put(starts[sl]) for sl in parts]
    own_obs: dict[str, list] = {}

    def obs_for(predictor) -> list:
        """The chunks' observations as the predictor reads them: a predictor with a
        ``filter_config`` of its own (a learned model's training filter) filters the observations
        of another filter again, which is done here once per configuration for all chunks instead
        of in each of its tasks (the filter runs per throw: the same states to the bit)."""
        from oipp_est.ekf import refilter

        cfg = getattr(predictor, "filter_config", None)
        foreign = [i for i, o in enumerate(observations) if cfg is not None and o.filter_config is not None
                   and o.filter_config != cfg]
        if not foreign:
            return obs_refs
        key = repr(cfg)
        if key not in own_obs:
            own = list(observations)
            redone = refilter([observations[i] for i in foreign], cfg, covariances=False)
            for i, o in zip(foreign, redone, strict=True):
                own[i] = o
            own_obs[key] = [ex.put(own[sl]) for sl in parts]
        return own_obs[key]

    derived = handover_names(names, handovers)
    adaptations = {n: a for n, a in (adaptations or {}).items() if n in names and n != "oracle"}
    every = list(names) + [d for ds in derived.values() for d, _, _ in ds] + [n + ADAPTED_SUFFIX for n in adaptations]
    preds = {n: [None] * len(parts) for n in every}
    seconds = dict.fromkeys(every, 0.0)
    outs = {f"{n}/{c}": [None] * len(parts) for n in every for c in controllers}

    builds = sum(n not in prebuilt and n != "oracle" for n in names)
    total = builds + len(parts) * (len(names) + len(every) * len(controllers))  # predictions, then closed loops
    with Pipeline(ex, desc="predict + catch", progress=progress, unit="job", total=total) as pipe:
        def catch(name: str, j: int) -> None:
            ref = ex.put(preds[name][j])
            for c in controllers:
                key = f"{name}/{c}"
                pipe.submit(_catch_job, c, case_refs[j], ref, start_refs[j], robot, protocol, int(j == 0),
                            task={"predictor": name, "controller": c, "throws": span(parts[j])},
                            then=lambda out, key=key: outs[key].__setitem__(j, out))

        def predicted(name: str, j: int):
            def then(value) -> None:
                preds[name][j], sec = value
                seconds[name] += sec
                catch(name, j)
                for variant, at, truth_early in derived.get(name, ()):
                    preds[variant][j] = [handover_predictions(case, p, at, truth_early)
                                         for case, p in zip(cases[parts[j]], preds[name][j], strict=True)]
                    catch(variant, j)
                if name in adaptations and adaptations[name][1] is not None:
                    adapt(name, [j])
                elif name in adaptations and all(p is not None for p in preds[name]):
                    adapt(name, range(len(parts)))  # the posteriors need every earlier throw's answers
            return then

        def adapt(name: str, js) -> None:
            prior, posteriors = adaptations[name]
            if posteriors is None:
                posteriors = tick_posteriors(prior, cases, [p for chunk in preds[name] for p in chunk],
                                             observations, adapt_window)
            none = prior.posterior([])[:2]
            for j in js:
                preds[name + ADAPTED_SUFFIX][j] = [
                    adapted_predictions(case, p, obs, prior, *posteriors.get(case.label, none))
                    for case, p, obs in zip(cases[parts[j]], preds[name][j], observations[parts[j]], strict=True)]
                catch(name + ADAPTED_SUFFIX, j)

        def ready(name: str, predictor, ref) -> None:
            chunk_obs = obs_for(predictor)
            for j, sl in enumerate(parts):
                pipe.submit(_predict_job, name, case_refs[j], chunk_obs[j], config, ref,
                            task={"predictor": name, "throws": span(sl)}, then=predicted(name, j))

        def built(name: str):
            def then(value) -> None:
                predictor, sec = value
                seconds[name] += sec
                reading.discard(name)
                if not reading:
                    let_go()
                ready(name, predictor, ex.put(predictor))
            return then

        def let_go() -> None:
            """The training throws (60 MB for the main job) go once no build needs them."""
            if "data" in refs:
                del refs["data"]
                kwargs["train"] = kwargs["val"] = None
                release_freed_memory()

        # training throws only to the builds that read them (a copy is pickled with each task);
        # checkpoint loads stay in the worker processes (ByName): the driver loads no model, it only imports torch
        loaded = {n for n in names if n not in prebuilt and n != "oracle"
                  and _loaded_by_name(n, kwargs.get("checkpoints") or {})}
        if loaded:
            ex.preload(["oipp_learn.predictor"])  # torch, shared by the workers that load the models
        token = uuid.uuid4().hex
        no_data = {k: v for k, v in kwargs.items() if k not in ("train", "val")}
        refs = {"data": ex.put(kwargs), "none": ex.put({**no_data, "train": None, "val": None})}
        reading = set()  # the builds that were given the training throws and have not returned
        for name in names:
            if name in prebuilt:
                ready(name, prebuilt[name], ex.put(prebuilt[name]))
            elif name == "oracle":
                ready(name, None, None)
            else:
                data = "none" if name in loaded or name in _NO_TRAINING_DATA else "data"
                if data == "data":
                    reading.add(name)
                pipe.submit(build_predictor, name, refs[data], token if name in loaded else None,
                            task={"predictor": name, "build": "by name"}, then=built(name))
        if not reading:
            let_go()
    predictions = {n: [p for part in preds[n] for p in part] for n in every}
    outputs = {k: _merge_outputs(outs[k]) for k in report.keys(every, controllers)}
    return predictions, {n: seconds[n] for n in every}, outputs


def handover_names(names: Sequence[str], handovers: Sequence[float]) -> dict[str, list[tuple[str, float, bool]]]:
    """Per predictor (the oracle has none) its handover variants ``(name, time s, truth early)``:
    for each time, truth early then truth late (:func:`oipp_ctrl.catching.handover_name`)."""
    for at in handovers:
        check_handover_time(at)
    return {n: [(handover_name(n, float(at), early), float(at), early) for at in handovers for early in (True, False)]
            for n in names if n != "oracle"}


def training_throws(ds: Dataset, split: Split, seed: int) -> tuple[Dataset, Dataset]:
    """The training (augmented with ``seed``) and validation throws of the seen objects that the
    fitted predictors (SVR, EKF-drift: ``registry.needs_training``) are fitted on, in every command."""
    from oipp_est.data.split import augment, subset

    return augment(subset(ds, split, "train", "seen"), rng=seed), subset(ds, split, "val", "seen")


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
                    executor: Executor | None = None, throws_per_task: int = THROWS_PER_TASK,
                    handovers: Sequence[float] = (),
                    adaptations: Mapping[str, tuple[AdaptationPrior, Mapping | None]] | None = None,
                    adapt_window: int = 0) -> CatchRun:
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
        The observations they are given carry the filter's states without covariances
        (``state_cov`` None: no predictor of this package reads them).
    throws_per_task : int
        Throws per prediction and per closed-loop task (:data:`THROWS_PER_TASK`; 0: one task per
        predictor and pair). Results depend on it only in the last bits of batch-dependent
        predictors (the SVR), never on the executor.
    handovers : sequence of float
        Times before the impact, s: every predictor but the oracle is also caught with the truth
        until that time and its own answers after (``<name>+truth-early@<t>``), and with its own
        answers until then and the truth after (``<name>+truth-late@<t>``); see
        :func:`oipp_ctrl.catching.handover_predictions`.
    adaptations : mapping, optional
        ``{name: (prior, {throw label: (mean (B, 3), cov (B, 3, 3))})}``: the predictor is also
        caught with every throw corrected by its object's few-shot posterior before that throw
        (``<name>+adapted``, :func:`oipp_ctrl.catching.adapted_predictions`; a label without a
        posterior gets the prior's, no correction). Posteriors None: every object's caught throws
        in recording order, each corrected by what its earlier ones taught
        (:func:`oipp_ctrl.catching.tick_posteriors`: the online catcher's way, from every tick's answer).
    adapt_window : int
        Landed throws remembered per object when the posteriors are learned here (0: all).

    Raises
    ------
    oipp_ctrl.registry.UnknownControllerError
        For an unknown controller; :class:`NoCatchCasesError` when no test throw is usable;
        ValueError for a negative or non-finite handover time.
    """
    from oipp_ctrl.registry import check_controllers
    from oipp_est.ekf import observe_many

    check_controllers(controllers)
    handover_names(names, handovers)  # bad times raise before any work
    cases, trajs, starts = catch_cases(ds, split, groups, config)
    if not cases:
        raise NoCatchCasesError("no usable test throws for catching")
    observations = observe_many(trajs, ekf, covariances=False)  # no predictor reads state_cov
    checkpoints = dict(checkpoints or {})
    predictors = dict(predictors or {})
    kwargs = {"train": None, "val": None, "checkpoints": checkpoints, "seed": seed, "ekf": ekf}
    from oipp_ctrl.registry import needs_training

    if any((needs_training(n) or n in checkpoints) and n not in predictors for n in names):
        # only in ``kwargs``: the schedule lets go of them once the builds that read them are done
        kwargs["train"], kwargs["val"] = training_throws(ds, split, seed)
    from oipp_ctrl.parallel import open_executor

    t_run = time.perf_counter()
    with contextlib.nullcontext(executor) if executor is not None else open_executor(jobs) as ex:
        predictions, pred_seconds, outputs = _schedule(
            names, controllers, cases, observations, starts, config, kwargs, robot, protocol, ex, predictors,
            progress, throws_per_task, handovers, adaptations, adapt_window)
    run_seconds = time.perf_counter() - t_run
    result = {
        "radii": list(config.radii),
        "results": {k: success_rates(cases, outputs[k]["miss"], config.radii) for k in outputs},
        "bound": bound_rates(cases, starts, robot, config.radii),
        "prediction_errors": {p: prediction_errors(cases, predictions[p]) for p in predictions},
        "details": {k: {"fallbacks": o["fallbacks"], "solves": o["solves"],
                        "mean_miss": float(np.mean(np.concatenate(o["miss"])))} for k, o in outputs.items()},
        "timing": {"predict_seconds": pred_seconds, "wall_seconds": run_seconds, "executor": ex.kind,
                   "workers": ex.workers, "throws_per_task": throws_per_task,
                   "pair_seconds": {k: round(o["seconds"], 2) for k, o in outputs.items()}},
    }
    return CatchRun(result, cases, trajs, starts, predictions, outputs)
