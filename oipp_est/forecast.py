"""How well the flight model has forecast the throw's latest samples: a per-throw error scale.

An error model that knows only the lead time gives a ball and a boomerang the same ellipse,
although early on the boomerang's errors are several times the ball's. What tells them apart
while they fly is how well the filter's point-mass model (:mod:`oipp_est.dynamics`) explains
the samples that have just come in: the augmented posterior ``[p, v, k_d, c]`` of ``lag``
samples ago, rolled forward without measurements, against the positions measured since,

.. math::

    e = \\sqrt{\\tfrac{1}{L} \\sum_{j=1}^{L} \\lVert \\hat p(t_{n-L+j}) - z_{n-L+j} \\rVert^2}
    \\quad\\text{(m)},

the *forecast residual* of the query ending at sample ``n`` (missing measurements are
skipped). A ballistic object gives millimetres to 2 cm (the measurement noise and timing
glitches over 0.125 s); a strongly lifting, fluttering or tumbling one several centimetres.
:class:`oipp_est.calibration.ErrorModel` scales its covariance, and its time variance, by
fitted powers of ``e``. The residual is undefined (NaN) unless the start sample ``n - lag`` is
at least ``start`` (default 0: from the first posterior on). The first posteriors still carry
the filter's prior velocity spread, so every throw's residual is large for queries ending
before about sample 30; that is kept on purpose, the predictions made from so short a history
being worse too (measured on the real recordings, unseen objects: with ``start = 15`` the
scaled ellipses' mean negative log-likelihood at k >= 31 was 1.50, with 0 it is 1.00, against
1.89 with no scale).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig
from oipp_est.types import Query

FORECAST_LAG = 15
"""Samples forecast by the residual (0.125 s at 120 Hz)."""

FORECAST_START = 0
"""Earliest sample index a forecast starts from (on the real recordings the median residual of
a ball falls from 0.5 m at start 0 to 6 cm at start 3 and 2-3 cm from start 13-15 on)."""


def forecast_positions(x0: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Positions (B, L, 3) m of augmented states ``x0`` (B, 10) rolled forward with the model and no
    measurement over the stamps ``t`` (B, L + 1) s (one RK4 step per gap; a NaN stamp makes its row
    NaN from there on)."""
    x = np.asarray(x0, dtype=float).copy()
    t = np.asarray(t, dtype=float)
    out = np.full((x.shape[0], t.shape[1] - 1, 3), np.nan)
    with np.errstate(invalid="ignore", over="ignore"):
        for j in range(t.shape[1] - 1):
            x = dyn.rk4_step(x, t[:, j + 1] - t[:, j])
            out[:, j] = x[:, dyn.POS]
    return out


def forecast_residuals(x0: np.ndarray, t: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Forecast residuals of a batch, m.

    Parameters
    ----------
    x0 : (B, 10) float
        Augmented posteriors at the forecast start.
    t : (B, L + 1) float
        Stamps of the start and of the L forecast samples, s.
    z : (B, L, 3) float
        Measured positions of the L samples, m (NaN rows: missing, skipped).

    Returns
    -------
    (B,) float
        RMS distance between the forecast and the measured positions; NaN where no
        measurement or the start state is non-finite.
    """
    x = np.asarray(x0, dtype=float)
    t = np.asarray(t, dtype=float)
    z = np.asarray(z, dtype=float)
    if x.ndim != 2 or x.shape[1] != dyn.AUG_DIM or t.shape != (x.shape[0], z.shape[1] + 1) or z.shape[2:] != (3,):
        raise ValueError(f"forecast_residuals: shapes x0 {x.shape}, t {t.shape}, z {z.shape} do not match "
                         "(B, 10), (B, L + 1), (B, L, 3)")
    return _rms_distance(forecast_positions(x, t), z)


def _rms_distance(forecast: np.ndarray, z: np.ndarray) -> np.ndarray:
    """RMS distance (B,) m between forecast and measured positions ``(B, L, 3)`` over the samples
    where both are finite; NaN for a row without one."""
    with np.errstate(invalid="ignore", over="ignore"):
        sq = np.sum((forecast - z) ** 2, axis=2)
    seen = np.isfinite(sq)
    n = seen.sum(axis=1)
    total = np.where(seen, sq, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(total / np.maximum(n, 1)), np.nan)


def _check(lag: int, start: int) -> tuple[int, int]:
    if int(lag) < 1 or int(start) < 0:
        raise ValueError(f"forecast lag must be >= 1 sample and start >= 0, got lag {lag}, start {start}")
    return int(lag), int(start)


def forecast_starts(queries: Sequence[Query], lag: int = FORECAST_LAG,
                    start: int = FORECAST_START) -> tuple[list[int], list[Query]]:
    """The rows of ``queries`` whose residual is defined (``end - lag >= start``) and, per such
    row, the query ending at its forecast start ``(obs, end - lag)``."""
    lag, start = _check(lag, start)
    rows = [i for i, (_obs, end) in enumerate(queries) if end - lag >= start]
    return rows, [(queries[i][0], queries[i][1] - lag) for i in rows]


def residuals_from_states(queries: Sequence[Query], rows: Sequence[int], x0: np.ndarray,
                          lag: int = FORECAST_LAG) -> np.ndarray:
    """Forecast residual (m) of every query, from the augmented posteriors ``x0 (len(rows), 10)``
    at the forecast starts of ``rows`` (:func:`forecast_starts`); NaN for the other rows."""
    out = np.full(len(queries), np.nan)
    if not len(rows):
        return out
    span = np.arange(int(lag) + 1)
    starts = [(queries[i][0], queries[i][1] - int(lag)) for i in rows]
    t = np.stack([np.asarray(obs.t, dtype=float)[s + span] for obs, s in starts])
    z = np.stack([np.asarray(obs.p, dtype=float)[s + 1 + span[:-1]] for obs, s in starts])
    out[list(rows)] = forecast_residuals(x0, t, z)
    return out


def query_residuals(queries: Sequence[Query], ekf: EKFConfig | None = None, lag: int = FORECAST_LAG,
                    start: int = FORECAST_START) -> np.ndarray:
    """Forecast residual (m) of every query ``(obs, end)``: the causal filter's posterior at
    ``end - lag`` (``ekf``, default ``EKFConfig()``) forecast over samples ``end - lag + 1 ..
    end``; NaN where ``end - lag < start``. The filter runs once per distinct observation
    (:meth:`oipp_est.baselines.physics.PhysicsPredictor.predict_with_residuals` shares that run
    with the physics rollout's)."""
    from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor

    rows, starts = forecast_starts(queries, lag, start)
    if not rows:
        return np.full(len(queries), np.nan)
    x0, _ = PhysicsPredictor(PhysicsConfig(ekf=ekf or EKFConfig())).filtered_states(starts)
    return residuals_from_states(queries, rows, x0, lag)


def answers_with_residuals(predictor, queries: Sequence[Query], plane_height: float, ekf: EKFConfig | None = None,
                           lag: int = FORECAST_LAG, start: int = FORECAST_START):
    """``predictor.predict_many(queries, plane_height)`` and :func:`query_residuals` of the
    queries under ``ekf`` (default ``EKFConfig()``), as ``(batch, residual (Q,) m)``. A
    predictor that runs that very filter itself (a ``predict_with_residuals`` method and
    ``config.ekf == ekf``, as EKF-physics) gives both from one filter run."""
    ekf = ekf or EKFConfig()
    shared = getattr(predictor, "predict_with_residuals", None)
    if shared is not None and getattr(getattr(predictor, "config", None), "ekf", None) == ekf:
        return shared(queries, plane_height, lag, start)
    return predictor.predict_many(queries, plane_height), query_residuals(queries, ekf, lag, start)


class ForecastResidualOnline:
    """The forecast residual of the latest sample, kept up to date one posterior at a time
    (``lag`` and ``start`` as in :func:`query_residuals`).

    Feed every sample (``update``; ``revise`` replaces the last one) and read ``residual()``:
    the same value :func:`query_residuals` gives for the query ending at the latest sample.
    """

    def __init__(self, lag: int = FORECAST_LAG, start: int = FORECAST_START) -> None:
        self.lag, self.start = _check(lag, start)
        self._samples: deque = deque(maxlen=self.lag + 1)
        self._n = 0

    def reset(self) -> None:
        """Forget the throw."""
        self._samples.clear()
        self._n = 0

    def update(self, t: float, z: np.ndarray, x: np.ndarray) -> None:
        """Store sample stamp ``t`` (s), measurement ``z`` (3,) m and augmented posterior ``x`` (10,)."""
        self._samples.append((float(t), np.array(z, dtype=float), np.array(x, dtype=float)))
        self._n += 1

    def revise(self, t: float, z: np.ndarray, x: np.ndarray) -> None:
        """Store this sample in place of the last one."""
        if self._samples:
            self._samples.pop()
            self._n -= 1
        self.update(t, z, x)

    def residual(self) -> float:
        """The latest sample's forecast residual, m (NaN until the sample ``start + lag``).

        The forecast is the compiled one-state rollout (:func:`oipp_est.baselines.physics.stamped_positions`,
        about 20 us for 15 steps), the same arithmetic as :func:`forecast_residuals` up to round-off."""
        from oipp_est.baselines.physics import stamped_positions  # the physics module reads this one

        if self._n - 1 - self.lag < self.start:
            return float("nan")
        samples = list(self._samples)
        stamps = np.array([s[0] for s in samples])
        measured = np.array([s[1] for s in samples[1:]])
        forecast = stamped_positions(samples[0][2], np.diff(stamps))
        return float(_rms_distance(forecast[None], measured[None])[0])
