"""SVR baseline: learns a synthetic drag law; hits a pure parabola's impact."""

from __future__ import annotations

import numpy as np

from oipp_est.baselines.svr import SVRConfig, SVRPredictor
from oipp_est.ekf import EKFConfig, observe
from oipp_est.impact import path_impact
from oipp_est.types import DT, GRAVITY, Dataset
from tests.est.helpers import PLANE, drag_throw, parabola, parabola_impact, trajectory

SMALL = SVRConfig(c_exponents=(9, 11), gamma_exponents=(11, 13), max_samples=600, max_val_samples=300)


def _throws(kd, rng, n_throws=12):
    out = []
    for i in range(n_throws):
        v0 = np.array([rng.uniform(2.5, 3.5), rng.uniform(-0.5, 0.5), rng.uniform(3.0, 4.0)])
        p, v = drag_throw(kd, v0=v0)
        out.append((trajectory(np.arange(p.shape[0]) * DT, p, throw_id=i), v))
    return out


def test_svr_learns_a_drag_law(rng):
    kd = 0.3
    data = _throws(kd, rng)
    train = Dataset(tuple(tr for tr, _ in data[:10]))
    val = Dataset(tuple(tr for tr, _ in data[10:]))
    model = SVRPredictor.fit(train, val, SMALL)
    tr, v = data[11]
    states = np.concatenate([tr.p, v], axis=1)[20:100]
    true_a = GRAVITY - kd * np.linalg.norm(v[20:100], axis=1, keepdims=True) * v[20:100]
    err = np.sqrt(np.mean((model.acceleration(states) - true_a) ** 2))
    drag = np.sqrt(np.mean((true_a - GRAVITY) ** 2))
    assert err < 0.25 * drag  # the drag is learned, not just gravity
    obs = observe(tr)
    truth = path_impact(tr.t, tr.p, PLANE)
    est = model.predict(obs, truth.index - 30, PLANE)
    assert np.linalg.norm(est.point - truth.point) < 0.03


def test_svr_on_pure_parabolas_hits_impact_within_1mm(rng):
    data = _throws(0.0, rng)
    model = SVRPredictor.fit(Dataset(tuple(tr for tr, _ in data)), None, SMALL)
    t, p = parabola()
    obs = observe(trajectory(t, p), EKFConfig(init_drag=0.0))
    truth, t_hit = parabola_impact()
    for end in (90, 100):
        est = model.predict(obs, end, PLANE)
        assert np.linalg.norm(est.point - truth) < 1e-3
        assert abs(est.time_to_impact - (t_hit - t[end])) < 0.01
