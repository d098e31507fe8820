"""Drag-plus-lift extended Kalman filter on filterpy: causal states s_t = [p, v, a] of a throw.

The filter tracks the augmented state ``x = [p, v, k_d, c]`` of :mod:`oipp_est.dynamics`
from position measurements. Its model and equations are written once, in
:mod:`oipp_est.ekf_core`; this module is the reference driver of them, built on
:class:`filterpy.kalman.ExtendedKalmanFilter`: its linear ``predict`` is overridden by the
core's RK4 predict (``F`` set to the exact RK4 Jacobian of the gap), the gate and re-lock
decision is the core's, and the update is filterpy's own (Joseph form); filterpy's
``predict_update`` is never used. The batched (:mod:`oipp_est.ekf_batch`) and online
(:mod:`oipp_est.ekf_online`) filters drive the same core and are held equal to this one.

.. math::

    x_k^- = \\Phi(x_{k-1}^+), \\quad P_k^- = F P_{k-1}^+ F^T + Q, \\qquad
    y_k = z_k - p_k^-, \\quad S_k = P_{pp,k}^- + R_k, \\quad
    \\epsilon_k = y_k^T S_k^{-1} y_k .

Choices the paper leaves open (all fields of :class:`EKFConfig`):

- process noise: piecewise-constant white acceleration on [p, v]
  (``Q_discrete_white_noise``) plus random walks on k_d and c;
- measurement noise ``R = sigma_p^2 I + sigma_t^2 v v^T``: white position noise plus a
  *timing* term along the predicted velocity. The real recordings carry uniform stamps but
  samples taken off their stamps (``../shared/data/README.md``); a sample taken ``dt``
  late sits ``v dt`` along the path, so this term absorbs the glitches instead of reading
  them as drag;
- initialisation from the first sample: p at the first measurement, a diffuse velocity
  prior (so the state after the second sample is essentially the two-point difference),
  k_d and c at their prior means; this keeps every output causal;
- outliers: an update whose NIS exceeds the chi-square quantile ``gate_prob`` (3 dof) is
  skipped, except after ``max_rejects`` skipped updates in a row: then the track is
  re-locked (the filter restarts from the initial prior at that measurement, keeping its
  velocity estimate) and updated;
- missing frames (NaN rows) skip the update; time gaps are bridged by several RK4 substeps
  of at most ``dt``.

The output acceleration is the model's at the posterior state, and the covariance of
``s = [p, v, a]`` is ``J P J^T`` with ``J = ds/dx`` (:func:`oipp_est.dynamics.output_state`).
:func:`observe_many` and :func:`refilter` run the core vectorised over throws
(:func:`oipp_est.ekf_core.run_batch`), equal to this filter to round-off.

The model functions (:func:`process_noise`, :func:`measurement_noise`, :func:`initial_prior`,
:func:`relock_prior`, :func:`substeps`) and :class:`FilterRun` live in
:mod:`oipp_est.ekf_core` and are re-exported here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from oipp_est import dynamics as dyn
from oipp_est.ekf_core import (
    EKFCore,
    FilterRun,
    H,
    check_inputs,
    initial_prior,
    measurement_noise,
    process_noise,
    relock_prior,
    run_batch,
    substeps,
)
from oipp_est.types import DT, Observation, Trajectory

__all__ = [
    "PRESET_FILE",
    "EKFConfig",
    "FilterRun",
    "ObjectEKF",
    "initial_prior",
    "measurement_noise",
    "observe",
    "observe_many",
    "process_noise",
    "refilter",
    "relock_prior",
    "run_filter",
    "substeps",
]

PRESET_FILE = "ekf.toml"
"""Packaged TOML (``oipp_est/configs/``) holding the named presets, one table each."""


@dataclass(frozen=True)
class EKFConfig:
    """Noise and initialisation parameters of the drag-plus-lift EKF.

    Defaults are the ``"real"`` preset (tuned on the OIPP recordings, see
    ``docs/estimation.md``); ``EKFConfig.preset("sim")`` gives the simulator's tuning.
    """

    dt: float = DT
    """Longest RK4 step, s; a time gap is bridged by ``ceil(gap / dt)`` substeps."""
    pos_std: float = 0.001
    """White position measurement noise per axis, m."""
    timing_std: float = 0.005
    """Std of a sample's timing offset, s; gives measurement noise ``timing_std * |v|`` along v."""
    accel_std: float = 8.0
    """Std of the piecewise-constant white acceleration per step (process noise), m/s^2."""
    drag_rw_std: float = 0.1
    """Random-walk intensity of the drag coefficient, 1/m per sqrt(s)."""
    lift_rw_std: float = 0.05
    """Random-walk intensity of each lift-vector component, 1/m per sqrt(s)."""
    init_pos_std: float = 0.05
    """Prior position std at the first sample (before its update), m."""
    init_vel_std: float = 6.0
    """Prior velocity std at the first sample (diffuse), m/s."""
    init_drag: float = 0.05
    """Prior mean of the drag coefficient, 1/m."""
    init_drag_std: float = 0.025
    """Prior std of the drag coefficient, 1/m."""
    init_lift_std: float = 0.05
    """Prior std of each lift-vector component, 1/m."""
    gate_prob: float = 0.999
    """NIS gate: updates with NIS above this chi-square (3 dof) quantile are skipped."""
    max_rejects: int = 3
    """After this many gated updates in a row the track is re-locked at the next measurement."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("init_drag",):
                continue
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"EKFConfig.{f.name} must be finite and >= 0, got {value!r}")
        if self.dt <= 0 or self.init_vel_std <= 0 or self.init_pos_std <= 0:
            raise ValueError("EKFConfig: dt, init_pos_std and init_vel_std must be > 0")
        if not 0.0 < self.gate_prob <= 1.0:
            raise ValueError(f"EKFConfig.gate_prob must be in (0, 1], got {self.gate_prob!r}")

    @classmethod
    def from_dict(cls, values: dict, where: str = "EKFConfig") -> EKFConfig:
        """Build from a mapping of field names; unknown keys raise ``ValueError`` naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{where}: unknown EKF parameter(s) {unknown}; known: {sorted(known)}")
        return cls(**values)

    @classmethod
    def from_toml(cls, path: str | Path, preset: str | None = None) -> EKFConfig:
        """Read a TOML file: its top-level keys, or the table ``[preset]`` when given
        (:func:`oipp_est.config.load_config`: bad content raises ``ConfigError`` naming file and key)."""
        from oipp_est.config import load_config

        return load_config(cls, path, section=preset, what="preset table")

    @classmethod
    def preset(cls, name: str) -> EKFConfig:
        """A named, tuned preset (``"real"`` or ``"sim"``) from the packaged ``ekf.toml``."""
        ref = resources.files("oipp_est").joinpath("configs", PRESET_FILE)
        with resources.as_file(ref) as path:
            return cls.from_toml(path, preset=name)

    @property
    def gate(self) -> float:
        """NIS threshold, the ``gate_prob`` quantile of chi-square with 3 dof."""
        return float(np.inf if self.gate_prob >= 1.0 else chi2.ppf(self.gate_prob, 3))


def _hx(x: np.ndarray) -> np.ndarray:
    return x[dyn.POS]


def _hjac(x: np.ndarray) -> np.ndarray:
    return H


class ObjectEKF(ExtendedKalmanFilter):
    """filterpy EKF with the drag-plus-lift model; ``x`` stays 1-D (10,).

    Parameters
    ----------
    config : EKFConfig
        Noise parameters.
    x0 : (10,) float
        Prior mean at the first sample.
    P0 : (10, 10) float
        Prior covariance.
    """

    def __init__(self, config: EKFConfig, x0: np.ndarray, P0: np.ndarray) -> None:
        super().__init__(dim_x=dyn.AUG_DIM, dim_z=3)
        self.config = config
        self.core = EKFCore(config)
        """The filter's equations (:class:`oipp_est.ekf_core.EKFCore`) for ``config``."""
        self.x = np.array(x0, dtype=float)
        self.P = np.array(P0, dtype=float)
        self.rejects = 0
        """Gated updates in a row."""

    def predict(self, u: float = DT) -> None:
        """Propagate over ``u`` seconds (the core's RK4 substeps); sets ``F`` to the gap's Jacobian."""
        self.x, self.P, self.F = self.core.predict(self.x, self.P, float(u))
        self.x_prior = self.x.copy()
        self.P_prior = self.P.copy()

    def gated_update(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """Update with measurement ``z`` (3,) unless it is missing (NaN) or gated out.

        Returns
        -------
        y : (3,) float
            Prior innovation, m (NaN when missing).
        S : (3, 3) float
            Innovation covariance, m^2.
        nis : float
            Normalised innovation squared (NaN when missing).
        accepted : bool
            Whether the update was applied.
        """
        z = np.asarray(z, dtype=float)
        inn = self.core.innovate(self.x, self.P, z)
        accept, relock, rejects = self.core.decide(inn.nis, inn.present, self.rejects)
        self.rejects = int(rejects)
        if relock:
            self.x, self.P = relock_prior(self.x, z, self.config)
        if accept:
            self.update(z, _hjac, _hx, R=inn.R)
        else:
            self.update(None, _hjac, _hx)
        return inn.y, inn.S, float(inn.nis), bool(accept)


def run_filter(
    t: np.ndarray,
    z: np.ndarray,
    config: EKFConfig | None = None,
    prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> FilterRun:
    """Filter one throw online (filterpy), sample by sample.

    Parameters
    ----------
    t : (N,) float
        Time stamps, s, strictly increasing.
    z : (N, 3) float
        Measured positions, m; NaN rows are missing frames (the first must be present).
    config : EKFConfig, optional
        Defaults to ``EKFConfig()``.
    prior : (x0 (10,), P0 (10, 10)), optional
        Prior at the first sample; defaults to :func:`initial_prior`.
    """
    config = config or EKFConfig()
    t, z = check_inputs(t, z)
    x0, P0 = prior if prior is not None else initial_prior(z[0], config)
    kf = ObjectEKF(config, x0, P0)
    n = t.size
    out = {
        "x": np.empty((n, dyn.AUG_DIM)),
        "P": np.empty((n, dyn.AUG_DIM, dyn.AUG_DIM)),
        "x_prior": np.empty((n, dyn.AUG_DIM)),
        "P_prior": np.empty((n, dyn.AUG_DIM, dyn.AUG_DIM)),
        "F": np.empty((n, dyn.AUG_DIM, dyn.AUG_DIM)),
        "innovation": np.empty((n, 3)),
        "S": np.empty((n, 3, 3)),
        "nis": np.empty(n),
        "accepted": np.empty(n, dtype=bool),
    }
    for k in range(n):
        if k > 0:
            kf.predict(t[k] - t[k - 1])
            out["F"][k] = kf.F
        else:
            out["F"][k] = np.eye(dyn.AUG_DIM)
        out["x_prior"][k], out["P_prior"][k] = kf.x, kf.P
        y, S, nis, ok = kf.gated_update(z[k])
        out["innovation"][k], out["S"][k], out["nis"][k], out["accepted"][k] = y, S, nis, ok
        out["x"][k], out["P"][k] = kf.x, kf.P
    return FilterRun(**out)


def _to_observation(t: np.ndarray, p: np.ndarray, name: str, run: FilterRun, config: EKFConfig,
                    covariances: bool = True) -> Observation:
    states, cov = run.outputs() if covariances else (run.states(), None)
    return Observation(t, p, states, cov, name, config)


def observe(traj: Trajectory, config: EKFConfig | None = None) -> Observation:
    """Causal EKF states [p, v, a] (N, 9) and covariances (N, 9, 9) of one throw."""
    config = config or EKFConfig()
    return _to_observation(traj.t, traj.p, traj.object_name, run_filter(traj.t, traj.p, config), config)


def observe_many(trajs: Sequence[Trajectory], config: EKFConfig | None = None,
                 covariances: bool = True) -> list[Observation]:
    """:func:`observe` of many throws at once, vectorised over throws (equal to the online filter).

    ``covariances=False`` leaves ``state_cov`` None (the same states; no predictor of this
    package reads it, and it is 9 times the size of the states).
    """
    trajs = list(trajs)
    return refilter([Observation(tr.t, tr.p, np.empty((tr.n, 0)), None, tr.object_name) for tr in trajs], config,
                    covariances)


FILTER_BATCH = 64
"""Throws filtered together by :func:`refilter` (and :func:`observe_many`): the batch filter keeps
every sample's covariances of its batch, padded to its longest throw (1,300 throws at once peaked
at 1 GB). The filter runs per throw, so the states do not depend on the batch."""


def refilter(observations: Sequence[Observation], config: EKFConfig | None = None,
             covariances: bool = True) -> list[Observation]:
    """The same measurements ``t, p`` filtered again with ``config``, vectorised over throws in
    batches of :data:`FILTER_BATCH` (``covariances`` as in :func:`observe_many`)."""
    config = config or EKFConfig()
    observations = list(observations)
    out = []
    for lo in range(0, len(observations), FILTER_BATCH):
        part = observations[lo : lo + FILTER_BATCH]
        runs = run_batch([o.t for o in part], [o.p for o in part], config)
        out += [_to_observation(o.t, o.p, o.object_name, run, config, covariances)
                for o, run in zip(part, runs, strict=True)]
    return out
