"""A catcher as a process on a transport: samples and base states in, commands and impacts out.

:func:`serve` polls a :class:`~oipp_ctrl.runtime.transport.CatcherEndpoint`, hands every
object sample to :meth:`Catcher.step` in arrival order and publishes the command (and the
impact estimate, when there is one) at once. With a measured base, a sample whose base
state has not arrived yet (the two come on separate topics) waits for it at most
``base_wait`` s, then goes on with the last one. Python's garbage collector is off while it
serves and runs only after ``IDLE_COLLECT`` s without a message. It runs until ``stop()`` returns True, a
``duration`` has passed or nothing arrived for ``idle_exit`` s, and returns its statistics.
"""

from __future__ import annotations

import gc
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from oipp_ctrl.runtime.catcher import Catcher
from oipp_ctrl.runtime.transport import BaseState, CatcherEndpoint, Sample

IDLE_COLLECT = 0.05
"""Seconds without a message after which the garbage collector runs (once per idle spell)."""


@dataclass
class ServeStats:
    """What a serving catcher did."""

    samples: int = 0
    """Object samples handled (each answered by one published command)."""
    overruns: int = 0
    """Samples whose handling (received -> command published) took longer than the deadline."""
    handling_ms: list[float] = field(default_factory=list)
    """Per sample: reception to command published, ms."""

    def to_dict(self, catcher: Catcher) -> dict:
        """JSON-ready summary with the catcher's event counters."""
        ms = np.asarray(self.handling_ms) if self.handling_ms else np.zeros(1)
        return {"samples": self.samples, "overruns": self.overruns,
                "throws": catcher.throws, "events": dict(sorted(catcher.events.items())),
                "handling_ms": {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
                                "max": float(ms.max())}}


def serve(catcher: Catcher, endpoint: CatcherEndpoint, *, measured_base: bool = True, base_wait: float = 0.002,
          duration: float | None = None, idle_exit: float | None = None,
          stop: Callable[[], bool] = lambda: False) -> ServeStats:
    """Run ``catcher`` on ``endpoint`` (see the module docstring)."""
    stats = ServeStats()
    gc_was_enabled = gc.isenabled()
    gc.disable()  # a collection can take tens of ms: collect only while idle (between throws)
    try:
        return _loop(catcher, endpoint, stats, measured_base, base_wait, duration, idle_exit, stop)
    finally:
        if gc_was_enabled:
            gc.enable()


def _loop(catcher, endpoint, stats, measured_base, base_wait, duration, idle_exit, stop) -> ServeStats:
    queue: deque[Sample] = deque()
    base: BaseState | None = None
    t_start = t_last = time.perf_counter()
    collected = False
    deadline_ms = catcher.config.deadline * 1e3
    while not stop():
        now = time.perf_counter()
        if duration is not None and now - t_start > duration:
            break
        if idle_exit is not None and not queue and now - t_last > idle_exit:
            break
        msgs = endpoint.poll(0.0005 if queue else 0.05)
        if not msgs and not queue and now - t_last > IDLE_COLLECT and not collected:
            gc.collect()
            collected = True
        for msg in msgs:
            t_last = time.perf_counter()
            collected = False
            if isinstance(msg, BaseState):
                base = msg
            else:
                queue.append(msg)
        while queue:
            sample = queue[0]
            if measured_base and (base is None or base.stamp < sample.stamp) \
                    and time.perf_counter() - sample.received < base_wait:
                break  # its base state is probably still on the way
            queue.popleft()
            args = (base.position, base.velocity) if (measured_base and base is not None) else ()
            cmd = catcher.step(sample.stamp, sample.position, *args)
            endpoint.publish_command(sample.stamp, cmd.velocity, sample.seq)
            if cmd.impact is not None:
                endpoint.publish_impact(sample.stamp, cmd.impact, cmd.time_to_impact)
            handled = (time.perf_counter() - sample.received) * 1e3
            stats.samples += 1
            stats.handling_ms.append(handled)
            stats.overruns += handled > deadline_ms
    return stats
