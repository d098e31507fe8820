"""Online forms of the predictors: one filter posterior in per tick, one impact estimate out.

The offline :class:`~oipp_est.types.Predictor` answers ``predict(obs, end, h)`` from a whole
observed throw. A robot sees the throw one sample at a time: its online filter
(:class:`oipp_est.ekf_online.OnlineEKF`) gives a posterior per sample, and the online form of a
predictor consumes that posterior and the growing history *incrementally*, without running the
filter again from the first sample. Every online form answers what the offline ``predict`` of
its predictor answers at the same tick, given the same filter configuration (the online and
batch filters agree to 1e-9).

- :class:`HistoryOnline` keeps the throw's measurements and filter states in growing buffers
  and asks the wrapped predictor for the last tick; it serves every predictor that reads the
  history (Newton's window of measurements, the learned models' windows of states) and any
  user predictor that has no online form of its own;
- :class:`PhysicsOnline` rolls the filter's current augmented posterior ``[p, v, k_d, c]``
  and (unless told not to) its covariance forward to the plane (EKF-physics);
- :class:`SVROnline` integrates the learned acceleration field from the current ``[p, v]``.

Each form also has ``revise(t, z, post)``, which replaces the last sample by another (a late
sample of a frame first fed as missing, with the filter's revised posterior,
:meth:`oipp_est.ekf_online.OnlineEKF.revise`): the form is then as if that sample had come
in its place. A user's form without it still works; the catcher then ignores late samples.

:func:`online_form` picks the form of a predictor: its own ``online()`` method where it has
one (the learned predictors), else one of the above.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from oipp_est.baselines.physics import PhysicsPredictor, rollout_single
from oipp_est.baselines.svr import SVRPredictor
from oipp_est.ekf import EKFConfig
from oipp_est.ekf_online import Posterior
from oipp_est.types import ImpactEstimate, Observation, Predictor


@runtime_checkable
class OnlinePredictor(Protocol):
    """A predictor fed one filtered sample at a time.

    ``filter_config`` is the filter configuration whose posteriors :meth:`update` expects
    (None: any, the form reads measurements only). ``update`` is called once per sample of
    the throw, missing frames included (``z`` NaN), ``predict`` at any tick after one. An
    optional ``revise(t, z, post)`` replaces the last sample (see the module docstring).
    """

    name: str
    filter_config: EKFConfig | None

    def reset(self) -> None: ...

    def update(self, t: float, z: np.ndarray, post: Posterior) -> None: ...

    def predict(self, plane_height: float) -> ImpactEstimate: ...


class History:
    """Growing buffers of one throw: time stamps, measurements, filter states and covariances.

    Parameters
    ----------
    capacity : int
        Initial number of samples; the buffers double when full.
    """

    def __init__(self, capacity: int = 256) -> None:
        self._cap = int(capacity)
        self.reset()

    def reset(self) -> None:
        """Forget the throw."""
        self.n = 0
        """Samples stored."""
        self.t = np.empty(self._cap)
        self.p = np.empty((self._cap, 3))
        self.states = np.empty((self._cap, 9))
        self.cov = np.empty((self._cap, 9, 9))

    def _grow(self) -> None:
        size = 2 * self.t.size
        for name in ("t", "p", "states", "cov"):
            old = getattr(self, name)
            new = np.empty((size,) + old.shape[1:])
            new[: self.n] = old[: self.n]
            setattr(self, name, new)

    def append(self, t: float, z: np.ndarray, post: Posterior) -> None:
        """Store one sample: stamp t (s), measurement z (3,) m (NaN: missing) and its posterior."""
        if self.n == self.t.size:
            self._grow()
        i = self.n
        self.t[i], self.p[i], self.states[i], self.cov[i] = t, z, post.s, post.cov
        self.n += 1

    def replace_last(self, t: float, z: np.ndarray, post: Posterior) -> None:
        """Store this sample in place of the last one."""
        if self.n == 0:
            raise ValueError("History.replace_last: no sample stored")
        self.n -= 1
        self.append(t, z, post)

    def observation(self, filter_config: EKFConfig | None, object_name: str = "") -> Observation:
        """The throw so far as an :class:`Observation` (views of the buffers, no copy)."""
        n = self.n
        return Observation(self.t[:n], self.p[:n], self.states[:n], self.cov[:n], object_name, filter_config)


class HistoryOnline:
    """Any offline predictor, asked for the last tick of the growing history.

    Parameters
    ----------
    predictor : Predictor
        The offline predictor (its ``predict(obs, end, h)`` is called with ``end`` the last sample).
    filter_config : EKFConfig or None
        Filter whose states the predictor reads (None: it reads measurements only).
    """

    def __init__(self, predictor: Predictor, filter_config: EKFConfig | None) -> None:
        self.predictor = predictor
        self.name = predictor.name
        self.filter_config = filter_config
        self.history = History()

    def reset(self) -> None:
        """Forget the throw."""
        self.history.reset()

    def update(self, t: float, z: np.ndarray, post: Posterior) -> None:
        """Append one sample and its posterior."""
        self.history.append(t, z, post)

    def revise(self, t: float, z: np.ndarray, post: Posterior) -> None:
        """Replace the last sample and its posterior."""
        self.history.replace_last(t, z, post)

    def predict(self, plane_height: float) -> ImpactEstimate:
        """The wrapped predictor's estimate at the last sample."""
        obs = self.history.observation(self.filter_config)
        return self.predictor.predict(obs, self.history.n - 1, plane_height)


class PhysicsOnline:
    """EKF-physics from the online filter's current posterior (no re-filtering).

    Parameters
    ----------
    predictor : PhysicsPredictor
    covariance : bool
        Roll the posterior's covariance forward to the impact too (the estimate's ``cov``);
        False: the point and the time only (``cov`` None), for a caller that reads no covariance
        of its own from this form, such as the fused predictor (the covariance pass is most of
        the rollout's cost).
    """

    def __init__(self, predictor: PhysicsPredictor, covariance: bool = True) -> None:
        self.predictor = predictor
        self.name = predictor.name
        self.filter_config = predictor.config.ekf
        self.covariance = covariance
        self._post: Posterior | None = None

    def reset(self) -> None:
        """Forget the throw."""
        self._post = None

    def update(self, t: float, z: np.ndarray, post: Posterior) -> None:
        """Keep the latest augmented posterior."""
        self._post = post

    revise = update  # only the latest posterior is kept: replacing the last sample is an update

    def predict(self, plane_height: float) -> ImpactEstimate:
        """Roll the posterior ``[p, v, k_d, c]`` (and its covariance, with ``covariance``) forward to the plane."""
        if self._post is None:
            raise RuntimeError("ekf-physics online: predict before the first update")
        post = self._post
        point, tti, cov = rollout_single(post.x, post.P if self.covariance else None, plane_height,
                                         self.predictor.config)
        return ImpactEstimate(point, tti, None, cov)


class SVROnline:
    """SVR acceleration field integrated from the online filter's current ``[p, v]``."""

    def __init__(self, predictor: SVRPredictor) -> None:
        self.predictor = predictor
        self.name = predictor.name
        self.filter_config = predictor.ekf or EKFConfig()
        self._s: np.ndarray | None = None

    def reset(self) -> None:
        """Forget the throw."""
        self._s = None

    def update(self, t: float, z: np.ndarray, post: Posterior) -> None:
        """Keep the latest filtered position and velocity."""
        self._s = post.s[:6]

    revise = update  # only the latest state is kept: replacing the last sample is an update

    def predict(self, plane_height: float) -> ImpactEstimate:
        """Integrate the learned field to the plane."""
        if self._s is None:
            raise RuntimeError("svr online: predict before the first update")
        point, tti = self.predictor.rollout_single(self._s, plane_height)
        return ImpactEstimate(point, tti)


def online_form(predictor: Predictor | OnlinePredictor) -> OnlinePredictor:
    """The online form of ``predictor`` (itself where it already is one).

    Order: an :class:`OnlinePredictor` as it is; the predictor's own ``online()``; the forms
    of EKF-physics and SVR; else :class:`HistoryOnline` with the predictor's
    ``filter_config`` attribute where it has one (None: the measurements only, as Newton).
    """
    if isinstance(predictor, OnlinePredictor) and hasattr(predictor, "update"):
        return predictor
    own = getattr(predictor, "online", None)
    if callable(own):
        return own()
    if isinstance(predictor, PhysicsPredictor):
        return PhysicsOnline(predictor)
    if isinstance(predictor, SVRPredictor):
        return SVROnline(predictor)
    return HistoryOnline(predictor, getattr(predictor, "filter_config", None))
