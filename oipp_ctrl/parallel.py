"""Where the commands' tasks run: in this process, in a local process pool, or on Ray.

:func:`open_executor` ``(jobs, ray)`` is a context manager that gives one :class:`Executor`, the
only interface the commands (``oipp catch``, ``evaluate``, ``cv``, ``train``, ``sweep``) use:

* ``ray=None, jobs=1``: every task runs in this process when it is submitted (no pickling);
* ``ray=None, jobs=N``: a ``concurrent.futures.ProcessPoolExecutor`` of N processes;
* ``ray="local"``: an embedded Ray started here and bound to the loopback interface
  (``num_cpus`` = ``jobs`` when it is > 1, else every core), shut down on exit;
* ``ray=ADDRESS``: joins the running cluster at ADDRESS (``ray.init(address=...)``; ``"auto"``
  finds a local one), disconnects on exit and stops nothing;
* a Ray that this process is already connected to is used as it is and left running.

``submit(fn, *args, task=...)`` returns a :class:`concurrent.futures.Future` (for Ray, the
``ObjectRef.future()`` of ``ray.remote(...).remote(fn, *args)``); ``task`` names the inputs of the
work (predictor, controller, fold, grid point, ...) for the error report. ``put(obj)`` puts a large
read-only input (a dataset, observations, predictions) in Ray's object store once, so that tasks
share it instead of each shipping a copy; top-level arguments that are object refs are resolved
by Ray before the task runs. ``put`` is the identity for the local pools. Workers get one math
thread each (the pool is the parallelism).

A task that raises is retried once on Ray (``max_retries=1, retry_exceptions=True``: a lost
node or a transient failure); if it fails again, or fails in a local pool (where a failure
is deterministic and is not retried), its future raises :class:`TaskError` naming the task and
its inputs, with the original exception as ``cause``. Nothing is dropped silently.

Results never depend on where tasks run: callers cut the work into tasks by the data alone
(never by the number of workers) and reduce the results in a fixed order.

``ray`` is imported only inside the functions that use it: without the ``ray`` extra everything
but ``--ray`` works, and ``--ray`` says how to install it (:class:`ExecutorError`).
"""

from __future__ import annotations

import abc
import contextlib
import gc
import importlib
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

LOCAL = "local"
"""The ``--ray`` value (also its value without an address) that starts an embedded Ray here."""

INSTALL_HINT = 'pip install ".[ray]"'
"""How to install the optional Ray extra."""

THROWS_PER_TASK = 16
"""Default throws per prediction task and per closed-loop task of the commands (0: one task per
predictor and per pair).

The cut depends on the data only, never on the workers: some predictors' answers depend on the
batch they are computed in by the last bits (the SVR's kernel products, BLAS), so the same cut is
made in one process, in a pool and on Ray, and the results are the same, bit for bit."""

RAY_RETRIES = 1
"""How often Ray runs a failed task again before its error is reported."""

ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
"""Environment of the worker processes: one math thread each."""


def ray_worker_env() -> dict[str, str]:
    """Environment of every Ray worker of this driver: :data:`ONE_THREAD_ENV` plus the training
    kernels' variables (:mod:`oipp_learn.kernels`) where this process has them, so that the nodes
    of a cluster started elsewhere train on the kernels the command chose."""
    from oipp_learn.kernels import KERNELS_ENV, PORTABLE_ENV

    return {**ONE_THREAD_ENV, **{k: os.environ[k] for k in (*PORTABLE_ENV, KERNELS_ENV) if k in os.environ}}

_LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray >= 2.61 turns a node address of 127.0.0.1 into the machine's external one unless this is 0
(the single-machine mode, which also makes every Ray server listen on loopback only)."""


class ExecutorError(RuntimeError):
    """``--ray`` cannot be served: Ray is not installed, or the cluster cannot be reached (a usage error)."""


class TaskError(RuntimeError):
    """A task that failed (on Ray: after its retry); names the task and its inputs.

    Attributes
    ----------
    stage : str
        What the task does (its function's name).
    task : dict
        Its inputs (predictor, controller, fold, grid point, ...).
    cause : BaseException
        The exception the task raised (Ray's wrapper removed where it carries the original).
    """

    def __init__(self, stage: str, task: Mapping[str, Any], cause: BaseException) -> None:
        self.stage, self.task, self.cause = stage, dict(task), cause
        super().__init__(f"task {self.where} failed: {type(cause).__name__}: {_first_line(cause)}")

    @property
    def where(self) -> str:
        """``stage(key=value, ...)``: the task and its inputs in one line."""
        inputs = ", ".join(f"{k}={v}" for k, v in self.task.items())
        return f"{self.stage}({inputs})"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def _unwrap(exc: BaseException) -> BaseException:
    """The exception a Ray task raised, without Ray's ``RayTaskError`` wrapper (when it has one)."""
    cause = getattr(exc, "cause", None)
    if "ray" in sys.modules and isinstance(exc, sys.modules["ray"].exceptions.RayTaskError) \
            and isinstance(cause, BaseException):
        return cause
    return exc


_LIMITED: list[object] = []
"""The thread-pool limit of this process once :func:`one_thread` has set it (kept alive here)."""


def one_thread() -> None:
    """Worker initialiser: one math thread per process (the pool provides the parallelism).

    The environment reaches the libraries loaded after it (torch in a worker); those loaded
    before (numpy's OpenBLAS in a worker forked from the driver) read their thread count at load
    time, so their pools are limited through ``threadpoolctl`` (once per process). Without it
    each forked worker kept one BLAS thread per core, and two workers oversubscribed the cores.
    """
    os.environ.update(ONE_THREAD_ENV)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    if not _LIMITED:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # scikit-learn's dependency; without it only the environment applies
            return
        _LIMITED.append(threadpool_limits(1))


TRIM_GROWTH = 32 << 20
"""Growth of a pool worker's resident memory (bytes) after which it hands the heap that its tasks
freed back to the system (glibc keeps freed memory for reuse: a worker that ran a large task
otherwise stays at its peak for the rest of the run)."""

_trim: dict[str, Any] = {}


def _resident() -> int:
    """This process's resident memory, bytes (0 where ``/proc`` is not there)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def release_freed_memory() -> None:
    """Hand the heap that this process has freed back to the system (glibc's ``malloc_trim``, a
    few ms; nothing where the C library has none)."""
    if "fn" not in _trim:
        import ctypes

        try:
            _trim["fn"] = ctypes.CDLL(None).malloc_trim
        except (OSError, AttributeError):
            _trim["fn"] = None
    if _trim["fn"] is not None:
        _trim["fn"](0)
    _trim["rss"] = _resident()


def _release_freed() -> None:
    """:func:`release_freed_memory` when the resident memory grew by :data:`TRIM_GROWTH` since the
    last release (the first call only takes the measure)."""
    if "rss" not in _trim:
        _trim["rss"] = _resident()
    elif _resident() > _trim["rss"] + TRIM_GROWTH:
        release_freed_memory()


def _pool_task(fn: Callable, *args):
    """What a pool worker runs: ``fn(*args)``, then the freed heap back to the system if it grew."""
    try:
        return fn(*args)
    finally:
        _release_freed()


def _pool_worker() -> None:
    """Process-pool initialiser: one math thread; Ctrl-C is left to the parent, which stops the
    workers (SIGTERM: no interpreter teardown) instead of each unwinding its own task."""
    one_thread()
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _call(fn: Callable, *args):
    """What a worker runs: ``fn(*args)`` with one math thread."""
    one_thread()
    return fn(*args)


class Executor:
    """Runs tasks in this process (``jobs=1``); the base of the pools.

    Attributes
    ----------
    kind : str
        ``"inline"``, ``"processes"`` or ``"ray"``.
    workers : int
        Tasks that can run at once.
    """

    kind = "inline"

    def __init__(self) -> None:
        self.workers = 1

    def submit(self, fn: Callable, *args, task: Mapping[str, Any] | None = None) -> Future:
        """Run ``fn(*args)``; its future raises :class:`TaskError` (naming ``task``) if it raised."""
        out: Future = Future()
        out.set_running_or_notify_cancel()
        try:
            out.set_result(fn(*args))
        except Exception as exc:  # a KeyboardInterrupt is not a task's failure: it propagates
            out.set_exception(TaskError(_name(fn), task or {}, exc))
        return out

    def put(self, obj):
        """``obj`` itself (the object store of Ray is the only one)."""
        return obj

    def preload(self, modules: Sequence[str]) -> None:
        """Import ``modules`` where the workers can share them (a forking pool: in this process
        before the workers fork); elsewhere nothing (a task imports what it needs)."""

    def map(self, fn: Callable, arglists: Sequence[Sequence], tasks: Sequence[Mapping] | None = None, *,
            desc: str = "tasks", progress: bool = True) -> list:
        """``[fn(*args) for args in arglists]`` as tasks, with a progress bar; results in input order."""
        results: dict[int, Any] = {}
        with Pipeline(self, desc=desc, progress=progress, total=len(arglists)) as pipe:
            for i, args in enumerate(arglists):
                pipe.submit(fn, *args, task=tasks[i] if tasks else {"index": i},
                            then=lambda value, i=i: results.__setitem__(i, value))
        return [results[i] for i in range(len(arglists))]

    def close(self, error: bool = False) -> None:
        """Release the workers (cancel what has not run when ``error``)."""


def _name(fn: Callable) -> str:
    return getattr(fn, "__name__", type(fn).__name__).lstrip("_")


class _Wrapped(Executor, abc.ABC):
    """A pool whose futures are translated: a failure becomes a :class:`TaskError`."""

    def __init__(self) -> None:
        super().__init__()
        self._inner: set[Future] = set()

    @abc.abstractmethod
    def _start(self, fn: Callable, args: tuple) -> Future:
        """Hand ``fn(*args)`` to the pool; its own future (translated by :meth:`submit`)."""

    def submit(self, fn: Callable, *args, task: Mapping[str, Any] | None = None) -> Future:
        inner = self._start(fn, args)
        self._inner.add(inner)
        out: Future = Future()
        out.set_running_or_notify_cancel()
        stage, task = _name(fn), dict(task or {})

        def settle(done: Future) -> None:
            self._inner.discard(done)
            if done.cancelled():
                out.set_exception(TaskError(stage, task, RuntimeError("cancelled")))
                return
            exc = done.exception()
            if exc is None:
                out.set_result(done.result())
            else:
                out.set_exception(TaskError(stage, task, _unwrap(exc)))

        inner.add_done_callback(settle)
        return out


class ProcessExecutor(_Wrapped):
    """A local process pool (``concurrent.futures.ProcessPoolExecutor``) of ``jobs`` workers."""

    kind = "processes"

    def __init__(self, jobs: int) -> None:
        super().__init__()
        self.workers = int(jobs)
        self._context = multiprocessing.get_context()  # the platform's default start method
        self._pool = ProcessPoolExecutor(self.workers, mp_context=self._context, initializer=_pool_worker)
        self._forked = False

    def preload(self, modules: Sequence[str]) -> None:
        """Import ``modules`` here before the workers fork, so that they share the pages (importing
        torch makes about 125 MB of private memory in a process) instead of importing each."""
        if not self._forked and self._context.get_start_method() == "fork":
            for name in modules:
                importlib.import_module(name)

    def _start(self, fn, args):
        if self._forked:
            return self._pool.submit(_pool_task, fn, *args)
        # the first submit forks the workers: the objects of this process are frozen for it, so
        # that the workers' garbage collector never writes to them (no copy of the pages they share)
        gc.freeze()
        try:
            return self._pool.submit(_pool_task, fn, *args)
        finally:
            self._forked = True
            gc.unfreeze()

    def close(self, error: bool = False) -> None:
        if error:  # do not wait for running tasks (a training can take minutes): stop the workers
            procs = list((getattr(self._pool, "_processes", None) or {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for proc in procs:
                proc.terminate()
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor(_Wrapped):
    """Tasks on Ray: ``ray.remote(...).remote(fn, *args)``, retried once, one CPU each."""

    kind = "ray"

    def __init__(self, ray_module, started: bool) -> None:
        super().__init__()
        self._ray, self.started = ray_module, started
        self._remote = ray_module.remote(num_cpus=1, max_retries=RAY_RETRIES, retry_exceptions=True)(_call)
        self._refs: dict[Future, Any] = {}
        self.workers = max(1, int(ray_module.cluster_resources().get("CPU", 1)))

    def _start(self, fn, args):
        ref = self._remote.remote(fn, *args)
        fut = ref.future()
        self._refs[fut] = ref
        fut.add_done_callback(lambda f: self._refs.pop(f, None))
        return fut

    def put(self, obj):
        """``ray.put(obj)``: one copy in the object store, resolved in every task it is handed to."""
        return self._ray.put(obj)

    def close(self, error: bool = False) -> None:
        for ref in list(self._refs.values()):
            with contextlib.suppress(Exception):
                self._ray.cancel(ref, force=True)
        self._refs.clear()
        if self.started:
            self._ray.shutdown()


class Pipeline:
    """Tasks in flight, each with an optional callback that may submit more (dependent work).

    ``submit(fn, *args, task=..., then=callback)`` starts a task (``total``: how many tasks the
    progress bar announces, when known up front); leaving the ``with`` block
    (or :meth:`run`) waits for every task, calling ``then(result)`` in this process as each one
    ends, and raises the first :class:`TaskError`. Results are stored by the callbacks under
    their own keys, so the order in which tasks end does not matter.
    """

    def __init__(self, executor: Executor, desc: str = "tasks", progress: bool = True, unit: str = "task",
                 total: int | None = None) -> None:
        from oipp_est.progress import progress as progress_bar

        self.executor = executor
        self.pending: dict[Future, Callable | None] = {}
        self.submitted = 0
        self.bar = progress_bar(total=total or 0, desc=desc, unit=unit, enabled=progress)

    def submit(self, fn: Callable, *args, task: Mapping[str, Any] | None = None,
               then: Callable[[Any], None] | None = None) -> Future:
        """Start ``fn(*args)``; ``then(result)`` runs here when it has ended."""
        fut = self.executor.submit(fn, *args, task=task)
        self.pending[fut] = then
        self.submitted += 1
        if self.submitted > self.bar.total:  # more than announced (or nothing announced)
            self.bar.total = self.submitted
            self.bar.refresh()
        return fut

    def run(self) -> None:
        """Wait for every task (and the ones their callbacks start)."""
        try:
            while self.pending:
                done, _ = wait(list(self.pending), return_when=FIRST_COMPLETED)
                for fut in done:
                    then = self.pending.pop(fut)
                    value = fut.result()  # a TaskError propagates from here
                    self.bar.update(1)
                    if then is not None:
                        then(value)
        finally:
            self.bar.close()

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.run()
        else:
            self.bar.close()


def import_ray():
    """The ``ray`` module, or :class:`ExecutorError` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise ExecutorError(f"--ray needs Ray, which is not installed: {INSTALL_HINT}") from exc
    return ray


@contextlib.contextmanager
def loopback_only() -> Iterator[None]:
    """While Ray nodes are started inside: they bind 127.0.0.1 only (and this process's Ray
    reports 127.0.0.1 as its address). Ray's servers listen on the node's address; Ray 2.61
    replaces a loopback node address by the machine's external one unless single-machine mode
    is on, so it is switched on here (in the environment the nodes inherit, and in Ray's constant)."""
    ray = import_ray()
    constants = ray._private.ray_constants
    old_env, old_flag = os.environ.get(_LOOPBACK_ENV), getattr(constants, "ENABLE_RAY_CLUSTER", None)
    os.environ[_LOOPBACK_ENV] = "0"
    constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if old_env is None:
            os.environ.pop(_LOOPBACK_ENV, None)
        else:
            os.environ[_LOOPBACK_ENV] = old_env
        if old_flag is not None:
            constants.ENABLE_RAY_CLUSTER = old_flag


def start_local_ray(num_cpus: int | None = None) -> float:
    """``ray.init`` of an embedded single-node Ray on loopback with ``num_cpus`` (default: every
    core), no dashboard, one math thread per worker. Returns the start-up time, s."""
    import logging

    ray = import_ray()
    t0 = time.perf_counter()
    with loopback_only():
        # address="local": a new instance even where another Ray runs on this machine (never join that one)
        ray.init(address="local", num_cpus=num_cpus or os.cpu_count() or 1, _node_ip_address="127.0.0.1",
                 include_dashboard=False,
                 logging_level=logging.WARNING, runtime_env={"env_vars": ray_worker_env()})
    return time.perf_counter() - t0


def _connect(address: str) -> None:
    import logging

    ray = import_ray()
    host = address.rsplit(":", 1)[0].removeprefix("ray://")
    local = host in ("127.0.0.1", "localhost")  # a cluster on loopback: this driver joins it on loopback too
    try:
        with loopback_only() if local else contextlib.nullcontext():
            ray.init(address=address, logging_level=logging.WARNING, runtime_env={"env_vars": ray_worker_env()})
    except (ConnectionError, RuntimeError, ValueError, TimeoutError) as exc:
        raise ExecutorError(f"--ray {address}: cannot join the Ray cluster there ({_first_line(exc)})") from exc


@contextlib.contextmanager
def open_executor(jobs: int | None = 1, ray: str | None = None) -> Iterator[Executor]:
    """The :class:`Executor` of ``jobs`` local workers, or of Ray (``ray="local"`` or an address).

    Shuts down only what it started: its process pool, or the Ray it started with
    ``ray="local"``; a Ray joined by address is disconnected from, one already connected to
    is left as it is. On an error inside the block the tasks still running are cancelled.
    """
    jobs = 1 if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    if ray is None:
        executor: Executor = Executor() if jobs == 1 else ProcessExecutor(jobs)
    else:
        module = import_ray()
        started = False
        if not module.is_initialized():
            if ray == LOCAL:
                start_local_ray(jobs if jobs > 1 else None)
            else:
                _connect(ray)
            started = True
        executor = RayExecutor(module, started)
    failed = True
    try:
        yield executor
        failed = False
    finally:
        executor.close(error=failed)


def chunks(n: int, per_chunk: int) -> list[slice]:
    """``n`` items cut into consecutive slices of ``per_chunk`` (0: one slice of all; none for n = 0).

    The cut depends on the data and ``per_chunk`` only, never on the workers, so that a result
    reduced over the slices in order is the same wherever its tasks ran.
    """
    if n <= 0:
        return []
    step = n if per_chunk <= 0 else int(per_chunk)
    return [slice(lo, min(lo + step, n)) for lo in range(0, n, step)]


def span(sl: slice) -> str:
    """A slice as ``"lo-hi"`` (inclusive), for task descriptions."""
    return f"{sl.start}-{sl.stop - 1}"
