"""Batched fixed-step RK4 of many throws at once, sampled on a half-sample grid.

All B throws advance together with the same internal step ``h = dt / (2 * substeps)``
(classical fourth-order Runge-Kutta, vectorised over the batch); the states are stored every
``dt / 2`` so that the sensor model can read the truth off the uniform stamps (timing
glitches of about half a sample, :mod:`oipp_est.world.sensor`). Integration stops once every
throw is below ``stop_height`` or at ``max_time``. The gust is held constant over each half
sample (zero-order hold on the storage grid), so the scheme stays fourth order (error falls 16x when
the step halves, tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est.types import DT
from oipp_est.world.aero import ForceParams, PreparedParams, state_derivative


@dataclass(frozen=True)
class IntegratorConfig:
    """Fixed-step integration settings."""

    substeps: int = 5
    """RK4 steps per half sample (dt/2 / substeps = 0.83 ms at 120 Hz), -."""
    stop_height: float = 0.35
    """A throw is finished once it is below this height, m (real recordings end at 0.33-0.45)."""
    max_time: float = 3.0
    """Longest simulated flight, s."""
    sample_period: float = DT
    """Motion-capture sample period dt, s."""

    def __post_init__(self) -> None:
        if self.substeps < 1:
            raise ValueError(f"IntegratorConfig.substeps must be >= 1, got {self.substeps}")
        if self.sample_period / (2 * self.substeps) > 1e-3 + 1e-12:
            raise ValueError("IntegratorConfig: internal step exceeds 1 ms; raise substeps")

    @property
    def step(self) -> float:
        """Internal RK4 step h, s."""
        return self.sample_period / (2 * self.substeps)


@dataclass(frozen=True)
class FlightBatch:
    """Integrated states of B throws on the half-sample grid (stride dt/2 from release).

    Attributes
    ----------
    half_dt : float
        Grid spacing, s.
    pv : (B, M, 6) float
        Positions (m) and velocities (m/s) at grid times ``j * half_dt``.
    acc : (B, (M + 1) // 2, 3) float
        Truth accelerations at the whole samples ``k * 2 half_dt``, m/s^2.
    n_half : (B,) int
        Number of valid grid points of each throw: up to and including the first
        whole-sample point below the stop height, or all points up to ``max_time`` (always
        odd: it ends on a whole sample). Later points repeat the last valid one.
    """

    half_dt: float
    pv: np.ndarray
    acc: np.ndarray
    n_half: np.ndarray


def rk4_step(t: float, y: np.ndarray, h: float, prep: PreparedParams, wind: np.ndarray | None,
             k1: np.ndarray | None = None) -> np.ndarray:
    """One classical RK4 step of size ``h`` (s) for the component-major batch ``y (9, B)``.

    ``k1``, the derivative at ``(t, y)``, is reused when the caller already has it.
    """
    if k1 is None:
        k1 = state_derivative(t, y, prep, wind)
    k2 = state_derivative(t + 0.5 * h, y + 0.5 * h * k1, prep, wind)
    k3 = state_derivative(t + 0.5 * h, y + 0.5 * h * k2, prep, wind)
    k4 = state_derivative(t + h, y + h * k3, prep, wind)
    return y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _subset(prep: PreparedParams, idx: np.ndarray) -> PreparedParams:
    """The prepared constants of the throws ``idx`` only."""
    out = {}
    for name in PreparedParams.__dataclass_fields__:
        value = getattr(prep, name)
        if name == "params":
            value = ForceParams(**{f: getattr(value, f)[idx] for f in ForceParams.__dataclass_fields__})
        elif name == "spin_axis":
            value = value[:, idx]
        else:
            value = value[idx]
        out[name] = value
    return PreparedParams(**out)


def integrate(y0: np.ndarray, params: ForceParams, config: IntegratorConfig,
              wind: np.ndarray | None = None) -> FlightBatch:
    """Integrate B throws from release until all are below the stop height.

    Finished throws leave the active batch (their remaining grid points repeat the last
    stored state), so a few long glides do not keep the whole batch busy.

    Parameters
    ----------
    y0 : (B, 9) float
        Release states.
    params : ForceParams
        Force coefficients of the B throws.
    config : IntegratorConfig
        Step and stopping rule.
    wind : (B, M_w, 3) float or None
        Air velocity on the half-sample grid (spacing dt/2), m/s, held constant over each
        half sample; the last value is held beyond its end. None means still air.

    Returns
    -------
    FlightBatch
    """
    y0 = np.asarray(y0, dtype=float)
    b = y0.shape[0]
    if y0.shape != (b, 9) or params.size != b:
        raise ValueError(f"integrate: y0 must be (B, 9) matching {params.size} throws, got {y0.shape}")
    h = config.step
    half_dt = config.sample_period / 2.0
    m_max = 2 * int(np.ceil(config.max_time / config.sample_period)) + 1
    pv = np.empty((b, m_max, 6))
    acc = np.empty((b, m_max // 2 + 1, 3))
    n_half = np.full(b, m_max)
    active = np.arange(b)
    prep = PreparedParams.of(params)
    y = y0.T.copy()
    wind_t = None if wind is None else np.ascontiguousarray(np.transpose(wind, (1, 2, 0)))  # (M_w, 3, B)
    m = 0
    for m in range(m_max):
        t = m * half_dt
        w = None if wind_t is None else wind_t[min(m, wind_t.shape[0] - 1)][:, active]
        k1 = state_derivative(t, y, prep, w)
        pv[active, m] = y[:6].T
        if m % 2 == 0:
            acc[active, m // 2] = k1[3:6].T
            done = y[2] < config.stop_height
            if done.any():
                n_half[active[done]] = m + 1
                keep = ~done
                active, y, k1 = active[keep], y[:, keep], k1[:, keep]
                prep = _subset(prep, keep)
                w = None if w is None else w[:, keep]
        if active.size == 0 or m == m_max - 1:
            break
        for j in range(config.substeps):
            y = rk4_step(t + j * h, y, h, prep, w, k1 if j == 0 else None)
    for i in np.flatnonzero(n_half < m_max):
        pv[i, n_half[i]:] = pv[i, n_half[i] - 1]
        acc[i, (n_half[i] + 1) // 2:] = acc[i, (n_half[i] - 1) // 2]
    width = int(n_half.max())
    return FlightBatch(half_dt, pv[:, :width], acc[:, : (width + 1) // 2], n_half)
