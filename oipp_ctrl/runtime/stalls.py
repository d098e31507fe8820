"""Platform stalls: what delays a process that does nothing, measured beside a real-time run.

A probe process per core sleeps ``period`` s at a time at a real-time priority above the
catcher's and records every wake-up that came more than ``late`` s after it was due, as an
interval of ``time.perf_counter`` (the system's monotonic clock, shared by all processes).
Whatever made it late (the hypervisor pausing the virtual machine, an interrupt storm, the
kernel) held any process of that core the same way, however fast its code. A stall longer
than ``period`` always delays one of its wake-ups; a shorter one only if it falls on one.
The period is a trade: probing at 1 kHz beside a catcher on this 2-core virtual machine made
the catcher's median handling 30 % slower and its deadline misses 3-20 times more (each
wake-up of a virtual machine's timer exits to the hypervisor), at 200 Hz (the default) it
did not measurably. ``oipp replay --stall-probe`` runs it while the throws stream and counts
which deadline misses came during such a stall; ``oipp bench stalls`` runs it alone, for a
machine's floor.

Run as ``python -m oipp_ctrl.runtime.stalls --cpu N [--priority P]``: it probes until it gets
``SIGTERM`` or ``SIGINT``, then prints its stalls as one JSON line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from oipp_ctrl.runtime.realtime import RealtimeError, make_realtime

PERIOD = 0.005
"""The probe's sleep, s."""
LATE = 0.002
"""A wake-up this much later than due is a stall, s."""


def probe(stop: Callable[[], bool], period: float = PERIOD,
          late: float = LATE) -> tuple[list[tuple[float, float]], int]:
    """Sleep ``period`` s at a time until ``stop()``; returns the stalls as (start, end)
    ``perf_counter`` intervals (sleeps that ended more than ``late`` s after ``period``) and
    the sleeps done."""
    stalls, n = [], 0
    while not stop():
        t0 = time.perf_counter()
        time.sleep(period)
        t1 = time.perf_counter()
        n += 1
        if t1 - t0 > period + late:
            stalls.append((t0, t1))
    return stalls, n


@dataclass
class StallRecord:
    """Stalls seen on each probed core."""

    cores: dict[int, list[tuple[float, float]]] = field(default_factory=dict)
    """Core -> its stalls as (start, end) ``perf_counter`` intervals, s."""
    seconds: float = 0.0
    """How long the cores were probed, s."""

    def all(self) -> list[tuple[float, float]]:
        """Every core's stalls, by start."""
        return sorted(s for stalls in self.cores.values() for s in stalls)

    def machine_wide(self) -> list[tuple[float, float]]:
        """Intervals in which every probed core was stalled at once (the whole machine paused)."""
        if not self.cores:
            return []
        common = sorted(next(iter(self.cores.values())))
        for stalls in list(self.cores.values())[1:]:
            common = [(max(a0, b0), min(a1, b1)) for a0, a1 in common for b0, b1 in stalls
                      if max(a0, b0) < min(a1, b1)]
        return sorted(common)

    def overlapping(self, start: float, end: float) -> bool:
        """Whether a stall of some core overlaps [start, end] (``perf_counter`` s)."""
        return any(a < end and b > start for a, b in self.all())

    def summary(self) -> dict:
        """JSON-ready counts: stalls per core, their longest and summed duration, the machine-wide ones."""
        stalls = self.all()
        lengths = [(b - a) * 1e3 for a, b in stalls]
        wide = self.machine_wide()
        return {"cores": sorted(self.cores), "seconds": self.seconds, "stalls": len(stalls),
                "per_core": {str(c): len(s) for c, s in sorted(self.cores.items())},
                "max_ms": max(lengths, default=0.0), "total_ms": sum(lengths),
                "machine_wide": len(wide), "machine_wide_max_ms": max(((b - a) * 1e3 for a, b in wide), default=0.0)}


@contextlib.contextmanager
def stall_probes(priority: int | None, cores: list[int] | None = None, period: float = PERIOD,
                 late: float = LATE) -> Iterator[StallRecord]:
    """A probe process on each of ``cores`` (default: every core this process may use) at real-time
    ``priority`` for the duration of the block; the yielded record is filled when it ends.

    ``priority`` must be above that of what it measures beside (a probe below it counts that
    process's own work as stalls); None probes at the normal priority, where any busy process
    of the core shows up as a stall.
    """
    cores = sorted(os.sched_getaffinity(0)) if cores is None else cores
    argv = [sys.executable, "-m", "oipp_ctrl.runtime.stalls", "--period", str(period), "--late", str(late)]
    if priority is not None:
        argv += ["--priority", str(priority)]
    procs = {c: subprocess.Popen(argv + ["--cpu", str(c)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in cores}
    record, t0 = StallRecord(), time.perf_counter()
    try:
        for c, p in procs.items():  # each says "ready" once it runs at its priority on its core
            line = p.stdout.readline()
            if not line.startswith("ready"):
                said = line.strip() or p.stderr.read().strip()
                raise RealtimeError(f"the stall probe on core {c} did not start: {said}")
        yield record
    finally:
        record.seconds = time.perf_counter() - t0
        for p in procs.values():
            p.send_signal(signal.SIGTERM)
        for c, p in procs.items():
            out, _ = p.communicate(timeout=10)
            if p.returncode == 0 and out.strip():
                record.cores[c] = [tuple(s) for s in json.loads(out.splitlines()[-1])["stalls"]]


def main(argv: list[str] | None = None) -> int:
    """Probe one core until SIGTERM/SIGINT; print ``{"stalls": [[start, end], ...], "sleeps": n}``."""
    p = argparse.ArgumentParser(description="Record the wake-ups of a sleeping process that came late.")
    p.add_argument("--cpu", type=int, required=True)
    p.add_argument("--priority", type=int, default=None)
    p.add_argument("--period", type=float, default=PERIOD)
    p.add_argument("--late", type=float, default=LATE)
    args = p.parse_args(argv)
    stopped = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopped.append(True))
    try:
        make_realtime(args.priority, args.cpu)
    except RealtimeError as exc:
        print(exc, flush=True)
        return 2
    print("ready", flush=True)
    stalls, n = probe(lambda: bool(stopped), args.period, args.late)
    print(json.dumps({"stalls": stalls, "sleeps": n}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
