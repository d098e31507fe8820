"""SVR baseline (Kim and Billard, RAS 2012, as the OIPP paper's baseline).

One RBF support-vector regressor per axis learns the acceleration from the state [p, v];
the learned field is integrated with RK4 from the filter's current state until the path
crosses the plane z = h.

Choices the papers leave open (all in :class:`SVRConfig`):

- inputs: the causal EKF states [p, v] of the training throws (what the predictor reads at
  query time); targets: the Savitzky-Golay second derivative of the measured positions
  (offline, centred window), which does not inherit the filter's own drag model;
- inputs and targets are standardised (sklearn ``StandardScaler``); ``epsilon`` is in
  standard deviations of the target;
- hyper-parameters by grid search on the validation throws (acceleration MSE), per axis:
  ``C = 2^(i-5)``, ``gamma = 2^(j-15)`` for the documented exponent ranges;
- training samples are subsampled (seeded) to ``max_samples`` so that the grid search
  fits within about a minute on two cores;
- prediction evaluates the RBF expansions in numpy on all queries at once (exactly the
  sklearn decision function), RK4 with ``step``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVR

from oipp_est.baselines.newton import parabola_impact
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.types import DT, DataError, Dataset, ImpactBatch, ImpactEstimate, Observation, Query


@dataclass(frozen=True)
class SVRConfig:
    """Training and integration settings of the SVR baseline."""

    c_exponents: tuple[int, ...] = (3, 5, 7, 9, 11)
    """Grid exponents i of ``C = 2^(i-5)``."""
    gamma_exponents: tuple[int, ...] = (9, 11, 13, 15, 17)
    """Grid exponents j of ``gamma = 2^(j-15)`` (inputs standardised), 1/std^2."""
    epsilon: float = 0.1
    """Width of the SVR's insensitive tube, in target standard deviations."""
    max_samples: int = 1500
    """Training samples kept (seeded subsample), count."""
    max_val_samples: int = 1500
    """Validation samples kept, count."""
    savgol_window: int = 15
    """Savitzky-Golay window of the acceleration targets, samples (odd)."""
    savgol_order: int = 2
    """Savitzky-Golay polynomial order."""
    step: float = 2 * DT
    """RK4 step of the rollout, s."""
    horizon: float = 3.0
    """Longest rollout, s; a path not crossed by then falls back to the ballistic parabola."""
    chunk: int = 2048
    """Queries integrated together (memory: chunk x support vectors)."""
    seed: int = 0
    """Seed of the subsampling."""


def training_samples(ds: Dataset, config: SVRConfig, ekf: EKFConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Inputs [p, v] (M, 6) from the causal EKF and SG acceleration targets (M, 3), m/s^2."""
    xs, ys = [], []
    trajs = [tr for tr in ds if tr.n >= config.savgol_window]
    if not trajs:
        raise DataError(f"dataset {ds.name!r}: no throw has {config.savgol_window} samples for SVR targets")
    for tr, obs in zip(trajs, observe_many(trajs, ekf), strict=True):
        dt = float(np.median(np.diff(tr.t)))
        acc = savgol_filter(tr.p, config.savgol_window, config.savgol_order, deriv=2, delta=dt, axis=0)
        xs.append(obs.states[:, :6])
        ys.append(acc)
    return np.concatenate(xs), np.concatenate(ys)


def _subsample(x: np.ndarray, y: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    if x.shape[0] <= n:
        return x, y
    idx = rng.choice(x.shape[0], n, replace=False)
    return x[idx], y[idx]


@dataclass(frozen=True)
class AxisModel:
    """One axis' RBF expansion in standardised units: ``a = b + sum_i alpha_i exp(-gamma |x - s_i|^2)``."""

    support: np.ndarray
    alpha: np.ndarray
    intercept: float
    gamma: float
    C: float


class SVRPredictor:
    """SVR acceleration field integrated to the plane (see the module docstring).

    Build it with :meth:`fit`.
    """

    name = "svr"

    def __init__(self, x_scaler: StandardScaler, y_scaler: StandardScaler, axes: Sequence[AxisModel],
                 config: SVRConfig, ekf: EKFConfig | None = None) -> None:
        self.x_scaler, self.y_scaler, self.axes = x_scaler, y_scaler, tuple(axes)
        self.config, self.ekf = config, ekf

    @classmethod
    def fit(cls, train: Dataset, val: Dataset | None = None, config: SVRConfig | None = None,
            ekf: EKFConfig | None = None) -> SVRPredictor:
        """Grid-search and fit the three per-axis SVRs.

        Parameters
        ----------
        train : Dataset
            Training throws (the seen objects' training split).
        val : Dataset, optional
            Validation throws for the grid search; without them a seeded quarter of the
            training samples is held out instead.
        """
        config = config or SVRConfig()
        rng = np.random.default_rng(config.seed)
        x, y = training_samples(train, config, ekf)
        if val is not None and len(val):
            xv, yv = training_samples(val, config, ekf)
        else:
            perm = rng.permutation(x.shape[0])
            cut = x.shape[0] // 4
            xv, yv, x, y = x[perm[:cut]], y[perm[:cut]], x[perm[cut:]], y[perm[cut:]]
        x, y = _subsample(x, y, config.max_samples, rng)
        xv, yv = _subsample(xv, yv, config.max_val_samples, rng)
        xs, ys = StandardScaler().fit(x), StandardScaler().fit(y)
        X, Y, XV, YV = xs.transform(x), ys.transform(y), xs.transform(xv), ys.transform(yv)
        axes = []
        for axis in range(3):
            best = None
            for i in config.c_exponents:
                for j in config.gamma_exponents:
                    C, gamma = 2.0 ** (i - 5), 2.0 ** (j - 15)
                    model = SVR(kernel="rbf", C=C, gamma=gamma, epsilon=config.epsilon).fit(X, Y[:, axis])
                    mse = float(np.mean((model.predict(XV) - YV[:, axis]) ** 2))
                    if best is None or mse < best[0]:
                        best = (mse, model, C, gamma)
            _, model, C, gamma = best
            axes.append(AxisModel(model.support_vectors_.copy(), model.dual_coef_[0].copy(),
                                  float(model.intercept_[0]), gamma, C))
        return cls(xs, ys, axes, config, ekf)

    def acceleration(self, state: np.ndarray) -> np.ndarray:
        """Learned acceleration (B, 3), m/s^2, at states [p, v] (B, 6)."""
        X = self.x_scaler.transform(state)
        out = np.empty((state.shape[0], 3))
        for k, ax in enumerate(self.axes):
            d2 = (X**2).sum(1)[:, None] - 2.0 * X @ ax.support.T + (ax.support**2).sum(1)[None, :]
            out[:, k] = np.exp(-ax.gamma * np.maximum(d2, 0.0)) @ ax.alpha + ax.intercept
        return self.y_scaler.inverse_transform(out)

    def _rollout(self, s: np.ndarray, plane_height: float) -> tuple[np.ndarray, np.ndarray]:
        h = self.config.step
        points = np.full((s.shape[0], 3), np.nan)
        tti = np.full(s.shape[0], np.nan)

        def f(x: np.ndarray) -> np.ndarray:
            return np.concatenate([x[:, 3:], self.acceleration(x)], axis=1)

        below = s[:, 2] <= plane_height
        points[below], tti[below] = s[below, :3], 0.0
        points[below, 2] = plane_height
        todo, cur = np.flatnonzero(~below), s[~below]
        for i in range(int(np.ceil(self.config.horizon / h))):
            if todo.size == 0:
                break
            k1 = f(cur)
            k2 = f(cur + 0.5 * h * k1)
            k3 = f(cur + 0.5 * h * k2)
            k4 = f(cur + h * k3)
            nxt = cur + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            hit = nxt[:, 2] <= plane_height
            w = (cur[hit, 2] - plane_height) / (cur[hit, 2] - nxt[hit, 2])
            points[todo[hit]] = cur[hit, :3] + w[:, None] * (nxt[hit, :3] - cur[hit, :3])
            points[todo[hit], 2] = plane_height
            tti[todo[hit]] = (i + w) * h
            todo, cur = todo[~hit], nxt[~hit]
        if todo.size:
            points[todo], tti[todo] = parabola_impact(s[todo, :3], s[todo, 3:6], plane_height)
        return points, tti

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Impact estimates of many queries from their EKF states [p, v] at ``end``."""
        queries = list(queries)
        for obs, end in queries:
            if not 0 <= end < obs.t.size:
                raise IndexError(f"query end {end} outside the observation of {obs.t.size} samples")
        s = np.array([obs.states[end, :6] for obs, end in queries]).reshape(-1, 6)
        points, tti = np.zeros((s.shape[0], 3)), np.zeros(s.shape[0])
        for lo in range(0, s.shape[0], self.config.chunk):
            sl = slice(lo, lo + self.config.chunk)
            points[sl], tti[sl] = self._rollout(s[sl], plane_height)
        return ImpactBatch(points, tti)

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """Impact estimate from the EKF state at sample ``end`` of ``obs``."""
        return self.predict_many([(obs, end)], plane_height)[0]
