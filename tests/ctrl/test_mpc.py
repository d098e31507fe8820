"""MPC: speed norm on every step (property), minimum time, OSQP failure fallback, delay,
bit-for-bit equality with the plain per-tick formulation, bad inputs, Ctrl-C during a solve."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import osqp
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import oipp_ctrl.mpc as mpc_module
from oipp_ctrl.interface import ControlInput
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.robot import Robot, RobotConfig, saturate_norm
from tests.ctrl.solver_proxy import SolverProxy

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


@pytest.mark.parametrize("status, accept", [
    (osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE, True),
    (osqp.SolverStatus.OSQP_UNSOLVED, True),
    (osqp.SolverStatus.OSQP_MAX_ITER_REACHED, False),
])
def test_solver_failure_falls_back_to_shifted_plan(status, accept):
    ctrl = MPCController(MPCConfig(accept_max_iter=accept), PAPER)
    robot = Robot(PAPER, np.zeros((1, 2)))
    target = np.array([0.5, 0.0])
    ctrl.reset(1)
    robot.step(ctrl.command(_inp(robot, target, 0.5)))
    planned_u = ctrl.plan(0)
    ctrl._qp = SolverProxy(ctrl._qp, status=status)
    u = ctrl.command(_inp(robot, target, 0.5 - PAPER.dt))
    assert ctrl.fallbacks == 1 and ctrl.inexact == 0
    np.testing.assert_allclose(u[0], planned_u[1])


def test_solve_stopped_at_the_iteration_limit_gives_its_iterate():
    """At max_iter the last iterate is the plan (counted inexact), projected onto the limits."""
    ctrl = MPCController(MPCConfig(max_iter=5, check_termination=1), QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    target = np.array([0.8, -0.4])
    ctrl.reset(1)
    for k in range(20):
        v0 = robot.preview_velocities()[-1, 0]
        u = ctrl.command(_inp(robot, target, 0.6 - k * QUADRUPED.dt))
        x = ctrl._qp.solution.x
        assert ctrl.last_info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED
        assert np.linalg.norm(u[0] - v0) <= QUADRUPED.max_dv * (1 + 1e-12)
        assert np.linalg.norm(u[0]) <= QUADRUPED.max_speed * (1 + 1e-12)
        # the plan kept is the iterate, turned back into the world frame
        assert np.isclose(np.linalg.norm(ctrl.plan(0)), np.linalg.norm(x), rtol=1e-12)
        robot.step(u)
    assert (ctrl.inexact, ctrl.fallbacks, ctrl.solves) == (20, 0, 20)
    assert np.linalg.norm(robot.velocity[0]) > 0.5  # it moves on the iterates, it does not stand


def test_a_solve_stopped_at_the_time_limit_gives_its_iterate_and_no_limit_changes_nothing():
    """A robot's wall-clock bound per solve: the iterate where it stopped is the plan (counted
    inexact and time_limited), within the limits; without a limit the commands are the default's."""
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    limited = MPCController(MPCConfig(time_limit=1e-9, max_iter=10**5), QUADRUPED)
    free, default = (MPCController(MPCConfig(time_limit=None), QUADRUPED), MPCController(MPCConfig(), QUADRUPED))
    target = np.array([0.8, -0.4])
    for ctrl in (limited, free, default):
        ctrl.reset(1)
    for k in range(10):
        v0 = robot.preview_velocities()[-1, 0]
        inp = _inp(robot, target, 0.6 - k * QUADRUPED.dt)
        u = limited.command(inp)
        assert limited.last_info.status_val == osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED
        assert np.isfinite(u).all() and np.linalg.norm(u[0] - v0) <= QUADRUPED.max_dv * (1 + 1e-12)
        np.testing.assert_array_equal(free.command(inp), default.command(inp))
        robot.step(u)
    assert (limited.time_limited, limited.inexact, limited.fallbacks, limited.solves) == (10, 10, 0, 10)
    assert free.time_limited == 0
    with pytest.raises(ValueError, match="time_limit must be > 0"):
        MPCConfig(time_limit=0.0)


@pytest.mark.parametrize("has_plan", [False, True])
def test_non_finite_solution_never_reaches_the_warm_start(has_plan):
    ctrl = _controller(True)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    target = np.array([0.5, 0.3])
    ctrl.reset(1)
    if has_plan:
        robot.step(ctrl.command(_inp(robot, target, 0.5)))
    plan = ctrl.plan(0)
    first_solver = ctrl._solver
    ctrl._qp = SolverProxy(ctrl._qp, status=osqp.SolverStatus.OSQP_SOLVED, x=np.full(ctrl.n_var, np.nan))
    v0 = robot.preview_velocities()[-1, 0]
    u = ctrl.command(_inp(robot, target, 0.5 - QUADRUPED.dt))
    assert ctrl.fallbacks == 1
    assert np.isfinite(u).all() and np.linalg.norm(u) <= QUADRUPED.max_speed
    assert np.linalg.norm(u[0] - v0) <= QUADRUPED.max_dv * (1 + 1e-12)
    assert np.isfinite(ctrl._x).all() and np.isfinite(ctrl._y).all()
    assert ctrl._solver is not first_solver  # OSQP set up afresh: no iterate or step size carried over
    if has_plan:
        np.testing.assert_array_equal(ctrl.plan(0), np.vstack([plan[1:], plan[-1:]]))
    robot.step(u)
    u = ctrl.command(_inp(robot, target, 0.5 - 2 * QUADRUPED.dt))  # the real solver again
    assert ctrl.fallbacks == 1 and np.isfinite(u).all()


def test_failure_without_plan_uses_projected_iterate():
    ctrl = MPCController(MPCConfig(max_iter=1, accept_max_iter=False), QUADRUPED)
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


# -- the optimised command against the plain per-tick formulation -------------------------
class _Reference:
    """The plain per-tick formulation of the controller's command, on its own OSQP.

    Everything is formed afresh each tick: the rotated weight and its key, the casadi call
    when the key changes, the upper bounds, the warm start; OSQP through its Python wrapper.
    Only the constructed QP (casadi Function, constraint matrix, bounds) comes from a second
    controller.
    """

    def __init__(self, config: MPCConfig, robot: RobotConfig) -> None:
        self.qp = MPCController(config, robot)
        self.config, self.robot = config, robot
        self.key = None
        self.solves = self.fallbacks = 0

    def reset(self, batch: int) -> None:
        n_var, n_con = self.qp.n_var, self.qp.n_con
        self.x, self.y = np.zeros((batch, n_var)), np.zeros((batch, n_con))
        self.has_plan, self.heading = np.zeros(batch, dtype=bool), np.zeros(batch)

    def _clip(self, p0, v0, target, t):
        offset = target - p0
        dist = float(np.linalg.norm(offset))
        if dist == 0.0:
            return target
        rob = self.robot
        s0 = float(np.clip(v0 @ offset / dist, 0.0, rob.max_speed))
        if rob.accel_limit is None:
            reach = rob.max_speed * t
        else:
            t_top = min(t, (rob.max_speed - s0) / rob.accel_limit)
            reach = s0 * t_top + 0.5 * rob.accel_limit * t_top**2 + rob.max_speed * (t - t_top)
        reach *= self.config.clip_margin
        return target if dist <= reach else p0 + offset * (reach / dist)

    def command(self, inp: ControlInput) -> np.ndarray:
        qp, cfg, rob = self.qp, self.config, self.robot
        d = inp.pending.shape[0]
        out = np.zeros((inp.position.shape[0], 2))
        for b in np.flatnonzero(inp.has_target):
            p0 = inp.position[b] + rob.dt * inp.pending[:, b].sum(axis=0)
            v0 = inp.pending[-1, b] if d else inp.velocity[b]
            cov = None if inp.cov is None else inp.cov[b]
            t = float(inp.time_to_go[b]) - d * rob.dt
            node = int(np.argmin(np.abs(qp.node_times - t))) + 1
            target = self._clip(p0, v0, inp.target[b], qp.node_times[node - 1])
            offset = target - p0
            if np.linalg.norm(offset) > cfg.heading_min_distance:
                self.heading[b] = np.arctan2(offset[1], offset[0])
            c, s = np.cos(self.heading[b]), np.sin(self.heading[b])
            rot = np.array([[c, s], [-s, c]])
            v0_f = rot @ v0
            w = np.eye(2) if cov is None else cfg.cov_scale**2 * np.linalg.inv(cov + cfg.cov_scale**2 * np.eye(2))
            weight = rot @ w @ rot.T
            key = (node, *np.round(weight.ravel(), 12))
            if key != self.key:
                hess, gain = qp._matrices(qp._weights(node, weight))
                qp._solver.update(Px=np.asarray(hess.nonzeros()))
                self.gain, self.key = np.asarray(gain.full()), key
            q = self.gain @ np.concatenate([np.zeros(2), v0_f, rot @ (target - p0)])
            upper = qp._upper.copy()
            if qp.has_accel:
                upper[qp._first_accel_rows] += qp._acc_normals @ v0_f
            qp._solver.update(q=q, u=upper)
            if self.has_plan[b]:
                qp._solver.warm_start(x=(self.x[b].reshape(-1, 2) @ rot.T).ravel(), y=self.y[b])
            elif self.solves:  # a trial's first solve starts as from a fresh set-up
                qp._solver.warm_start(x=np.zeros(qp.n_var), y=np.zeros(qp.n_con))
                qp._solver.update_settings(rho=cfg.rho)
            self.solves += 1
            res = qp._solver.solve(raise_error=False)
            status = res.info.status_val
            at_limit = status in (osqp.SolverStatus.OSQP_MAX_ITER_REACHED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
            solved = status == osqp.SolverStatus.OSQP_SOLVED or (at_limit and cfg.accept_max_iter)
            self.fallbacks += not solved
            if solved or not self.has_plan[b]:
                self.x[b], self.y[b] = (res.x.reshape(-1, 2) @ rot).ravel(), res.y
                self.has_plan[b] = True
            else:
                u = self.x[b].reshape(-1, 2)
                self.x[b] = np.vstack([u[1:], u[-1:]]).ravel()
            out[b] = v0 + saturate_norm(self.x[b][:2] - v0, rob.max_dv)
        return saturate_norm(out, rob.max_speed)


def _random_covariances(rng, ticks: int, batch: int) -> np.ndarray:
    a = rng.normal(size=(ticks, batch, 2, 2)) * rng.uniform(0.005, 0.3, (ticks, batch, 1, 1))
    cov = a @ np.swapaxes(a, -1, -2) + 1e-8 * np.eye(2)
    cov[::5] = np.diag([0.01, 0.04])  # a steady covariance now and then
    return cov


def _compare_closed_loop(ctrl, other, robot_cfg: RobotConfig, with_cov: bool, seed: int, ticks: int = 70):
    """Drive ``ctrl`` and ``other`` with the same inputs; return both command sequences."""
    rng = np.random.default_rng(seed)
    batch = 2
    robot = Robot(robot_cfg, rng.uniform(-1.5, 1.5, (batch, 2)))
    ctrl.reset(batch)
    other.reset(batch)
    target, t_go = rng.uniform(-1.5, 1.5, (batch, 2)), rng.uniform(0.2, 1.1, batch)
    covs = _random_covariances(rng, ticks, batch)
    mine, theirs = [], []
    for k in range(ticks):
        target = target + rng.normal(0.0, 0.01, target.shape)  # a prediction that moves
        has = np.ones(batch, dtype=bool) if k < 3 else rng.uniform(size=batch) > 0.1
        inp = ControlInput(robot.position, robot.velocity, robot.preview_velocities(), target,
                           t_go - k * robot_cfg.dt, has, covs[k] if with_cov else None)
        mine.append(ctrl.command(inp))
        theirs.append(other.command(inp))
        robot.step(mine[-1])
    return np.array(mine), np.array(theirs)


@pytest.mark.parametrize("accel", [False, True])
@pytest.mark.parametrize("with_cov", [False, True])
def test_commands_bit_for_bit_those_of_the_plain_formulation(accel, with_cov):
    robot_cfg = QUADRUPED if accel else PAPER
    ctrl, ref = _controller(accel), _Reference(MPCConfig(), robot_cfg)
    mine, theirs = _compare_closed_loop(ctrl, ref, robot_cfg, with_cov, seed=3 + accel + 2 * with_cov)
    np.testing.assert_array_equal(mine, theirs)
    assert (ctrl.solves, ctrl.fallbacks, ctrl.faults) == (ref.solves, ref.fallbacks, 0)


@pytest.mark.parametrize("accel", [False, True])
def test_wrapper_and_plain_casadi_paths_give_the_same_commands(accel, monkeypatch):
    robot_cfg = QUADRUPED if accel else PAPER
    fast = _controller(accel)
    monkeypatch.setattr(mpc_module, "_extension_solver", mpc_module._WrapperSolver)
    plain = _controller(accel)
    plain._evaluate._eval = None  # a casadi without the buffer interface
    assert isinstance(plain._qp, mpc_module._WrapperSolver) and not isinstance(fast._qp, mpc_module._WrapperSolver)
    mine, theirs = _compare_closed_loop(fast, plain, robot_cfg, with_cov=True, seed=11)
    np.testing.assert_array_equal(mine, theirs)


def test_impact_node_is_the_nearest_node():
    ctrl = _controller(False)
    nt = ctrl.node_times
    mids = (nt[1:] + nt[:-1]) / 2  # ties go to the earlier node, as argmin does
    times = np.concatenate([nt, mids, np.nextafter(mids, 0), np.nextafter(mids, 1), [-1.0, 0.0, 5.0, 2e3, 1e17],
                            np.random.default_rng(0).uniform(-0.1, 1.0, 500)])
    for t in times:
        assert ctrl.impact_node(t) == int(np.argmin(np.abs(nt - t))) + 1, t
    assert ctrl.impact_node(np.nan) == ctrl.impact_node(np.inf) == ctrl.n_stages


def test_rotated_identity_weight_rounds_to_the_identity_key():
    # the controller skips forming the rotated covariance-free weight when its key is current
    for h in np.random.default_rng(1).uniform(-np.pi, np.pi, 2000):
        c, s = np.cos(h), np.sin(h)
        rot = np.array([[c, s], [-s, c]])
        assert (3, *np.round((rot @ np.eye(2) @ rot.T).ravel(), 12)) == (3, 1.0, 0.0, 0.0, 1.0)


# -- bad inputs ---------------------------------------------------------------------------
STATE_FAULTS = [("target", np.nan), ("target", np.inf), ("time_to_go", np.nan), ("time_to_go", np.inf),
                ("position", np.nan), ("position", -np.inf), ("velocity", np.nan), ("velocity", np.inf),
                ("pending", np.nan)]


def _fields(robot: Robot, target, t_go: float) -> dict:
    return dict(position=robot.position.copy(), velocity=robot.velocity.copy(), pending=robot.preview_velocities(),
                target=np.array(target, dtype=float).reshape(1, 2), time_to_go=np.array([t_go]))


def _spoil(fields: dict, field: str, value: float) -> None:
    if field == "time_to_go":
        fields[field][0] = value
    elif field == "pending":
        fields[field][-1, 0, 1] = value
    else:
        fields[field][0, 1] = value


def _check_limits(u: np.ndarray, fields: dict, last_u: np.ndarray, robot_cfg: RobotConfig) -> None:
    assert np.isfinite(u).all()
    assert np.linalg.norm(u[0]) <= robot_cfg.max_speed * (1 + 1e-12)
    v_ref = fields["pending"][-1, 0] if fields["pending"].shape[0] else fields["velocity"][0]
    if not np.isfinite(v_ref).all():
        v_ref = last_u
    assert np.linalg.norm(u[0] - v_ref) <= robot_cfg.max_dv * (1 + 1e-12)


FAULT_CASES = [(accel, field, value) for accel in (False, True) for field, value in STATE_FAULTS
               if accel or field != "pending"]  # the paper robot has no pending commands


@pytest.mark.parametrize(("accel", "field", "value"), FAULT_CASES)
@pytest.mark.parametrize("bad_tick", [0, 30])
def test_bad_state_input_falls_back_and_recovers(accel, field, value, bad_tick):
    robot_cfg = QUADRUPED if accel else PAPER
    ctrl = _controller(accel)
    robot = Robot(robot_cfg, np.zeros((1, 2)))
    target, t_go = np.array([0.6, -0.2]), 0.75
    ctrl.reset(1)
    last_u = np.zeros(2)
    ticks = int(round(t_go / robot_cfg.dt))
    for k in range(ticks):
        fields = _fields(robot, target, t_go - k * robot_cfg.dt)
        if k == bad_tick:
            _spoil(fields, field, value)
            solves = ctrl.solves
        u = ctrl.command(ControlInput(has_target=np.array([True]), **fields))
        _check_limits(u, fields, last_u, robot_cfg)
        if k == bad_tick:
            assert ctrl.solves == solves and ctrl.faults == 1 and ctrl.fallbacks == 1
            assert np.isfinite(ctrl._x).all() and np.isfinite(ctrl._y).all()
            if bad_tick == 0:  # no plan yet: a safe stop (the base is at rest)
                np.testing.assert_array_equal(u, 0.0)
        last_u = u[0]
        robot.step(u)
    assert ctrl.faults == 1 and ctrl.fallbacks == 1  # every later solve converged
    assert np.linalg.norm(robot.position[0] - target) < 0.005  # and the catch still lands


def test_bad_input_without_plan_decelerates_by_one_step():
    ctrl = _controller(True)
    ctrl.reset(1)
    v = np.array([[1.0, 0.5]])
    fields = dict(position=np.zeros((1, 2)), velocity=v, pending=np.repeat(v[None], QUADRUPED.delay_ticks, 0),
                  target=np.array([[np.nan, 0.0]]), time_to_go=np.array([0.5]))
    u = ctrl.command(ControlInput(has_target=np.array([True]), **fields))
    np.testing.assert_allclose(u[0], v[0] * (1 - QUADRUPED.max_dv / np.linalg.norm(v)), rtol=1e-12)
    assert ctrl.fallbacks == 1 and ctrl.solves == 0


def _spoiled_covariance(kind: str, cov: np.ndarray) -> np.ndarray:
    s2 = MPCConfig().cov_scale ** 2
    return {
        "nan": np.where([[True, False], [False, False]], np.nan, cov),
        "inf": np.where([[False, True], [True, False]], np.inf, cov),
        "negative_definite": -s2 * np.eye(2),  # Sigma + s^2 I singular: inv raised LinAlgError
        "strongly_negative": -np.eye(2),  # an indefinite weight: a non-convex QP
        "indefinite": np.diag([0.01, -0.5]),
        "asymmetric": np.array([[0.01, 0.02], [-0.02, 0.01]]),
    }[kind]


@pytest.mark.parametrize("accel", [False, True])
@pytest.mark.parametrize("kind", ["nan", "inf", "negative_definite", "strongly_negative", "indefinite", "asymmetric"])
def test_invalid_covariance_is_planned_as_absent(accel, kind):
    robot_cfg = QUADRUPED if accel else PAPER
    spoiled, absent = _controller(accel), _controller(accel)
    robot = Robot(robot_cfg, np.array([[-0.4, 0.3]]))
    spoiled.reset(1)
    absent.reset(1)
    cov = np.diag([0.002, 0.03])
    bad_ticks = {0, 7, 8, 40}
    for k in range(60):
        fields = _fields(robot, [0.5, 0.2], 0.6 - k * robot_cfg.dt)
        bad = k in bad_ticks
        u = spoiled.command(ControlInput(has_target=np.array([True]), cov=(_spoiled_covariance(kind, cov) if bad
                                                                           else cov)[None], **fields))
        # the same tick without a covariance (where it is bad): the same command, bit for bit
        np.testing.assert_array_equal(u, absent.command(ControlInput(has_target=np.array([True]),
                                                                     cov=None if bad else cov[None], **fields)))
        _check_limits(u, fields, u[0], robot_cfg)
        robot.step(u)
    assert spoiled.faults == len(bad_ticks) and absent.faults == 0
    assert spoiled.fallbacks == absent.fallbacks == 0


def test_batch_trials_are_independent_under_a_fault():
    ctrl, clean = _controller(True), _controller(True)
    robot = Robot(QUADRUPED, np.array([[0.0, 0.0], [0.5, -0.5]]))
    ctrl.reset(2)
    clean.reset(2)
    for k in range(20):
        fields = dict(position=robot.position.copy(), velocity=robot.velocity.copy(),
                      pending=robot.preview_velocities(), target=np.array([[0.6, -0.2], [0.1, 0.4]]),
                      time_to_go=np.full(2, 0.5 - k * QUADRUPED.dt))
        u_clean = clean.command(ControlInput(has_target=np.array([True, False]), **fields))
        fields["target"][1] = np.nan  # the other trial's prediction breaks down
        u = ctrl.command(ControlInput(has_target=np.array([True, True]), **fields))
        np.testing.assert_array_equal(u[0], u_clean[0])
        assert np.isfinite(u).all()
        robot.step(u)
    assert ctrl.faults == 20 and ctrl.fallbacks == 20


# -- Ctrl-C -------------------------------------------------------------------------------
def test_ctrl_c_during_a_solve_raises_keyboard_interrupt():
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers run in the main thread only")
    # solves that never converge (no termination check): nearly all the time is inside OSQP
    ctrl = MPCController(MPCConfig(max_iter=10**5, check_termination=0), QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    ctrl.reset(1)
    inp = _inp(robot, np.array([0.5, 0.3]), 0.5)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    sent = []
    timer = threading.Timer(0.2, lambda: (sent.append(time.perf_counter()), os.kill(os.getpid(), signal.SIGINT)))
    try:
        start = time.perf_counter()
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            while time.perf_counter() - start < 2.0:  # a swallowed Ctrl-C lets this loop run on
                ctrl.command(inp)
        assert time.perf_counter() - sent[0] < 1.0
    finally:
        timer.cancel()
        timer.join()
        signal.signal(signal.SIGINT, previous)


@pytest.mark.parametrize("robot", [PAPER, QUADRUPED], ids=["paper", "quadruped"])
def test_a_trial_after_others_is_solved_as_by_a_fresh_controller(robot):
    """After reset the first solve starts from OSQP's set-up state, not from another trial's iterate."""
    rng = np.random.default_rng(7)

    def approach(ctrl, start, target, t_go):
        base = Robot(robot, start[None])
        ctrl.reset(1)
        out = []
        for k in range(40):
            inp = ControlInput(base.position, base.velocity, base.preview_velocities(), target[None],
                               np.array([t_go - k * robot.dt]), np.ones(1, dtype=bool))
            out.append(ctrl.command(inp))
            base.step(out[-1])
        return np.array(out)

    used = MPCController(MPCConfig(), robot)
    approach(used, rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2), 0.8)
    start, target = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
    np.testing.assert_array_equal(approach(used, start, target, 0.7),
                                  approach(MPCController(MPCConfig(), robot), start, target, 0.7))


def test_the_protocols_mpc_horizons():
    # the paper protocol plans 0.40 s ahead, the quadruped 0.73 s (it must see its braking)
    from oipp_ctrl.protocol import load_protocol
    from oipp_ctrl.registry import make_controller

    ends = {name: make_controller("mpc", RobotConfig(), load_protocol(name)).node_times[-1]
            for name in ("paper", "quadruped")}
    assert ends == pytest.approx({"paper": 48 / 120, "quadruped": 88 / 120})
