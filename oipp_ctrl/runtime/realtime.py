"""Real-time scheduling of a catcher process: a core of its own, a fixed priority, locked memory.

On a stock Linux kernel a process at the default (time-sharing) priority waits for any busy
process on its core: a sample that arrives while another process runs is answered a time slice
later (milliseconds). :func:`make_realtime` puts the calling process under ``SCHED_FIFO`` at a
fixed priority, so that it runs as soon as a sample wakes it, and locks its memory
(``mlockall``), so that no page fault stalls a tick; optionally it pins it to one core. It needs
the right to do so (root, ``CAP_SYS_NICE`` and ``CAP_IPC_LOCK``, or an ``rtprio`` and
``memlock`` limit in ``/etc/security/limits.conf``); without it, it raises
:class:`RealtimeError` saying which. The kernel's real-time throttling (by default 95 % of
each second at most for real-time tasks) still leaves the other processes time to run.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
from collections.abc import Iterator

MCL_CURRENT, MCL_FUTURE = 1, 2
"""``mlockall`` flags (Linux): the pages mapped now and those mapped later."""


class RealtimeError(RuntimeError):
    """The process may not take the real-time scheduling it was asked for."""


@contextlib.contextmanager
def realtime_scheduling(priority: int | None = None, cpu: int | None = None) -> Iterator[None]:
    """:func:`make_realtime` for the duration of a ``with`` block; the scheduling, the cores and the
    memory lock of before are restored after it."""
    policy, param, cores = os.sched_getscheduler(0), os.sched_getparam(0), os.sched_getaffinity(0)
    make_realtime(priority, cpu)
    try:
        yield
    finally:
        if priority is not None:
            ctypes.CDLL(None).munlockall()
            os.sched_setscheduler(0, policy, param)
        if cpu is not None:
            os.sched_setaffinity(0, cores)


def make_realtime(priority: int | None = None, cpu: int | None = None) -> None:
    """Pin this process to core ``cpu`` and run it under ``SCHED_FIFO`` at ``priority`` (1-99)
    with its memory locked; None leaves that part as it is. It applies to the calling thread and
    the threads it starts afterwards (a transport's receive threads, when it is opened after)."""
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
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise RealtimeError(f"cannot lock the process's memory (needs root, CAP_IPC_LOCK or a memlock limit "
                            f"in /etc/security/limits.conf): {os.strerror(err)}")
