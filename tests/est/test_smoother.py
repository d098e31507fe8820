"""RTS smoother: equals filterpy's linear RTS in the ballistic limit; beats the filter."""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from oipp_est.ekf import EKFConfig, run_filter
from oipp_est.smoother import rts_smooth, smoothed_outputs
from oipp_est.types import DT, GRAVITY
from tests.synth import drag_throw, parabola


def test_ballistic_limit_equals_filterpy_rts(rng):
    cfg = EKFConfig(timing_std=0.0, init_drag=0.0, init_drag_std=0.0, init_lift_std=0.0, drag_rw_std=0.0,
                    lift_rw_std=0.0, gate_prob=1.0, pos_std=0.003, accel_std=1.5)
    t, p, *_ = parabola(n=80)
    z = p + 0.003 * rng.standard_normal(p.shape)
    xs, Ps = rts_smooth(run_filter(t, z, cfg))
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.F = np.block([[np.eye(3), DT * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf.R = cfg.pos_std**2 * np.eye(3)
    kf.Q = Q_discrete_white_noise(2, dt=DT, var=cfg.accel_std**2, block_size=3, order_by_dim=False)
    # gravity enters as a known input; filter the gravity-free coordinates, then add it back
    g_part = np.concatenate([0.5 * GRAVITY * t[:, None] ** 2, GRAVITY * t[:, None]], axis=1)
    kf.x = np.concatenate([z[0], np.zeros(3)])
    kf.P = np.diag([cfg.init_pos_std**2] * 3 + [cfg.init_vel_std**2] * 3)
    means, covs, _, _ = kf.batch_filter(z - g_part[:, :3], update_first=True)
    ref_x, ref_P, _, _ = kf.rts_smoother(means, covs)
    assert np.allclose(xs[:, :6], ref_x + g_part, atol=1e-9)
    assert np.allclose(Ps[:, :6, :6], ref_P, atol=1e-9)


def test_smoothing_reduces_error_on_a_drag_throw(rng):
    flight = drag_throw(0.3, n=120)
    v = flight.v
    run = run_filter(*flight.noisy(0.001, rng))
    assert run.accepted.all()  # a re-lock would break the recursion's assumptions
    s, cov = smoothed_outputs(run)
    filt_err = np.linalg.norm(run.x[10:-10, 3:6] - v[10:-10], axis=1).mean()
    smooth_err = np.linalg.norm(s[10:-10, 3:6] - v[10:-10], axis=1).mean()
    assert smooth_err < 0.7 * filt_err
    tr_s, tr_f = np.trace(cov[:, :3, :3], axis1=1, axis2=2), np.trace(run.P[:, :3, :3], axis1=1, axis2=2)
    assert np.all(tr_s <= tr_f * (1 + 1e-9))
