"""Benchmark of the world simulator: the full dataset against a naive per-throw scipy solve.

Measures (wall clock, this machine):
1. the full dataset, 20 objects x 100 throws simulated as vectorised batches plus 3 rigid
   augmentation copies each (``oipp_est.data.split.augment``): 8,000 trajectories (target <= 30 s);
2. 8,000 distinct throws simulated directly (target: "simulate 8,000 throws <= 30 s");
3. the naive reference: the same force model integrated throw by throw with
   ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-8, dense output sampled at 120 Hz) on a subset,
   scaled to 2,000 throws; the ratio against the batched integration of 2,000 throws is printed.

Run: ``python benchmarks/bench_world.py [--naive-throws 40]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from oipp_est.data.split import augment
from oipp_est.types import Dataset
from oipp_est.world.aero import PreparedParams, state_derivative
from oipp_est.world.builtin import generate
from oipp_est.world.catalogue import CATALOGUE
from oipp_est.world.sampler import ThrowConfig, sample_throws
from oipp_est.world.simulation import WorldConfig, simulate, simulate_truth


def naive_seconds_per_throw(n: int, seed: int) -> float:
    """Mean wall time of one throw integrated alone by solve_ivp (still air), s."""
    names = list(CATALOGUE)
    rng = np.random.default_rng(seed)
    cfg = WorldConfig().integrator
    start = time.perf_counter()
    for i in range(n):
        y0, par = sample_throws(CATALOGUE[names[i % len(names)]], 1, rng, ThrowConfig(gust_std=0.0))
        prep = PreparedParams.of(par)

        def rhs(t, y, prep=prep):
            return state_derivative(t, y[:, None], prep, None)[:, 0]

        def landed(t, y):
            return y[2] - cfg.stop_height

        landed.terminal = True
        sol = solve_ivp(rhs, (0.0, cfg.max_time), y0[0], rtol=1e-8, atol=1e-10, events=landed, dense_output=True)
        t = np.arange(0.0, sol.t[-1], cfg.sample_period / 2.0)
        sol.sol(t)
    return (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--naive-throws", type=int, default=40, help="throws integrated by the naive reference")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    t0 = time.perf_counter()
    ds = generate(100, args.seed)
    t1 = time.perf_counter()
    full = augment(ds, copies=3, rng=np.random.default_rng(args.seed))
    t2 = time.perf_counter()
    print(f"full dataset: {len(ds)} simulated + augmented to {len(full)} trajectories in {t2 - t0:.1f} s "
          f"(simulate {t1 - t0:.1f} s, augment {t2 - t1:.1f} s; target <= 30 s)")

    t0 = time.perf_counter()
    trajs = simulate(list(CATALOGUE), 400, args.seed)
    t1 = time.perf_counter()
    n = len(Dataset(tuple(trajs)))
    print(f"8,000 distinct throws simulated and measured in {t1 - t0:.1f} s ({n} trajectories)")

    t0 = time.perf_counter()
    simulate_truth(list(CATALOGUE), 100, args.seed, WorldConfig(throw=ThrowConfig(gust_std=0.0)))
    batched = time.perf_counter() - t0
    naive = naive_seconds_per_throw(args.naive_throws, args.seed) * 2000
    print(f"truth of 2,000 throws: batched RK4 {batched:.1f} s; naive per-throw solve_ivp {naive:.1f} s "
          f"(extrapolated from {args.naive_throws} throws); ratio {naive / batched:.1f}x")


if __name__ == "__main__":
    main()
