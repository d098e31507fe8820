"""Synthetic throws shared by every test: closed-form parabolas and their impact, drag throws, noisy
trajectories with truth, observations with true states, and the tiny training config.

A throw is a :class:`Flight`, its truth sampled at 120 Hz; from it come the measured positions
(:meth:`Flight.noisy`), a :class:`~oipp_est.types.Trajectory` (:meth:`Flight.trajectory`) and an
observation whose states are the truth (:meth:`Flight.observation`, :func:`truth_observation`).
Noise and random release velocities are drawn from the generator the caller passes, in the order
the calls are made, so a test's draws are reproducible from its seed.
"""

from __future__ import annotations

import json
from dataclasses import fields
from typing import NamedTuple

import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.types import DT, GRAVITY, Observation, Trajectory

P0 = np.array([0.0, 0.0, 1.5])
"""Release point of the default throw, m."""
V0 = np.array([3.0, 0.5, 3.5])
"""Release velocity of the default throw, m/s."""
PLANE = 0.63
"""Height of the catching plane, m."""
NO_LIFT = (0.0, 0.0, 0.0)

SCHEMES = ("rk4", "euler", "taylor")
"""How :func:`drag_throw` steps the drag law: ``rk4`` is the filter's own model (drag and lift, the
EKF's RK4 step); ``euler`` is semi-implicit Euler (velocity first, then position with the new velocity);
``taylor`` is the constant-acceleration step ``p + v dt + a dt^2 / 2``, ``v + a dt``."""


class Flight(NamedTuple):
    """The truth of one throw: times (N,) s, positions, velocities and accelerations (N, 3)."""

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray

    def above(self, height: float) -> Flight:
        """The samples strictly above ``z = height``."""
        keep = self.p[:, 2] > height
        return Flight(self.t[keep], self.p[keep], self.v[keep], self.a[keep])

    def noisy(self, noise: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Times and measured positions: the truth plus N(0, noise^2) on every coordinate, m."""
        return self.t, self.p + rng.normal(0.0, noise, self.p.shape)

    def trajectory(self, name: str = "obj", throw_id: int = 0, *, noise: float = 0.0,
                   rng: np.random.Generator | None = None, truth: bool = False, source: str = "") -> Trajectory:
        """A trajectory measuring the flight: exact without ``rng``, else with ``noise`` (m) drawn from it;
        ``truth`` stores the flight as its truth (which evaluation then scores against)."""
        p = self.p if rng is None else self.noisy(noise, rng)[1]
        if not truth:
            return Trajectory(self.t, p, name, throw_id, source=source)
        return Trajectory(self.t, p, name, throw_id, source=source, p_true=self.p, v_true=self.v, a_true=self.a)

    def observation(self, name: str = "") -> Observation:
        """The exact flight as the estimator would see it with a perfect filter: states [p, v, a]."""
        return Observation(self.t, self.p, np.hstack([self.p, self.v, self.a]), None, name)


def parabola(n: int = 130, *, p0=P0, v0=V0, dt: float = DT) -> Flight:
    """The closed-form ballistic flight of ``n`` samples ``dt`` apart from ``p0`` with ``v0``."""
    t = np.arange(n) * dt
    p = np.asarray(p0) + np.outer(t, v0) + 0.5 * np.outer(t**2, GRAVITY)
    v = np.asarray(v0) + np.outer(t, GRAVITY)
    return Flight(t, p, v, np.tile(GRAVITY, (n, 1)))


def parabola_impact(p0=P0, v0=V0, h: float = PLANE) -> tuple[np.ndarray, float]:
    """Closed-form descending crossing of ``z = h`` by :func:`parabola`: point (3,) m, time s."""
    g = -GRAVITY[2]
    t = (v0[2] + np.sqrt(v0[2] ** 2 + 2 * g * (p0[2] - h))) / g
    return p0 + v0 * t + 0.5 * GRAVITY * t**2, float(t)


def drag_throw(kd: float, n: int = 140, *, p0=P0, v0=V0, lift=NO_LIFT, scheme: str = "rk4") -> Flight:
    """A throw under quadratic drag ``a = g - kd |v| v`` (and, for ``rk4``, the filter's lift), stepped
    at 120 Hz by one of :data:`SCHEMES`."""
    if scheme == "rk4":
        xs = [np.concatenate([p0, v0, [kd], lift])]
        for _ in range(n - 1):
            xs.append(dyn.rk4_step(xs[-1], DT))
        x = np.array(xs)
        return Flight(np.arange(n) * DT, x[:, :3], x[:, 3:6], dyn.acceleration(x[:, 3:6], x[:, 6], x[:, 7:10]))
    if scheme not in SCHEMES:
        raise ValueError(f"unknown scheme {scheme!r}; choose one of {SCHEMES}")
    if np.any(np.asarray(lift) != 0.0):
        raise ValueError(f"the {scheme} scheme has no lift; use rk4")
    p, v, a = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    p[0], v[0] = p0, v0
    for k in range(n):
        a[k] = GRAVITY - kd * np.linalg.norm(v[k]) * v[k]
        if k + 1 == n:
            break
        if scheme == "euler":
            v[k + 1] = v[k] + DT * a[k]
            p[k + 1] = p[k] + DT * v[k + 1]
        else:
            p[k + 1], v[k + 1] = p[k] + v[k] * DT + 0.5 * a[k] * DT**2, v[k] + a[k] * DT
    return Flight(np.arange(n) * DT, p, v, a)


def random_velocity(rng: np.random.Generator, low=(2.5, -0.5, 3.0), high=(3.5, 0.5, 4.0)) -> np.ndarray:
    """A release velocity uniform in the box ``[low, high]`` (m/s), drawn x, y, z."""
    return rng.uniform(low, high)


def drag_flight(rng: np.random.Generator, name: str, throw_id: int, drag: float, n: int = 110) -> Trajectory:
    """A learning-test flight: released at a random point 1.6 m high with a random velocity, quadratic drag
    ``drag`` (1/m) by semi-implicit Euler, 1 mm noise, truth stored (source ``"test"``)."""
    p0 = np.array([*rng.uniform(-0.2, 0.2, 2), 1.6])
    v0 = random_velocity(rng, (2.5, -0.3, 2.0), (3.5, 0.3, 3.0))
    flight = drag_throw(drag, n, p0=p0, v0=v0, scheme="euler")
    return flight.trajectory(name, throw_id, noise=1e-3, rng=rng, truth=True, source="test")


def raw_observation(t: np.ndarray, p: np.ndarray, name: str = "obj") -> Observation:
    """An observation without filter states (for measurement-only predictors)."""
    return Observation(t, p, np.full((t.size, 9), np.nan), None, name)


def truth_observation(traj: Trajectory) -> Observation:
    """A stand-in for the EKF: the measured positions with the truth states [p, v, a]."""
    return Observation(traj.t, traj.p, np.hstack([traj.p_true, traj.v_true, traj.a_true]), None, traj.object_name)


def truth_observe(trajs) -> list[Observation]:
    """An ``observe_many`` stand-in: :func:`truth_observation` of each trajectory."""
    return [truth_observation(tr) for tr in trajs]


def sim_observations(indices, plane_height: float = PLANE) -> list[Observation]:
    """Throws of the built-in simulated dataset as the default filter sees them."""
    from oipp_est.data.loaders import load
    from oipp_est.ekf import observe

    trajs = load(None, "sim", plane_height=plane_height).dataset.trajectories
    return [observe(trajs[i]) for i in indices]


def tiny_config():
    """A training config of seconds: a few small batches, two epochs (the tests' shared one, ``TINY``)."""
    from oipp_learn.train import TrainConfig

    return TrainConfig(max_future=120, batch_size=16, max_epochs=2, windows_per_epoch=32, val_windows=16,
                       norm_windows=256, max_minutes=0, augment_copies=1)


def __getattr__(name: str):
    """``TINY`` is :func:`tiny_config`, made on first use: the estimation tests never import torch for it."""
    if name == "TINY":
        globals()["TINY"] = tiny_config()
        return globals()["TINY"]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def toml_of(cfg) -> str:
    """The TOML file of ``cfg``: the fields that differ from the defaults (for ``oipp train --config``)."""
    default = type(cfg)()
    return "".join(f"{f.name} = {json.dumps(getattr(cfg, f.name))}\n" for f in fields(cfg)
                   if getattr(cfg, f.name) != getattr(default, f.name))
