"""Side drift: the part of the lift that turns sideways while a lifting object flies.

The filter's point-mass model (:mod:`oipp_est.dynamics`) holds its lift vector ``c`` fixed over
the rollout. A disc, a plane or a boomerang banks as it flies, so its lift turns towards one
side and the object curves away from the rolled-out path; by the time the filter sees the
turn, the early predictions have been made. On the real recordings the early misses of the
lifting objects lie on one side of the path (the thrower's spin), and they grow with the lift
the filter measures and with the time left. The side drift moves the rolled-out impact point
sideways by

.. math::

    \\delta = \\beta \\, \\lVert c \\rVert \\, \\lVert v \\rVert^2 \\, \\tau^2 \\; \\hat n ,
    \\qquad \\hat n = \\hat z \\times \\frac{v_{xy}}{\\lVert v_{xy} \\rVert} ,

``c`` (1/m) and ``v`` (m/s) the query's (clipped) state, ``||c|| ||v||^2`` the size of the lift
acceleration (m/s^2), ``tau`` the rolled-out time to impact (s) and ``n`` the horizontal
normal to the left of the flight. ``beta`` (dimensionless; > 0 drifts left) is one number
fitted by least squares on the seen objects' training throws (:func:`fit_side_drift`): from
states along each throw, the filter's model is forecast over the next samples and the
measured positions' sideways deviation is regressed on the same feature, with the forecast's
horizon as ``tau``. That fit reads no plane, so it serves any plane height. ``beta = 0`` is
the filter's rollout unchanged (:class:`oipp_est.baselines.physics.PhysicsConfig`).

:func:`track_frame` is the query's frame both the drift and the few-shot adaptation
(:mod:`oipp_est.adaptation`) read errors in: along the horizontal velocity and to its left.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.ekf import EKFConfig
from oipp_est.ekf_batch import run_filter_batch
from oipp_est.forecast import forecast_positions
from oipp_est.types import Trajectory

DRIFT_HORIZONS = (12, 24, 36, 48, 60, 72)
"""Forecast horizons of the fit, samples (0.1-0.6 s at 120 Hz: the leads at which early
predictions are made)."""

DRIFT_STRIDE = 6
"""Samples between the fit's forecast starts along a throw."""

DRIFT_START = 20
"""First forecast start of a throw, sample index (the filter's first posteriors still carry
its prior's velocity spread)."""


def track_frame(velocity: np.ndarray) -> np.ndarray:
    """Unit along-track and left cross-track directions ``(Q, 2, 2)`` (columns) of horizontal velocities.

    Parameters
    ----------
    velocity : (Q, 2) or (Q, 3) float
        Velocities at the queries, m/s (only x, y are read). A zero or NaN horizontal velocity
        gets the world x axis as its along-track direction.
    """
    v = np.asarray(velocity, dtype=float)[:, :2]
    speed = np.linalg.norm(v, axis=1, keepdims=True)
    ok = np.isfinite(speed) & (speed > 0)
    u = np.where(ok, v / np.where(ok, speed, 1.0), np.array([1.0, 0.0]))
    left = np.stack([-u[:, 1], u[:, 0]], axis=1)
    return np.stack([u, left], axis=2)


def _left_normal(v: np.ndarray) -> np.ndarray:
    """The left axis (B, 2) of :func:`track_frame` of velocities ``v (B, 3)``; 0 where ``v_xy`` is
    zero or not finite (no heading: no sideways offset)."""
    return track_frame(v)[:, :, 1] * (np.linalg.norm(v[:, :2], axis=1) > 0)[:, None]


def drift_feature(x: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """``||c|| ||v||^2 tau^2`` (B,) m of augmented states ``x (B, 10)`` and times ``tau (B,)`` s."""
    x = np.asarray(x, dtype=float)
    lift = np.linalg.norm(x[:, dyn.LIFT], axis=1)
    speed2 = np.sum(x[:, dyn.VEL] ** 2, axis=1)
    return lift * speed2 * np.asarray(tau, dtype=float) ** 2


def side_drift_offset(x: np.ndarray, tau: np.ndarray, beta: float) -> np.ndarray:
    """Horizontal offset (B, 2) m of the impact points rolled out from states ``x (B, 10)`` with
    times to impact ``tau (B,)`` s (module docstring); 0 where ``tau`` is not finite."""
    x = np.asarray(x, dtype=float)
    f = np.nan_to_num(drift_feature(x, tau), nan=0.0, posinf=0.0, neginf=0.0)
    return (float(beta) * f)[:, None] * _left_normal(x[:, dyn.VEL])


def side_drift_offset_single(x, tau: float, beta: float) -> tuple[float, float]:
    """:func:`side_drift_offset` of one state ``x`` (10,) and time ``tau`` s, on Python floats (the
    online rollout's path: the same arithmetic, without the batch's array passes), m."""
    _, _, _, vx, vy, vz, _, c0, c1, c2 = (x.tolist() if isinstance(x, np.ndarray) else list(x))
    f = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) * (vx * vx + vy * vy + vz * vz) * (float(tau) * float(tau))
    speed = math.sqrt(vx * vx + vy * vy)
    if not (math.isfinite(f) and math.isfinite(speed) and speed > 0):
        return 0.0, 0.0
    g = float(beta) * f
    return g * -(vy / speed), g * (vx / speed)


@dataclass(frozen=True)
class SideDriftFit:
    """A fitted side drift.

    Attributes
    ----------
    beta : float
        The coefficient (dimensionless; > 0 drifts left).
    forecasts : int
        Forecasts (start, horizon) the fit used.
    rms_before, rms_after : float
        Root mean square of their sideways deviation, m, without and with the drift.
    """

    beta: float
    forecasts: int
    rms_before: float
    rms_after: float


def forecast_deviations(trajectories: Iterable[Trajectory], ekf: EKFConfig | None = None,
                        clip: Callable[[np.ndarray], np.ndarray] | None = None, horizons=DRIFT_HORIZONS,
                        stride: int = DRIFT_STRIDE, start: int = DRIFT_START) -> tuple[np.ndarray, np.ndarray]:
    """The fit's data: ``(feature (F,) m, sideways deviation (F,) m)`` of every forecast.

    Every throw (rigid copies, ``copy_id > 0``, skipped: they add nothing sideways) is filtered
    with ``ekf`` (default ``EKFConfig()``); from its posterior at samples ``start, start +
    stride, ...`` the model is forecast over the measured stamps (``clip``: a function applied to
    the start states, the rollout's parameter clipping) and, at each horizon that the throw still
    covers, the measured position's deviation along the start's left normal is paired with
    :func:`drift_feature` at the start state and the horizon's elapsed time. Missing samples
    are skipped.
    """
    trajs = [tr for tr in trajectories if tr.copy_id == 0]
    horizons = tuple(int(h) for h in horizons)
    if not horizons or min(horizons) < 1 or int(stride) < 1 or int(start) < 0:
        raise ValueError(f"side drift: horizons must be >= 1 sample, stride >= 1 and start >= 0, got "
                         f"{horizons}, {stride}, {start}")
    if not trajs:
        raise ValueError("side drift: no training throws to fit on")
    runs = run_filter_batch([tr.t for tr in trajs], [tr.p for tr in trajs], ekf or EKFConfig())
    top = max(horizons)
    x0, stamps, pos = [], [], []
    for tr, run in zip(trajs, runs, strict=True):
        n = tr.t.size
        for s in range(int(start), n - min(horizons), int(stride)):
            span = np.arange(s, s + top + 1)
            inside = span < n
            t = np.where(inside, tr.t[np.minimum(span, n - 1)], np.nan)
            z = np.where(inside[:, None], tr.p[np.minimum(span, n - 1)], np.nan)
            x0.append(run.x[s])
            stamps.append(t)
            pos.append(z)
    if not x0:
        raise ValueError(f"side drift: no throw is longer than {start + min(horizons)} samples")
    x = np.array(x0)
    if clip is not None:
        x = clip(x)
    t, z = np.array(stamps), np.array(pos)
    normal = _left_normal(x[:, dyn.VEL])
    forecast = forecast_positions(x, t)  # forecast[:, j - 1]: at sample start + j (NaN past the throw)
    feats, devs = [], []
    with np.errstate(invalid="ignore"):
        for h in sorted(set(horizons)):
            dev = np.sum((z[:, h, :2] - forecast[:, h - 1, :2]) * normal, axis=1)
            f = drift_feature(x, t[:, h] - t[:, 0])
            ok = np.isfinite(dev) & np.isfinite(f)
            feats.append(f[ok])
            devs.append(dev[ok])
    return np.concatenate(feats), np.concatenate(devs)


def fit_side_drift(trajectories: Iterable[Trajectory], ekf: EKFConfig | None = None,
                   clip: Callable[[np.ndarray], np.ndarray] | None = None,
                   horizons=DRIFT_HORIZONS, stride: int = DRIFT_STRIDE, start: int = DRIFT_START) -> SideDriftFit:
    """The least-squares ``beta`` of the forecasts of :func:`forecast_deviations`
    (``beta = sum f d / sum f^2``); ValueError where no forecast has a non-zero feature."""
    f, d = forecast_deviations(trajectories, ekf, clip, horizons, stride, start)
    ff = float(np.sum(f * f))
    if not ff > 0:
        raise ValueError("side drift: no forecast with a lift to fit on")
    beta = float(np.sum(f * d)) / ff
    return SideDriftFit(beta, int(f.size), float(np.sqrt(np.mean(d * d))), float(np.sqrt(np.mean((d - beta * f) ** 2))))
