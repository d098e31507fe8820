"""Motion-capture sensor model: 120 Hz stamps, white noise, timing glitches, dropouts, outliers.

The real recordings carry uniform stamps, but in about a quarter of the steps a sample sits
off its stamp (data/README.md). Measured here on the real recordings (the offset of sample k
along the motion, from its distance to the midpoint of its neighbours), the offsets are
symmetric in sign, about 16 % of the samples sit more than 0.2 dt off, 5 % more than 0.3 dt and
almost none more than 0.5 dt. The model: each interior sample k is, with probability
``glitch_prob``, the truth at :math:`t_k + \\delta_k`, :math:`\\delta_k \\sim N(0, (\\sigma_g dt)^2)`
clipped to :math:`\\pm` ``glitch_max`` dt; the stamp stays :math:`t_k`. The truth at off-stamp
times is the cubic Hermite interpolant of the stored positions and velocities on the
half-sample grid. The defaults (0.25, 0.22 dt) reproduce those offset fractions to about 0.02
and give a *glitch rate* (:func:`oipp_est.data.analysis.glitch_rate`: the share of steps whose displacement differs by
more than 25 % from the previous one) of about 0.25, as the real recordings (0.22-0.51 per
object, 0.27 on average; ``oipp world calibrate`` prints both). Dropouts remove frames (the stamps of
the remaining samples keep their gap); outliers add a displacement of random direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est.types import DT


@dataclass(frozen=True)
class SensorConfig:
    """Measurement model of the motion-capture system."""

    noise_std: float = 0.001
    """White position noise per axis, m."""
    glitch_prob: float = 0.25
    """Probability that an interior sample is taken off its stamp, - (calibrated, see module doc)."""
    glitch_std: float = 0.22
    """Standard deviation of the off-stamp offset, in sample periods dt, -."""
    glitch_max: float = 0.5
    """Largest off-stamp offset, in sample periods dt, -."""
    dropout_prob: float = 0.0
    """Probability that an interior frame is missing, - (off by default)."""
    outlier_prob: float = 0.0
    """Probability that a sample is an outlier, - (off by default)."""
    outlier_size: tuple[float, float] = (0.02, 0.1)
    """Range of the outlier displacement, m."""
    sample_period: float = DT
    """Stamp spacing dt, s."""

    def __post_init__(self) -> None:
        for name in ("glitch_prob", "dropout_prob", "outlier_prob", "glitch_max"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"SensorConfig.{name} must lie in [0, 1], got {value}")
        for name in ("noise_std", "glitch_std"):
            if getattr(self, name) < 0.0:
                raise ValueError(f"SensorConfig.{name} must be >= 0, got {getattr(self, name)}")

    @staticmethod
    def clean() -> SensorConfig:
        """A perfect sensor: no noise, glitches, dropouts or outliers."""
        return SensorConfig(noise_std=0.0, glitch_prob=0.0)


def hermite_positions(p_half: np.ndarray, v_half: np.ndarray, half_dt: float, times: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of a path stored every ``half_dt``.

    Parameters
    ----------
    p_half, v_half : (M, 3) float
        Positions (m) and velocities (m/s) at ``j * half_dt``.
    half_dt : float
        Grid spacing, s.
    times : (K,) float
        Query times in ``[0, (M - 1) half_dt]``, s.

    Returns
    -------
    (K, 3) float
        Interpolated positions, m.
    """
    u = np.clip(times / half_dt, 0.0, p_half.shape[0] - 1.0)
    j = np.minimum(np.floor(u).astype(int), p_half.shape[0] - 2)
    s = (u - j)[:, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p_half[j] + h10 * half_dt * v_half[j] + h01 * p_half[j + 1] + h11 * half_dt * v_half[j + 1]


def measure(p_half: np.ndarray, v_half: np.ndarray, n: int, rng: np.random.Generator,
            config: SensorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Measure one flight: stamps, measured positions and the indices of the kept frames.

    Parameters
    ----------
    p_half, v_half : (2n - 1, 3) float
        Truth positions (m) and velocities (m/s) on the half-sample grid from release.
    n : int
        Number of uniform stamps ``k * dt``, k = 0..n-1.
    rng : numpy.random.Generator
        Source of the noise, glitches, dropouts and outliers.
    config : SensorConfig
        Measurement model.

    Returns
    -------
    t : (N,) float
        Stamps of the kept frames, s (N = n without dropouts).
    p : (N, 3) float
        Measured positions, m.
    kept : (N,) int
        Indices of the kept frames among the n stamps (for aligning the truth).
    """
    if p_half.shape[0] < 2 * n - 1:
        raise ValueError(f"measure: need {2 * n - 1} half-grid points for {n} stamps, got {p_half.shape[0]}")
    dt = config.sample_period
    stamps = np.arange(n) * dt
    offset = np.zeros(n)
    glitch = rng.random(n) < config.glitch_prob
    glitch[[0, -1]] = False
    size = np.clip(config.glitch_std * rng.standard_normal(n), -config.glitch_max, config.glitch_max)
    offset[glitch] = dt * size[glitch]
    p = hermite_positions(p_half, v_half, 0.5 * dt, stamps + offset)
    p = p + config.noise_std * rng.standard_normal((n, 3))
    outlier = rng.random(n) < config.outlier_prob
    if outlier.any():
        direction = rng.standard_normal((int(outlier.sum()), 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        p[outlier] += direction * rng.uniform(*config.outlier_size, int(outlier.sum()))[:, None]
    keep = rng.random(n) >= config.dropout_prob
    keep[[0, -1]] = True
    kept = np.flatnonzero(keep)
    return stamps[kept], p[kept], kept
