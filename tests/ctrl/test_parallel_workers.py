"""Pool workers: one math thread each, also in the libraries loaded before the fork; freed heap
handed back after a task that grew them."""

from __future__ import annotations

import os

import pytest

from oipp_ctrl import parallel


def _blas_threads() -> list[int]:
    from threadpoolctl import threadpool_info

    return [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"]


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: a BLAS pool has one thread anyway")
def test_a_forked_worker_runs_numpy_blas_in_one_thread(monkeypatch):
    import numpy as np

    np.ones((2, 2)) @ np.ones((2, 2))  # numpy's BLAS is loaded here, before the workers fork
    for var in parallel.ONE_THREAD_ENV:
        monkeypatch.delenv(var, raising=False)
    with parallel.open_executor(2) as ex:
        threads = ex.submit(_blas_threads).result()
    assert threads and set(threads) == {1}  # every BLAS loaded (numpy's, and scipy's or torch's where loaded)


def test_a_worker_trims_its_heap_only_after_it_grew(monkeypatch):
    calls, rss = [], {"now": 100 << 20}
    monkeypatch.setattr(parallel, "_resident", lambda: rss["now"])
    monkeypatch.setattr(parallel, "_trim", {"fn": calls.append})
    parallel._release_freed()  # the first task only takes the measure
    rss["now"] += parallel.TRIM_GROWTH // 2
    parallel._release_freed()
    assert calls == []
    rss["now"] += parallel.TRIM_GROWTH
    parallel._release_freed()
    assert calls == [0]
    parallel._release_freed()  # measured again after the trim: no growth since
    assert calls == [0]


def test_a_task_in_the_pool_still_raises_its_own_error():
    with parallel.open_executor(2) as ex:
        fut = ex.submit(int, "x", task={"what": "bad"})
        with pytest.raises(parallel.TaskError, match=r"task int\(what=bad\) failed: ValueError"):
            fut.result()
