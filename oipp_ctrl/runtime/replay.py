"""Real-time replay: recorded throws streamed over a transport into a catcher, the base simulated.

:func:`replay` plays the robot's side. For each throw it places a simulated base (the
protocol's :class:`~oipp_ctrl.robot.Robot`) at the trial's start, then for every sample,
at its recorded time divided by ``rate``, publishes the base's measured state and the
sample, and applies to the base, at each control tick of the offline protocol, the command
that answers that sample if it came back before the next sample is due (else the previous
command: the robot holds it). For a frame that is not sent (a dropped frame), the base applies
the newest command that arrives before the next sample is due, if any (the catcher's watchdog
answers missing frames: :mod:`oipp_ctrl.runtime.serve`), else it holds the previous one. The
miss is measured at the true impact instant as the offline loop measures it
(:func:`oipp_ctrl.catching.simulate_throw`), on the same trials (same starts, one trial per
throw), so the offline success rates are the reference.

``rate = 0`` runs in lock-step as fast as the catcher answers (each sample waits for its
command, a dropped frame for the watchdog's, at most ``MISSED_WAIT``): the way to replay
quickly with the offline result guaranteed.

Faults (:class:`Faults`) are injected into the stream, seeded: dropped frames (alone or in
bursts), outliers of 1-5 m, jittered stamps.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from oipp_ctrl.catching import ThrowCase
from oipp_ctrl.robot import Robot, RobotConfig
from oipp_ctrl.runtime.realtime import host_steal_seconds
from oipp_ctrl.runtime.transport import CommandMsg, SourceEndpoint
from oipp_est.progress import progress
from oipp_est.types import Trajectory

SPIN = 0.0015
"""The last this many seconds before a sample is due are busy-waited, s."""
MISSED_WAIT = 0.2
"""In lock-step, how long a dropped frame waits for the catcher's watchdog command, s."""


@dataclass(frozen=True)
class Faults:
    """Faults injected into the replayed stream."""

    dropout: float = 0.0
    """Share of samples not sent."""
    outliers: float = 0.0
    """Share of samples moved by 1-5 m in a random direction."""
    jitter: float = 0.0
    """Std of the noise added to the sent stamps, s (may reorder them)."""
    burst: int = 1
    """Dropped samples come in bursts of this many (same overall share)."""

    @classmethod
    def parse(cls, text: str | None) -> Faults:
        """``"dropout=0.1,outliers=0.01[,jitter=S,burst=N]"`` (empty or None: no faults)."""
        if not text:
            return cls()
        values: dict = {}
        for item in text.split(","):
            key, sep, val = item.partition("=")
            key = key.strip()
            if not sep or key not in ("dropout", "outliers", "jitter", "burst"):
                raise ValueError(f"--faults: {item!r} is not one of dropout=P, outliers=P, jitter=S, burst=N")
            try:
                values[key] = int(val) if key == "burst" else float(val)
            except ValueError:
                raise ValueError(f"--faults: {key} needs a number, got {val!r}") from None
        out = cls(**values)
        if not (0 <= out.dropout < 1 and 0 <= out.outliers <= 1 and out.jitter >= 0 and out.burst >= 1):
            raise ValueError(f"--faults: shares in [0, 1), jitter >= 0, burst >= 1; got {text!r}")
        return out

    def apply(self, traj: Trajectory, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """Stamps (N,), positions (N, 3) to send, whether each is sent (N,), and the counts injected."""
        n = traj.n
        stamps = traj.t + (rng.normal(0.0, self.jitter, n) if self.jitter > 0 else 0.0)
        pos = traj.p.copy()
        sent = np.ones(n, dtype=bool)
        if self.dropout > 0:
            starts = rng.uniform(size=n) < self.dropout / self.burst
            for i in np.flatnonzero(starts):
                sent[i : i + self.burst] = False
        bad = rng.uniform(size=n) < self.outliers
        if bad.any():
            d = rng.normal(size=(int(bad.sum()), 3))
            pos[bad] += d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(1.0, 5.0, (int(bad.sum()), 1))
        return stamps, pos, sent, {"dropped": int((~sent).sum()), "outliers": int(bad.sum()),
                                   "jittered": n if self.jitter > 0 else 0}


@dataclass(frozen=True)
class ThrowReplay:
    """What happened to one replayed throw."""

    miss: float
    """Distance from the base to the true impact at the impact instant, m."""
    timeline: list[tuple[float, float, float]]
    """Per sample sent, in order: when it was due, published and answered (command received),
    ``perf_counter`` s (NaN: never answered)."""
    late: int
    """Control ticks whose command (for a dropped frame: any newer command) had not come when the
    next sample was due (the base held the previous one)."""
    injected: dict
    """Faults injected into this throw."""
    steal_s: float | None = None
    """CPU time the host took from this machine while the throw streamed, s (None: not reported)."""

    @property
    def latency_ms(self) -> list[float]:
        """Per answered sample: published -> command received, ms."""
        return [(got - sent) * 1e3 for _, sent, got in self.timeline if not math.isnan(got)]

    @property
    def unanswered(self) -> int:
        """Samples sent that got no command."""
        return sum(math.isnan(got) for _, _, got in self.timeline)

    def late_runs(self, deadline: float) -> list[tuple[float, float, int]]:
        """Runs of consecutive samples answered later than ``deadline`` s after publication (or
        never): (first one's due time, last one's answer or publication + ``deadline``, samples)."""
        runs: list[tuple[float, float, int]] = []
        previous = -2  # index of the last late sample
        for i, (due, sent, got) in enumerate(self.timeline):
            if got - sent <= deadline:  # False for NaN: never answered is late too
                continue
            end = sent + deadline if math.isnan(got) else got
            if previous == i - 1:
                runs[-1] = (runs[-1][0], end, runs[-1][2] + 1)
            else:
                runs.append((due, end, 1))
            previous = i
        return runs


def _wait(endpoint: SourceEndpoint, until: float, got: dict[float, CommandMsg],
          pick: Callable[[dict[float, CommandMsg]], CommandMsg | None]) -> CommandMsg | None:
    """Poll commands into ``got`` (by stamp) until ``pick(got)`` finds one or ``until`` (perf_counter) passed."""
    while (found := pick(got)) is None:
        left = until - time.perf_counter()
        if left <= 0:
            return None
        for msg in endpoint.poll(min(left, 0.002)):
            if isinstance(msg, CommandMsg):
                got[msg.stamp] = msg
    return found


def _wait_command(endpoint: SourceEndpoint, stamp: float, until: float,
                  got: dict[float, CommandMsg]) -> CommandMsg | None:
    """The command answering the sample stamped ``stamp``, once it arrived (None after ``until``).

    Commands are paired with samples by stamp: every transport echoes it (ROS 2 carries no
    sequence number), and the replayed stamps are exactly representable on the wire.
    """
    return _wait(endpoint, until, got, lambda g: g.get(stamp))


def _wait_newer(endpoint: SourceEndpoint, after: float, until: float,
                got: dict[float, CommandMsg]) -> CommandMsg | None:
    """The newest command stamped later than ``after``, once one arrived (None after ``until``)."""
    def newest(g: dict[float, CommandMsg]) -> CommandMsg | None:
        newer = [s for s in g if s > after]
        return g[max(newer)] if newer else None
    return _wait(endpoint, until, got, newest)


def replay_throw(endpoint: SourceEndpoint, traj: Trajectory, case: ThrowCase, start: np.ndarray,
                 robot: RobotConfig, *, rate: float, seq0: int, faults: Faults,
                 rng: np.random.Generator, timeout: float = 2.0) -> ThrowReplay:
    """Stream one throw (see the module docstring); samples get the sequence numbers seq0, seq0 + 1, ..."""
    stamps, pos, sent, injected = faults.apply(traj, rng)
    base = Robot(robot, start[None])
    ticks = set(case.ticks.tolist())
    last_tick = int(case.ticks[-1])
    path = [base.position[0].copy()]
    u = np.zeros((1, 2))
    got: dict[float, CommandMsg] = {}
    published: dict[float, float] = {}
    due_at: dict[float, float] = {}
    late, t_wall0 = 0, time.perf_counter()
    applied = -math.inf  # stamp of the command the base applies
    for k in range(traj.n):
        due_next = t_wall0 + (traj.t[min(k + 1, traj.n - 1)] - traj.t[0]) / rate if rate > 0 else None
        if rate > 0:
            due = t_wall0 + (traj.t[k] - traj.t[0]) / rate
            wait = due - time.perf_counter() - SPIN
            if wait > 0:
                time.sleep(wait)
            while time.perf_counter() < due:
                pass  # the last SPIN s busy-waited: sleep alone overshoots by up to a millisecond
        seq = seq0 + k
        if sent[k]:
            endpoint.publish_base(stamps[k], base.position[0], base.velocity[0])
            published[stamps[k]] = time.perf_counter()
            due_at[stamps[k]] = due if rate > 0 else published[stamps[k]]
            endpoint.publish_sample(stamps[k], pos[k], seq)
            until = due_next if due_next is not None else time.perf_counter() + timeout
            msg = _wait_command(endpoint, stamps[k], until, got)
            if k <= last_tick:
                if msg is not None:
                    u, applied = msg.velocity[None].astype(float), msg.stamp
                else:
                    late += 1
        elif k <= last_tick:  # a dropped frame: whatever newer command comes before the next frame
            until = due_next if due_next is not None else time.perf_counter() + MISSED_WAIT
            msg = _wait_newer(endpoint, applied + 0.25 * robot.dt, until, got)
            if msg is not None:
                u, applied = msg.velocity[None].astype(float), msg.stamp
            else:
                late += 1
        if k in ticks:
            base.step(u)
            path.append(base.position[0].copy())
        if k >= last_tick + 3:  # past the crossing: the catcher has seen the throw end
            break
    for stamp in published:  # the answers to the samples past the last tick
        if _wait_command(endpoint, stamp, time.perf_counter() + 0.05, got) is None:
            break
    timeline = [(due_at[s], published[s], got[s].received if s in got else math.nan) for s in published]
    frac = np.clip((case.t_impact - case.t_ticks[-1]) / robot.dt, 0.0, 1.0)
    at_impact = path[-2] + frac * (path[-1] - path[-2])
    return ThrowReplay(float(np.linalg.norm(at_impact - case.impact)), timeline, late, injected)


def back_to_back(trajs: list[Trajectory], pause: float = 0.5,
                 wire: Callable[[float], float] | None = None) -> list[Trajectory]:
    """The throws on one clock: throw i's stamps continue ``pause`` s after throw i-1's last one.

    ``wire`` rounds a stamp to what the transport delivers (ROS 2: whole nanoseconds), so the
    stamps stream unchanged. The replay streams these stamps and the offline reference is
    computed on them too: both see bitwise the same inputs.
    """
    out, end = [], 0.0
    for traj in trajs:
        t = traj.t - traj.t[0] + end
        if wire is not None:
            t = np.array([wire(float(s)) for s in t])
        shifted = traj.evolve(t=t)
        out.append(shifted)
        end = shifted.t[-1] + pause
    return out


def replay(endpoint: SourceEndpoint, trajs: list[Trajectory], cases: list[ThrowCase], starts: list[np.ndarray],
           robot: RobotConfig, *, rate: float = 1.0, faults: Faults | None = None, seed: int = 0,
           pause: float = 0.5, names: Sequence[str] | None = None) -> list[ThrowReplay]:
    """Replay every throw in turn (their stamps as given, e.g. by :func:`back_to_back`), each one
    after its object's name where ``names`` gives them (``publish_object_name``)."""
    faults = faults or Faults()
    rng = np.random.default_rng(seed)
    out, seq = [], 0
    gc_was_enabled = gc.isenabled()
    try:
        if names is not None and len(names) != len(trajs):
            raise ValueError(f"replay: {len(names)} names for {len(trajs)} throws")
        for i, (traj, case, start) in enumerate(progress(list(zip(trajs, cases, starts, strict=True)), desc="replay",
                                                         unit="throw")):
            if names is not None:
                endpoint.publish_object_name(names[i])
            gc.disable()  # no collection pauses inside a throw: the replay's clock is the robot's
            steal0 = host_steal_seconds()
            run = replay_throw(endpoint, traj, case, start, robot, rate=rate, seq0=seq, faults=faults, rng=rng)
            steal1 = host_steal_seconds()
            out.append(run if steal0 is None or steal1 is None else dataclasses.replace(run, steal_s=steal1 - steal0))
            seq += traj.n
            gc.collect()
            if rate > 0:
                time.sleep(pause / rate)
    finally:
        if gc_was_enabled:
            gc.enable()
    return out
