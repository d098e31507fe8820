"""The drag-plus-lift EKF: linear-KF limit, batch = online, gating, gaps, causality, config."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from oipp_est import ekf
from oipp_est.ekf import EKFConfig, observe, observe_many, refilter, run_filter
from oipp_est.ekf_batch import run_filter_batch
from oipp_est.types import DT, GRAVITY, DataError, Trajectory
from tests.synth import drag_throw


def test_zero_drag_and_lift_equals_linear_kalman_filter(rng):
    cfg = EKFConfig(timing_std=0.0, init_drag=0.0, init_drag_std=0.0, init_lift_std=0.0, drag_rw_std=0.0,
                    lift_rw_std=0.0, gate_prob=1.0, pos_std=0.003, accel_std=1.5)
    t, z = drag_throw(0.0, 90, scheme="taylor").noisy(0.002, rng)
    run = run_filter(t, z, cfg)
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.F = np.block([[np.eye(3), DT * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    kf.B = np.vstack([0.5 * DT**2 * np.eye(3), DT * np.eye(3)])
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = cfg.pos_std**2 * np.eye(3)
    kf.Q = Q_discrete_white_noise(2, dt=DT, var=cfg.accel_std**2, block_size=3, order_by_dim=False)
    kf.x = np.concatenate([z[0], np.zeros(3)])
    kf.P = np.diag([cfg.init_pos_std**2] * 3 + [cfg.init_vel_std**2] * 3)
    for k in range(t.size):
        if k:
            kf.predict(u=GRAVITY)
        kf.update(z[k])
        assert np.allclose(run.x[k, :6], kf.x, atol=1e-9, rtol=0)
        assert np.allclose(run.P[k, :6, :6], kf.P, atol=1e-9, rtol=0)
    assert np.all(run.x[:, 6:] == 0.0)


def test_batch_equals_online_with_gaps_missing_frames_and_outliers(rng):
    ts, zs = [], []
    for b in range(4):
        t, z = drag_throw(0.2, 60 + 7 * b, scheme="taylor").noisy(0.002, rng)
        if b == 1:
            z[12] = np.nan
        if b == 2:
            t, z = np.delete(t, [20, 21, 22]), np.delete(z, [20, 21, 22], axis=0)
        if b == 3:
            z[30] += 0.4
        ts.append(t)
        zs.append(z)
    batch = run_filter_batch(ts, zs)
    for t, z, rb in zip(ts, zs, batch, strict=True):
        ro = run_filter(t, z)
        for field in ("x", "P", "x_prior", "P_prior", "F", "S"):
            assert np.allclose(getattr(ro, field), getattr(rb, field), atol=1e-9, rtol=0), field
        assert np.array_equal(ro.accepted, rb.accepted)
        assert np.allclose(ro.nis, rb.nis, atol=1e-9, equal_nan=True)


def test_outlier_is_gated_and_missing_frame_skipped(rng):
    t, z = drag_throw(0.0, 90, scheme="taylor").noisy(0.002, rng)
    z[40] += np.array([0.0, 0.5, 0.0])
    z[50] = np.nan
    run = run_filter(t, z)
    assert not run.accepted[40] and run.nis[40] > EKFConfig().gate
    assert not run.accepted[50] and np.isnan(run.nis[50])
    assert run.accepted[[10, 41, 51]].all()
    # the gated outlier does not pull the estimate: its posterior is its prior
    assert np.allclose(run.x[40], run.x_prior[40])


def test_lost_track_relocks_after_max_rejects(rng):
    t, z = drag_throw(0.0, 90, scheme="taylor").noisy(0.002, rng)
    z[40:] += np.array([0.0, 1.0, 0.0])  # a jump that persists
    run = run_filter(t, z)
    cfg = EKFConfig()
    assert not run.accepted[40 : 40 + cfg.max_rejects].any()
    assert run.accepted[40 + cfg.max_rejects]


def test_time_gap_uses_substeps():
    t, z, *_ = drag_throw(0.0, 90, scheme="taylor")  # noiseless
    keep = np.r_[0:30, 36:t.size]
    run = run_filter(t[keep], z[keep])
    assert abs(run.x[30, 2] - z[36, 2]) < 0.01
    assert run.accepted.all()


def test_observe_is_causal_and_shapes(rng):
    t, z = drag_throw(0.2, 90, scheme="taylor").noisy(0.002, rng)
    full = observe(Trajectory(t, z, "obj", 0))
    part = observe(Trajectory(t[:40], z[:40], "obj", 0))
    assert full.states.shape == (t.size, 9) and full.state_cov.shape == (t.size, 9, 9)
    assert full.object_name == "obj"
    assert np.allclose(full.states[:40], part.states, atol=1e-12)
    many = observe_many([Trajectory(t, z, "obj", 0), Trajectory(t[:40], z[:40], "obj", 1)])
    assert np.allclose(many[0].states, full.states, atol=1e-9)
    cov = full.state_cov[-1]
    assert np.allclose(cov, cov.T) and np.linalg.eigvalsh(cov).min() > -1e-12


def test_observations_without_covariances_have_the_same_states(rng):
    trajs = [Trajectory(*drag_throw(0.2, n, scheme="taylor").noisy(0.002, rng), "obj", i)
             for i, n in enumerate((90, 60))]
    full, light = observe_many(trajs), observe_many(trajs, covariances=False)
    again = refilter(light, EKFConfig(pos_std=0.004), covariances=False)
    for a, b, c in zip(full, light, again, strict=True):
        assert b.state_cov is None and c.state_cov is None and a.state_cov.shape == (a.t.size, 9, 9)
        assert np.array_equal(a.states, b.states)
        assert not np.array_equal(c.states, b.states) and c.filter_config == EKFConfig(pos_std=0.004)


def test_filtering_in_batches_is_filtering_all_at_once(rng, monkeypatch):
    trajs = [Trajectory(*drag_throw(0.2, n, scheme="taylor").noisy(0.002, rng), "obj", i)
             for i, n in enumerate((90, 60, 75, 40))]
    cfg = EKFConfig(pos_std=0.002)
    whole = observe_many(trajs, cfg)
    monkeypatch.setattr(ekf, "FILTER_BATCH", 3)
    for a, b in zip(observe_many(trajs, cfg), whole, strict=True):
        assert np.array_equal(a.states, b.states) and np.array_equal(a.state_cov, b.state_cov)


def test_estimates_converge_on_a_drag_throw(rng):
    flight = drag_throw(0.3, 100, scheme="taylor")
    t, z = flight.noisy(0.001, rng)
    cfg = EKFConfig(init_drag_std=0.3, accel_std=0.5, timing_std=0.0)
    s = observe(Trajectory(t, z, "obj", 0), cfg).states
    run = run_filter(t, z, cfg)
    assert abs(run.x[-1, 6] - 0.3) < 0.05
    assert np.linalg.norm(s[-1, 3:6] - flight.v[-1]) < 0.1
    assert s[-1, 8] > GRAVITY[2] + 1.0  # drag shows up as less than free-fall deceleration


def test_config_presets_and_toml(tmp_path):
    assert EKFConfig.preset("real") == EKFConfig()
    assert isinstance(EKFConfig.preset("sim"), EKFConfig)
    with pytest.raises(ValueError, match="no preset table"):
        EKFConfig.preset("moon")
    path = tmp_path / "ekf.toml"
    path.write_text("pos_std = 0.01\n")
    assert EKFConfig.from_toml(path) == dataclasses.replace(EKFConfig(), pos_std=0.01)
    path.write_text("pos_sdt = 0.01\n")
    with pytest.raises(ValueError, match="pos_sdt"):
        EKFConfig.from_toml(path)
    with pytest.raises(ValueError, match="accel_std"):
        EKFConfig(accel_std=-1.0)


def test_bad_input_raises():
    t = np.arange(5) * DT
    z = np.zeros((5, 3))
    with pytest.raises(DataError, match="strictly increasing"):
        run_filter(t[::-1], z)
    z[0] = np.nan
    with pytest.raises(DataError, match="first measurement"):
        run_filter(t, z)
    with pytest.raises(DataError, match="expected"):
        run_filter(t, np.zeros((4, 3)))
