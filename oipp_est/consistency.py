"""Filter consistency: Monte Carlo NEES, NIS and innovation whiteness (Bar-Shalom et al.).

Over R Monte Carlo runs, the run-averaged NEES of an n-dimensional state and the
run-averaged NIS of m-dimensional innovations satisfy

.. math::

    R\\,\\bar\\epsilon_k \\sim \\chi^2(R n), \\qquad R\\,\\bar\\nu_k \\sim \\chi^2(R m)

for a consistent filter, so each lies in ``[chi2.ppf(a/2, R n), chi2.ppf(1 - a/2, R n)] / R``
with probability 1 - a. Whiteness: the whitened innovations ``e_k = L_k^{-1} y_k``
(``S_k = L_k L_k^T``) have a pooled lag-1 autocorrelation whose magnitude stays below
``1.96 / sqrt(N)`` with 95 % probability, N the number of lagged products.
:func:`simulate_model` draws throws from the filter's own model with known noise, which is
what these tests need.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig, FilterRun, measurement_noise, process_noise


def simulate_model(x0: np.ndarray, P0: np.ndarray, n_steps: int, runs: int, config: EKFConfig,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Draw ``runs`` throws of ``n_steps`` samples every ``config.dt`` from the filter's model.

    The initial state is drawn from N(x0, P0); each step applies the RK4 map plus process
    noise N(0, Q); each sample measures the position with noise N(0, R(v_true)).

    Returns
    -------
    t : (n_steps,) float
        Time stamps, s.
    x_true : (runs, n_steps, 10) float
        True augmented states.
    z : (runs, n_steps, 3) float
        Measurements, m.
    """
    Q = process_noise(config, config.dt)
    x = rng.multivariate_normal(x0, P0, size=runs, method="eigh")
    xs = np.empty((runs, n_steps, dyn.AUG_DIM))
    for k in range(n_steps):
        if k > 0:
            x = dyn.rk4_step(x, config.dt) + rng.multivariate_normal(np.zeros(dyn.AUG_DIM), Q, size=runs, method="eigh")
        xs[:, k] = x
    R = measurement_noise(config, xs[..., dyn.VEL])
    noise = np.einsum("rkij,rkj->rki", np.linalg.cholesky(R), rng.standard_normal((runs, n_steps, 3)))
    return np.arange(n_steps) * config.dt, xs, xs[..., dyn.POS] + noise


def nees(x_true: np.ndarray, runs: list[FilterRun]) -> np.ndarray:
    """Normalised estimation error squared (R, N) of the posterior states."""
    x = np.stack([r.x for r in runs])
    P = np.stack([r.P for r in runs])
    err = x_true - x
    return np.einsum("rki,rki->rk", err, np.linalg.solve(P, err[..., None])[..., 0])


def nis(runs: list[FilterRun]) -> np.ndarray:
    """Normalised innovation squared (R, N) of the prior innovations."""
    return np.stack([r.nis for r in runs])


def chi2_band(dof: int, runs: int, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided ``prob`` interval of a run-averaged chi-square statistic with ``dof`` each."""
    a = (1.0 - prob) / 2.0
    return float(chi2.ppf(a, dof * runs) / runs), float(chi2.ppf(1.0 - a, dof * runs) / runs)


def lag1_autocorrelation(runs: list[FilterRun], skip: int = 1) -> tuple[float, int]:
    """Pooled lag-1 autocorrelation of whitened innovations and the number of products.

    Steps before ``skip`` (the initial update) and missing frames are left out.
    """
    num = den = 0.0
    count = 0
    for r in runs:
        L = np.linalg.cholesky(r.S[skip:])
        e = np.linalg.solve(L, r.innovation[skip:, :, None])[..., 0]
        ok = np.isfinite(e).all(axis=1)
        pair = ok[:-1] & ok[1:]
        num += float((e[:-1][pair] * e[1:][pair]).sum())
        den += float((e[ok] ** 2).sum())
        count += int(pair.sum()) * 3
    return num / den, count


@dataclass(frozen=True)
class ConsistencyReport:
    """Outcome of the NEES / NIS / whiteness tests."""

    nees_inside: float
    """Fraction of steps whose run-averaged NEES lies in the 95 % band."""
    nis_inside: float
    """Fraction of steps whose run-averaged NIS lies in the 95 % band."""
    autocorrelation: float
    """Pooled lag-1 autocorrelation of whitened innovations."""
    autocorrelation_bound: float
    """Its 95 % bound ``1.96 / sqrt(N)``."""
    min_inside: float
    """Required fraction of steps inside the bands."""

    @property
    def passed(self) -> bool:
        """All three tests pass."""
        return (self.nees_inside >= self.min_inside and self.nis_inside >= self.min_inside
                and abs(self.autocorrelation) <= self.autocorrelation_bound)


def consistency_report(x_true: np.ndarray, runs: list[FilterRun], skip: int = 1,
                       min_inside: float = 0.9) -> ConsistencyReport:
    """Run the three tests on filter runs of simulated throws (truth ``x_true`` (R, N, 10))."""
    R = len(runs)
    e = nees(x_true, runs)[:, skip:].mean(axis=0)
    v = nis(runs)[:, skip:].mean(axis=0)
    lo, hi = chi2_band(dyn.AUG_DIM, R)
    lo_v, hi_v = chi2_band(3, R)
    rho, n = lag1_autocorrelation(runs, skip)
    return ConsistencyReport(float(np.mean((e >= lo) & (e <= hi))), float(np.mean((v >= lo_v) & (v <= hi_v))),
                             rho, 1.96 / np.sqrt(n), min_inside)


def nis_plot(runs_by_object: dict[str, list[FilterRun]], path: str, max_steps: int = 120) -> dict[str, float]:
    """Run-averaged NIS against sample index per object, with the chi-square(3) 95 % band.

    Parameters
    ----------
    runs_by_object : dict of str to list of FilterRun
        Filter runs of each object's throws.
    path : str
        Output PNG.
    max_steps : int
        Samples shown.

    Returns
    -------
    dict of str to float
        Mean NIS of each object over all its steps (3 for a consistent filter).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    means = {}
    for i, (name, runs) in enumerate(runs_by_object.items()):
        n = min(max_steps, max(r.nis.size for r in runs))
        table = np.full((len(runs), n), np.nan)
        for j, r in enumerate(runs):
            table[j, : min(n, r.nis.size)] = r.nis[:n]
        ax.plot(np.arange(1, n), np.nanmean(table[:, 1:], axis=0), color=f"C{i % 10}", lw=1, label=name)
        means[name] = float(np.nanmean(table[:, 1:]))
    runs = max(len(r) for r in runs_by_object.values())
    lo, hi = chi2_band(3, runs)
    ax.axhspan(lo, hi, color="grey", alpha=0.3, label=f"95 % band, {runs} runs")
    ax.set_yscale("log")
    ax.set_xlabel("sample index")
    ax.set_ylabel("run-averaged NIS (3 dof)")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return means
