"""Dataset analysis: the paper's Parabola Deviation Score (Appendix A) and flight statistics.

PDS of one trajectory with samples p_0..p_N at times t_0..t_N (t relative to t_0):

.. math::

    v_0 = \\arg\\min_{v_0} \\sum_{i=0}^{N} \\| p_i - (p_0 + v_0 t_i + \\tfrac12 g t_i^2) \\|^2,
    \\qquad
    \\mathrm{PDS} = \\frac{1}{N} \\sum_{i=1}^{N} \\| p_i - (p_0 + v_0 t_i + \\tfrac12 g t_i^2) \\|

with p_0 the first sample and g = (0, 0, -9.81) known; the least-squares v_0 has the closed
form :math:`v_0 = \\sum_i t_i r_i / \\sum_i t_i^2` with :math:`r_i = p_i - p_0 - \\tfrac12 g t_i^2`.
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

    def as_dict(self) -> dict:
        return {k: (round(v, 6) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def object_stats(trajs: list[Trajectory], excluded: int = 0) -> ObjectStats:
    """Statistics of one object's trajectories: PDS, flight time (s), horizontal travel (m),
    timing-glitch rate, median vertical acceleration (m/s^2)."""
    scores = np.array([pds(tr) for tr in trajs])
    return ObjectStats(
        throws=len(trajs),
        excluded=excluded,
        pds_mean=float(scores.mean()),
        pds_std=float(scores.std()),
        flight_time=float(np.mean([tr.t[-1] - tr.t[0] for tr in trajs])),
        travel=float(np.mean([np.linalg.norm(tr.p[-1, :2] - tr.p[0, :2]) for tr in trajs])),
        glitch_rate=float(np.mean([glitch_rate(tr.p) for tr in trajs])),
        vertical_accel=float(np.median([median_vertical_acceleration(tr) for tr in trajs])),
    )
