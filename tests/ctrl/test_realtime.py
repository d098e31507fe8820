"""Real-time scheduling of a catcher process: taken and given back, or a clear error."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys

import pytest

from oipp_ctrl.cli import main
from oipp_ctrl.runtime import realtime
from oipp_ctrl.runtime.realtime import RealtimeError, make_realtime

CHILD = """
import os
from oipp_ctrl.runtime.realtime import RealtimeError, realtime_scheduling
before = os.sched_getscheduler(0)
try:
    with realtime_scheduling(10, cpu=0):
        inside = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, os.sched_getaffinity(0)
except RealtimeError as exc:
    print("refused", exc)
else:
    print(inside[0] == os.SCHED_FIFO, inside[1], sorted(inside[2]),
          os.sched_getscheduler(0) == before, len(os.sched_getaffinity(0)) == os.cpu_count())
"""


def test_a_process_runs_fifo_on_its_core_inside_the_block_and_as_before_after():
    """In a child process (the test process keeps its scheduling): where the rights are missing
    the block is refused with the error that says which."""
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, check=True).stdout.split()
    if out[0] == "refused":
        assert "CAP_SYS_NICE" in " ".join(out)
    else:
        assert out == ["True", "10", "[0]", "True", "True"]


def test_nothing_asked_changes_nothing():
    before = os.sched_getscheduler(0), os.sched_getaffinity(0)
    make_realtime(None, None)
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before


def test_missing_rights_and_bad_values_are_refused_with_the_reason(monkeypatch):
    def denied(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(realtime.os, "sched_setscheduler", denied)
    with pytest.raises(RealtimeError, match=r"SCHED_FIFO at priority 20 \(needs root, CAP_SYS_NICE"):
        make_realtime(20)
    with pytest.raises(RealtimeError, match="priority 100 outside 1..99"):
        make_realtime(100)
    with pytest.raises(RealtimeError, match="cannot pin the process to core 4096"):
        make_realtime(None, cpu=4096)


@pytest.mark.parametrize("argv", [["serve", "--priority", "0"], ["replay", "--serve-priority", "100"]])
def test_a_priority_outside_the_range_is_a_usage_error(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert "expected a real-time priority in 1..99" in capsys.readouterr().err


def test_host_steal_is_the_steal_column_of_proc_stat(tmp_path):
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 1000 10 0 5 300 0 0\ncpu0 50 0 25 500 5 0 2 150 0 0\n")
    assert realtime.host_steal_seconds(str(stat)) == 300 / os.sysconf("SC_CLK_TCK")
    stat.write_text("cpu  100 0 50 1000 10 0 5\n")  # a kernel without the column
    assert realtime.host_steal_seconds(str(stat)) is None
    assert realtime.host_steal_seconds(str(tmp_path / "none")) is None
    here = realtime.host_steal_seconds()
    assert here is None or here >= 0


def test_one_math_thread_inside_the_block_and_the_pools_of_before_after():
    import numpy as np
    import torch
    from threadpoolctl import threadpool_info, threadpool_limits

    from oipp_ctrl.runtime.realtime import one_math_thread

    np.ones((2, 2)) @ np.ones((2, 2))  # numpy's BLAS loaded

    def blas() -> list[int]:
        return [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"]

    with threadpool_limits(2), torch_threads(torch, 2):  # two threads before, whatever the machine
        before = blas()
        with one_math_thread():
            assert set(blas()) == {1} and torch.get_num_threads() == 1
        assert blas() == before and torch.get_num_threads() == 2
        with pytest.raises(KeyError), one_math_thread():  # restored after an error too
            raise KeyError("x")
        assert blas() == before and torch.get_num_threads() == 2



@contextlib.contextmanager
def torch_threads(torch, n: int):
    """torch's intra-op threads set to n inside the block, restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
