"""Scaling out on Ray: a small ``oipp catch`` table and a small ``oipp cv`` with ``--jobs 1``,
``--jobs 2``, ``--ray local`` and on a local two-node Ray cluster, Ray's own costs, and a
projection to 4 nodes x 16 cores from the measured per-task costs.

Each command runs as its own process (start-up, imports and, for ``--ray local``, Ray's start
included) and its JSON, less the timing fields, is compared with the ``--jobs 1`` run's; ratios
are against that ``--jobs 1`` run of the same invocation (the machine is shared: compare within
one run). The two-node cluster is ``ray.cluster_utils.Cluster`` (a head and a worker node of
one CPU each), started and shut down here; every Ray node binds 127.0.0.1 only. Run::

    PYTHONPATH=. python benchmarks/bench_ray.py [--json out/bench_ray.json]

(about 4 minutes on 2 cores; docs/performance.md, "Scaling out on Ray", has its numbers).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CATCH = ["catch", "--format", "sim", "--protocol", "paper", "--predictors", "oracle,ekf-physics,newton,dpe",
         "--controllers", "pid,mpc", "--trials", "20"]
"""The small catching table: 4 predictors x 2 controllers on the simulated test throws of 10 objects."""

CV_CONFIG = {"max_future": 120, "batch_size": 32, "max_epochs": 4, "windows_per_epoch": 256, "val_windows": 64,
             "norm_windows": 256, "augment_copies": 1}
"""Training config of the small cross-validation (seconds per fold model)."""

TIMING_KEYS = {"timing", "seconds", "minutes", "out_dir", "checkpoint"}


def _without(x):
    if isinstance(x, dict):
        return {k: _without(v) for k, v in x.items() if k not in TIMING_KEYS}
    if isinstance(x, list):
        return [_without(v) for v in x]
    return x


def _flights(root: Path) -> Path:
    """Four objects (drag 0 to 0.3 1/m) of 15 throws each, 1 mm noise, as a project-format dataset."""
    from oipp_est.data.store import save_dataset
    from oipp_est.types import DT, GRAVITY, Dataset, Trajectory

    rng = np.random.default_rng(7)
    trajs = []
    for name, drag in (("ball", 0.0), ("box", 0.1), ("cone", 0.2), ("leaf", 0.3)):
        for i in range(15):
            n = 110
            p, v, a = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
            p[0] = [*rng.uniform(-0.2, 0.2, 2), 1.6]
            v[0] = rng.uniform((2.5, -0.3, 2.0), (3.5, 0.3, 3.0))
            for k in range(n):
                a[k] = GRAVITY - drag * np.linalg.norm(v[k]) * v[k]
                if k + 1 < n:
                    v[k + 1] = v[k] + DT * a[k]
                    p[k + 1] = p[k] + DT * v[k + 1]
            trajs.append(Trajectory(np.arange(n) * DT, p + rng.normal(0, 1e-3, p.shape), name, i, source="bench",
                                    p_true=p, v_true=v, a_true=a))
    save_dataset(Dataset(tuple(trajs), "bench"), root / "flights")
    (root / "cv.toml").write_text("".join(f"{k} = {json.dumps(v)}\n" for k, v in CV_CONFIG.items()))
    return root / "flights"


def _cv_args(root: Path, data: Path, tag: str) -> list[str]:
    return ["cv", "--data", str(data), "--format", "oipp", "--folds", "4", "--predictors", "ekf-physics,dpe,nae",
            "--out-dir", str(root / tag / "cv"), "--config", str(root / "cv.toml"), "--ks", "60,30,10",
            "--resamples", "200", "--json", str(root / tag / "cv.json")]


def _run(args: list[str], json_path: Path, env: dict) -> tuple[float, dict]:
    """Wall time of ``oipp ARGS`` as its own process, and its JSON."""
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "oipp_ctrl", *args], capture_output=True, text=True, env=env,
                          timeout=900)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"oipp {' '.join(args)} failed:\n{done.stderr[-3000:]}")
    return wall, json.loads(json_path.read_text())


def _noop(x=None):
    return 0 if x is None else len(x)


def _task_costs(executor, payload) -> dict:
    """Round trip of a no-op task (one at a time), throughput of 200 at once, and put + fetch of ``payload``."""
    executor.submit(_noop).result()  # warm the workers
    trips = []
    for _ in range(30):
        t0 = time.perf_counter()
        executor.submit(_noop).result()
        trips.append(time.perf_counter() - t0)
    t0 = time.perf_counter()
    futures = [executor.submit(_noop) for _ in range(200)]
    for f in futures:
        f.result()
    burst = (time.perf_counter() - t0) / 200
    uses = []
    for _ in range(2):  # the first use also imports the payload's classes in the worker
        t0 = time.perf_counter()
        ref = executor.put(payload)
        put = time.perf_counter() - t0
        t0 = time.perf_counter()
        executor.submit(_noop, ref).result()
        uses.append(time.perf_counter() - t0 - statistics.median(trips))
    return {"round_trip_ms": 1e3 * statistics.median(trips), "per_task_in_burst_ms": 1e3 * burst,
            "put_ms": 1e3 * put, "first_use_ms": 1e3 * max(uses[0], 0.0), "use_ms": 1e3 * max(uses[1], 0.0)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=None, help="write the measurements here")
    args = ap.parse_args()
    import ray
    from ray.cluster_utils import Cluster

    from oipp_ctrl import parallel
    from oipp_est.data.loaders import load
    from oipp_est.ekf import observe_many

    report: dict = {"load_before": os.getloadavg(), "cpus": os.cpu_count()}
    print(f"{os.cpu_count()} cores, load average {report['load_before'][0]:.2f} (1 min)")
    ds = load(None, "sim").dataset  # builds the simulator's cache once, outside the timings
    payload = observe_many(list(ds.trajectories[:16]))  # one prediction task's observations
    payload_mb = sum(o.states.nbytes + o.p.nbytes + o.t.nbytes for o in payload) / 1e6
    path = str(Path(__file__).resolve().parents[1])
    root = Path(tempfile.mkdtemp(prefix="bench_ray_"))
    flights = _flights(root)

    runs: dict[str, dict] = {"catch": {}, "cv": {}}

    def both(tag: str, extra: list[str]) -> None:
        # the environment as it is now: inside loopback_only() and after a Cluster set Ray's token auth
        # (RAY_AUTH_MODE), which a driver joining the cluster needs (without it, it waits for ever)
        env = {**os.environ, "PYTHONPATH": path}
        (root / tag).mkdir(exist_ok=True)
        js = root / tag / "catch.json"
        load = os.getloadavg()[0]
        wall, res = _run([*CATCH, "--json", str(js), *extra], js, env)
        runs["catch"][tag] = {"wall": wall, "result": res, "load": load}
        load_cv = os.getloadavg()[0]
        wall_cv, res_cv = _run([*_cv_args(root, flights, tag), *extra], root / tag / "cv.json", env)
        runs["cv"][tag] = {"wall": wall_cv, "result": res_cv, "load": load_cv}
        print(f"{tag:>12}: catch {wall:6.1f} s (load before {load:.2f}), cv {wall_cv:6.1f} s (load {load_cv:.2f})")

    both("jobs 1", [])
    both("jobs 2", ["--jobs", "2"])
    both("ray local", ["--ray"])

    # a head and a worker node (1 CPU each) on this machine, loopback only
    with parallel.loopback_only():
        t0 = time.perf_counter()
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "node_ip_address": "127.0.0.1",
                                                                "include_dashboard": False})
        cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
        cluster_start = time.perf_counter() - t0
        try:
            both("2-node ray", ["--ray", cluster.address])
        finally:
            cluster.shutdown()

    # Ray's own costs on one embedded node of 2 CPUs, and a local process pool's for comparison
    startup = parallel.start_local_ray(2)
    with parallel.open_executor(2, "local") as ex:
        ray_costs = _task_costs(ex, payload)
    t0 = time.perf_counter()
    ray.shutdown()
    shutdown = time.perf_counter() - t0
    with parallel.open_executor(2) as ex:
        pool_costs = _task_costs(ex, payload)

    print(f"\nRay start-up (one node, 2 CPUs) {startup:.1f} s, shutdown {shutdown:.1f} s; two-node cluster start "
          f"{cluster_start:.1f} s")
    for name, c in (("ray", ray_costs), ("process pool", pool_costs)):
        print(f"{name:>12}: no-op task round trip {c['round_trip_ms']:.2f} ms, {c['per_task_in_burst_ms']:.2f} ms per "
              f"task in a burst of 200; put of {payload_mb:.2f} MB (16 throws' observations) {c['put_ms']:.1f} ms, "
              f"its use in a task +{c['use_ms']:.1f} ms (the first, with imports: +{c['first_use_ms']:.0f} ms)")

    print("\n| command | jobs 1 | jobs 2 | ray local | 2-node ray | identical results |")
    print("| --- | --- | --- | --- | --- | --- |")
    for cmd, by in runs.items():
        ref = by["jobs 1"]
        same = all(_without(r["result"]) == _without(ref["result"]) for r in by.values())
        cells = [f"{r['wall']:.1f} s ({r['wall'] / ref['wall']:.2f}x)" for r in by.values()]
        print(f"| {cmd} | " + " | ".join(cells) + f" | {'yes' if same else 'NO'} |")

    # projection: the work of the tasks spread over 4 nodes x 16 cores, the rest stays serial
    catch = runs["catch"]["jobs 1"]["result"]["timing"]
    n_pred = len(catch["predict_seconds"])
    n_pairs = len(catch["pair_seconds"])
    cases = sum(runs["catch"]["jobs 1"]["result"]["config"]["throws_with_trials"].values())
    chunks = int(np.ceil(cases / catch["throws_per_task"]))
    work = sum(catch["predict_seconds"].values()) + sum(catch["pair_seconds"].values())
    tasks = (n_pred - 1) + n_pred * chunks + n_pairs * chunks
    longest = max(catch["predict_seconds"].values()) / chunks + max(catch["pair_seconds"].values()) / chunks
    serial = runs["catch"]["jobs 1"]["wall"] - work
    cv_res = runs["cv"]["jobs 1"]["result"]
    cv_work = sum(f["seconds"] for f in cv_res["folds"])
    cv_tasks = len(cv_res["folds"]) * (len(cv_res["predictors"]) + 1)
    cv_longest = max(f["seconds"] for f in cv_res["folds"]) / len(cv_res["predictors"])
    cv_serial = runs["cv"]["jobs 1"]["wall"] - cv_work
    overhead = ray_costs["per_task_in_burst_ms"] / 1e3
    projection = {}
    for name, w, n, cp, ser in (("catch", work, tasks, longest, serial), ("cv", cv_work, cv_tasks, cv_longest,
                                                                          cv_serial)):
        # each worker's first task also imports the project (once, in parallel on every worker)
        spread = max(w / 64 + n * overhead / 64, cp) + ray_costs["first_use_ms"] / 1e3
        projected = ser + startup + spread
        projection[name] = {"work_s": w, "tasks": n, "critical_path_s": cp, "serial_s": ser,
                            "projected_wall_s": projected}
        print(f"projection {name}: {n} tasks, {w:.1f} s of task work, critical path ~{cp:.1f} s, serial part "
              f"{ser:.1f} s -> 4 x 16 cores ~{projected:.1f} s (jobs 1: {runs[name]['jobs 1']['wall']:.1f} s)")
    report.update({"runs": {c: {t: r["wall"] for t, r in by.items()} for c, by in runs.items()},
                   "identical": {c: all(_without(r["result"]) == _without(by["jobs 1"]["result"]) for r in by.values())
                                 for c, by in runs.items()},
                   "ray_startup_s": startup, "ray_shutdown_s": shutdown, "cluster_start_s": cluster_start,
                   "ray_costs": ray_costs, "pool_costs": pool_costs, "payload_mb": payload_mb,
                   "projection": projection, "load_after": os.getloadavg()})
    print(f"load average {report['load_after'][0]:.2f} (1 min) at the end")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
