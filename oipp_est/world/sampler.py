"""Throw sampler: release states and per-throw force coefficients, plus the gust.

A throw starts at a release point drawn around ``release_xy`` at a height between 1.45 and
1.8 m, heads along +x within ``heading_spread``, and leaves the hand with the
object's own speed and elevation ranges (``ObjectSpec.speed``, ``ObjectSpec.elevation``: a
thrower adapts to the object, as in the real recordings). Spin, attitude, tumbling rate,
bank and flutter phase are drawn per throw from the catalogue's ranges. The gust is an
Ornstein-Uhlenbeck air velocity per axis, sampled exactly on the internal step grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est.world.aero import STATE_SIZE, ForceParams
from oipp_est.world.catalogue import ObjectSpec


@dataclass(frozen=True)
class ThrowConfig:
    """Where and how throws start, and the air they fly through."""

    release_x: float = -1.25
    """Mean release x, m (the real recordings start near x = -1.2)."""
    release_y: float = -1.7
    """Mean release y, m."""
    release_spread: float = 0.15
    """Half-width of the uniform horizontal release offset, m."""
    release_height: tuple[float, float] = (1.45, 1.8)
    """Release height range, m."""
    heading_spread: float = 10.0
    """Half-width of the uniform heading about +x, deg."""
    air_density: float = 1.204
    """Air density rho, kg/m^3 (20 C, sea level)."""
    gust_std: float = 0.2
    """Stationary standard deviation of each gust component, m/s (0 switches the gust off)."""
    gust_time: float = 0.5
    """Correlation time of the Ornstein-Uhlenbeck gust, s."""


def _uniform(rng: np.random.Generator, bounds: tuple[float, float], n: int) -> np.ndarray:
    lo, hi = bounds
    return rng.uniform(lo, hi, n) if hi > lo else np.full(n, float(lo))


def sample_throws(spec: ObjectSpec, n: int, rng: np.random.Generator,
                  config: ThrowConfig) -> tuple[np.ndarray, ForceParams]:
    """Release states and force coefficients of ``n`` throws of one object.

    Parameters
    ----------
    spec : ObjectSpec
        The object.
    n : int
        Number of throws.
    rng : numpy.random.Generator
        Source of every random draw.
    config : ThrowConfig
        Release geometry and air.

    Returns
    -------
    y0 : (n, 9) float
        Release states [p, v, pitch, pitch rate, flutter phase].
    params : ForceParams
        Force coefficients, each (n,) (spin (n, 3)).
    """
    if n < 1:
        raise ValueError(f"sample_throws: n must be >= 1, got {n}")
    heading = np.deg2rad(rng.uniform(-config.heading_spread, config.heading_spread, n))
    speed = _uniform(rng, spec.speed, n)
    elev = np.deg2rad(_uniform(rng, spec.elevation, n))
    y0 = np.zeros((n, STATE_SIZE))
    y0[:, 0] = config.release_x + rng.uniform(-config.release_spread, config.release_spread, n)
    y0[:, 1] = config.release_y + rng.uniform(-config.release_spread, config.release_spread, n)
    y0[:, 2] = _uniform(rng, config.release_height, n)
    y0[:, 3] = speed * np.cos(elev) * np.cos(heading)
    y0[:, 4] = speed * np.cos(elev) * np.sin(heading)
    y0[:, 5] = speed * np.sin(elev)
    y0[:, 6] = elev + _uniform(rng, spec.pitch, n)
    y0[:, 7] = _uniform(rng, spec.pitch_rate, n) * rng.choice([-1.0, 1.0], n)
    y0[:, 8] = rng.uniform(0.0, 2.0 * np.pi, n)

    # spin axis: throw axes (forward, left, up) -> world, tilted at random
    axis_body = np.asarray(spec.spin_axis, dtype=float) + spec.spin_axis_spread * rng.standard_normal((n, 3))
    fwd = np.stack([np.cos(heading), np.sin(heading), np.zeros(n)], axis=1)
    left = np.stack([-np.sin(heading), np.cos(heading), np.zeros(n)], axis=1)
    up = np.broadcast_to([0.0, 0.0, 1.0], (n, 3))
    axis = axis_body[:, :1] * fwd + axis_body[:, 1:2] * left + axis_body[:, 2:3] * up
    axis /= np.maximum(np.linalg.norm(axis, axis=1), 1e-12)[:, None]
    spin0 = axis * _uniform(rng, spec.spin, n)[:, None]

    sign = rng.choice([-1.0, 1.0], n) if spec.random_bank_sign else np.ones(n)
    full = np.full(n, 1.0)
    params = ForceParams(
        k=full * config.air_density * spec.area / (2.0 * spec.mass),
        cd0=full * spec.cd0,
        cd_alpha=full * spec.cd_alpha,
        alpha0=full * spec.alpha0,
        cl0=full * spec.cl0,
        cl_alpha=full * spec.cl_alpha,
        magnus_slope=full * spec.magnus_slope,
        magnus_max=full * spec.magnus_max,
        spin_radius=full * spec.spin_radius,
        spin0=spin0,
        spin_decay=full * spec.spin_decay,
        heading=heading,
        bank0=sign * _uniform(rng, spec.bank, n),
        bank_rate=sign * _uniform(rng, spec.bank_rate, n),
        pitch_stiffness=full * spec.pitch_stiffness,
        pitch_damping=full * spec.pitch_damping,
        alpha_trim=full * spec.alpha_trim,
        flutter=full * spec.flutter,
        flutter_rate=full * (2.0 * np.pi * spec.strouhal / spec.length),
    )
    return y0, params


def sample_gust(n: int, points: int, spacing: float, rng: np.random.Generator,
                config: ThrowConfig) -> np.ndarray | None:
    """Ornstein-Uhlenbeck air velocity of ``n`` throws on a grid of ``points`` times.

    The exact discretisation :math:`w_{j+1} = e^{-h/\\tau} w_j + \\sigma\\sqrt{1-e^{-2h/\\tau}}\\,\\xi_j`
    (``h = spacing``, s), started from the stationary law, run by ``scipy.signal.lfilter``.
    Returns ``(n, points, 3)`` m/s, or None when ``config.gust_std`` is 0 (still air).
    """
    from scipy.signal import lfilter  # imported here: scipy.signal takes ~1 s to import

    if config.gust_std <= 0.0:
        return None
    phi = np.exp(-spacing / config.gust_time)
    sd = config.gust_std * np.sqrt(1.0 - phi * phi)
    xi = rng.standard_normal((n, points, 3))
    xi[:, 0] *= config.gust_std / sd
    return lfilter([sd], [1.0, -phi], xi, axis=1)
