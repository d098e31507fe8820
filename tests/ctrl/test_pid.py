"""PID: hand-computed law, norm saturation, derivative on measurement, anti-windup, bad inputs."""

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


# -- bad inputs ---------------------------------------------------------------------------
PAPER = RobotConfig()
QUADRUPED = RobotConfig(accel_limit=4.0, latency=0.03)


def _ticks(robot_cfg: RobotConfig, n: int = 40, batch: int = 2, seed: int = 0) -> list[ControlInput]:
    """A closed-loop-like input sequence (moving base, moving prediction) fed open loop."""
    rng = np.random.default_rng(seed)
    d = robot_cfg.delay_ticks
    pos = rng.uniform(-0.3, 0.3, (batch, 2))
    target = pos + rng.uniform(-0.2, 0.2, (batch, 2))
    out = []
    for k in range(n):
        vel = rng.uniform(-1.0, 1.0, (batch, 2))
        pos = pos + robot_cfg.dt * vel
        target = target + rng.normal(0.0, 0.005, (batch, 2))
        out.append(ControlInput(pos.copy(), vel, rng.uniform(-1.0, 1.0, (d, batch, 2)), target.copy(),
                                np.full(batch, 0.5 - k * robot_cfg.dt), np.ones(batch, dtype=bool),
                                np.repeat(np.diag([0.01, 0.02])[None], batch, 0)))
    return out


def _replace(inp: ControlInput, **changes) -> ControlInput:
    fields = {k: getattr(inp, k) for k in ("position", "velocity", "pending", "target", "time_to_go",
                                            "has_target", "cov")}
    fields.update(changes)
    return ControlInput(**fields)


def _spoil(array: np.ndarray, value: float, index) -> np.ndarray:
    array = np.array(array, dtype=float)
    array[index] = value
    return array


def _check_safe_stop(u: np.ndarray, inp: ControlInput, robot_cfg: RobotConfig) -> None:
    assert np.isfinite(u).all() and np.linalg.norm(u) <= robot_cfg.max_speed * (1 + 1e-12)
    v_ref = inp.pending[-1, 0] if inp.pending.shape[0] else inp.velocity[0]
    assert np.linalg.norm(u - v_ref) <= robot_cfg.max_dv * (1 + 1e-12)
    if robot_cfg.accel_limit is None:
        np.testing.assert_array_equal(u, 0.0)  # exactly the command of a trial without target


@pytest.mark.parametrize("robot_cfg", [PAPER, QUADRUPED], ids=["paper", "quadruped"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_bad_target_is_a_tick_without_target(robot_cfg, value):
    seq = _ticks(robot_cfg)
    pid, clean = PIDController(paper_pid(), robot_cfg), PIDController(paper_pid(), robot_cfg)
    pid.reset(2)
    clean.reset(2)
    bad = 12
    for k, inp in enumerate(seq):
        if k == bad:
            integral = pid.integral.copy()
            u = pid.command(_replace(inp, target=_spoil(inp.target, value, (0, 1))))
            u_clean = clean.command(_replace(inp, has_target=np.array([False, True])))
            _check_safe_stop(u[0], inp, robot_cfg)
            np.testing.assert_array_equal(u[1], u_clean[1])  # the other trial is untouched
            np.testing.assert_array_equal(pid.integral[0], integral[0])  # nothing integrated
            np.testing.assert_array_equal(pid.integral, clean.integral)
            assert pid.faults == 1
        else:
            np.testing.assert_array_equal(pid.command(inp), clean.command(inp))
    np.testing.assert_array_equal(pid.integral, clean.integral)
    assert pid.faults == 1 and clean.faults == 0


@pytest.mark.parametrize("robot_cfg", [PAPER, QUADRUPED], ids=["paper", "quadruped"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_bad_position_holds_the_integrator_and_the_last_measurement(robot_cfg, value):
    seq = _ticks(robot_cfg)
    pid = PIDController(paper_pid(), robot_cfg)
    pid.reset(2)
    bad = 12
    for inp in seq[:bad]:
        pid.command(inp)
    integral, last_y = pid.integral.copy(), pid._last_y.copy()
    u = pid.command(_replace(seq[bad], position=_spoil(seq[bad].position, value, (0, 0))))
    _check_safe_stop(u[0], seq[bad], robot_cfg)
    assert pid.faults == 1
    np.testing.assert_array_equal(pid.integral[0], integral[0])
    np.testing.assert_array_equal(pid._last_y[0], last_y[0])  # finite: the last good measurement
    # the next good tick is the first after a reset (no derivative) with the integrator kept
    fresh = PIDController(paper_pid(), robot_cfg)
    fresh.reset(2)
    fresh.integral = pid.integral.copy()
    u_next, u_fresh = pid.command(seq[bad + 1]), fresh.command(seq[bad + 1])
    np.testing.assert_array_equal(u_next[0], u_fresh[0])
    np.testing.assert_array_equal(pid.integral[0], fresh.integral[0])
    for inp in seq[bad + 2:]:  # and from then on the same controller
        np.testing.assert_array_equal(pid.command(inp)[0], fresh.command(inp)[0])
    assert np.isfinite(pid.integral).all() and np.isfinite(pid._last_y).all()


@pytest.mark.parametrize("robot_cfg", [PAPER, QUADRUPED], ids=["paper", "quadruped"])
@pytest.mark.parametrize("field", ["velocity", "pending", "time_to_go", "cov", "negative_definite_cov"])
def test_inputs_the_pid_does_not_read_change_nothing(robot_cfg, field):
    seq = _ticks(robot_cfg)
    pid, clean = PIDController(paper_pid(), robot_cfg), PIDController(paper_pid(), robot_cfg)
    pid.reset(2)
    clean.reset(2)
    for inp in seq:
        if field == "negative_definite_cov":
            spoiled = {"cov": -inp.cov}
        else:
            value = np.inf if field == "pending" else np.nan
            spoiled = {field: np.full_like(getattr(inp, field), value)}
        np.testing.assert_array_equal(pid.command(_replace(inp, **spoiled)), clean.command(inp))
    assert pid.faults == 0


def test_safe_stop_without_finite_velocity_decelerates_from_the_last_command():
    robot_cfg = QUADRUPED
    seq = _ticks(robot_cfg)
    pid = PIDController(paper_pid(), robot_cfg)
    pid.reset(2)
    last = pid.command(seq[0])
    inp = _replace(seq[1], target=_spoil(seq[1].target, np.nan, (0, 0)),
                   pending=_spoil(seq[1].pending, np.nan, (-1, 0, 1)))
    u = pid.command(inp)
    assert np.isfinite(u).all()
    assert np.linalg.norm(u[0] - last[0]) <= robot_cfg.max_dv * (1 + 1e-12)
    assert np.linalg.norm(u[0]) < np.linalg.norm(last[0])
