"""A catcher as a process on a transport: samples and base states in, commands and impacts out.

:func:`serve` polls a :class:`~oipp_ctrl.runtime.transport.CatcherEndpoint`, hands every
object sample to :meth:`Catcher.step` in arrival order and publishes the command (and the
impact estimate, when there is one) at once. With a measured base, a sample whose base
state has not arrived yet (the two come on separate topics) waits for it at most
``base_wait`` s, then goes on with the last one. An object name
(:class:`~oipp_ctrl.runtime.transport.ObjectName`) becomes the catcher's ``object_name``: the
throws that start after it are corrected by, and teach, that object's memory.

A watchdog keeps the frame clock during a throw: when the next frame has not arrived
``frame_timeout`` s after it was due (one period after the last frame's arrival), the catcher
is stepped with the frame missing (:meth:`Catcher.step` with ``None``: the filter predicts
through it) and the command for that frame is published with the frame's stamp (the last
stamp plus one period). A robot that holds its last command through a missing frame loses
that tick of acceleration for good under an acceleration limit; with the watchdog it gets a
command every frame (measured on 100 real throws with 10 % of the frames dropped: docs/runtime.md).
Missing frames are bridged so for at most the catcher's ``max_gap``. The watchdog is off by
default: on a loaded machine a sample that is merely late (its sender or this process
descheduled) is then taken for missing. It arrives as a ``late_sample``, which the catcher uses
as that frame's measurement after all (``late_update``), but the frame's command is gone and
each frame taken for missing costs a tick more (measured at real time with two other busy
processes on this 2-core machine, a clean replay of 100 throws: 607 frames taken for missing,
462 late updates, success at r = 0.10 0.39 against 0.44 without the watchdog and 0.46
offline). Ask for it with real-time scheduling (``oipp serve --priority``) where the catcher is
not short of CPU: there a clean replay of the same 100 throws had the offline loop's outcomes.

Python's garbage collector is off while it serves and runs only after ``IDLE_COLLECT`` s
without a message, over the objects made since the start only (the catcher, its models and the
imports are frozen out of it: a full collection of a catcher process takes 35-50 ms, one after
the freeze a fraction of a millisecond), so that a sample that comes during a collection (a
recording's timing glitch is a pause within a throw) waits little. It runs until ``stop()``
returns True, a ``duration`` has passed or nothing arrived for ``idle_exit`` s, and returns its
statistics. ``oipp serve --priority N`` runs it under real-time scheduling
(:mod:`oipp_ctrl.runtime.realtime`).
"""

from __future__ import annotations

import gc
import heapq
import resource
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from oipp_ctrl.runtime.catcher import CATCHING, TRACKING, Catcher, Command
from oipp_ctrl.runtime.transport import BaseState, CatcherEndpoint, ObjectName, Sample

IDLE_COLLECT = 0.05
"""Seconds without a message after which the garbage collector runs (once per idle spell)."""
FRAME_TIMEOUT = 0.003
"""A watchdog delay that leaves a fast tick time to answer before the next frame, s (the watchdog
is off unless asked for: under CPU load it also fires for samples that are merely late)."""
SLOWEST = 10
"""How many of the slowest samples the statistics describe tick by tick."""
CONTROLLER_COUNTERS = ("solves", "inexact", "time_limited", "fallbacks", "faults")
"""The controller's counters reported where it has them (the MPCs': see :mod:`oipp_ctrl.mpc`)."""


@dataclass
class ServeStats:
    """What a serving catcher did."""

    samples: int = 0
    """Object samples handled (each answered by one published command)."""
    overruns: int = 0
    """Samples whose handling (received -> command published) took longer than the deadline."""
    handling_ms: list[float] = field(default_factory=list)
    """Per sample: reception to command published, ms."""
    missed_frames: int = 0
    """Frames that did not come in time, commanded by the watchdog."""
    object_names: list[str] = field(default_factory=list)
    """The object names received, in order."""
    major_faults: int = 0
    """Page faults of this process while serving that had to read from disk (a page of code or
    data the kernel had evicted): each one stalls a tick by the read."""
    controller: dict[str, int] = field(default_factory=dict)
    """What the controller counted while serving (of :data:`CONTROLLER_COUNTERS`, those it has)."""
    slowest: list[tuple[float, int, dict]] = field(default_factory=list)
    """The ``SLOWEST`` samples of longest handling: a heap of (handling ms, sample number, where
    the time went)."""

    def record(self, cmd: Command, handled_ms: float, queued_ms: float, publish_ms: float,
               deadline_ms: float) -> None:
        """Count one answered sample: its handling (reception -> command published), ms, split
        into waiting before the step, the step's filter / predictor / controller and the publishing."""
        self.samples += 1
        self.handling_ms.append(handled_ms)
        self.overruns += handled_ms > deadline_ms
        full = len(self.slowest) >= SLOWEST
        if full and handled_ms <= self.slowest[0][0]:
            return  # not among the slowest: nothing built on a fast tick
        split = {"handling_ms": handled_ms, "queued_ms": queued_ms, "filter_ms": cmd.timing.filter_ms,
                 "predict_ms": cmd.timing.predict_ms, "control_ms": cmd.timing.control_ms,
                 "step_ms": cmd.timing.total_ms, "publish_ms": publish_ms, "status": cmd.status,
                 "tick": cmd.tick, "events": list(cmd.events)}
        (heapq.heapreplace if full else heapq.heappush)(self.slowest, (handled_ms, self.samples, split))

    def to_dict(self, catcher: Catcher) -> dict:
        """JSON-ready summary with the catcher's event counters."""
        ms = np.asarray(self.handling_ms) if self.handling_ms else np.zeros(1)
        return {"samples": self.samples, "overruns": self.overruns, "missed_frames": self.missed_frames,
                "object_names": list(self.object_names),
                "memory": None if catcher.memory is None else catcher.memory.objects,
                "major_faults": self.major_faults, "throws": catcher.throws,
                "events": dict(sorted(catcher.events.items())),
                "handling_ms": {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
                                "max": float(ms.max())},
                "slowest": [split for _, _, split in sorted(self.slowest, reverse=True)],
                "controller": self.controller}


def serve(catcher: Catcher, endpoint: CatcherEndpoint, *, measured_base: bool = True, base_wait: float = 0.002,
          frame_timeout: float | None = None, duration: float | None = None, idle_exit: float | None = None,
          stop: Callable[[], bool] = lambda: False, clock: Callable[[], float] = time.perf_counter) -> ServeStats:
    """Run ``catcher`` on ``endpoint`` (see the module docstring; ``frame_timeout`` None: no watchdog,
    e.g. :data:`FRAME_TIMEOUT`: the watchdog). ``clock`` (s) times the watchdog, the waits and the
    statistics; it must be the clock the endpoint stamps ``Sample.received`` with (every transport
    here uses ``time.perf_counter``; a simulated clock makes a serving run independent of load)."""
    stats = ServeStats()
    gc_was_enabled = gc.isenabled()
    gc.disable()  # a collection can take tens of ms: collect only while idle (between throws)
    gc.freeze()  # and never over what exists now (the catcher, its models, the imports): ~0.1 ms, not ~40
    faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_majflt
    counters0 = _controller_counters(catcher)
    try:
        return _loop(catcher, endpoint, stats, measured_base, base_wait, frame_timeout, duration, idle_exit, stop,
                     clock)
    finally:
        stats.major_faults = resource.getrusage(resource.RUSAGE_SELF).ru_majflt - faults0
        stats.controller = {k: v - counters0[k] for k, v in _controller_counters(catcher).items()}
        gc.unfreeze()
        if gc_was_enabled:
            gc.enable()


def _controller_counters(catcher: Catcher) -> dict[str, int]:
    return {k: int(getattr(catcher.controller, k)) for k in CONTROLLER_COUNTERS if hasattr(catcher.controller, k)}


def _loop(catcher, endpoint, stats, measured_base, base_wait, frame_timeout, duration, idle_exit, stop,
          clock) -> ServeStats:
    queue: deque[Sample | ObjectName] = deque()
    base: BaseState | None = None
    t_start = t_last = clock()
    collected = False
    deadline_ms = catcher.config.deadline * 1e3
    period = catcher.robot.dt
    # mid-throw: (last frame's stamp, when the next one is expected, last real stamp)
    frame_clock: tuple[float, float, float] | None = None

    def handle(stamp: float, position, received: float, seq: int) -> None:
        nonlocal frame_clock
        args = (base.position, base.velocity) if (measured_base and base is not None) else ()
        t_step = clock()
        cmd = catcher.step(stamp, position, *args)
        t_publish = clock()
        endpoint.publish_command(stamp, cmd.velocity, seq)
        if cmd.impact is not None:
            endpoint.publish_impact(stamp, cmd.impact, cmd.time_to_impact)
        if position is None:
            stats.missed_frames += 1
        else:
            t_done = clock()
            stats.record(cmd, (t_done - received) * 1e3, (t_step - received) * 1e3, (t_done - t_publish) * 1e3,
                         deadline_ms)
        # the next frame is expected one period after this one arrived, and not before this
        # command went out (a slow tick must not make its successor look missing)
        expected = max(received + period, clock())
        if frame_timeout is None or catcher.status not in (TRACKING, CATCHING):
            frame_clock = None
        elif "late_sample" in cmd.events:
            pass  # its frame was handled as missed: the frame clock stands
        elif position is None:
            frame_clock = (stamp, expected, frame_clock[2])
        else:
            frame_clock = (stamp, expected, stamp)

    while not stop():
        now = clock()
        if duration is not None and now - t_start > duration:
            break
        if idle_exit is not None and not queue and now - t_last > idle_exit:
            break
        wait = 0.0005 if queue else 0.05
        if frame_clock is not None and not queue:
            wait = min(wait, max(frame_clock[1] + frame_timeout - now, 0.0))
        msgs = endpoint.poll(wait)
        if not msgs and not queue and now - t_last > IDLE_COLLECT and not collected:
            gc.collect()
            collected = True
        for msg in msgs:
            t_last = clock()
            collected = False
            if isinstance(msg, BaseState):
                base = msg
            else:
                queue.append(msg)  # samples and object names, applied in their order
        while queue:
            sample = queue[0]
            if isinstance(sample, ObjectName):
                queue.popleft()
                catcher.object_name = sample.name
                stats.object_names.append(sample.name)
                continue
            if measured_base and (base is None or base.stamp < sample.stamp) \
                    and clock() - sample.received < base_wait:
                break  # its base state is probably still on the way
            queue.popleft()
            handle(sample.stamp, sample.position, sample.received, sample.seq)
        if frame_clock is not None and not queue and clock() >= frame_clock[1] + frame_timeout:
            stamp = frame_clock[0] + period  # the frame that did not come
            if stamp - frame_clock[2] > catcher.config.max_gap:
                frame_clock = None  # too long without a frame: the catcher drops the throw at the next one
            else:
                handle(stamp, None, frame_clock[1], -1)
    return stats
