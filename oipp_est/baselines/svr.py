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
- prediction evaluates the RBF expansions in numpy on all queries at once (the sklearn
  decision function to round-off), RK4 with ``step``. The three axes' support vectors are
  subsets of the same training samples: axes of equal ``gamma`` share one kernel evaluation
  per distinct support vector (:class:`MergedField`), which is the same sum to round-off.
  The kernel exponents of a block of states are one matrix product with the lifted states
  ``[X, |X|^2, 1]``, exponentiated in place and reduced with the dual coefficients while
  the block's ``(rows, M)`` buffer is still in the cache (:data:`BLOCK_ENTRIES`), in one
  math thread (the commands' worker processes are the parallelism: a BLAS thread per core in
  each of them oversubscribed the cores).
  :meth:`SVRPredictor.rollout_single` is the one-state fast path of the online loop.

A fit can be saved (:meth:`SVRPredictor.save`, JSON, exact to the bit) and named in
:data:`KNOWN_FITS`: :meth:`SVRPredictor.fit` then reads it instead of fitting again when the key
of its inputs (:func:`fit_key`: the throws, the settings and the filter) is that file's. The
commands name the shipped fit of the built-in simulated dataset this way. A file may also list
``equivalent_keys``: the keys of the same throws made on other processors, whose bits differ
from the fit's own inputs at round-off (each one added only after a fresh fit on them was
checked to answer as the file does).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter
from sklearn.preprocessing import StandardScaler
from sklearn.svm import SVR
from threadpoolctl import threadpool_limits

from oipp_est.baselines.newton import parabola_impact
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.progress import progress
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
    """Queries integrated together (memory: chunk x 6 states; the kernel buffer is one block of
    :data:`BLOCK_ENTRIES`)."""
    seed: int = 0
    """Seed of the subsampling."""


BLOCK_ENTRIES = 1 << 16
"""Kernel values per block of :meth:`SVRPredictor.acceleration` (512 kB of float64: the block's
exponents, kernel values and their product with the dual coefficients stay in the L2 cache)."""


FIT_FORMAT = 1
"""Layout version of a saved fit (:meth:`SVRPredictor.save`); part of :func:`fit_key`."""

KNOWN_FITS: list[Path] = []
"""Saved fits that :meth:`SVRPredictor.fit` reads instead of fitting when their key is the one of
its inputs (:func:`fit_key`); the commands add the shipped fit of the simulated dataset."""

_read_fits: dict[tuple[str, int], dict] = {}


def fit_key(train: Dataset, val: Dataset | None, config: SVRConfig, ekf: EKFConfig | None) -> str:
    """SHA-256 (hex) of everything :meth:`SVRPredictor.fit` reads: the measured stamps and
    positions of every training and validation throw in order, the settings and the filter."""
    h = hashlib.sha256(repr((FIT_FORMAT, config, ekf or EKFConfig())).encode())
    for part in (train, val if val is not None and len(val) else None):
        h.update(b"\0none" if part is None else f"\0set {len(part)}".encode())
        for tr in part or ():
            h.update(np.ascontiguousarray(tr.t, dtype=float).tobytes())
            h.update(np.ascontiguousarray(tr.p, dtype=float).tobytes())
    return h.hexdigest()


def _known_fit(key: str) -> dict | None:
    """The saved fit of :data:`KNOWN_FITS` whose key, or one of its ``equivalent_keys``, is ``key``
    (files are read once)."""
    for path in KNOWN_FITS:
        path = Path(path)
        try:
            stamp = (str(path), path.stat().st_mtime_ns)
        except OSError:
            continue
        if stamp not in _read_fits:
            _read_fits[stamp] = json.loads(path.read_text())
        fit = _read_fits[stamp]
        if key == fit.get("key") or key in fit.get("equivalent_keys", ()):
            return fit
    return None


def _scaler_dict(scaler: StandardScaler) -> dict:
    return {"mean": scaler.mean_.tolist(), "scale": scaler.scale_.tolist(), "var": scaler.var_.tolist(),
            "n_samples_seen": int(scaler.n_samples_seen_)}


def _scaler_of(d: dict) -> StandardScaler:
    """A fitted ``StandardScaler`` with the saved statistics."""
    scaler = StandardScaler()
    scaler.mean_, scaler.scale_, scaler.var_ = (np.array(d[k], dtype=float) for k in ("mean", "scale", "var"))
    scaler.n_features_in_ = scaler.mean_.size
    scaler.n_samples_seen_ = np.int64(d["n_samples_seen"])
    return scaler


def _usable(ds: Dataset, config: SVRConfig) -> list:
    trajs = [tr for tr in ds if tr.n >= config.savgol_window]
    if not trajs:
        raise DataError(f"dataset {ds.name!r}: no throw has {config.savgol_window} samples for SVR targets")
    return trajs


def _samples_of(trajs, config: SVRConfig, ekf: EKFConfig | None) -> tuple[list[np.ndarray], list[np.ndarray]]:
    xs, ys = [], []
    for tr, obs in zip(trajs, observe_many(trajs, ekf, covariances=False), strict=True):
        dt = float(np.median(np.diff(tr.t)))
        xs.append(obs.states[:, :6])
        ys.append(savgol_filter(tr.p, config.savgol_window, config.savgol_order, deriv=2, delta=dt, axis=0))
    return xs, ys


def training_samples(ds: Dataset, config: SVRConfig, ekf: EKFConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Inputs [p, v] (M, 6) from the causal EKF and SG acceleration targets (M, 3), m/s^2."""
    xs, ys = _samples_of(_usable(ds, config), config, ekf)
    return np.concatenate(xs), np.concatenate(ys)


def subsampled_training_samples(ds: Dataset, n: int, rng: np.random.Generator, config: SVRConfig,
                                ekf: EKFConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``_subsample(*training_samples(ds, config, ekf), n, rng)``, equal to the last bit, filtering only
    the throws that hold a drawn sample (each throw's states do not depend on the others')."""
    trajs = _usable(ds, config)
    offsets = np.concatenate([[0], np.cumsum([tr.n for tr in trajs])])
    total = int(offsets[-1])
    idx = rng.choice(total, n, replace=False) if total > n else np.arange(total)
    owner = np.searchsorted(offsets, idx, side="right") - 1
    needed = np.unique(owner)
    xs, ys = _samples_of([trajs[i] for i in needed], config, ekf)
    x_all, y_all = np.concatenate(xs), np.concatenate(ys)
    start = np.concatenate([[0], np.cumsum([trajs[i].n for i in needed])])
    rows = start[np.searchsorted(needed, owner)] + idx - offsets[owner]
    return x_all[rows], y_all[rows]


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


@dataclass(frozen=True)
class MergedField:
    """The three axes' RBF expansions as one: distinct support vectors with a column of dual
    coefficients per axis (0 where an axis does not use the vector), grouped by ``gamma``.

    ``a_std = exp(-gamma_i max(|X - s_i|^2, 0)) @ alpha + intercept`` at the standardised input X,
    ``a = a_std * y_scale + y_mean``, m/s^2.

    Attributes
    ----------
    support : (M, 6) float
        Distinct support vectors of each gamma group, standardised.
    sq_norm : (M,) float
        Their squared norms.
    neg_gamma : (M,) float
        ``-gamma`` of each vector's group, 1/std^2.
    alpha : (M, 3) float
        Dual coefficients per axis.
    intercept : (3,) float
        Per-axis intercepts, standardised.
    x_mean, x_scale : (6,) float
        Input standardisation ``X = (x - x_mean) / x_scale``.
    y_mean, y_scale : (3,) float
        Target standardisation.
    exponent : (M, 8) float, Fortran order
        ``[2 gamma s_i, -gamma, -gamma |s_i|^2]``: ``exponent @ [X, |X|^2, 1]`` is the kernel
        exponent ``-gamma |X - s_i|^2`` in one matrix-vector product (the one-state path; the
        batch multiplies the lifted states by ``exponent.T``, C-contiguous).
    alpha_t : (3, M) float
        ``alpha`` transposed, contiguous.
    """

    support: np.ndarray
    sq_norm: np.ndarray
    neg_gamma: np.ndarray
    alpha: np.ndarray
    intercept: np.ndarray
    x_mean: np.ndarray
    x_scale: np.ndarray
    y_mean: np.ndarray
    y_scale: np.ndarray
    exponent: np.ndarray
    alpha_t: np.ndarray

    @classmethod
    def build(cls, axes: Sequence[AxisModel], x_scaler: StandardScaler, y_scaler: StandardScaler) -> MergedField:
        """Merge three fitted axes and the scalers (``StandardScaler.transform`` arithmetic)."""
        support, alpha, gamma = [], [], []
        for g in dict.fromkeys(ax.gamma for ax in axes):
            ks = [k for k, ax in enumerate(axes) if ax.gamma == g]
            rows, inverse = np.unique(np.concatenate([axes[k].support for k in ks]), axis=0, return_inverse=True)
            inverse = inverse.ravel()
            coef = np.zeros((rows.shape[0], len(axes)))
            lo = 0
            for k in ks:
                n = axes[k].alpha.size
                np.add.at(coef[:, k], inverse[lo : lo + n], axes[k].alpha)
                lo += n
            support.append(rows)
            alpha.append(coef)
            gamma.append(np.full(rows.shape[0], g))
        S, A, G = np.concatenate(support), np.concatenate(alpha), np.concatenate(gamma)
        sq = (S**2).sum(1)
        exponent = np.asfortranarray(np.column_stack([2.0 * G[:, None] * S, -G, -G * sq]))

        def stats(scaler: StandardScaler, n: int) -> tuple[np.ndarray, np.ndarray]:
            mean = scaler.mean_ if scaler.with_mean else np.zeros(n)
            scale = scaler.scale_ if scaler.with_std else np.ones(n)
            return np.asarray(mean, dtype=float), np.asarray(scale, dtype=float)

        x_mean, x_scale = stats(x_scaler, S.shape[1])
        y_mean, y_scale = stats(y_scaler, len(axes))
        return cls(S, sq, -G, A, np.array([ax.intercept for ax in axes]), x_mean, x_scale, y_mean, y_scale,
                   exponent, np.ascontiguousarray(A.T))


class SVRPredictor:
    """SVR acceleration field integrated to the plane (see the module docstring).

    Build it with :meth:`fit`.
    """

    name = "svr"

    def __init__(self, x_scaler: StandardScaler, y_scaler: StandardScaler, axes: Sequence[AxisModel],
                 config: SVRConfig, ekf: EKFConfig | None = None, key: str | None = None) -> None:
        self.x_scaler, self.y_scaler, self.axes = x_scaler, y_scaler, tuple(axes)
        self.config, self.ekf = config, ekf
        self.key = key
        """:func:`fit_key` of the inputs it was fitted on (None: made by hand)."""
        self.field = MergedField.build(self.axes, x_scaler, y_scaler)
        self._x_mean, self._x_scale = self.field.x_mean.tolist(), self.field.x_scale.tolist()
        self._y_affine = (self.field.intercept.tolist(), self.field.y_scale.tolist(), self.field.y_mean.tolist())

    @classmethod
    def fit(cls, train: Dataset, val: Dataset | None = None, config: SVRConfig | None = None,
            ekf: EKFConfig | None = None) -> SVRPredictor:
        """Grid-search and fit the three per-axis SVRs (or read the fit of :data:`KNOWN_FITS` whose
        key is :func:`fit_key` of these inputs: the same predictor, without the ~20 CPU-s of fitting).

        Parameters
        ----------
        train : Dataset
            Training throws (the seen objects' training split).
        val : Dataset, optional
            Validation throws for the grid search; without them a seeded quarter of the
            training samples is held out instead.
        """
        config = config or SVRConfig()
        key = fit_key(train, val, config, ekf)
        known = _known_fit(key)
        if known is not None:
            return cls.from_dict(known, ekf)
        rng = np.random.default_rng(config.seed)
        if val is not None and len(val):
            x, y = subsampled_training_samples(train, config.max_samples, rng, config, ekf)
            xv, yv = subsampled_training_samples(val, config.max_val_samples, rng, config, ekf)
        else:
            x, y = training_samples(train, config, ekf)
            perm = rng.permutation(x.shape[0])
            cut = x.shape[0] // 4
            xv, yv, x, y = x[perm[:cut]], y[perm[:cut]], x[perm[cut:]], y[perm[cut:]]
            x, y = _subsample(x, y, config.max_samples, rng)
            xv, yv = _subsample(xv, yv, config.max_val_samples, rng)
        xs, ys = StandardScaler().fit(x), StandardScaler().fit(y)
        X, Y, XV, YV = xs.transform(x), ys.transform(y), xs.transform(xv), ys.transform(yv)
        axes = []
        grid = [(i, j) for i in config.c_exponents for j in config.gamma_exponents]
        bar = progress(total=3 * len(grid), desc="svr grid search", unit="fit")
        for axis in range(3):
            best = None
            for i, j in grid:
                C, gamma = 2.0 ** (i - 5), 2.0 ** (j - 15)
                model = SVR(kernel="rbf", C=C, gamma=gamma, epsilon=config.epsilon).fit(X, Y[:, axis])
                mse = float(np.mean((model.predict(XV) - YV[:, axis]) ** 2))
                if best is None or mse < best[0]:
                    best = (mse, model, C, gamma)
                bar.update(1)
            _, model, C, gamma = best
            axes.append(AxisModel(model.support_vectors_.copy(), model.dual_coef_[0].copy(),
                                  float(model.intercept_[0]), gamma, C))
        bar.close()
        return cls(xs, ys, axes, config, ekf, key)

    def to_dict(self) -> dict:
        """The fit as JSON-ready data (every float as its shortest repr: exact to the bit)."""
        return {"format": FIT_FORMAT, "key": self.key, "config": asdict(self.config),
                "x_scaler": _scaler_dict(self.x_scaler), "y_scaler": _scaler_dict(self.y_scaler),
                "axes": [{"support": ax.support.tolist(), "alpha": ax.alpha.tolist(), "intercept": ax.intercept,
                          "gamma": ax.gamma, "C": ax.C} for ax in self.axes]}

    @classmethod
    def from_dict(cls, d: dict, ekf: EKFConfig | None = None) -> SVRPredictor:
        """The predictor of :meth:`to_dict`'s data (the same arrays to the bit)."""
        if d.get("format") != FIT_FORMAT:
            raise DataError(f"saved SVR fit of format {d.get('format')!r}, this version reads {FIT_FORMAT}")
        cfg = {k: tuple(v) if isinstance(v, list) else v for k, v in d["config"].items()}
        axes = [AxisModel(np.array(ax["support"], dtype=float).reshape(-1, 6), np.array(ax["alpha"], dtype=float),
                          float(ax["intercept"]), float(ax["gamma"]), float(ax["C"])) for ax in d["axes"]]
        return cls(_scaler_of(d["x_scaler"]), _scaler_of(d["y_scaler"]), axes, SVRConfig(**cfg), ekf, d.get("key"))

    def save(self, path: str | Path) -> Path:
        """Write :meth:`to_dict` as JSON to ``path``; returns the path."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), separators=(",", ":")) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path, ekf: EKFConfig | None = None) -> SVRPredictor:
        """The fit saved by :meth:`save` (``ekf``: the filter of the observations it reads)."""
        return cls.from_dict(json.loads(Path(path).read_text()), ekf)

    def acceleration(self, state: np.ndarray) -> np.ndarray:
        """Learned acceleration (B, 3), m/s^2, at states [p, v] (B, 6).

        Per block of ``BLOCK_ENTRIES // M`` states: the exponents ``-gamma_i |X - s_i|^2`` as
        one product ``[X, |X|^2, 1] @ exponent.T``, ``exp`` in place, times ``alpha``. Equal to
        the per-axis expansions to round-off (the clip of ``|X - s_i|^2`` at 0 is left out as
        in the one-state path: it only removed round-off).
        """
        f = self.field
        X = (np.asarray(state, dtype=float) - f.x_mean) / f.x_scale
        n, m = X.shape[0], f.support.shape[0]
        lifted = np.empty((n, X.shape[1] + 2))
        lifted[:, :-2] = X
        lifted[:, -2] = (X**2).sum(1)
        lifted[:, -1] = 1.0
        out = np.empty((n, f.alpha.shape[1]))
        rows = max(1, BLOCK_ENTRIES // max(m, 1))
        work = np.empty((min(rows, n), m))
        exponent_t = f.exponent.T  # (8, M), C-contiguous
        for lo in range(0, n, rows):
            hi = min(lo + rows, n)
            k = work[: hi - lo]
            np.matmul(lifted[lo:hi], exponent_t, out=k)
            np.exp(k, out=k)
            np.matmul(k, f.alpha, out=out[lo:hi])
        out += f.intercept
        out *= f.y_scale
        out += f.y_mean
        return out

    def _acceleration_single(self, x: list[float], work: np.ndarray) -> list[float]:
        """:meth:`acceleration` of one state [p, v] (list of 6 floats), m/s^2, equal to round-off.

        ``work`` is a (M,) float scratch array for the kernel values.
        """
        f = self.field
        p0, p1, p2, v0, v1, v2 = x
        m0, m1, m2, m3, m4, m5 = self._x_mean
        s0, s1, s2, s3, s4, s5 = self._x_scale
        X0, X1, X2 = (p0 - m0) / s0, (p1 - m1) / s1, (p2 - m2) / s2
        X3, X4, X5 = (v0 - m3) / s3, (v1 - m4) / s4, (v2 - m5) / s5
        sq = X0 * X0 + X1 * X1 + X2 * X2 + X3 * X3 + X4 * X4 + X5 * X5
        np.dot(f.exponent, np.array((X0, X1, X2, X3, X4, X5, sq, 1.0)), out=work)
        np.exp(work, out=work)  # the batch's clip of |X - s_i|^2 at 0 only removes round-off: left out
        a0, a1, a2 = np.dot(f.alpha_t, work).tolist()
        (b0, b1, b2), (t0, t1, t2), (c0, c1, c2) = self._y_affine
        return [(a0 + b0) * t0 + c0, (a1 + b1) * t1 + c1, (a2 + b2) * t2 + c2]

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

    def rollout_single(self, s: np.ndarray, plane_height: float) -> tuple[np.ndarray, float]:
        """The rollout of one state to the plane (fast path for the online loop).

        The RK4 arithmetic of the batched rollout on Python floats, with one matrix-vector
        product, one ``exp`` and one product with the dual coefficients per field evaluation
        (:class:`MergedField`); equal to the batched rollout to round-off.

        Parameters
        ----------
        s : (6,) float
            State [p, v], m and m/s.
        plane_height : float
            Plane height h, m.

        Returns
        -------
        point : (3,) float
            Impact point, m (z = h); a state at or below the plane gives its own horizontal
            position, and a path that has not crossed within the horizon the ballistic parabola's.
        time_to_impact : float
            Time to impact, s.
        """
        x = np.asarray(s, dtype=float).tolist()
        if len(x) != 6:
            raise ValueError(f"rollout_single: state of length 6 expected, got {len(x)}")
        h = float(plane_height)
        if x[2] <= h:
            return np.array([x[0], x[1], h]), 0.0
        step = self.config.step
        half, sixth = 0.5 * step, step / 6.0
        acc, work = self._acceleration_single, np.empty(self.field.support.shape[0])
        cur = x
        for i in range(int(np.ceil(self.config.horizon / step))):
            k1 = cur[3:] + acc(cur, work)
            x2 = [c + half * k for c, k in zip(cur, k1, strict=True)]
            k2 = x2[3:] + acc(x2, work)
            x3 = [c + half * k for c, k in zip(cur, k2, strict=True)]
            k3 = x3[3:] + acc(x3, work)
            x4 = [c + step * k for c, k in zip(cur, k3, strict=True)]
            k4 = x4[3:] + acc(x4, work)
            nxt = [c + sixth * (a + 2 * b + 2 * d + e) for c, a, b, d, e in zip(cur, k1, k2, k3, k4, strict=True)]
            if nxt[2] <= h:
                w = (cur[2] - h) / (cur[2] - nxt[2])
                point = np.array([cur[0] + w * (nxt[0] - cur[0]), cur[1] + w * (nxt[1] - cur[1]), h])
                return point, (i + w) * step
            cur = nxt
        points, tti = parabola_impact(np.array([x[:3]]), np.array([x[3:]]), h)
        return points[0], float(tti[0])

    def predict_state(self, s: np.ndarray, plane_height: float) -> ImpactEstimate:
        """Impact estimate of one filtered state [p, v] (6,) (the online loop's fast path).

        Returns
        -------
        ImpactEstimate
            Point (3,) m and time to impact s (:meth:`rollout_single`), no covariance.
        """
        point, tti = self.rollout_single(s, plane_height)
        return ImpactEstimate(point, tti)

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Impact estimates of many queries from their EKF states [p, v] at ``end``."""
        queries = list(queries)
        for obs, end in queries:
            if not 0 <= end < obs.t.size:
                raise IndexError(f"query end {end} outside the observation of {obs.t.size} samples")
        s = np.array([obs.states[end, :6] for obs, end in queries]).reshape(-1, 6)
        points, tti = np.zeros((s.shape[0], 3)), np.zeros(s.shape[0])
        with threadpool_limits(1, user_api="blas"):  # one math thread (module docstring)
            for lo in range(0, s.shape[0], self.config.chunk):
                sl = slice(lo, lo + self.config.chunk)
                points[sl], tti[sl] = self._rollout(s[sl], plane_height)
        return ImpactBatch(points, tti)

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """Impact estimate from the EKF state at sample ``end`` of ``obs``."""
        return self.predict_many([(obs, end)], plane_height)[0]
