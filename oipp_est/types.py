"""Shared types of the whole stack: the one place where they live.

Conventions: right-handed world frame, z up, SI units; arrays are
rows-in-time ``(T, n)``, batches ``(B, T, n)``, vectors 1-D ``(n,)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import numpy as np

GRAVITY = np.array([0.0, 0.0, -9.81])
"""Gravity in the z-up world frame, m/s^2, shape (3,)."""

SAMPLE_RATE = 120.0
"""Motion-capture sample rate, Hz."""

DT = 1.0 / SAMPLE_RATE
"""Nominal sample period, s."""

STATE_DIM = 9
"""Dimension of the estimator state s_t = [p(3), v(3), a(3)] (paper Sec. III-A)."""

LEADS: tuple[str, ...] = ("own", "physics")
"""What a calibrated error model is binned by (:class:`oipp_est.calibration.ErrorModel`): the
predictor's own predicted time to impact, or the EKF-physics rollout's of the same query."""


class DataError(ValueError):
    """Malformed input data; the message names the file, field and index at fault."""


class CheckpointError(ValueError):
    """A checkpoint that is corrupted, of another format version or of another model."""


def _as_rows(name: str, values: np.ndarray | None, n: int, width: int) -> np.ndarray | None:
    if values is None:
        return None
    arr = np.asarray(values, dtype=float)
    if arr.shape != (n, width):
        raise DataError(f"{name}: expected shape ({n}, {width}), got {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class Trajectory:
    """One thrown flight sampled at (nominally) 120 Hz, z-up world frame.

    Attributes
    ----------
    t : (N,) float
        Sample time stamps, s, strictly increasing (the first need not be 0).
    p : (N, 3) float
        Measured positions, m.
    object_name : str
        Name of the thrown object, e.g. ``"ball"``.
    throw_id : int
        Index of the recorded (or simulated) throw within its object.
    copy_id : int
        Augmentation copy: 0 for the original, 1..3 for rigid copies.
    source : str
        Where it came from (file path, ``"sim"``...).
    p_true, v_true, a_true : (N, 3) float or None
        Truth position (m), velocity (m/s) and acceleration (m/s^2) where known (simulator).
    """

    t: np.ndarray
    p: np.ndarray
    object_name: str
    throw_id: int
    copy_id: int = 0
    source: str = ""
    p_true: np.ndarray | None = None
    v_true: np.ndarray | None = None
    a_true: np.ndarray | None = None

    def __post_init__(self) -> None:
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise DataError(f"{self.label}: t must be 1-D with at least 2 samples, got {t.shape}")
        n = t.size
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "p", _as_rows(f"{self.label}: p", self.p, n, 3))
        for name in ("p_true", "v_true", "a_true"):
            object.__setattr__(self, name, _as_rows(f"{self.label}: {name}", getattr(self, name), n, 3))
        bad = np.flatnonzero(np.diff(t) <= 0)
        if bad.size:
            raise DataError(f"{self.label}: time not strictly increasing at index {bad[0] + 1}")
        if not np.isfinite(self.p).all():
            row = int(np.flatnonzero(~np.isfinite(self.p).all(axis=1))[0])
            raise DataError(f"{self.label}: non-finite position at index {row}")

    @property
    def label(self) -> str:
        """Human-readable identity ``object#throw.copy``."""
        return f"{self.object_name}#{self.throw_id}.{self.copy_id}"

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.t.size)

    @property
    def has_truth(self) -> bool:
        """Whether truth position, velocity and acceleration are stored."""
        return self.p_true is not None and self.v_true is not None and self.a_true is not None

    def evolve(self, **changes) -> Trajectory:
        """A copy with some fields replaced (validated again)."""
        return replace(self, **changes)


@dataclass(frozen=True)
class Dataset:
    """An ordered collection of trajectories, with the objects they belong to."""

    trajectories: tuple[Trajectory, ...]
    name: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "trajectories", tuple(self.trajectories))

    def __len__(self) -> int:
        return len(self.trajectories)

    def __iter__(self) -> Iterator[Trajectory]:
        return iter(self.trajectories)

    def __getitem__(self, i: int) -> Trajectory:
        return self.trajectories[i]

    @property
    def objects(self) -> list[str]:
        """Object names in order of first appearance."""
        return list(dict.fromkeys(tr.object_name for tr in self.trajectories))

    def by_object(self) -> dict[str, list[Trajectory]]:
        """Trajectories grouped by object name."""
        out: dict[str, list[Trajectory]] = {}
        for tr in self.trajectories:
            out.setdefault(tr.object_name, []).append(tr)
        return out

    def select(self, objects: Sequence[str]) -> Dataset:
        """The trajectories of the named objects only."""
        keep = set(objects)
        missing = keep - set(self.objects)
        if missing:
            raise DataError(f"dataset {self.name!r} has no object(s) {sorted(missing)}")
        return Dataset(tuple(tr for tr in self.trajectories if tr.object_name in keep), self.name)


@dataclass(frozen=True, eq=False)
class Observation:
    """One throw as the estimator sees it: measurements plus causal filter states.

    Attributes
    ----------
    t : (N,) float
        Time stamps, s.
    p : (N, 3) float
        Measured positions, m (NaN rows are missing frames).
    states : (N, 9) float
        Causal filter estimate s_t = [p, v, a] after each sample (m, m/s, m/s^2).
    state_cov : (N, 9, 9) float or None
        Covariance of ``states`` where the filter provides it.
    object_name : str
        Name of the thrown object, where known.
    filter_config : object or None
        Configuration of the filter that made ``states`` (an ``oipp_est.ekf.EKFConfig``);
        a predictor trained on another filter's states re-filters ``t, p`` with its own.
    """

    t: np.ndarray
    p: np.ndarray
    states: np.ndarray
    state_cov: np.ndarray | None = None
    object_name: str = ""
    filter_config: object | None = None


@dataclass(frozen=True)
class ImpactEstimate:
    """A prediction of where and when the object crosses the plane z = h.

    Attributes
    ----------
    point : (3,) float
        Predicted impact point, m (its z equals the plane height).
    time_to_impact : float
        Predicted time from the last observed sample to the impact, s.
    path : (M, 3) float or None
        Predicted future path up to the plane, m, where the predictor makes one.
    cov : (2, 2) float or None
        Covariance of the horizontal impact point (x, y), m^2, where available.
    tti_var : float or None
        Variance of the time to impact, s^2, where available.
    """

    point: np.ndarray
    time_to_impact: float
    path: np.ndarray | None = None
    cov: np.ndarray | None = None
    tti_var: float | None = None


@dataclass(frozen=True)
class ImpactBatch:
    """Impact estimates of B queries.

    Attributes
    ----------
    points : (B, 3) float
        Predicted impact points, m.
    time_to_impact : (B,) float
        Predicted times to impact from each query's last sample, s.
    cov : (B, 2, 2) float or None
        Horizontal covariance, m^2, where available.
    tti_var : (B,) float or None
        Variance of the time to impact, s^2, where available.
    """

    points: np.ndarray
    time_to_impact: np.ndarray
    cov: np.ndarray | None = None
    tti_var: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def __getitem__(self, i: int) -> ImpactEstimate:
        cov = None if self.cov is None else self.cov[i]
        tti_var = None if self.tti_var is None else float(self.tti_var[i])
        return ImpactEstimate(self.points[i], float(self.time_to_impact[i]), None, cov, tti_var)


Query = tuple[Observation, int]
"""A prediction request: an observed throw and the index of the last sample to use."""


@runtime_checkable
class Predictor(Protocol):
    """Anything that turns an observed history into an impact estimate.

    ``predict(obs, end, h)`` may use samples ``0..end`` (inclusive) of ``obs`` only.
    ``predict_many`` answers many queries at once, vectorised where the predictor can be.
    """

    name: str

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate: ...

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch: ...


def stack_estimates(estimates: Sequence[ImpactEstimate]) -> ImpactBatch:
    """Stack single estimates into a batch (for predictors with no vectorised path)."""
    points = np.array([e.point for e in estimates], dtype=float).reshape(-1, 3)
    tti = np.array([e.time_to_impact for e in estimates], dtype=float)
    covs = [e.cov for e in estimates]
    cov = None if any(c is None for c in covs) or not covs else np.stack(covs)
    tvs = [e.tti_var for e in estimates]
    tti_var = None if any(v is None for v in tvs) or not tvs else np.array(tvs, dtype=float)
    return ImpactBatch(points, tti, cov, tti_var)


@dataclass(frozen=True)
class Split:
    """Object lists and per-object throw ids of a train/val/test split."""

    seen: tuple[str, ...]
    unseen: tuple[str, ...]
    train: dict[str, tuple[int, ...]] = field(default_factory=dict)
    val: dict[str, tuple[int, ...]] = field(default_factory=dict)
    test: dict[str, tuple[int, ...]] = field(default_factory=dict)
