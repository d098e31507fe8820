"""PID: hand-computed law, norm saturation, derivative on measurement, anti-windup."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.pid import PIDConfig, PIDController, p_controller, paper_pid
from oipp_ctrl.robot import Robot, RobotConfig


def _inp(pos, target, vel=None):
    pos = np.atleast_2d(np.asarray(pos, dtype=float))
    b = pos.shape[0]
    return ControlInput(
        position=pos, velocity=np.zeros((b, 2)) if vel is None else vel, pending=np.zeros((0, b, 2)),
        target=np.broadcast_to(np.asarray(target, dtype=float), (b, 2)), time_to_go=np.ones(b),
        has_target=np.ones(b, dtype=bool),
    )


def test_paper_gains_hand_computed():
    robot = RobotConfig()
    pid = PIDController(paper_pid(), robot)
    pid.reset(1)
    u = pid.command(_inp([0.0, 0.0], [0.1, 0.2]))
    dt = robot.dt
    expected = [7 * 0.1 + 0.01 * 0.1 * dt, 4 * 0.2 + 0.01 * 0.2 * dt]
    np.testing.assert_allclose(u[0], expected)
    # second tick: base moved by (0.01, 0); derivative on measurement subtracts Kd * 0.01 / dt
    u2 = pid.command(_inp([0.01, 0.0], [0.1, 0.2]))
    integ = np.array([0.1 * dt + 0.09 * dt, 0.4 * dt])
    expected2 = [7 * 0.09 + 0.01 * integ[0] - 0.05 * 0.01 / dt, 4 * 0.2 + 0.01 * integ[1]]
    np.testing.assert_allclose(u2[0], expected2)


def test_norm_saturation_keeps_direction():
    pid = PIDController(p_controller(20.0), RobotConfig())
    pid.reset(1)
    u = pid.command(_inp([0.0, 0.0], [0.3, 0.3]))
    assert np.linalg.norm(u) == pytest.approx(2.5)
    assert u[0, 0] == pytest.approx(u[0, 1])


def test_no_derivative_kick_on_target_jump():
    pid = PIDController(PIDConfig(kp=(1.0, 1.0), ki=(0.0, 0.0), kd=(0.5, 0.5)), RobotConfig())
    pid.reset(1)
    pid.command(_inp([0.0, 0.0], [0.1, 0.0]))
    u = pid.command(_inp([0.0, 0.0], [0.5, 0.0]))
    np.testing.assert_allclose(u[0], [0.5, 0.0])


def test_no_target_holds_still():
    pid = PIDController(paper_pid(), RobotConfig())
    pid.reset(2)
    inp = _inp([[0.0, 0.0], [1.0, 1.0]], [0.5, 0.5])
    inp = ControlInput(inp.position, inp.velocity, inp.pending, inp.target, inp.time_to_go,
                       np.array([True, False]))
    u = pid.command(inp)
    assert np.all(u[1] == 0.0) and np.linalg.norm(u[0]) > 0


def _overshoot(anti_windup: bool) -> tuple[float, float]:
    robot_cfg = RobotConfig()
    cfg = PIDConfig(kp=(2.0, 2.0), ki=(5.0, 5.0), kd=(0.0, 0.0), anti_windup=anti_windup)
    pid = PIDController(cfg, robot_cfg)
    pid.reset(1)
    robot = Robot(robot_cfg, np.zeros((1, 2)))
    target = np.array([2.0, 0.0])
    peak = 0.0
    integral_while_saturated = 0.0
    for k in range(600):
        u = pid.command(_inp(robot.position, target))
        if k == 30:
            integral_while_saturated = float(pid.integral[0, 0])
        robot.step(u)
        peak = max(peak, robot.position[0, 0])
    return peak - target[0], integral_while_saturated


def test_anti_windup_limits_integrator_and_overshoot():
    over_aw, integ_aw = _overshoot(True)
    over_plain, integ_plain = _overshoot(False)
    assert integ_aw == 0.0  # saturated from the first tick: frozen
    assert integ_plain > 0.3  # 31 ticks of about 1.7 m mean error
    assert over_aw < 0.5 * over_plain
    assert over_plain > 0.1


def test_bad_gains_raise():
    with pytest.raises(ValueError, match="kp"):
        PIDConfig(kp=(1.0,))
    with pytest.raises(ValueError, match="ki"):
        PIDConfig(ki=(-1.0, 0.0))
