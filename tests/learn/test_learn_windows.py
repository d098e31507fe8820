"""Windows: frame change, steps to impact, impact point, padding masks, normaliser."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_est.types import DT, DataError, Observation, Trajectory
from oipp_learn.windows import Normalizer, ThrowBank, WindowConfig, history_from_states


def line_throw(n: int = 30) -> tuple[Trajectory, Observation]:
    """x = 0.01 i, z = 2 - 0.1 i: crosses z = 0.63 between samples 13 and 14 (w = 0.7)."""
    i = np.arange(n, dtype=float)
    p = np.stack([0.01 * i, np.zeros(n), 2.0 - 0.1 * i], axis=1)
    states = np.hstack([p, np.tile([1.2, 0.0, -12.0], (n, 1)), np.tile([0.0, 0.0, -9.81], (n, 1))])
    traj = Trajectory(i * DT, p, "line", 0)
    return traj, Observation(traj.t, p, states)


def test_window_geometry_by_hand():
    traj, obs = line_throw()
    bank = ThrowBank([obs], [traj], WindowConfig(history=5, plane_height=0.63, max_future=30))
    assert bank.windows.shape == (10, 2)  # ends 4..13
    assert bank.steps_to_impact().tolist() == list(range(10, 0, -1))
    b = bank.gather(np.array([0]))
    assert b.hist.shape == (1, 5, 9) and b.future.shape == (1, 30, 9)
    np.testing.assert_allclose(b.hist[0, -1, :3], 0.0)
    np.testing.assert_allclose(b.hist[0, 0, :3], [-0.04, 0.0, 0.4], atol=1e-6)
    np.testing.assert_allclose(b.hist[0, :, 3:6], np.tile([1.2, 0.0, -12.0], (5, 1)), atol=1e-6)
    np.testing.assert_allclose(b.origin[0], [0.04, 0.0, 1.6])
    np.testing.assert_allclose(b.impact[0], [0.097, 0.0, -0.97], atol=1e-6)
    assert b.k[0] == 10
    assert b.tti[0] == pytest.approx(9.7 * DT, rel=1e-5)
    assert b.plane[0] == pytest.approx(-0.97)
    assert b.valid[0].sum() == 25  # samples 5..29 exist
    np.testing.assert_allclose(b.future[0, 0, :3], [0.01, 0.0, -0.1], atol=1e-6)
    assert np.all(b.future[0, 25:] == 0.0)


def test_throws_that_never_cross_are_excluded():
    traj, obs = line_throw()
    high = Trajectory(traj.t, traj.p + [0, 0, 5.0], "high", 1)
    obs_high = Observation(high.t, high.p, obs.states + np.r_[0, 0, 5.0, np.zeros(6)])
    bank = ThrowBank([obs, obs_high], [traj, high], WindowConfig(history=5))
    assert bank.n_throws == 1
    assert bank.excluded[0][0] == "high#1.0"
    with pytest.raises(DataError, match="no usable throw"):
        ThrowBank([obs_high], [high], WindowConfig(history=5))


def test_state_shape_mismatch_raises():
    traj, obs = line_throw()
    bad = Observation(obs.t, obs.p, obs.states[:, :6])
    with pytest.raises(DataError, match="states shape"):
        ThrowBank([bad], [traj], WindowConfig(history=5))


def test_history_padding_repeats_first_sample():
    states = np.arange(5 * 9, dtype=float).reshape(5, 9)
    h = history_from_states(states, 1, 4)
    np.testing.assert_allclose(h[:, 3:], states[[0, 0, 0, 1], 3:])
    np.testing.assert_allclose(h[:, :3], states[[0, 0, 0, 1], :3] - states[1, :3])
    with pytest.raises(IndexError):
        history_from_states(states, 5, 4)


def test_normaliser_fit_and_round_trip():
    traj, obs = line_throw()
    bank = ThrowBank([obs], [traj], WindowConfig(history=5, max_future=30))
    norm = Normalizer.fit(bank.gather(np.arange(10)))
    assert norm.state_std[3] == pytest.approx(1e-3)  # constant channel: floored
    again = Normalizer.from_dict(norm.to_dict())
    np.testing.assert_array_equal(again.state_mean, norm.state_mean)
    assert again.tti_std == norm.tti_std
    bad = norm.to_dict() | {"state_std": [1.0, 2.0]}
    with pytest.raises(ValueError, match="state_std"):
        Normalizer.from_dict(bad)


def test_window_config_validation():
    with pytest.raises(ValueError, match="history"):
        WindowConfig(history=1)


def test_windows_further_than_the_longest_rollout_are_left_out():
    traj, obs = line_throw()
    bank = ThrowBank([obs], [traj], WindowConfig(history=5, plane_height=0.63, max_future=6))
    assert bank.steps_to_impact().tolist() == [6, 5, 4, 3, 2, 1]
