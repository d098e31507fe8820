"""MPC: speed norm on every step (property), minimum time, OSQP failure fallback, delay."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import osqp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.robot import Robot, RobotConfig

PAPER = RobotConfig()
QUADRUPED = RobotConfig(accel_limit=4.0, latency=0.03)


def _controller(accel: bool, **changes) -> MPCController:
    """A fresh controller (OSQP adapts its step size: a shared one would carry history)."""
    return MPCController(MPCConfig(**changes), QUADRUPED if accel else PAPER)


def _inp(robot: Robot, target: np.ndarray, t_go: float, cov=None) -> ControlInput:
    b = robot.position.shape[0]
    return ControlInput(
        robot.position, robot.velocity, robot.preview_velocities(), np.broadcast_to(target, (b, 2)),
        np.full(b, t_go), np.ones(b, dtype=bool), cov,
    )


def _run(ctrl: MPCController, start, target, t_go: float, ticks: int):
    robot = Robot(ctrl.robot, np.atleast_2d(start))
    ctrl.reset(1)
    commands, velocities, positions = [], [], []
    for k in range(ticks):
        u = ctrl.command(_inp(robot, np.asarray(target), t_go - k * ctrl.robot.dt))
        commands.append(u[0].copy())
        robot.step(u)
        velocities.append(robot.velocity[0].copy())
        positions.append(robot.position[0].copy())
    return np.array(commands), np.array(velocities), np.array(positions)


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
    st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
    st.floats(0.05, 1.2),
    st.booleans(),
)
def test_mpc_never_exceeds_speed_norm(start, target, t_go, accel):
    ctrl = _controller(accel)
    commands, velocities, _ = _run(ctrl, np.array(start), np.array(target), t_go, 40)
    assert np.all(np.linalg.norm(commands, axis=1) <= ctrl.robot.max_speed + 1e-9)
    assert np.all(np.linalg.norm(velocities, axis=1) <= ctrl.robot.max_speed + 1e-9)
    if accel:
        # the plan respects the acceleration limit itself (the robot never has to clip it)
        dv = np.diff(np.vstack([np.zeros(2), commands]), axis=0)
        assert np.all(np.linalg.norm(dv, axis=1) <= ctrl.robot.max_dv * (1 + 1e-6))


@pytest.mark.parametrize("distance", [0.05, 0.3, 0.7, 1.0])
@pytest.mark.parametrize("angle", [0.0, 0.2, 1.0])
def test_static_target_within_one_tick_of_minimum_time(distance, angle):
    ctrl = _controller(False)
    tol = 0.005
    target = distance * np.array([np.cos(angle), np.sin(angle)])
    _, _, positions = _run(ctrl, np.zeros(2), target, 5.0, 80)
    err = np.linalg.norm(positions - target, axis=1)
    reached = int(np.flatnonzero(err <= tol)[0]) + 1
    t_min = int(np.ceil((distance - tol) / (PAPER.max_speed * PAPER.dt)))
    assert reached <= t_min + 1
    assert np.all(err[reached:] <= tol)  # and it stays there


@pytest.mark.parametrize("accel", [False, True])
def test_straight_approach_keeps_full_speed_between_world_axes(accel):
    # pi/8 is the worst heading for an 8-gon in world axes (a face, 7.6 % slower); the planning
    # frame turns a vertex onto the approach, so the base cruises at the full speed norm
    ctrl = _controller(accel)
    target = 2.5 * np.array([np.cos(np.pi / 8), np.sin(np.pi / 8)])
    _, velocities, _ = _run(ctrl, np.zeros(2), target, 1.5, 100)
    speed = np.linalg.norm(velocities, axis=1)
    assert speed.max() >= ctrl.robot.max_speed * (1 - 2 * ctrl.config.speed_margin)
    if accel:  # and it speeds up at the acceleration limit (an 8-gon face would give 0.924 of it)
        ramp = np.flatnonzero(speed > 0)[:40]
        rate = (speed[ramp[-1]] - speed[ramp[0]]) / ((ramp[-1] - ramp[0]) * ctrl.robot.dt)
        assert rate >= 0.95 * ctrl.robot.accel_limit


@pytest.mark.parametrize("t_go", [0.75, 1.0])
def test_on_target_at_impact_time_with_delay_and_accel_limit(t_go):
    ctrl = _controller(True)
    target = np.array([0.6, -0.2])
    n = int(round(t_go / QUADRUPED.dt))
    _, _, positions = _run(ctrl, np.zeros(2), target, t_go, n)
    assert np.linalg.norm(positions[-1] - target) < 0.005  # millimetre task accuracy (measured ~1 mm)


def test_solver_failure_falls_back_to_shifted_plan(monkeypatch):
    ctrl = MPCController(MPCConfig(), PAPER)
    robot = Robot(PAPER, np.zeros((1, 2)))
    target = np.array([0.5, 0.0])
    ctrl.reset(1)
    robot.step(ctrl.command(_inp(robot, target, 0.5)))
    planned_u = ctrl.plan(0)
    real_solve = ctrl._solver.solve

    def failing_solve(raise_error=False):
        res = real_solve(raise_error=raise_error)
        return SimpleNamespace(x=res.x, y=res.y, info=SimpleNamespace(
            status_val=osqp.SolverStatus.OSQP_MAX_ITER_REACHED, status="maximum iterations reached"))

    monkeypatch.setattr(ctrl._solver, "solve", failing_solve)
    u = ctrl.command(_inp(robot, target, 0.5 - PAPER.dt))
    assert ctrl.fallbacks == 1
    np.testing.assert_allclose(u[0], planned_u[1])


def test_failure_without_plan_uses_projected_iterate():
    ctrl = MPCController(MPCConfig(max_iter=1), QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    ctrl.reset(1)
    u = ctrl.command(_inp(robot, np.array([0.5, 0.3]), 0.5))
    assert ctrl.fallbacks == 1 and ctrl.solves == 1
    assert np.isfinite(u).all() and np.linalg.norm(u) <= QUADRUPED.max_dv + 1e-12


def test_covariance_weight_trades_uncertain_axis():
    ctrl = MPCController(MPCConfig(), RobotConfig(max_speed=0.5))
    robot = Robot(ctrl.robot, np.zeros((1, 2)))
    ctrl.reset(1)
    cov = np.diag([1e-6, 1.0])[None]  # sure about x, unsure about y
    u = ctrl.command(_inp(robot, np.array([0.5, 0.5]), 0.3, cov))
    assert u[0, 0] > 2 * abs(u[0, 1])
    ctrl.reset(1)
    u_plain = ctrl.command(_inp(robot, np.array([0.5, 0.5]), 0.3))
    assert u_plain[0, 0] == pytest.approx(u_plain[0, 1], abs=2e-2)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="polygons"):
        MPCConfig(n_sides=2)
    with pytest.raises(ValueError, match="fine_stages"):
        MPCConfig(fine_stages=0)
