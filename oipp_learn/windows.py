"""Training windows cut from causal EKF state sequences (paper Sec. III).

A *window* is one throw observed up to sample ``end``: the history
:math:`s_{t-T:t}` (``history`` samples, the paper's :math:`T + 1`), the future states
:math:`s_{t+1}, s_{t+2}, \\dots` (variable length, padded and masked), the number of steps to
impact :math:`K` (``oipp_est.impact`` definition: first sample at or below the plane minus
``end``), the impact point and the time to impact.

Frame change
------------
All positions of a window (history, future, impact point) are expressed relative to the
position of its **last history sample** :math:`p_t`; velocities and accelerations are
unchanged. The plane then sits at :math:`z = h - p_{t,z}` in the window frame. This makes the
models translation invariant (augmented copies differ by a horizontal shift) and keeps the
inputs of similar magnitude for every throw.

Normalisation
-------------
:class:`Normalizer` standardises the relative 9-D states channel-wise with the mean and
standard deviation of a sample of training windows (history and future states together), and
the relative impact point and the time to impact with their own mean and standard deviation.
The statistics are saved in every checkpoint.

States are the **causal EKF states** of ``oipp_est.ekf.observe`` for history and future alike
(the future targets therefore carry the filter's lag and noise; they are what the real
recordings offer, which have no truth). The impact point comes from the truth positions where
the trajectory has them (simulator), otherwise from the measured positions, exactly as the
evaluation defines it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from oipp_est.data.formats import PAPER_PLANE_HEIGHT
from oipp_est.impact import trajectory_impact
from oipp_est.types import STATE_DIM, DataError, Observation, Trajectory


@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut from throws."""

    history: int = 15
    """Samples in the history window (the paper's T + 1 inputs s_{t-T..t}), count."""
    plane_height: float = PAPER_PLANE_HEIGHT
    """Height h of the catching plane, m."""
    max_future: int = 200
    """Longest future stored per window and longest rollout at prediction, steps (1/120 s)."""

    def __post_init__(self) -> None:
        if self.history < 2:
            raise ValueError(f"history must be >= 2 samples, got {self.history}")
        if self.max_future < 2:
            raise ValueError(f"max_future must be >= 2 steps, got {self.max_future}")


@dataclass(frozen=True)
class WindowBatch:
    """Windows gathered for one batch, in the window frame (numpy, float32).

    Attributes
    ----------
    hist : (B, L, 9)
        History states, positions relative to the last history sample.
    future : (B, F, 9)
        Future states s_{t+1..t+F} (zeros where ``valid`` is False).
    valid : (B, F) bool
        Whether the recording has the future sample.
    k : (B,) int
        Steps to impact K.
    impact : (B, 3)
        Impact point relative to the last history sample, m.
    tti : (B,)
        Time from the last history sample to the impact, s.
    plane : (B,)
        Plane height in the window frame h - z_t, m.
    origin : (B, 3)
        World position of the last history sample, m.
    throw : (B,) int
        Index of the throw in its :class:`ThrowBank`.
    """

    hist: np.ndarray
    future: np.ndarray
    valid: np.ndarray
    k: np.ndarray
    impact: np.ndarray
    tti: np.ndarray
    plane: np.ndarray
    origin: np.ndarray
    throw: np.ndarray

    def __len__(self) -> int:
        return int(self.hist.shape[0])


class ThrowBank:
    """Concatenated EKF state sequences of many throws, with every valid window indexed.

    Parameters
    ----------
    observations : sequence of Observation
        Causal EKF observations, one per throw (``states`` (N, 9)).
    trajectories : sequence of Trajectory
        The same throws (for the impact point, the object name and the label).
    config : WindowConfig
        Window geometry.

    Notes
    -----
    Throws that never cross the plane are left out and listed in ``excluded``. The windows of
    a throw end at ``end = max(history - 1, j - max_future) .. j - 1`` where ``j`` is the first
    sample at or below the plane, so that 1 <= K <= max_future (a window further from the plane
    than the longest rollout could not be answered by a rollout model).
    """

    def __init__(
        self, observations: Sequence[Observation], trajectories: Sequence[Trajectory], config: WindowConfig
    ) -> None:
        if len(observations) != len(trajectories):
            raise DataError(f"{len(observations)} observations for {len(trajectories)} trajectories")
        self.config = config
        self.excluded: list[tuple[str, str]] = []
        states, times, starts, lengths, impacts, t_imp, j_imp, labels, objects = ([] for _ in range(9))
        offset = 0
        for obs, traj in zip(observations, trajectories, strict=True):
            s = np.asarray(obs.states, dtype=float)
            if s.shape != (traj.n, STATE_DIM):
                raise DataError(f"{traj.label}: states shape {s.shape}, expected ({traj.n}, {STATE_DIM})")
            imp = trajectory_impact(traj, config.plane_height, truth=traj.has_truth)
            if imp is None:
                self.excluded.append((traj.label, f"never crosses z = {config.plane_height} m"))
                continue
            if imp.index <= config.history - 1:
                self.excluded.append((traj.label, f"reaches the plane within the first {config.history} samples"))
                continue
            if not np.isfinite(s).all():
                self.excluded.append((traj.label, "non-finite EKF state"))
                continue
            states.append(s)
            times.append(traj.t)
            starts.append(offset)
            lengths.append(traj.n)
            impacts.append(imp.point)
            t_imp.append(imp.time)
            j_imp.append(imp.index)
            labels.append(traj.label)
            objects.append(traj.object_name)
            offset += traj.n
        if not states:
            raise DataError("no usable throw: every trajectory was excluded " + repr(self.excluded[:3]))
        self.states = np.concatenate(states).astype(np.float32)  # (S, 9)
        self.times = np.concatenate(times)  # (S,)
        self.start = np.asarray(starts, dtype=np.int64)  # (n_throws,)
        self.length = np.asarray(lengths, dtype=np.int64)
        self.impact = np.asarray(impacts, dtype=float)  # (n_throws, 3)
        self.impact_time = np.asarray(t_imp, dtype=float)
        self.impact_index = np.asarray(j_imp, dtype=np.int64)
        self.labels = labels
        self.objects = objects
        ends = [np.arange(max(config.history - 1, j - config.max_future), j) for j in self.impact_index]
        self.windows = np.concatenate(
            [np.stack([np.full(e.size, i), e], axis=1) for i, e in enumerate(ends)]
        ).astype(np.int64)  # (W, 2): throw index, end sample

    @property
    def n_throws(self) -> int:
        """Number of usable throws."""
        return int(self.start.size)

    def steps_to_impact(self) -> np.ndarray:
        """K of every window, (W,) int."""
        return self.impact_index[self.windows[:, 0]] - self.windows[:, 1]

    def gather(self, ids: np.ndarray, future: int | None = None) -> WindowBatch:
        """The windows ``ids`` (indices into ``windows``) with ``future`` steps of future."""
        cfg = self.config
        f = cfg.max_future if future is None else int(future)
        throw, end = self.windows[ids, 0], self.windows[ids, 1]  # (B,)
        base = self.start[throw] + end  # global index of the last history sample
        hist_idx = base[:, None] + np.arange(-cfg.history + 1, 1)  # (B, L)
        fut_idx = base[:, None] + np.arange(1, f + 1)  # (B, F)
        last = (self.start[throw] + self.length[throw] - 1)[:, None]
        valid = fut_idx <= last  # (B, F)
        origin = self.states[base, :3].astype(float)  # (B, 3)
        hist = self.states[hist_idx]  # (B, L, 9)
        fut = self.states[np.minimum(fut_idx, last)]  # (B, F, 9)
        rel = np.concatenate([origin.astype(np.float32), np.zeros((len(ids), 6), np.float32)], axis=1)
        hist = hist - rel[:, None, :]
        fut = np.where(valid[..., None], fut - rel[:, None, :], 0.0).astype(np.float32)
        return WindowBatch(
            hist=hist.astype(np.float32),
            future=fut,
            valid=valid,
            k=self.impact_index[throw] - end,
            impact=(self.impact[throw] - origin).astype(np.float32),
            tti=(self.impact_time[throw] - self.times[base]).astype(np.float32),
            plane=(cfg.plane_height - origin[:, 2]).astype(np.float32),
            origin=origin,
            throw=throw,
        )


def history_from_states(states: np.ndarray, end: int, history: int) -> np.ndarray:
    """The relative history of one query, left-padded by repeating the first sample.

    Parameters
    ----------
    states : (N, 9) float
        Causal EKF states of the throw.
    end : int
        Last usable sample index (inclusive).
    history : int
        Window length L.

    Returns
    -------
    (L, 9) float32
        States ``end-L+1 .. end`` with positions relative to sample ``end``; where the throw
        has fewer than L samples the first one is repeated (documented padding).
    """
    if not 0 <= end < states.shape[0]:
        raise IndexError(f"end index {end} outside a throw of {states.shape[0]} samples")
    idx = np.clip(np.arange(end - history + 1, end + 1), 0, None)
    h = np.array(states[idx], dtype=np.float32)  # (L, 9)
    h[:, :3] -= h[-1, :3]
    return h


@dataclass(frozen=True)
class Normalizer:
    """Channel-wise standardisation of window-frame states, impact points and times."""

    state_mean: np.ndarray
    """(9,) mean of the relative states (m, m/s, m/s^2)."""
    state_std: np.ndarray
    """(9,) standard deviation of the relative states."""
    impact_mean: np.ndarray
    """(3,) mean of the relative impact point, m."""
    impact_std: np.ndarray
    """(3,) standard deviation of the relative impact point, m."""
    tti_mean: float
    """Mean time to impact, s."""
    tti_std: float
    """Standard deviation of the time to impact, s."""

    @classmethod
    def fit(cls, batch: WindowBatch, floor: float = 1e-3) -> Normalizer:
        """Statistics of a batch of training windows (history and future states pooled).

        ``floor`` bounds every standard deviation from below (a constant channel, such as the
        relative position of the last sample, must not divide by zero).
        """
        fut = batch.future[batch.valid]  # (n, 9)
        pooled = np.concatenate([batch.hist.reshape(-1, STATE_DIM), fut]).astype(float)
        return cls(
            state_mean=pooled.mean(axis=0),
            state_std=np.maximum(pooled.std(axis=0), floor),
            impact_mean=batch.impact.mean(axis=0).astype(float),
            impact_std=np.maximum(batch.impact.std(axis=0), floor).astype(float),
            tti_mean=float(batch.tti.mean()),
            tti_std=float(max(batch.tti.std(), floor)),
        )

    def to_dict(self) -> dict:
        """Plain lists, for a checkpoint."""
        return {
            "state_mean": self.state_mean.tolist(),
            "state_std": self.state_std.tolist(),
            "impact_mean": self.impact_mean.tolist(),
            "impact_std": self.impact_std.tolist(),
            "tti_mean": self.tti_mean,
            "tti_std": self.tti_std,
        }

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        """Inverse of :meth:`to_dict`; raises KeyError / ValueError on a malformed dict."""
        out = cls(
            state_mean=np.asarray(d["state_mean"], dtype=float),
            state_std=np.asarray(d["state_std"], dtype=float),
            impact_mean=np.asarray(d["impact_mean"], dtype=float),
            impact_std=np.asarray(d["impact_std"], dtype=float),
            tti_mean=float(d["tti_mean"]),
            tti_std=float(d["tti_std"]),
        )
        for name, size in (("state_mean", 9), ("state_std", 9), ("impact_mean", 3), ("impact_std", 3)):
            if getattr(out, name).shape != (size,):
                raise ValueError(f"normaliser field {name} has shape {getattr(out, name).shape}, expected ({size},)")
        return out
