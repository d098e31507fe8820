"""The catching simulation of the paper (Sec. IV-F, RQ3): EKF -> predictor -> controller -> robot.

For each test throw, the impact estimates of every 120 Hz tick do not depend on the robot:
they are computed once per throw and predictor (one batched ``predict_many`` call for all
throws and ticks, :func:`predict_cases`) and reused across all trials and controllers. A
controller whose trials are independent rows (the PIDs, :func:`rows_independent`) runs the
trials of all the throws of a call as one batch (:func:`simulate_throws`, the same outcomes to
the bit); the MPCs run one throw's trials per batch.

Open choices fixed here (and in :class:`CatchConfig`):

* the robot acts from the first tick that has ``history`` samples (index ``T - 1``) to the
  last sample before the impact; before that it stands at its start;
* the ground truth is the true impact (truth positions where the data have them, the
  measured path otherwise), interpolated in time: the base position at the impact instant
  is interpolated inside the tick (exact, the velocity is constant within a tick);
* a tick whose prediction does not cross the plane keeps the previous target; before any
  valid prediction the base stands still; optionally (``target_smoothing``, off by default)
  the targets are low-passed before any controller sees them (:func:`smooth_predictions`);
* trials: ``trials_per_object`` per object, dealt round-robin over its test throws, start
  uniform in the disc of ``start_radius`` around the true impact, drawn from a generator
  seeded by ``(seed, crc32(object))`` so every predictor and controller sees the same starts;
* the physical bound of a trial at radius r: a base at rest at the start can cover
  ``distance - r`` in the time from the first tick to the impact under the limits
  (:func:`oipp_ctrl.robot.reachable`).
"""

from __future__ import annotations

import math
import warnings
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from oipp_ctrl.interface import ControlInput, Controller
from oipp_ctrl.robot import Robot, RobotConfig, reachable
from oipp_est.adaptation import AdaptationPrior, ObjectMemory, throw_numbers
from oipp_est.data.formats import PAPER_PLANE_HEIGHT
from oipp_est.drift import track_frame
from oipp_est.impact import trajectory_impact
from oipp_est.types import DT, Observation, Predictor, Trajectory


@dataclass(frozen=True)
class CatchConfig:
    """Protocol of the catching simulation (paper Sec. IV-F)."""

    history: int = 15
    """Samples T before the first prediction (125 ms)."""
    radii: tuple[float, ...] = (0.05, 0.10, 0.15, 0.20)
    """Basket radii r at which success is counted, m."""
    trials_per_object: int = 100
    """Trials per object (paper: 100)."""
    start_radius: float = 0.3
    """Radius of the start disc around the true impact, m (paper 0.3; quadruped 1.0)."""
    plane_height: float = PAPER_PLANE_HEIGHT
    """Catching plane height h, m."""
    seed: int = 0
    """Seed of the start positions."""
    target_smoothing: float = 0.0
    """Time constant of a first-order low-pass on the predicted point and impact instant before
    any controller sees them, s (0: off, the paper's loop)."""

    def __post_init__(self) -> None:
        if self.history < 2 or self.trials_per_object < 1 or self.start_radius < 0 or self.target_smoothing < 0:
            raise ValueError(f"invalid CatchConfig {self}")
        object.__setattr__(self, "radii", tuple(float(r) for r in self.radii))


@dataclass(frozen=True)
class ThrowCase:
    """One test throw prepared for catching.

    Attributes
    ----------
    label, object_name, group : str
        Throw identity and ``"seen"`` / ``"unseen"``.
    impact : (2,) float
        True horizontal impact point, m.
    t_impact : float
        True impact time after the first tick, s.
    ticks : (K,) int
        Sample indices of the control ticks (the last observed sample of each prediction).
    t_ticks : (K,) float
        Their times after the first tick, s.
    landed : (2,) float
        Horizontal impact point measured at the plane (the samples' crossing: what a robot sees
        land), m; ``impact`` where the data have no truth or the samples do not cross.
    t_landed : float
        Its time after the first tick, s.
    """

    label: str
    object_name: str
    group: str
    impact: np.ndarray
    t_impact: float
    ticks: np.ndarray
    t_ticks: np.ndarray
    landed: np.ndarray
    t_landed: float


@dataclass(frozen=True)
class ThrowPredictions:
    """Impact estimates of every tick of one throw (forward-filled where invalid).

    Attributes
    ----------
    points : (K, 2) float
        Horizontal targets, m.
    time_to_go : (K,) float
        Predicted time from the tick to the impact, s.
    valid : (K,) bool
        Whether a (possibly earlier) valid prediction exists at the tick.
    cov : (K, 2, 2) float or None
        Covariance of the points, m^2.
    """

    points: np.ndarray
    time_to_go: np.ndarray
    valid: np.ndarray
    cov: np.ndarray | None = None


def prepare_case(traj: Trajectory, group: str, config: CatchConfig) -> ThrowCase | None:
    """A :class:`ThrowCase`, or None (with a warning naming it) when the throw is unusable."""
    imp = trajectory_impact(traj, config.plane_height, truth=traj.has_truth)
    if imp is None or imp.index - 1 < config.history - 1:
        warnings.warn(f"catching: {traj.label} ({traj.source}) skipped: no impact after the first "
                      f"{config.history} samples", stacklevel=2)
        return None
    ticks = np.arange(config.history - 1, imp.index)
    t0 = traj.t[ticks[0]]
    seen = trajectory_impact(traj, config.plane_height, truth=False) if traj.has_truth else None
    landed = imp if seen is None else seen
    return ThrowCase(traj.label, traj.object_name, group, imp.point[:2].copy(), float(imp.time - t0),
                     ticks, traj.t[ticks] - t0, landed.point[:2].copy(), float(landed.time - t0))


def _forward_fill(points: np.ndarray, tti: np.ndarray, cov: np.ndarray | None, t_ticks: np.ndarray
                  ) -> ThrowPredictions:
    """A tick without an answer keeps the last answer's point and impact instant (its time to go
    shortened by the time since), as the online catcher keeps its target."""
    ok = np.isfinite(points).all(axis=1) & np.isfinite(tti)
    idx = np.where(ok, np.arange(ok.size), -1)
    idx = np.maximum.accumulate(idx)
    valid = idx >= 0
    src = np.maximum(idx, 0)
    ttg = tti[src] - (t_ticks - t_ticks[src])
    return ThrowPredictions(points[src], ttg, valid, None if cov is None else cov[src])


def predict_cases(predictor: Predictor, cases: Sequence[ThrowCase], observations: Sequence[Observation],
                  plane_height: float) -> list[ThrowPredictions]:
    """Every tick's prediction of every throw, in ONE batched ``predict_many`` call."""
    queries = [(obs, int(k)) for case, obs in zip(cases, observations, strict=True) for k in case.ticks]
    batch = predictor.predict_many(queries, plane_height)
    out, start = [], 0
    for case in cases:
        sl = slice(start, start + case.ticks.size)
        start = sl.stop
        cov = None if batch.cov is None else np.asarray(batch.cov[sl], dtype=float)
        # a time to go is counted from the query's sample, which is the tick itself
        out.append(_forward_fill(np.asarray(batch.points[sl, :2], dtype=float),
                                 np.asarray(batch.time_to_impact[sl], dtype=float), cov, case.t_ticks))
    return out


def smooth_predictions(case: ThrowCase, pred: ThrowPredictions, tau: float) -> ThrowPredictions:
    """Predictions low-passed with time constant ``tau`` (s) from the first valid tick on.

    Each tick ``x_k = x_{k-1} + a (y_k - x_{k-1})``, ``a = 1 - exp(-dt_k / tau)``, on the point
    and on the predicted impact *instant* (tick time + time to go), so a steady prediction
    is unchanged. It trades lag for averaging of tick-to-tick noise; the covariance is kept.
    """
    if tau <= 0 or not pred.valid.any():
        return pred
    points = pred.points.copy()
    instant = case.t_ticks + pred.time_to_go
    first = int(np.argmax(pred.valid))
    gains = 1.0 - np.exp(-np.diff(case.t_ticks) / tau)
    for k in range(first + 1, points.shape[0]):
        points[k] = points[k - 1] + gains[k - 1] * (points[k] - points[k - 1])
        instant[k] = instant[k - 1] + gains[k - 1] * (instant[k] - instant[k - 1])
    return ThrowPredictions(points, instant - case.t_ticks, pred.valid, pred.cov)


def oracle_predictions(case: ThrowCase) -> ThrowPredictions:
    """The true impact point and time from the first tick on (the oracle predictor)."""
    k = case.ticks.size
    return ThrowPredictions(np.tile(case.impact, (k, 1)), case.t_impact - case.t_ticks, np.ones(k, dtype=bool))


def handover_name(name: str, at: float, truth_early: bool) -> str:
    """Result name of ``name`` with the truth before (``truth-early``) or from (``truth-late``)
    ``at`` s before the impact, e.g. ``ekf-physics+truth-early@0.25``."""
    return f"{name}+truth-{'early' if truth_early else 'late'}@{at:g}"


ADAPTED_SUFFIX = "+adapted"
"""Result name suffix of a predictor corrected by its object's few-shot posterior, e.g. ``ekf-physics+adapted``."""


def check_handover_time(at: float) -> None:
    """Raise ValueError unless ``at`` (s before the impact) is finite and >= 0."""
    if not (math.isfinite(at) and at >= 0):
        raise ValueError(f"handover time must be finite and >= 0 s, got {at}")


def handover_predictions(case: ThrowCase, pred: ThrowPredictions, at: float, truth_early: bool) -> ThrowPredictions:
    """``pred`` with the oracle's answers at some ticks: a reference for where prediction error costs catches.

    With ``truth_early`` the ticks whose true time to impact is at least ``at`` s get the truth
    (perfect early prediction, the predictor's own answers for the last ``at`` s); otherwise
    the ticks below ``at`` s do (the predictor's answers early, perfect late prediction). The
    truth is the true point and time to go with a zero covariance (where ``pred`` has one).
    """
    check_handover_time(at)
    true_ttg = case.t_impact - case.t_ticks
    use = true_ttg >= at if truth_early else true_ttg < at
    points, ttg = pred.points.copy(), pred.time_to_go.copy()
    points[use], ttg[use] = case.impact, true_ttg[use]
    cov = None
    if pred.cov is not None:
        cov = pred.cov.copy()
        cov[use] = 0.0
    return ThrowPredictions(points, ttg, pred.valid | use, cov)


def adapted_predictions(case: ThrowCase, pred: ThrowPredictions, obs: Observation, prior: AdaptationPrior,
                        mean: np.ndarray, cov: np.ndarray) -> ThrowPredictions:
    """``pred`` corrected by an object's few-shot posterior (:mod:`oipp_est.adaptation`).

    Each valid tick's point and time to go move by the posterior mean at its predicted time to
    go (the point in the frame of the filter's velocity at the tick), and its covariance becomes
    the adapted one; invalid ticks stay as they are.

    Parameters
    ----------
    obs : Observation
        The throw's observation (``states`` at ``case.ticks`` give the velocities).
    prior : AdaptationPrior
    mean, cov : (B, 3), (B, 3, 3) float
        The posterior of the throw's object before the throw (:meth:`AdaptationPrior.posterior`).
    """
    frame = track_frame(obs.states[case.ticks, 3:6])
    points, ttg, pcov, _ = prior.apply(pred.points, pred.time_to_go, frame, mean, cov)
    keep = ~pred.valid
    points[keep], ttg[keep] = pred.points[keep], pred.time_to_go[keep]
    if pred.cov is not None:
        pcov[keep] = pred.cov[keep]
    else:
        pcov[keep] = 0.0
    return ThrowPredictions(points, ttg, pred.valid, pcov)


def tick_posteriors(prior: AdaptationPrior, cases: Sequence[ThrowCase], preds: Sequence[ThrowPredictions],
                    observations: Sequence[Observation], window: int = 0) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Each throw's few-shot posterior before it was thrown, learned as the online catcher learns.

    Every object's throws are taken in recording order (:func:`oipp_est.adaptation.throw_numbers`
    of the labels); each gets its object's posterior from the throws before it, and is then
    recorded in an :class:`~oipp_est.adaptation.ObjectMemory`: the errors of its valid ticks'
    answers against the impact measured at the plane (``ThrowCase.landed``, what the robot sees
    land), the answer's time to go as the lead.

    Parameters
    ----------
    cases, preds, observations : sequences of equal length
        The caught throws, the predictor's answers to them and their observations.
    window : int
        Landed throws the memory keeps per object (0: all).

    Returns
    -------
    dict
        ``{label: (mean (B, 3), cov (B, 3, 3))}``, as :func:`adapted_predictions` takes them.
    """
    if not len(cases) == len(preds) == len(observations):
        raise ValueError(f"tick_posteriors: {len(cases)} cases, {len(preds)} predictions, "
                         f"{len(observations)} observations")
    order = throw_numbers([c.label for c in cases])
    memory, out = ObjectMemory(prior, window), {}
    for i in sorted(range(len(cases)), key=lambda i: (cases[i].object_name, order[i])):
        case, pred = cases[i], preds[i]
        out[case.label] = memory.posterior(case.object_name)[:2]
        v = pred.valid
        memory.record_answers(case.object_name, pred.points[v], pred.time_to_go[v],
                              observations[i].states[case.ticks[v], 3:6], case.landed, case.t_landed - case.t_ticks[v])
    return out


def trial_starts(cases: Sequence[ThrowCase], config: CatchConfig) -> list[np.ndarray]:
    """Start positions ``(B_i, 2)`` m of the trials dealt to each case (per object, seeded)."""
    starts: list[list[np.ndarray]] = [[] for _ in cases]
    by_object: dict[str, list[int]] = {}
    for i, case in enumerate(cases):
        by_object.setdefault(case.object_name, []).append(i)
    for name, idx in by_object.items():
        rng = np.random.default_rng([config.seed, zlib.crc32(name.encode())])
        radius = config.start_radius * np.sqrt(rng.uniform(size=config.trials_per_object))
        angle = rng.uniform(0.0, 2 * np.pi, size=config.trials_per_object)
        offsets = radius[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
        for trial, off in enumerate(offsets):
            i = idx[trial % len(idx)]
            starts[i].append(cases[i].impact + off)
    return [np.array(s).reshape(-1, 2) for s in starts]


@dataclass(frozen=True)
class ThrowOutcome:
    """What happened in the trials of one throw.

    Attributes
    ----------
    miss : (B,) float
        Horizontal distance from the base to the true impact at the impact instant, m.
    path : (K + 1, B, 2) float
        Base positions at the first tick and after each tick, m.
    """

    miss: np.ndarray
    path: np.ndarray


def _tick_inputs(preds: Sequence[ThrowPredictions], sizes: np.ndarray, owner: np.ndarray, ticks: int):
    """Each tick's targets ``(T, R, 2)``, times to go and validity ``(T, R)`` and covariances
    ``(T, R, 2, 2)`` (or None) of the R trial rows, row ``r`` reading throw ``owner[r]``'s
    prediction. Past a throw's last tick (ticks its rows do not use) its last prediction is
    repeated, without target (a controller counts no fault there)."""
    at = np.minimum(np.arange(ticks)[None, :], sizes[:, None] - 1)  # (J, T) tick read by each throw
    points = np.stack([p.points[a] for p, a in zip(preds, at, strict=True)])[owner]  # (R, T, 2)
    ttg = np.stack([p.time_to_go[a] for p, a in zip(preds, at, strict=True)])[owner]
    inside = np.arange(ticks)[None, :] < sizes[:, None]
    valid = np.stack([p.valid[a] & ok for p, a, ok in zip(preds, at, inside, strict=True)])[owner]
    cov = None
    if preds[0].cov is not None:
        cov = np.ascontiguousarray(np.stack([p.cov[a] for p, a in zip(preds, at, strict=True)])[owner].swapaxes(0, 1))
    return (np.ascontiguousarray(points.swapaxes(0, 1)), np.ascontiguousarray(ttg.T), np.ascontiguousarray(valid.T),
            cov)


def _closed_loop(controller: Controller, robot: RobotConfig, starts: np.ndarray, targets: np.ndarray,
                 time_to_go: np.ndarray, valid: np.ndarray, cov: np.ndarray | None) -> np.ndarray:
    """Base positions ``(T + 1, R, 2)`` at the first tick and after each of the T ticks."""
    ticks, batch = valid.shape
    base = Robot(robot, starts)
    controller.reset(batch)
    path = np.empty((ticks + 1, batch, 2))
    path[0] = base.position
    for i in range(ticks):
        inp = ControlInput(base.position.copy(), base.velocity.copy(), base.preview_velocities(), targets[i],
                           time_to_go[i], valid[i], None if cov is None else cov[i])
        path[i + 1] = base.step(controller.command(inp))
    return path


def _miss(case: ThrowCase, path: np.ndarray, robot: RobotConfig) -> np.ndarray:
    """Distance to the true impact of the bases ``path (K + 1, B, 2)`` at the impact instant, m."""
    # impact between the last tick and the next sample: interpolate inside that tick
    frac = np.clip((case.t_impact - case.t_ticks[-1]) / robot.dt, 0.0, 1.0)
    at_impact = path[-2] + frac * (path[-1] - path[-2])
    return np.linalg.norm(at_impact - case.impact, axis=1)


def simulate_throw(case: ThrowCase, pred: ThrowPredictions, controller: Controller, robot: RobotConfig,
                   starts: np.ndarray) -> ThrowOutcome:
    """Run the closed loop of one throw for the B trials starting at ``starts (B, 2)``."""
    k = case.ticks.size
    owner = np.zeros(starts.shape[0], dtype=int)
    path = _closed_loop(controller, robot, starts, *_tick_inputs([pred], np.array([k]), owner, k))
    return ThrowOutcome(_miss(case, path, robot), path)


def rows_independent(controller: Controller) -> bool:
    """Whether ``controller`` treats the trials of a batch as independent rows, every operation
    elementwise per trial (the PID family), so that the trials of several throws can share
    one batch with the same results to the bit. The MPCs solve the trials one after the other
    with one warm-started solver: their batches stay one throw each."""
    from oipp_ctrl.pid import PIDController

    return type(controller) is PIDController


def simulate_throws(cases: Sequence[ThrowCase], preds: Sequence[ThrowPredictions], controller: Controller,
                    robot: RobotConfig, starts: Sequence[np.ndarray]) -> list[ThrowOutcome]:
    """:func:`simulate_throw` of several throws as ONE batch of all their trials.

    For a controller whose trials are independent rows (:func:`rows_independent`): each row
    reads its own throw's prediction, and the loop runs to the longest throw's last tick;
    a throw's outcome is read from its rows up to its own last tick, so it is the one
    :func:`simulate_throw` gives (tested to the bit), at one controller call per tick of the
    longest throw instead of one per tick of every throw.
    """
    sizes = np.array([c.ticks.size for c in cases])
    owner = np.concatenate([np.full(st.shape[0], j) for j, st in enumerate(starts)]).astype(int)
    path = _closed_loop(controller, robot, np.concatenate(starts).reshape(-1, 2),
                        *_tick_inputs(preds, sizes, owner, int(sizes.max())))
    out, lo = [], 0
    for case, k, st in zip(cases, sizes, starts, strict=True):
        own = path[: k + 1, lo : lo + st.shape[0]]
        lo += st.shape[0]
        out.append(ThrowOutcome(_miss(case, own, robot), own))
    return out


def physical_bound(case: ThrowCase, starts: np.ndarray, robot: RobotConfig, radii: Sequence[float]) -> np.ndarray:
    """Whether each trial's target is reachable at all at each radius, ``(B, R)`` bool."""
    dist = np.linalg.norm(starts - case.impact, axis=1)
    need = np.maximum(dist[:, None] - np.asarray(radii)[None, :], 0.0)
    return reachable(robot, need, np.full(need.shape, case.t_impact))


def run_controller(cases: Sequence[ThrowCase], predictions: Sequence[ThrowPredictions],
                   starts: Sequence[np.ndarray], make_controller: Callable[[], Controller],
                   robot: RobotConfig, keep_paths: int = 1, progress=None) -> dict:
    """All trials of all cases with one predictor and one controller.

    Returns
    -------
    dict
        ``miss`` list of (B_i,) arrays per case, ``paths`` the first ``keep_paths`` cases'
        paths, ``fallbacks`` / ``solves`` where the controller counts them.
    """
    controller = make_controller()
    misses, paths = [], []
    used = [i for i, st in enumerate(starts) if st.shape[0]]
    if used and rows_independent(controller) and len({predictions[i].cov is None for i in used}) == 1:
        # one batch of every trial (the same outcomes)
        outcomes = dict(zip(used, simulate_throws([cases[i] for i in used], [predictions[i] for i in used],
                                                  controller, robot, [starts[i] for i in used]), strict=True))
    else:
        outcomes = None
    for i, (case, pred, st) in enumerate(zip(cases, predictions, starts, strict=True)):
        if st.shape[0] == 0:
            misses.append(np.zeros(0))
            continue
        out = outcomes[i] if outcomes is not None else simulate_throw(case, pred, controller, robot, st)
        misses.append(out.miss)
        if i < keep_paths:
            paths.append(out.path[:, 0])
        if progress is not None:
            progress.update(1)
    return {"miss": misses, "paths": paths, "fallbacks": int(getattr(controller, "fallbacks", 0)),
            "solves": int(getattr(controller, "solves", 0))}


def radius_rates(misses: np.ndarray, radii: Sequence[float]) -> dict[str, float]:
    """Share of the ``misses (N,)`` m within each radius, ``{"0.05": share, ...}`` (NaN without trials)."""
    misses = np.asarray(misses, dtype=float)
    return {f"{r:.2f}": float(np.mean(misses <= r)) if misses.size else math.nan for r in radii}


def _success_by(cases: Sequence[ThrowCase], misses: Sequence[np.ndarray], radii: Sequence[float],
                key: Callable[[ThrowCase], str], names: Sequence[str]) -> dict:
    """Success rate per radius of the trials of each ``name`` of ``key(case)`` (names without trials left out)."""
    out: dict[str, dict[str, float]] = {}
    for name in names:
        m = [mi for c, mi in zip(cases, misses, strict=True) if key(c) == name]
        if not m or sum(x.size for x in m) == 0:
            continue
        out[name] = radius_rates(np.concatenate(m), radii)
    return out


def success_rates(cases: Sequence[ThrowCase], misses: Sequence[np.ndarray], radii: Sequence[float]) -> dict:
    """Success rate per group and radius: ``{"seen": {"0.05": sr, ...}, "unseen": {...}}``."""
    return _success_by(cases, misses, radii, lambda c: c.group, ("seen", "unseen"))


def object_success_rates(cases: Sequence[ThrowCase], misses: Sequence[np.ndarray], radii: Sequence[float]) -> dict:
    """Success rate per object and radius: ``{object: {"0.05": sr, ...}}`` (objects with trials)."""
    return _success_by(cases, misses, radii, lambda c: c.object_name, sorted({c.object_name for c in cases}))


def prediction_errors(cases: Sequence[ThrowCase], predictions: Sequence[ThrowPredictions]) -> dict:
    """Mean point error (m) and mean absolute time-to-impact error (s) over every valid tick.

    The MPC plans with both; the PID uses the point only. Returns ``{"point": m, "time": s}``.
    """
    point, time = [], []
    for case, pred in zip(cases, predictions, strict=True):
        ok = pred.valid
        point.append(np.linalg.norm(pred.points[ok] - case.impact, axis=1))
        time.append(np.abs(pred.time_to_go[ok] - (case.t_impact - case.t_ticks[ok])))
    return {"point": float(np.mean(np.concatenate(point))), "time": float(np.mean(np.concatenate(time)))}


def bound_rates(cases: Sequence[ThrowCase], starts: Sequence[np.ndarray], robot: RobotConfig,
                radii: Sequence[float]) -> dict:
    """Share of trials whose target is reachable under the limits, per group and radius."""
    out: dict[str, dict[str, float]] = {}
    for group in ("seen", "unseen"):
        rows = [physical_bound(c, s, robot, radii) for c, s in zip(cases, starts, strict=True)
                if c.group == group and s.shape[0]]
        if rows:
            allb = np.concatenate(rows)
            out[group] = {f"{r:.2f}": float(v) for r, v in zip(radii, allb.mean(axis=0), strict=True)}
    return out


def robot_dt_check(traj: Trajectory) -> None:
    """Raise ValueError if a throw's sampling is far from the robot's 120 Hz tick."""
    step = float(np.median(np.diff(traj.t)))
    if abs(step - DT) > 0.1 * DT:
        raise ValueError(f"{traj.label}: median sample step {step:.4f} s, the catching loop runs at {DT:.4f} s")
