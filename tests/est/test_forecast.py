"""Forecast residual: exact on the model's own flights, the right size for a known offset,
causal, equal online and offline."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est import dynamics as dyn
from oipp_est.baselines.physics import PhysicsPredictor, stamped_positions
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.ekf_online import OnlineEKF
from oipp_est.forecast import (
    FORECAST_LAG,
    FORECAST_START,
    ForecastResidualOnline,
    forecast_positions,
    forecast_residuals,
    query_residuals,
)
from oipp_est.types import DT, GRAVITY, Trajectory


def model_flight(n: int = 80, x0=(0.0, 0.0, 1.6, 4.0, 0.3, 3.0, 0.08, 0.0, 0.0, 0.05)) -> np.ndarray:
    """Augmented states (n, 10) of the filter's own model, one RK4 step per sample."""
    xs = [np.asarray(x0, dtype=float)]
    for _ in range(n - 1):
        xs.append(dyn.rk4_step(xs[-1], DT))
    return np.array(xs)


def test_zero_on_the_models_own_flight_and_the_offset_for_a_shifted_one():
    xs = model_flight()
    lag = 15
    t = (np.arange(lag + 1) * DT)[None]
    z = xs[1 : lag + 1, :3][None]
    assert forecast_residuals(xs[:1], t, z)[0] == pytest.approx(0.0, abs=1e-12)
    shifted = z + np.array([0.0, 0.03, 0.04])  # a 5 cm offset of every measured position
    assert forecast_residuals(xs[:1], t, shifted)[0] == pytest.approx(0.05, rel=1e-9)
    half = z.copy()
    half[0, ::2] += [0.0, 0.0, 0.1]  # every other sample 10 cm off: RMS = 0.1 sqrt(8 / 15)
    assert forecast_residuals(xs[:1], t, half)[0] == pytest.approx(0.1 * np.sqrt(8 / 15), rel=1e-9)


def test_missing_samples_are_skipped_and_bad_shapes_refused():
    xs = model_flight()
    t = (np.arange(4) * DT)[None]
    z = xs[1:4, :3][None] + [0.0, 0.0, 0.02]
    z[0, 1] = np.nan
    assert forecast_residuals(xs[:1], t, z)[0] == pytest.approx(0.02, rel=1e-9)
    z[0, :] = np.nan
    assert np.isnan(forecast_residuals(xs[:1], t, z)[0])
    with pytest.raises(ValueError, match="shapes"):
        forecast_residuals(xs[:1, :9], t, z)
    with pytest.raises(ValueError, match="lag"):
        ForecastResidualOnline(0)
    with pytest.raises(ValueError, match="lag"):
        query_residuals([], lag=0)
    with pytest.raises(ValueError, match="start"):
        query_residuals([], start=-1)


def flights(k: int = 3) -> list[Trajectory]:
    rng = np.random.default_rng(4)
    out = []
    for i in range(k):
        xs = model_flight(70, (0.0, 0.0, 1.6, 4.0 + i, 0.3, 3.0, 0.08, 0.0, 0.0, 0.05 * i))
        p = xs[:, :3] + rng.normal(0.0, 0.002, (70, 3))
        out.append(Trajectory(np.arange(70) * DT, p, "flight", i))
    return out


def test_query_residuals_are_the_causal_filters_forecast():
    trajs = flights()
    obs = observe_many(trajs, EKFConfig())
    first = FORECAST_START + FORECAST_LAG  # the earliest query with a residual
    queries = [(o, end) for o in obs for end in (5, first - 1, first, 45, 69)]
    res = query_residuals(queries, EKFConfig())
    assert FORECAST_START == 0
    assert np.isnan(res[[0, 1, 5, 6]]).all() and np.isfinite(res[[2, 3, 4, 7, 8, 9]]).all()
    x0, _ = PhysicsPredictor().filtered_states([(o, end - FORECAST_LAG) for o, end in queries[2:5]])
    span = np.arange(FORECAST_LAG + 1)
    t = np.stack([obs[0].t[end - FORECAST_LAG + span] for _, end in queries[2:5]])
    z = np.stack([obs[0].p[end - FORECAST_LAG + 1 + span[:-1]] for _, end in queries[2:5]])
    np.testing.assert_allclose(res[2:5], forecast_residuals(x0, t, z))
    # causal: the same query of a throw cut after its end gives the same residual
    cut = observe_many([Trajectory(trajs[1].t[:46], trajs[1].p[:46], "flight", 1)], EKFConfig())[0]
    assert query_residuals([(cut, 45)])[0] == pytest.approx(res[8], rel=1e-9)
    # the model's own flight with 2 mm noise: about a centimetre from a settled posterior,
    # decimetres from the filter's first one (its prior velocity spread)
    assert np.all(res[[3, 4, 8, 9, 13, 14]] < 0.03) and np.all(res[[2, 7, 12]] > 0.1)
    held = query_residuals(queries, EKFConfig(), start=15)
    assert np.isnan(held[[2, 7, 12]]).all() and np.array_equal(held[[3, 8, 13]], res[[3, 8, 13]])


def test_the_compiled_one_state_forecast_is_the_vectorised_one():
    rng = np.random.default_rng(2)
    for lag in (1, 15, 40):
        for _ in range(5):
            x = np.r_[rng.normal(0, 1, 3), rng.normal(0, 4, 3), rng.uniform(0, 0.3), rng.normal(0, 0.2, 3)]
            steps = rng.uniform(0.2, 3.0, lag) * DT  # timing glitches: uneven steps
            stamps = np.r_[0.0, np.cumsum(steps)]
            reference = forecast_positions(x[None], stamps[None])[0]
            np.testing.assert_allclose(stamped_positions(x, np.diff(stamps)), reference, rtol=1e-12, atol=1e-12)
    at_rest = np.zeros(10)
    np.testing.assert_allclose(stamped_positions(at_rest, np.full(3, DT))[:, 2],
                               0.5 * GRAVITY[2] * (DT * np.arange(1, 4)) ** 2, rtol=1e-12)


def test_online_residual_equals_the_offline_one():
    traj = flights(1)[0]
    obs = observe_many([traj], EKFConfig())[0]
    offline = query_residuals([(obs, end) for end in range(traj.n)], EKFConfig())
    ekf, online = OnlineEKF(EKFConfig()), ForecastResidualOnline()
    for i in range(traj.n):
        post = ekf.step(traj.t[i], traj.p[i])
        online.update(traj.t[i], traj.p[i], post.x)
        if i < FORECAST_START + FORECAST_LAG:
            assert np.isnan(online.residual()) and np.isnan(offline[i])
        else:
            assert online.residual() == pytest.approx(offline[i], rel=1e-6, abs=1e-9)
    online.revise(traj.t[-1], traj.p[-1] + [0.0, 0.0, 0.5], post.x)  # a late sample replaces the last one
    assert online.residual() > 0.5 / FORECAST_LAG ** 0.5 - 0.02 > offline[-1]
    online.reset()
    assert np.isnan(online.residual())


def test_physics_shares_one_filter_run_with_the_residuals(monkeypatch):
    import oipp_est.baselines.physics as physics
    from oipp_est.calibration import CalibratedPredictor, ErrorModel
    from oipp_est.forecast import answers_with_residuals

    obs = observe_many(flights(), EKFConfig())
    queries = [(o, end) for o in obs for end in (5, 20, 45, 69)]
    pred = PhysicsPredictor()
    alone, residual = pred.predict_many(queries, 0.5), query_residuals(queries)
    runs = []
    real = physics.run_filter_batch
    monkeypatch.setattr(physics, "run_filter_batch", lambda t, p, ekf: runs.append(len(t)) or real(t, p, ekf))
    batch, shared = pred.predict_with_residuals(queries, 0.5)
    assert runs == [3]  # one run of each of the three throws, for the rollout and the forecasts
    np.testing.assert_array_equal(batch.points, alone.points)
    np.testing.assert_array_equal(batch.cov, alone.cov)
    np.testing.assert_array_equal(shared, residual)
    # another filter than the predictor's: two runs, the residuals of that filter
    runs.clear()
    other = EKFConfig.preset("sim")
    _, foreign = answers_with_residuals(pred, queries, 0.5, other)
    assert len(runs) == 2
    np.testing.assert_array_equal(foreign, query_residuals(queries, other))
    # a calibrated EKF-physics reads its residuals from the same run
    runs.clear()
    model = ErrorModel((0.0, float("inf")), np.eye(2)[None] * 1e-2, (10,), scale_exponent=1.0, scale_reference=0.02)
    out = CalibratedPredictor(pred, model).predict_many(queries, 0.5)
    assert runs == [3]
    np.testing.assert_array_equal(out.cov, model.covariance(alone.time_to_impact, residual))
