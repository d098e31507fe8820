"""Fast batch-1 prediction for every learned model: :func:`fast_predictor`.

The 120 Hz loop asks one prediction per tick, and at batch 1 the torch predictor
(:class:`oipp_learn.predictor.LearnedPredictor`) spends most of its time in per-call
overhead. :func:`fast_predictor` wraps a torch predictor in a :class:`FastPredictor` whose
``predict`` runs the model's numpy engine (:mod:`oipp_learn.fast_models`: the same
equations on the same float32 weights) and otherwise follows ``LearnedPredictor.predict``
rule for rule:

- observations made with another filter configuration are filtered again with the
  model's (``LearnedPredictor._own_states``, reused), and DPE-type models refuse a plane
  height other than their training one (``LearnedPredictor._check_plane``, reused);
- a history shorter than the window is left-padded by repeating its first sample
  (:func:`oipp_learn.windows.history_from_states`);
- rollout models stop where the torch rollout stops; the impact is the first descending
  crossing, linearly interpolated (a descending start at or below the plane is an impact at
  the start), and a path that never crosses within ``max_future`` steps is answered with
  its last point on the plane and ``max_future * DT``; the path is returned up to the
  crossing, as torch returns it;
- DPE-type models answer from their direct head (point and time to impact, no path).

Results equal the torch predictor's to float32 round-off. ``predict_many`` (many queries at
once) stays on the batched torch path, which is the faster one there.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from oipp_est.types import DT, ImpactBatch, ImpactEstimate, Observation, Query
from oipp_learn.fast_models import FastDirect, FastNAE, FastResidual, fast_engine
from oipp_learn.predictor import LearnedPredictor, load_predictor
from oipp_learn.windows import history_from_states

__all__ = ["FastDirect", "FastNAE", "FastPredictor", "FastResidual", "fast_predictor",
           "load_fast_predictor"]


class FastPredictor:
    """A learned predictor whose single-query :meth:`predict` runs the model's numpy engine.

    Parameters
    ----------
    learned : LearnedPredictor
        The torch predictor: its window geometry, name, filter configuration and plane rule
        are kept, and :meth:`predict_many` uses it.

    Attributes
    ----------
    fast : FastNAE, FastResidual or FastDirect
        The numpy engine (weights copied and buffers for the window made at construction).
    """

    def __init__(self, learned: LearnedPredictor) -> None:
        self.learned = learned
        self.window = learned.window
        self.name = learned.name
        self.fast = fast_engine(learned.model)
        self.fast.prepare(self.window.history, self.window.max_future)
        self._direct = learned.model.spec.kind == "direct"

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """One estimate, equal to ``LearnedPredictor.predict`` (rollout models: with the path up to the crossing).

        Parameters
        ----------
        obs : Observation
            The throw so far.
        end : int
            Index of the last sample to use.
        plane_height : float
            Height of the catching plane, m.

        Raises
        ------
        ValueError
            A DPE-type model asked for a plane other than its training one.
        """
        learned = self.learned
        learned._check_plane(plane_height)
        ((obs, end),) = learned._own_states([(obs, end)])
        states = np.asarray(obs.states)
        hist = history_from_states(states, end, self.window.history)  # (L, 9) float32
        origin = np.asarray(states[end, :3], dtype=float)  # (3,)
        if self._direct:
            point, tti = self.fast.direct(hist)
            point = point + origin
            point[2] = plane_height
            return ImpactEstimate(point, tti)
        point, steps, path = self.fast.impact(hist, plane_height - origin[2], self.window.max_future)
        point = point + origin
        point[2] = plane_height
        tti = steps * DT
        return ImpactEstimate(point, tti, (path + origin)[: int(np.ceil(tti / DT)) + 1])

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Many queries in one batched torch pass (``LearnedPredictor.predict_many``)."""
        return self.learned.predict_many(queries, plane_height)


def fast_predictor(learned: LearnedPredictor) -> FastPredictor:
    """The fast batch-1 path of a learned predictor (any of the seven models)."""
    return FastPredictor(learned)


def load_fast_predictor(name_or_path: str = "oipp-nae") -> FastPredictor:
    """:func:`oipp_learn.predictor.load_predictor` wrapped by :func:`fast_predictor`."""
    return fast_predictor(load_predictor(name_or_path))
