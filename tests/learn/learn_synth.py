"""Synthetic drag flights with truth states, and a truth-state stand-in for the EKF."""

from __future__ import annotations

import numpy as np

from oipp_est.types import DT, GRAVITY, Observation, Trajectory


def drag_flight(rng: np.random.Generator, name: str, throw_id: int, drag: float, n: int = 110) -> Trajectory:
    """A quadratic-drag flight from 1.6 m, semi-implicit Euler at DT, with 1 mm noise."""
    p = np.zeros((n, 3))
    v = np.zeros((n, 3))
    a = np.zeros((n, 3))
    p[0] = [rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 1.6]
    v[0] = [rng.uniform(2.5, 3.5), rng.uniform(-0.3, 0.3), rng.uniform(2.0, 3.0)]
    for k in range(n):
        a[k] = GRAVITY - drag * np.linalg.norm(v[k]) * v[k]
        if k + 1 < n:
            v[k + 1] = v[k] + DT * a[k]
            p[k + 1] = p[k] + DT * v[k + 1]
    return Trajectory(np.arange(n) * DT, p + rng.normal(0, 1e-3, p.shape), name, throw_id, source="test",
                      p_true=p, v_true=v, a_true=a)


def truth_observation(traj: Trajectory) -> Observation:
    """A stand-in for the EKF: the truth states [p, v, a]."""
    return Observation(traj.t, traj.p, np.hstack([traj.p_true, traj.v_true, traj.a_true]), None, traj.object_name)


def truth_observe(trajs) -> list[Observation]:
    """``observe_many`` stand-in."""
    return [truth_observation(tr) for tr in trajs]


def _tiny_config():
    from oipp_learn.train import TrainConfig

    return TrainConfig(max_future=120, batch_size=16, max_epochs=2, windows_per_epoch=32, val_windows=16,
                       norm_windows=256, max_minutes=0, augment_copies=1)


TINY = _tiny_config()
"""A training config of seconds: a few small batches, two epochs (the tests' shared one)."""


def toml_of(cfg) -> str:
    """The TOML file of ``cfg``: the fields that differ from the defaults (for ``oipp train --config``)."""
    import json
    from dataclasses import fields

    default = type(cfg)()
    return "".join(f"{f.name} = {json.dumps(getattr(cfg, f.name))}\n" for f in fields(cfg)
                   if getattr(cfg, f.name) != getattr(default, f.name))
