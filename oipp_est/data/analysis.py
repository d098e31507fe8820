"""Dataset analysis: the paper's Parabola Deviation Score (Appendix A), flight statistics, and
two signatures of how a recording was made: inserted frames and a tumbling marker.

PDS of one trajectory with samples p_0..p_N at times t_0..t_N (t relative to t_0):

.. math::

    v_0 = \\arg\\min_{v_0} \\sum_{i=0}^{N} \\| p_i - (p_0 + v_0 t_i + \\tfrac12 g t_i^2) \\|^2,
    \\qquad
    \\mathrm{PDS} = \\frac{1}{N} \\sum_{i=1}^{N} \\| p_i - (p_0 + v_0 t_i + \\tfrac12 g t_i^2) \\|

with p_0 the first sample and g = (0, 0, -9.81) known; the least-squares v_0 has the closed
form :math:`v_0 = \\sum_i t_i r_i / \\sum_i t_i^2` with :math:`r_i = p_i - p_0 - \\tfrac12 g t_i^2`.

*Inserted frames* (:func:`inserted_frames`): a sample that sits halfway between its neighbours,
the two steps beside it each about half the local step. A capture slower than its stamps,
resampled to them, shows one every few samples, and the steps between them are then longer
than the stamps say (one in 13 samples: 8 % longer).

*Tumbling marker* (:func:`tumble_fit`): a marker off the centre of mass of a body that
rotates about a fixed axis traces a circle about it, so the positions are a parabola plus
one harmonic,

.. math::

    p(t) = c_0 + v_0 t + \\tfrac12 a t^2 + u \\cos \\omega t + w \\sin \\omega t ,

linear in (c_0, v_0, a, u, w) for a given omega (the free constant acceleration a takes the
smooth aerodynamic bend); omega is the grid value with the least residual among those that
the flight spans :data:`TUMBLE_MIN_CYCLES` times at least (one slow cycle could mimic a bend).
The marker's radius is :math:`\\sqrt{(|u|^2 + |w|^2) / 2}` (r for a circle of radius r).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est.types import GRAVITY, Trajectory

GLITCH_TOLERANCE = 0.25
"""A step is a timing glitch when its displacement differs from the previous step's by more
than this fraction (``../shared/data/README.md``)."""


def parabola_residuals(t: np.ndarray, p: np.ndarray, g: np.ndarray = GRAVITY) -> np.ndarray:
    """Residuals (N, 3) of the best-fit gravity-known parabola through the first sample."""
    tau = np.asarray(t, dtype=float) - t[0]
    r = p - p[0] - 0.5 * np.outer(tau**2, g)
    v0 = tau @ r / (tau @ tau)
    return r - np.outer(tau, v0)


def pds(traj: Trajectory) -> float:
    """Parabola Deviation Score of one trajectory, m (paper Appendix A)."""
    res = parabola_residuals(traj.t, traj.p)
    return float(np.linalg.norm(res[1:], axis=1).mean())


def glitch_rate(p: np.ndarray) -> float:
    """Fraction of steps whose displacement differs by more than 25 % from the previous step's."""
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    prev, cur = d[:-1], d[1:]
    ok = prev > 0
    return float(np.mean(np.abs(cur[ok] - prev[ok]) > GLITCH_TOLERANCE * prev[ok])) if ok.any() else 0.0


INSERT_HALF = (0.25, 0.75)
"""A step beside an inserted frame is this fraction of the local step (about a half)."""

INSERT_SUM = 0.35
"""The two steps beside an inserted frame add up to the local step within this fraction."""

INSERT_WINDOW = 6
"""Steps on each side whose median is the local step."""


def inserted_frames(p: np.ndarray) -> np.ndarray:
    """Which samples ``p (N, 3)`` sit between two captured frames, ``(N,)`` bool (the ends never).

    Sample i is inserted when the steps i-1 -> i and i -> i+1 are each within
    :data:`INSERT_HALF` of the local step (the median step length of the
    :data:`INSERT_WINDOW` steps on either side) and add up to it within :data:`INSERT_SUM`.
    """
    p = np.asarray(p, dtype=float)
    d = np.linalg.norm(np.diff(p, axis=0), axis=1)
    out = np.zeros(p.shape[0], dtype=bool)
    lo, hi = INSERT_HALF
    for i in range(1, p.shape[0] - 1):
        ref = float(np.median(d[max(0, i - INSERT_WINDOW): i + INSERT_WINDOW]))
        a, b = d[i - 1], d[i]
        halves = lo * ref <= a <= hi * ref and lo * ref <= b <= hi * ref
        out[i] = ref > 0 and halves and abs(a + b - ref) <= INSERT_SUM * ref
    return out


TUMBLE_FREQUENCIES = np.arange(1.0, 12.0 + 1e-9, 0.05)
"""Rotation frequencies tried by :func:`tumble_fit`, Hz."""

TUMBLE_MIN_CYCLES = 1.5
"""Fewest rotations the flight must span for a frequency to be tried."""


@dataclass(frozen=True)
class TumbleFit:
    """The best parabola-plus-harmonic fit of one throw (:func:`tumble_fit`).

    Attributes
    ----------
    radius : float
        Radius of the marker's circle about the fitted centre, m.
    frequency : float
        Rotation frequency, Hz (NaN when the flight is too short for any).
    ratio : float
        RMS residual of the fit over that of the parabola alone (near 1: no rotation seen).
    """

    radius: float
    frequency: float
    ratio: float


def tumble_fit(t: np.ndarray, p: np.ndarray, frequencies: np.ndarray = TUMBLE_FREQUENCIES) -> TumbleFit:
    """Fit a parabola plus one rotation (module docstring) to ``p (N, 3)`` m at times ``t (N,)`` s
    (N >= 8 samples); radius 0, frequency NaN and ratio 1 when no frequency is spanned
    :data:`TUMBLE_MIN_CYCLES` times. Least squares for every frequency at once (normal equations)."""
    t = np.asarray(t, dtype=float) - t[0]
    p = np.asarray(p, dtype=float)
    if t.size < 8:
        raise ValueError(f"tumble_fit needs at least 8 samples, got {t.size}")
    base = np.column_stack([np.ones_like(t), t, 0.5 * t**2])
    coef0, *_ = np.linalg.lstsq(base, p, rcond=None)
    rms0 = float(np.sqrt(np.mean(np.sum((p - base @ coef0) ** 2, axis=1))))
    f = np.asarray(frequencies, dtype=float)
    f = f[f * t[-1] >= TUMBLE_MIN_CYCLES]
    if f.size == 0 or rms0 == 0:
        return TumbleFit(0.0, float("nan"), 1.0)
    wt = 2 * np.pi * f[:, None] * t[None, :]  # (F, N)
    A = np.concatenate([np.broadcast_to(base, (f.size, *base.shape)), np.cos(wt)[..., None], np.sin(wt)[..., None]],
                       axis=2)  # (F, N, 5)
    At = A.transpose(0, 2, 1)
    coef = np.linalg.solve(At @ A, At @ p)  # (F, 5, 3)
    rms = np.sqrt(np.mean(np.sum((p - A @ coef) ** 2, axis=2), axis=1))
    i = int(np.argmin(rms))
    radius = float(np.sqrt((coef[i, 3] @ coef[i, 3] + coef[i, 4] @ coef[i, 4]) / 2))
    return TumbleFit(radius, float(f[i]), float(rms[i]) / rms0)


def median_vertical_acceleration(traj: Trajectory) -> float:
    """Median second difference of height over the flight, m/s^2."""
    dt = np.diff(traj.t)
    vz = np.diff(traj.p[:, 2]) / dt
    az = np.diff(vz) / (0.5 * (dt[1:] + dt[:-1]))
    return float(np.median(az))


@dataclass(frozen=True)
class ObjectStats:
    """Per-object statistics of a dataset (means over its throws)."""

    throws: int
    excluded: int
    pds_mean: float
    pds_std: float
    flight_time: float
    travel: float
    glitch_rate: float
    vertical_accel: float
    inserted_rate: float
    tumble_radius: float
    tumble_frequency: float
    tumble_ratio: float

    def as_dict(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def object_stats(trajs: list[Trajectory], excluded: int = 0) -> ObjectStats:
    """Statistics of one object's trajectories: PDS, flight time (s), horizontal travel (m),
    timing-glitch rate, median vertical acceleration (m/s^2), inserted frames per sample, and
    the medians of the tumbling-marker fit (radius m, frequency Hz, residual ratio)."""
    scores = np.array([pds(tr) for tr in trajs])
    tumbles = [tumble_fit(tr.t, tr.p) for tr in trajs]
    spun = [f.frequency for f in tumbles if np.isfinite(f.frequency)]
    return ObjectStats(
        throws=len(trajs),
        excluded=excluded,
        pds_mean=float(scores.mean()),
        pds_std=float(scores.std()),
        flight_time=float(np.mean([tr.t[-1] - tr.t[0] for tr in trajs])),
        travel=float(np.mean([np.linalg.norm(tr.p[-1, :2] - tr.p[0, :2]) for tr in trajs])),
        glitch_rate=float(np.mean([glitch_rate(tr.p) for tr in trajs])),
        vertical_accel=float(np.median([median_vertical_acceleration(tr) for tr in trajs])),
        inserted_rate=float(np.mean([inserted_frames(tr.p).mean() for tr in trajs])),
        tumble_radius=float(np.median([f.radius for f in tumbles])),
        tumble_frequency=float(np.median(spun)) if spun else float("nan"),
        tumble_ratio=float(np.median([f.ratio for f in tumbles])),
    )
