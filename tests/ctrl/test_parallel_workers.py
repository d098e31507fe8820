"""Pool workers: one math thread each, also in the libraries loaded before the fork; freed heap
handed back after a task that grew them; forked from frozen objects, with the preloaded modules."""

from __future__ import annotations

import gc
import os
import sys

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


def _frozen_and_loaded(module: str) -> tuple[int, bool]:
    return gc.get_freeze_count(), module in sys.modules


def test_workers_fork_from_frozen_objects_with_the_preloaded_modules(monkeypatch):
    monkeypatch.delitem(sys.modules, "colorsys", raising=False)
    monkeypatch.delitem(sys.modules, "tabnanny", raising=False)
    with parallel.open_executor(2) as ex:
        if ex._context.get_start_method() != "fork":
            pytest.skip("the workers do not fork from this process here")
        ex.preload(["colorsys"])
        assert "colorsys" in sys.modules
        frozen, loaded = ex.submit(_frozen_and_loaded, "colorsys").result()
        assert frozen > 0 and loaded  # the worker's collector leaves the parent's objects alone
        assert gc.get_freeze_count() == 0  # the parent collects its objects again after the fork
        ex.preload(["tabnanny"])
        assert "tabnanny" not in sys.modules  # too late: the workers exist
