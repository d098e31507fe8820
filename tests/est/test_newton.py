"""Newton baseline: RANSAC + LS parabola with known gravity."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est.baselines.newton import NewtonConfig, NewtonPredictor, parabola_impact, ransac_parabola
from oipp_est.impact import path_impact
from tests.synth import PLANE, V0, parabola, raw_observation
from tests.synth import parabola_impact as closed_form


def test_noiseless_parabola_impact_within_1mm():
    t, p, *_ = parabola()
    obs = raw_observation(t, p)
    truth, t_hit = closed_form()
    for end in (20, 50, 80):
        est = NewtonPredictor().predict(obs, end, PLANE)
        assert np.linalg.norm(est.point - truth) < 1e-3
        assert est.time_to_impact == pytest.approx(t_hit - t[end], abs=1e-6)


def test_thirty_percent_outliers_still_within_1mm(rng):
    t, p, *_ = parabola()
    z = p.copy()
    bad = rng.choice(t.size, int(0.3 * t.size), replace=False)
    z[bad] += rng.uniform(0.3, 1.0, (bad.size, 3)) * rng.choice([-1, 1], (bad.size, 3))
    obs = raw_observation(t, z)
    truth, _ = closed_form()
    for end in (60, 90):
        est = NewtonPredictor().predict(obs, end, PLANE)
        assert np.linalg.norm(est.point - truth) < 1e-3
    # plain least squares on the same window is far off: the outliers matter
    lsq = NewtonPredictor(NewtonConfig(threshold=1e6)).predict(obs, 90, PLANE)
    assert np.linalg.norm(lsq.point - truth) > 0.01


def test_vectorised_equals_single_and_is_batch_independent(rng):
    t, p, *_ = parabola()
    obs = raw_observation(t, p + 0.01 * rng.standard_normal(p.shape))
    pred = NewtonPredictor()
    queries = [(obs, e) for e in (15, 30, 45, 60)]
    batch = pred.predict_many(queries, PLANE)
    for i, (o, e) in enumerate(queries):
        assert np.allclose(batch.points[i], pred.predict(o, e, PLANE).point)


def test_window_uses_only_recent_samples():
    t, p, *_ = parabola()
    z = p.copy()
    z[:30] += 5.0  # far-off early samples, outside a 50-sample window ending at 90
    est = NewtonPredictor().predict(raw_observation(t, z), 90, PLANE)
    assert np.linalg.norm(est.point - closed_form()[0]) < 1e-3


def test_fit_recovers_velocity():
    t, p, *_ = parabola()
    p0, v0 = ransac_parabola([(raw_observation(t, p), 40)], NewtonConfig())
    assert np.allclose(p0[0], p[40]) and np.allclose(v0[0], V0 + np.array([0, 0, -9.81]) * t[40])


def test_apex_below_plane_gives_apex():
    points, times = parabola_impact(np.array([[0.0, 0.0, 0.5]]), np.array([[1.0, 0.0, 1.0]]), PLANE)
    assert points[0, 2] == pytest.approx(0.5 + 1.0 / (2 * 9.81))
    assert times[0] == pytest.approx(1.0 / 9.81)


def test_closed_form_agrees_with_sampled_crossing():
    t, p, *_ = parabola(n=200)
    imp = path_impact(t, p, PLANE)
    pts, _ = parabola_impact(p[:1], V0[None], PLANE)
    assert np.linalg.norm(pts[0] - imp.point) < 1e-3


def test_bad_input():
    t, p, *_ = parabola()
    with pytest.raises(IndexError):
        NewtonPredictor().predict(raw_observation(t, p), t.size, PLANE)
    with pytest.raises(ValueError):
        NewtonConfig(window=1)
    z = p.copy()
    z[:] = np.nan
    with pytest.raises(ValueError, match="fewer than 2"):
        NewtonPredictor().predict(raw_observation(t, z), 10, PLANE)
