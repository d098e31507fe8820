"""EKF speed: online filterpy step (analytic RK4 Jacobian) and the batched filter, against a
naive reference (the same filterpy filter with a finite-difference Jacobian). One core.

    taskset -c 0 python benchmarks/bench_ekf.py
"""

from __future__ import annotations

import time

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig, ObjectEKF, initial_prior, run_filter
from oipp_est.ekf_batch import run_filter_batch
from oipp_est.types import DT, GRAVITY

STEPS = 120
THROWS = 200
EPS = 1e-6


class NumericJacobianEKF(ObjectEKF):
    """Naive reference: F by central finite differences of the RK4 step."""

    def predict(self, u: float = DT) -> None:
        x = self.x
        cols = []
        for i in range(dyn.AUG_DIM):
            d = np.zeros(dyn.AUG_DIM)
            d[i] = EPS
            cols.append((dyn.rk4_step(x + d, u) - dyn.rk4_step(x - d, u)) / (2 * EPS))
        F = np.stack(cols, axis=1)
        self.x = dyn.rk4_step(x, u)
        self.P = F @ self.P @ F.T + self.Q_step
        self.F = F


def _throw(rng):
    t = np.arange(STEPS) * DT
    p = np.array([0, 0, 1.5]) + np.array([3, 0.5, 3.5]) * t[:, None] + 0.5 * GRAVITY * t[:, None] ** 2
    return t, p + 0.002 * rng.standard_normal(p.shape)


def _median_step(kf_cls, z, cfg, reps=5):
    from oipp_est.ekf import process_noise

    times = []
    for _ in range(reps):
        kf = kf_cls(cfg, *initial_prior(z[0], cfg))
        kf.Q_step = process_noise(cfg, DT)
        t0 = time.perf_counter()
        for k in range(1, z.shape[0]):
            kf.predict(DT)
            kf.gated_update(z[k])
        times.append((time.perf_counter() - t0) / (z.shape[0] - 1))
    return float(np.median(times))


def main() -> None:
    rng = np.random.default_rng(0)
    cfg = EKFConfig()
    t, z = _throw(rng)
    naive = _median_step(NumericJacobianEKF, z, cfg)
    online = _median_step(ObjectEKF, z, cfg)
    throws = [_throw(rng) for _ in range(THROWS)]
    t0 = time.perf_counter()
    run_filter_batch([a for a, _ in throws], [b for _, b in throws], cfg)
    batch = (time.perf_counter() - t0) / (THROWS * (STEPS - 1))
    t0 = time.perf_counter()
    for a, b in throws[:20]:
        run_filter(a, b, cfg)
    loop = (time.perf_counter() - t0) / (20 * (STEPS - 1))
    print(f"naive filterpy step, numeric Jacobian : {naive * 1e6:8.1f} us")
    print(f"online filterpy step, exact Jacobian  : {online * 1e6:8.1f} us  ({naive / online:.1f}x faster)")
    print(f"run_filter per step (with bookkeeping): {loop * 1e6:8.1f} us")
    print(f"batched filter per throw-step (B={THROWS}) : {batch * 1e6:8.1f} us  ({naive / batch:.1f}x faster)")


if __name__ == "__main__":
    main()
