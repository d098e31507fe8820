"""Impact point and impact time on the catching plane z = h.

The impact is the first crossing of z = h while descending, linearly interpolated between the
two samples that straddle the plane. ``steps to impact`` k counts samples from the last
observed sample to the first sample at or below the plane.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oipp_est.types import Trajectory


@dataclass(frozen=True)
class Impact:
    """Where and when a path crosses the plane.

    Attributes
    ----------
    point : (3,) float
        Crossing point, m (z equals the plane height).
    time : float
        Crossing time, s, on the path's own time axis.
    index : int
        Index of the first sample at or below the plane (the sample after the crossing).
    """

    point: np.ndarray
    time: float
    index: int


def crossing_index(z: np.ndarray, plane_height: float) -> int | None:
    """Index j of the first sample with ``z[j] <= h < z[j-1]`` (descending crossing), or None.

    Parameters
    ----------
    z : (N,) float
        Heights, m.
    plane_height : float
        Plane height h, m.
    """
    z = np.asarray(z, dtype=float)
    above = z[:-1] > plane_height
    below = z[1:] <= plane_height
    hits = np.flatnonzero(above & below & (z[1:] < z[:-1]))
    return None if hits.size == 0 else int(hits[0] + 1)


def path_impact(t: np.ndarray, p: np.ndarray, plane_height: float) -> Impact | None:
    """First descending crossing of a sampled path ``p (N, 3)`` at times ``t (N,)``, or None."""
    j = crossing_index(p[:, 2], plane_height)
    if j is None:
        return None
    z0, z1 = p[j - 1, 2], p[j, 2]
    w = (z0 - plane_height) / (z0 - z1)
    point = p[j - 1] + w * (p[j] - p[j - 1])
    point[2] = plane_height
    time = float(t[j - 1] + w * (t[j] - t[j - 1]))
    return Impact(point, time, j)


def trajectory_impact(traj: Trajectory, plane_height: float, truth: bool = False) -> Impact | None:
    """Impact of a trajectory's measured (or, with ``truth``, true) positions, or None."""
    p = traj.p_true if truth and traj.p_true is not None else traj.p
    return path_impact(traj.t, p, plane_height)


def batch_path_impact(p: np.ndarray, dt: float, plane_height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised crossing of B paths sampled every ``dt`` from step 0.

    Parameters
    ----------
    p : (B, M, 3) float
        Paths, m; step 0 is the current position.
    dt : float
        Step, s.
    plane_height : float
        Plane height, m.

    Returns
    -------
    points : (B, 3) float
        Crossing points (NaN where the path never crosses).
    times : (B,) float
        Crossing times after step 0, s (NaN where it never crosses).
    found : (B,) bool
        Whether the path crosses.
    """
    z = p[..., 2]
    cross = (z[:, :-1] > plane_height) & (z[:, 1:] <= plane_height)
    found = cross.any(axis=1)
    j = np.argmax(cross, axis=1) + 1
    rows = np.arange(p.shape[0])
    z0, z1 = z[rows, j - 1], z[rows, j]
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(found, (z0 - plane_height) / (z0 - z1), np.nan)
    points = p[rows, j - 1] + w[:, None] * (p[rows, j] - p[rows, j - 1])
    points[:, 2] = np.where(found, plane_height, np.nan)
    times = (j - 1 + w) * dt
    return points, times, found


def steps_to_impact(impact: Impact, end: int) -> int:
    """Steps k from the last observed sample ``end`` to the first sample past the plane."""
    return impact.index - end
