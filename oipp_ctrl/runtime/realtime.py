"""Real-time scheduling of a catcher process: a fixed priority, optionally a core of its own.

On a stock Linux kernel a process at the default (time-sharing) priority waits for any busy
process on its core: a sample that arrives while another process runs is answered a time slice
later (milliseconds). :func:`make_realtime` puts the calling process under ``SCHED_FIFO`` at a
fixed priority, so that it runs as soon as a sample wakes it; optionally it pins it to one core.
It needs the right to do so (root, ``CAP_SYS_NICE``, or an ``rtprio`` limit in
``/etc/security/limits.conf``); without it, it raises :class:`RealtimeError` saying so. The
kernel's real-time throttling (by default at most 95 % of each second for real-time tasks)
still leaves the other processes time to run; a catcher sleeps between samples and stays far
below it.

Memory is not locked with ``mlockall``, which real-time setups often do: on 100 real throws
with faults (the catcher in one process at this priority, pausing 4 ms after each tick),
locking the future mappings too (``MCL_FUTURE``: every allocation is populated and locked as it
is made) gave a tick of 53 ms, locking the current ones only a tick of 14 ms, no lock at most 7 ms.

:func:`one_math_thread` keeps numpy's BLAS (and torch) to one thread while a catcher runs: a
tick's matrices are small (the learned models' 15 x 129 by 129 x 512 input products), and a
second BLAS thread only contends for the cores; measured here, that product took 66 us on one
thread and 143 us on two with the other core busy.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator


class RealtimeError(RuntimeError):
    """The process may not take the real-time scheduling it was asked for."""


@contextlib.contextmanager
def realtime_scheduling(priority: int | None = None, cpu: int | None = None) -> Iterator[None]:
    """:func:`make_realtime` for the duration of a ``with`` block; the scheduling and the cores of
    before are restored after it."""
    policy, param, cores = os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0)
    make_realtime(priority, cpu)
    try:
        yield
    finally:
        if priority is not None:
            os.sched_setscheduler(0, policy, param)
        if cpu is not None:
            os.sched_setaffinity(0, cores)


@contextlib.contextmanager
def one_math_thread() -> Iterator[None]:
    """One thread for numpy's BLAS and OpenMP pools (``threadpoolctl``) and for torch (where it is
    loaded) for the duration of a ``with`` block; their thread counts of before are restored after."""
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch is not None else None
    try:
        with threadpool_limits(1):
            if torch is not None:
                torch.set_num_threads(1)
            yield
    finally:
        if torch is not None:
            torch.set_num_threads(threads)


def make_realtime(priority: int | None = None, cpu: int | None = None) -> None:
    """Pin this process to core ``cpu`` and run it under ``SCHED_FIFO`` at ``priority`` (1-99);
    None leaves that part as it is. It applies to the calling thread and the threads it starts
    afterwards (a transport's receive threads, when it is opened after)."""
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as exc:
            raise RealtimeError(f"cannot pin the process to core {cpu} (cores here: "
                                f"{sorted(os.sched_getaffinity(0))}): {exc}") from exc
    if priority is None:
        return
    low, high = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not low <= priority <= high:
        raise RealtimeError(f"real-time priority {priority} outside {low}..{high}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        raise RealtimeError(f"cannot run under SCHED_FIFO at priority {priority} (needs root, CAP_SYS_NICE "
                            f"or an rtprio limit in /etc/security/limits.conf): {exc}") from exc


def host_steal_seconds(stat: str = "/proc/stat") -> float | None:
    """CPU time the host of this (virtual) machine has taken from it since boot, s: the ``steal``
    column of ``stat`` (``/proc/stat``) over all cores; None where the kernel does not report it.

    Two readings bracket a run: a catcher on a virtual machine is descheduled by its host while
    the host runs other guests, which no priority inside the guest prevents.
    """
    try:
        with open(stat) as f:
            fields = f.readline().split()
        return int(fields[8]) / os.sysconf("SC_CLK_TCK") if fields[0] == "cpu" and len(fields) > 8 else None
    except (OSError, ValueError):
        return None
