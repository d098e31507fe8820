"""The online catcher: one motion-capture sample in, one base velocity command out, every tick.

:class:`Catcher` owns the chain a robot runs once per 120 Hz frame: the online EKF step
(:class:`oipp_est.ekf_online.OnlineEKF`), the predictor's online form
(:func:`oipp_est.online.online_form`, incremental, no re-filtering), the controller, and the
queue of commands issued but not yet applied under the actuation latency. The base state is
either measured (passed to :meth:`Catcher.step`) or simulated by the catcher's own
:class:`oipp_ctrl.robot.Robot` from the commands it issues.

The loop of one throw follows the offline closed loop of :mod:`oipp_ctrl.catching` tick for
tick, so the commands are the same (tests hold them equal to 1e-9):

* a throw starts at the first valid sample (after the previous throw ended): the filter,
  predictor and controller are reset;
* before ``history`` samples the base is commanded to stand (status ``tracking``);
* from then on every sample gives a prediction; an invalid one (non-finite, or the predictor
  raised) keeps the previous valid target, before any valid one the base stands; the target
  may be low-passed (``target_smoothing``) as the offline loop does;
* the throw ends at the first sample accepted by the filter at or below the plane, below the
  previous accepted one, which was above it (status ``done``, zero command); the catcher then
  re-arms by itself: the next valid sample above the plane starts a new throw (a throw always
  starts above the plane). Commands still pending from the previous throw are taken as
  applied when the new one starts later than the latency.

Faults never stop or poison the catcher. Each is counted in :attr:`Catcher.events` and named
in the tick's :attr:`Command.events`:

``bad_sample`` (NaN, inf or farther than ``max_position`` from the origin: treated as a
missing frame), ``gated`` (a sample the filter's innovation gate rejected, e.g. an outlier),
``frame_gap`` (one or more frames missing before this one: the filter bridges the gap, and the
queue of pending commands, like the simulated base, takes the last command as held through the
missing ticks, as a robot that gets no new command does),
``missed_frame`` (``step(t, None)``: a frame that did not come in time, e.g. told by a
watchdog on the frame clock: the filter predicts through it and the tick is commanded as
usual, so the robot is not left holding the previous command; a sample of that frame that
arrives afterwards is ``late_sample``: while that frame is still the throw's latest, it
becomes the frame's measurement after all (``late_update``: the filter and the predictor are
revised to what they would be had it come in time, :meth:`OnlineEKF.revise`, so the next
ticks' estimates are those of the offline loop again; the frame's command is not taken back), else, or
with a predictor whose online form cannot revise, it is ignored),
``bad_base`` (a non-finite or malformed measured base state: the last good one is used),
``stale_stamp`` (a stamp not after the previous one: the sample is ignored and
the last command repeated), ``gap`` (a stamp more than ``max_gap`` s after the previous one:
the throw is dropped and a new one may start), ``filter_fault`` (the filter raised or became
non-finite: the throw is dropped), ``predictor_fault`` / ``predictor_nan`` (the previous
target is kept), ``controller_fault`` (the controller raised or gave a non-finite command: a
stop command, which the robot's acceleration limit turns into braking), ``no_base`` (no
measured base state yet: stand), ``overrun`` (a tick longer than ``deadline``).

Few-shot adaptation (:mod:`oipp_est.adaptation`): given an :class:`~oipp_est.adaptation.ObjectMemory`
(``memory``) the catcher corrects every estimate of a throw of :attr:`Catcher.object_name` by
that object's posterior before the throw (the point, the time to impact, and the covariance and
time variance the controller reads), and once the throw lands (status ``done``) it records the
raw estimates' errors against the impact it measured: the crossing of the plane interpolated
between the last accepted sample above it and the first at or below it, as the offline
protocol defines the impact of a recording. A dropped throw teaches nothing.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from oipp_ctrl.interface import ControlInput, Controller
from oipp_ctrl.robot import Robot, RobotConfig, next_velocity, saturate_norm
from oipp_est.adaptation import ObjectMemory
from oipp_est.data.formats import PAPER_PLANE_HEIGHT
from oipp_est.drift import track_frame
from oipp_est.ekf import EKFConfig
from oipp_est.ekf_online import OnlineEKF, Posterior
from oipp_est.online import OnlinePredictor, online_form
from oipp_est.types import DT, Predictor

IDLE, TRACKING, CATCHING, DONE = "idle", "tracking", "catching", "done"
"""Statuses of a tick: no throw; collecting the history; commanding the base; throw ended."""


@dataclass(frozen=True)
class CatcherConfig:
    """What the catcher needs beyond the predictor, the controller and the robot."""

    plane_height: float = PAPER_PLANE_HEIGHT
    """Catching plane z = h, m."""
    history: int = 15
    """Samples before the first prediction (the offline protocol's T)."""
    target_smoothing: float = 0.0
    """Time constant of the low-pass on the predicted point and impact instant, s (0: off)."""
    ekf: EKFConfig | None = None
    """Filter for predictors that read measurements only (None: ``EKFConfig()``)."""
    max_position: float = 100.0
    """Samples farther than this from the origin are faults, m."""
    max_gap: float = 0.25
    """A stamp this long after the previous sample drops the throw in progress, s."""
    deadline: float = DT
    """A tick longer than this counts as an overrun, s."""

    def __post_init__(self) -> None:
        if self.history < 2:
            raise ValueError(f"CatcherConfig.history must be >= 2, got {self.history}")
        for name in ("target_smoothing", "max_position", "max_gap", "deadline"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0) or (name != "target_smoothing" and value == 0):
                raise ValueError(f"CatcherConfig.{name} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class TickTiming:
    """Wall time of one tick's parts, ms."""

    filter_ms: float
    predict_ms: float
    control_ms: float
    total_ms: float


@dataclass(frozen=True)
class Command:
    """The catcher's answer to one sample.

    Attributes
    ----------
    t : float
        Stamp of the sample it answers, s.
    velocity : (2,) float
        Base velocity command, m/s, within the robot's speed norm.
    status : str
        ``idle``, ``tracking``, ``catching`` or ``done``.
    impact : (3,) float or None
        Current impact estimate (the controller's target), m.
    time_to_impact : float
        Predicted time from this sample to the impact, s (NaN without an estimate).
    cov : (2, 2) float or None
        Covariance of the impact point, m^2, where the predictor gives one.
    throw : int
        Throws started since the catcher was built (0 before the first).
    tick : int
        Index of the sample within its throw (-1 outside a throw).
    events : tuple of str
        Faults of this tick (see the module docstring).
    timing : TickTiming
        Where the tick's time went.
    tti_var : float or None
        Variance of the time to impact, s^2, where the predictor gives one.
    """

    t: float
    velocity: np.ndarray
    status: str
    impact: np.ndarray | None
    time_to_impact: float
    cov: np.ndarray | None
    throw: int
    tick: int
    events: tuple[str, ...]
    timing: TickTiming
    tti_var: float | None = None


class Catcher:
    """Online EKF -> online predictor -> controller -> base command (see the module docstring).

    Parameters
    ----------
    predictor : Predictor or OnlinePredictor
        Any predictor; its online form is used.
    controller : Controller
        Driven at batch 1.
    robot : RobotConfig
        The base's limits and actuation latency.
    config : CatcherConfig, optional
    memory : ObjectMemory, optional
        Few-shot adaptation to the thrown object (see the module docstring); None: off.
    """

    def __init__(self, predictor: Predictor | OnlinePredictor, controller: Controller, robot: RobotConfig,
                 config: CatcherConfig | None = None, memory: ObjectMemory | None = None) -> None:
        self.config = config or CatcherConfig()
        self.memory = memory
        """The landed throws of each object (few-shot adaptation), or None."""
        self.object_name = ""
        """Object of the throws to come: its memory corrects their estimates and learns from them
        (set during a throw, it applies from the next one)."""
        self.robot = robot
        self.controller = controller
        self.online = online_form(predictor)
        self.filter_config = self.online.filter_config or self.config.ekf or EKFConfig()
        self.ekf = OnlineEKF(self.filter_config)
        self.events: Counter[str] = Counter()
        """Every event counted since the catcher was built."""
        self.throws = 0
        """Throws started."""
        self.ticks = 0
        """Samples handled."""
        self._zero = np.zeros(2)
        self.reset()

    @classmethod
    def from_names(cls, predictor: str, controller: str, protocol: str | dict = "paper", *,
                   plane_height: float = PAPER_PLANE_HEIGHT, checkpoints: dict[str, str] | None = None,
                   ekf: EKFConfig | None = None, train=None, val=None, seed: int = 0,
                   **config) -> Catcher:
        """A catcher from a protocol (name, TOML path or loaded dict), a predictor and a controller name.

        ``checkpoints`` maps learned predictor names to checkpoint files; ``train`` / ``val``
        are the training throws the SVR is fitted on; ``config`` overrides
        :class:`CatcherConfig` fields.
        """
        from oipp_ctrl.protocol import catch_config, load_protocol, robot_config
        from oipp_ctrl.registry import make_controller, make_predictor

        spec = load_protocol(protocol) if isinstance(protocol, str) else protocol
        robot = robot_config(spec)
        catch, _ = catch_config(spec, plane_height, seed)
        pred = make_predictor(predictor, train=train, val=val, checkpoints=checkpoints, seed=seed, ekf=ekf)
        defaults = {"plane_height": plane_height, "history": catch.history,
                    "target_smoothing": catch.target_smoothing, "ekf": ekf}
        return cls(pred, make_controller(controller, robot, spec), robot, CatcherConfig(**{**defaults, **config}))

    def warm_up(self) -> None:
        """Run one synthetic ballistic throw through the chain, then forget it (counters included).

        The first call of each part builds what it caches (the rollout's compiled steps, the
        solver's factorisation), which would otherwise land on the first real tick.
        """
        t = np.arange(60) / 120.0
        p = np.column_stack([2.0 * t, 0.2 * t, self.config.plane_height + 1.0 + 3.0 * t - 4.905 * t**2])
        self.reset(base_position=p[-1, :2])
        memory, self.memory = self.memory, None  # the synthetic throw teaches the memory nothing
        try:
            for tk, pk in zip(t, p, strict=True):
                self.step(tk, pk)
        finally:
            self.memory = memory
        self.events.clear()
        self.throws = self.ticks = 0
        self.reset()

    # -- state --------------------------------------------------------------------------
    def reset(self, base_position: np.ndarray | None = None) -> None:
        """Forget the throw, the pending commands and the base; optionally place a simulated base.

        With ``base_position`` (2,) m the catcher simulates the base itself (at rest there)
        and :meth:`step` needs no measured base state; without it the base must be measured.
        """
        self._t: float | None = None
        self._t_missed = -math.inf  # stamp of the last frame commanded as missed
        self._end_throw(IDLE)
        self._queue: deque[np.ndarray] = deque([self._zero] * self.robot.delay_ticks)
        self._t_last_command = -math.inf
        self._sim = None if base_position is None else Robot(self.robot, np.asarray(base_position, float)[None])
        self._base: tuple[np.ndarray, np.ndarray] | None = None
        self._last_command = self._zero

    def _end_throw(self, status: str) -> None:
        """End the throw in progress; a ``done`` throw keeps its last estimate for the commands that follow."""
        self.status = status
        self._n = 0
        self._z_last = -math.inf
        if status != DONE:
            self._forget_target()

    def _forget_target(self) -> None:
        self._raw: tuple[np.ndarray, float, np.ndarray | None, float | None] | None = None
        self._target: np.ndarray | None = None
        self._instant = math.nan
        self._cov: np.ndarray | None = None
        self._tti_var: float | None = None
        self._t_tick_prev = math.nan
        self._log: list[tuple[float, np.ndarray, float, np.ndarray]] = []  # raw estimates, for the memory
        self._posterior = None
        self._throw_object = self.object_name  # the object the throw in flight is of
        self._post: Posterior | None = None
        self._accepted: tuple[float, np.ndarray] | None = None

    def _start_throw(self, t: float) -> None:
        self._forget_target()
        self.ekf.reset()
        self.online.reset()
        self.controller.reset(1)
        self._throw_object = self.object_name  # a name given during the throw applies to the next one
        if self.memory is not None:
            self._posterior = self.memory.posterior(self._throw_object)[:2]
        self.throws += 1
        self.status = TRACKING
        self._n = 0
        self._t_first, self._frames = t, 1  # the throw's frame clock: frames received or held
        if t - self._t_last_command > self.robot.latency + self.robot.dt:
            self._queue = deque([self._zero] * self.robot.delay_ticks)  # the pending commands were applied

    @property
    def base(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The base's position (2,) m and velocity (2,) m/s as last measured or simulated."""
        if self._sim is not None:
            return self._sim.position[0].copy(), self._sim.velocity[0].copy()
        return self._base

    # -- one tick -----------------------------------------------------------------------
    def step(self, t: float, xyz: np.ndarray, base_position: np.ndarray | None = None,
             base_velocity: np.ndarray | None = None) -> Command:
        """Handle one motion-capture sample and return the base command for it.

        Parameters
        ----------
        t : float
            Sample stamp, s.
        xyz : (3,) float or None
            Measured object position, m (NaN: a bad sample; None: the frame did not come, the
            tick is commanded from the prediction alone).
        base_position, base_velocity : (2,) float, optional
            Measured base state, m and m/s (a simulated base needs none).
        """
        t0 = time.perf_counter_ns()
        events: list[str] = []
        self.ticks += 1
        if base_position is not None and base_velocity is not None:
            pos, vel = np.asarray(base_position, float), np.asarray(base_velocity, float)
            if pos.shape == (2,) and vel.shape == (2,) and np.isfinite(pos).all() and np.isfinite(vel).all():
                self._base = (pos, vel)
            else:
                events.append("bad_base")
        t = float(t)
        missed = xyz is None
        z = np.full(3, np.nan) if missed else np.asarray(xyz, dtype=float).reshape(-1)
        if not missed and abs(t - self._t_missed) < 0.5 * self.robot.dt:
            events.append("late_sample")  # its frame was already commanded as missed
            t1 = time.perf_counter_ns()
            self._late_update(t, z, events)
            return self._finish(t, self._last_command, events, t0, time.perf_counter_ns() - t1, 0, 0,
                                advance=False)
        if not math.isfinite(t) or (self._t is not None and t <= self._t):
            events.append("stale_stamp")
            return self._finish(t, self._last_command, events, t0, 0, 0, 0, advance=False)
        if missed:
            events.append("missed_frame")
            self._t_missed = t
        elif not self._plausible(z):
            events.append("bad_sample")
            z = np.full(3, np.nan)
        if self.status in (TRACKING, CATCHING) and self._t is not None:
            if t - self._t > self.config.max_gap:
                events.append("gap")
                self._end_throw(IDLE)
            else:
                missing = round((t - self._t_first) / self.robot.dt) - self._frames
                if missing >= 1:  # counted on the throw's frame clock: a jittered stamp is no gap
                    events.append("frame_gap")
                    self._hold(missing)
                    self._frames += missing
                self._frames += 1
        valid = bool(np.isfinite(z).all())
        if self.status in (IDLE, DONE) and valid and z[2] > self.config.plane_height:
            self._start_throw(t)
        self._t = t
        if self.status not in (TRACKING, CATCHING):
            return self._finish(t, self._zero, events, t0, 0, 0, 0)
        t1 = time.perf_counter_ns()
        post = self._filter(t, z, events)
        t2 = time.perf_counter_ns()
        if post is None:
            return self._finish(t, self._zero, events, t0, t2 - t1, 0, 0)
        self._post = post
        self._n += 1
        if self._crossed(t, post, z, valid, events):
            return self._finish(t, self._zero, events, t0, t2 - t1, 0, 0)
        if self._n < self.config.history:
            return self._finish(t, self._zero, events, t0, t2 - t1, 0, 0)
        self.status = CATCHING
        self._predict(t, events)
        t3 = time.perf_counter_ns()
        u = self._control(t, events)
        t4 = time.perf_counter_ns()
        return self._finish(t, u, events, t0, t2 - t1, t3 - t2, t4 - t3)

    def _hold(self, ticks: int) -> None:
        """Account for ``ticks`` frames that never came: the robot held the last command through them."""
        for _ in range(ticks):
            if self.robot.delay_ticks:
                self._queue.append(self._last_command)
                self._queue.popleft()
            if self._sim is not None:
                self._sim.step(self._last_command[None])

    def _plausible(self, z: np.ndarray) -> bool:
        """Whether a sample is a finite position (3,) within ``max_position`` of the origin."""
        return z.shape == (3,) and bool(np.isfinite(z).all()) and float(np.abs(z).max()) <= self.config.max_position

    def _crossed(self, t: float, post: Posterior, z: np.ndarray, valid: bool, events: list[str]) -> bool:
        """Whether an accepted sample ends the throw at the plane (then ended); counts a gated one."""
        if valid and not post.accepted:
            events.append("gated")
        if post.accepted and z[2] <= self.config.plane_height < self._z_last:
            self._learn(t, z)
            self._end_throw(DONE)
            return True
        if post.accepted:
            self._z_last = float(z[2])
            self._accepted = (t, z.copy())
        return False

    def _learn(self, t: float, z: np.ndarray) -> None:
        """Record the landed throw's raw estimates' errors in the memory (the impact measured at the plane)."""
        if self.memory is None or not self._log or self._accepted is None:
            return
        t0, z0 = self._accepted
        w = (z0[2] - self.config.plane_height) / (z0[2] - z[2])
        point, instant = z0 + w * (z - z0), t0 + w * (t - t0)
        ts, points, ttis, velocities = (np.array(c, dtype=float) for c in zip(*self._log, strict=True))
        self.memory.record_answers(self._throw_object, points, ttis, velocities, point, instant - ts)

    def _late_update(self, t: float, z: np.ndarray, events: list[str]) -> None:
        """The late sample of the frame last commanded as missed, as that frame's measurement,
        while the frame is the throw's latest and the predictor's online form can revise."""
        if (self.status not in (TRACKING, CATCHING) or self._t != self._t_missed
                or not callable(getattr(self.online, "revise", None)) or not self._plausible(z)):
            return
        self._t_missed = -math.inf  # one revision per missed frame
        post = self._filter(t, z, events, revise=True)
        if post is None:
            return
        self._t = t
        events.append("late_update")
        self._crossed(t, post, z, True, events)

    def _filter(self, t: float, z: np.ndarray, events: list[str], revise: bool = False) -> Posterior | None:
        """Filter and predictor fed one sample (``revise``: in place of the last one)."""
        try:
            post = self.ekf.revise(t, z) if revise else self.ekf.step(t, z)
            ok = bool(np.isfinite(post.x).all() and np.isfinite(post.P).all())
        except (ValueError, ArithmeticError, np.linalg.LinAlgError):
            ok = False
        if not ok:
            events.append("filter_fault")
            self._end_throw(IDLE)
            return None
        try:
            if revise:
                self.online.revise(t, z, post)
            else:
                self.online.update(t, z, post)
        except Exception:  # a user predictor's fault must not stop the catcher
            events.append("predictor_fault")
        return post

    def _predict(self, t: float, events: list[str]) -> None:
        """Update the target: the new estimate where valid, else the last valid one (then smoothed)."""
        try:
            est = self.online.predict(self.config.plane_height)
            point, tti = np.asarray(est.point, dtype=float), float(est.time_to_impact)
            if np.isfinite(point).all() and math.isfinite(tti):
                self._raw = (point, tti, None if est.cov is None else np.asarray(est.cov, dtype=float),
                             getattr(est, "tti_var", None))
                if self._posterior is not None and self._post is not None:
                    self._raw = self._adapted(t, point, tti)
            else:
                events.append("predictor_nan")
        except Exception:  # a user predictor's fault must not stop the catcher
            events.append("predictor_fault")
        t_prev, self._t_tick_prev = self._t_tick_prev, t
        if self._raw is None:
            return
        point, tti, self._cov, self._tti_var = self._raw
        instant = t + tti
        tau = self.config.target_smoothing
        if tau > 0 and self._target is not None:
            a = 1.0 - math.exp(-(t - t_prev) / tau)
            point = self._target + a * (point - self._target)
            instant = self._instant + a * (instant - self._instant)
        self._target, self._instant = point, instant

    def _adapted(self, t: float, point: np.ndarray, tti: float) -> tuple:
        """The raw estimate logged for the memory, and corrected by the object's posterior."""
        velocity = self._post.x[3:6].copy()
        self._log.append((t, point.copy(), tti, velocity))
        p, tt, cov, var = self.memory.prior.apply(point[None], np.array([tti]), track_frame(velocity[None]),
                                                  *self._posterior)
        return p[0], float(tt[0]), cov[0], float(var[0])

    def _control(self, t: float, events: list[str]) -> np.ndarray:
        base = self.base
        if base is None:
            events.append("no_base")
            return self._zero
        if self._target is None:
            return self._zero  # no valid prediction yet: stand, as the offline loop does
        pos, vel = base
        pending = self._preview(vel)
        inp = ControlInput(pos[None], vel[None], pending, self._target[None, :2], np.array([self._instant - t]),
                           np.ones(1, dtype=bool), None if self._cov is None else self._cov[None])
        try:
            u = np.asarray(self.controller.command(inp), dtype=float)[0]
        except Exception:  # a controller's fault must not stop the catcher
            events.append("controller_fault")
            return self._zero
        if u.shape != (2,) or not np.isfinite(u).all():
            events.append("controller_fault")
            return self._zero
        return u

    def _preview(self, velocity: np.ndarray) -> np.ndarray:
        """Velocities the pending commands will produce, ``(d, 1, 2)`` (as ``Robot.preview_velocities``)."""
        out = np.empty((len(self._queue), 1, 2))
        v = velocity
        for i, cmd in enumerate(self._queue):
            v = next_velocity(self.robot, v, cmd)
            out[i, 0] = v
        return out

    def _finish(self, t: float, u: np.ndarray, events: list[str], t0: int, f_ns: int, p_ns: int, c_ns: int,
                advance: bool = True) -> Command:
        u = saturate_norm(u, self.robot.max_speed)
        if advance:
            if self.robot.delay_ticks:
                self._queue.append(u)
                self._queue.popleft()
            if self._sim is not None:
                self._sim.step(u[None])
            self._t_last_command = t
            self._last_command = u
        total = time.perf_counter_ns() - t0
        if total > self.config.deadline * 1e9:
            events.append("overrun")
        self.events.update(events)
        target = None if self._target is None else self._target.copy()
        tti = self._instant - t if self._target is not None else math.nan
        timing = TickTiming(f_ns * 1e-6, p_ns * 1e-6, c_ns * 1e-6, total * 1e-6)
        tick = self._n - 1 if self.status in (TRACKING, CATCHING) else -1
        return Command(t, u.copy(), self.status, target, tti, self._cov, self.throws, tick, tuple(events), timing,
                       self._tti_var)
