"""Robot base: norm saturation, inscribed polygon, acceleration limit, delay, physical bound."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oipp_ctrl.robot import Robot, RobotConfig, max_travel, polygon_halfplanes, reachable, saturate_norm


def test_saturate_norm_scales_long_rows_only():
    v = np.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    out = saturate_norm(v, 2.5)
    np.testing.assert_allclose(out[0], [1.5, 2.0])
    np.testing.assert_allclose(out[1:], v[1:])


@settings(max_examples=200, deadline=None)
@given(st.integers(3, 40), st.floats(0.0, 2 * np.pi), st.floats(0.0, 1.0))
def test_inscribed_polygon_stays_inside_the_disc(n_sides, angle, frac):
    normals, offset = polygon_halfplanes(n_sides, 2.5)
    # the boundary point of the polygon in this direction is inside the disc
    direction = np.array([np.cos(angle), np.sin(angle)])
    reach = np.min(offset / np.maximum(normals @ direction, 1e-300))
    assert reach <= 2.5 + 1e-12
    assert reach >= 2.5 * np.cos(np.pi / n_sides) - 1e-12
    point = frac * reach * direction
    assert np.all(normals @ point <= offset + 1e-12)


def test_polygon_vertices_lie_on_the_circle():
    normals, offset = polygon_halfplanes(16, 2.5)
    vertex = 2.5 * np.array([1.0, 0.0])
    active = np.isclose(normals @ vertex, offset)
    assert active.sum() == 2


def test_single_integrator_moves_at_saturated_command():
    cfg = RobotConfig()
    robot = Robot(cfg, np.zeros((2, 2)))
    pos = robot.step(np.array([[1.0, 0.0], [30.0, 40.0]]))
    np.testing.assert_allclose(pos, [[cfg.dt, 0.0], [1.5 * cfg.dt, 2.0 * cfg.dt]])


def test_acceleration_limit_bounds_velocity_change():
    cfg = RobotConfig(accel_limit=4.0)
    robot = Robot(cfg, np.zeros((1, 2)))
    speeds = []
    for _ in range(100):
        robot.step(np.array([[2.5, 0.0]]))
        speeds.append(robot.velocity[0, 0])
    np.testing.assert_allclose(np.diff(speeds[:60]), 4.0 * cfg.dt)
    assert speeds[-1] == pytest.approx(2.5)


def test_actuation_delay_applies_commands_later():
    cfg = RobotConfig(latency=0.03)
    assert cfg.delay_ticks == 4
    robot = Robot(cfg, np.zeros((1, 2)))
    for _ in range(4):
        robot.step(np.array([[1.0, 0.0]]))
        assert robot.velocity[0, 0] == 0.0
    robot.step(np.array([[0.0, 0.0]]))
    assert robot.velocity[0, 0] == 1.0
    np.testing.assert_allclose(robot.preview_velocities()[:, 0, 0], [1.0, 1.0, 1.0, 0.0])


def test_max_travel_closed_forms():
    free = RobotConfig()
    np.testing.assert_allclose(max_travel(free, 5), 2.5 * free.dt * np.arange(6))
    acc = RobotConfig(accel_limit=4.0, latency=0.03)
    travel = max_travel(acc, 200)
    # after the 4-tick delay, ramp of 75 ticks to 2.5 m/s then cruise
    ramp = 4.0 * acc.dt * np.arange(1, 76)
    assert travel[4] == 0.0
    assert travel[79] == pytest.approx(np.sum(ramp) * acc.dt)
    assert travel[80] - travel[79] == pytest.approx(2.5 * acc.dt)


def test_reachable_matches_speed_times_time():
    cfg = RobotConfig()
    assert reachable(cfg, np.array(1.0), np.array(0.4 + 1e-9))
    assert not reachable(cfg, np.array(1.0), np.array(0.39))


def test_bad_config_raises():
    with pytest.raises(ValueError, match="max_speed"):
        RobotConfig(max_speed=0.0)
    with pytest.raises(ValueError, match="accel_limit"):
        RobotConfig(accel_limit=-1.0)
    with pytest.raises(ValueError, match="shape"):
        Robot(RobotConfig(), np.zeros(2))
