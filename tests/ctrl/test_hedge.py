"""Hedging MPC: limits on every step, commitment to the heavier of two modes, collapse onto the
point MPC, the scenario tree's structure, failures and bad inputs, configuration, the runtime."""

from __future__ import annotations

import copy

import numpy as np
import osqp
import pytest

from oipp_ctrl.hedge import HedgeConfig, HedgeController, fill_slots, sigma_points
from oipp_ctrl.interface import ControlInput
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.protocol import load_protocol
from oipp_ctrl.registry import CONTROLLERS, make_controller
from oipp_ctrl.robot import Robot, RobotConfig
from tests.ctrl.solver_proxy import SolverProxy

PAPER = RobotConfig()
QUADRUPED = RobotConfig(accel_limit=4.0, latency=0.03)
ROBOTS = pytest.mark.parametrize("robot_cfg", [PAPER, QUADRUPED], ids=["paper", "quadruped"])


def _inp(robot: Robot, target, t_go, cov=None, scenarios=None, weights=None) -> ControlInput:
    b = robot.position.shape[0]
    return ControlInput(robot.position.copy(), robot.velocity.copy(), robot.preview_velocities(),
                        np.broadcast_to(np.asarray(target, dtype=float), (b, 2)).copy(), np.full(b, float(t_go)),
                        np.ones(b, dtype=bool), cov, scenarios, weights)


def _drive(ctrl, robot_cfg: RobotConfig, start, t_go: float, inputs):
    """Closed loop from rest at ``start`` until the impact; ``inputs(k, robot)`` gives each tick's
    ``(target, cov, scenarios, weights)``. Returns the commands and the final position."""
    robot = Robot(robot_cfg, np.atleast_2d(np.asarray(start, dtype=float)))
    ctrl.reset(1)
    commands = []
    for k in range(int(round(t_go / robot_cfg.dt))):
        target, cov, scenarios, weights = inputs(k, robot)
        u = ctrl.command(_inp(robot, target, t_go - k * robot_cfg.dt, cov, scenarios, weights))
        commands.append(u[0].copy())
        robot.step(u)
    return np.array(commands), robot.position[0].copy()


def _check_steps(commands: np.ndarray, robot_cfg: RobotConfig) -> None:
    """Every command is finite, inside the speed norm and one acceleration step from the previous one
    (with the delay, the velocity the base has when a command applies is the previous command)."""
    assert np.isfinite(commands).all()
    assert np.all(np.linalg.norm(commands, axis=1) <= robot_cfg.max_speed * (1 + 1e-12))
    if robot_cfg.accel_limit is not None:
        dv = np.diff(np.vstack([np.zeros(2), commands]), axis=0)
        assert np.all(np.linalg.norm(dv, axis=1) <= robot_cfg.max_dv * (1 + 1e-9))


# -- limits ---------------------------------------------------------------------------------
@ROBOTS
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_speed_and_acceleration_limits_hold_on_every_step(robot_cfg, seed):
    """Closed loops with a moving target, a changing (sometimes broad, sometimes degenerate)
    covariance and, now and then, an explicit mixture: every command within the limits."""
    rng = np.random.default_rng(seed)
    ctrl = HedgeController(HedgeConfig(), robot_cfg)
    target = rng.uniform(-1.0, 1.0, 2)
    axes = rng.normal(size=(120, 2, 2)) * rng.uniform(0.0, 0.4, (120, 1, 1))
    covs = axes @ np.swapaxes(axes, -1, -2)
    covs[::7] = np.diag([0.09, 0.0])  # degenerate: a line

    def inputs(k, robot):
        point = target + rng.normal(0.0, 0.02, 2) * (120 - k) / 120
        if k % 11 == 5:  # a two-point mixture on either side of the point
            pts = point + np.array([[0.4, 0.1], [-0.4, -0.1]])
            return point, None, pts[None], np.array([[0.7, 0.3]])
        return point, covs[k][None], None, None

    commands, _ = _drive(ctrl, robot_cfg, rng.uniform(-1.0, 1.0, 2), rng.uniform(0.5, 1.0), inputs)
    _check_steps(commands, robot_cfg)
    assert ctrl.faults == 0 and ctrl.solves == commands.shape[0]
    assert np.abs(commands).max() > 0.1  # the base moved


# -- hedging: two modes ---------------------------------------------------------------------
@ROBOTS
def test_two_modes_hedge_commits_to_the_heavier_one_point_mpc_ends_between(robot_cfg):
    """Modes 0.8 m apart, weights 0.8 / 0.2, 0.5 s left from the base between them: only the heavy
    mode is within reach. The hedge ends inside its basket; the point MPC, fed the mixture's
    mean, ends at the mean, in the basket of neither."""
    heavy, light = np.array([0.3, 0.1]), np.array([-0.5, 0.1])
    weights = np.array([0.8, 0.2])
    modes = np.vstack([heavy, light])
    mean = weights @ modes
    t_go, radius = 0.5, 0.05

    def mixture(k, robot):
        return mean, None, modes[None], weights[None]

    _, hedge_end = _drive(HedgeController(HedgeConfig(), robot_cfg), robot_cfg, [0.0, 0.1], t_go, mixture)
    _, point_end = _drive(MPCController(MPCConfig(), robot_cfg), robot_cfg, [0.0, 0.1], t_go, mixture)
    assert np.linalg.norm(hedge_end - heavy) <= radius
    assert np.linalg.norm(point_end - mean) <= 0.01  # certainty equivalence: the mean
    for mode in modes:
        assert np.linalg.norm(point_end - mode) > 2 * radius
    along = (point_end - light) @ (heavy - light) / np.sum((heavy - light) ** 2)
    assert 0.0 < along < 1.0  # between the two


@ROBOTS
def test_without_clipping_the_huber_term_is_what_commits(robot_cfg):
    """Clipping the light mode onto the reachable disc already weakens its pull; without the clip,
    the Huber terminal (linear beyond its radius) still commits to the heavy mode, while a
    quadratic one (a radius beyond every miss) ends at the mixture's mean: certainty equivalence."""
    heavy, light = np.array([0.3, 0.1]), np.array([-0.5, 0.1])
    weights = np.array([0.8, 0.2])
    modes = np.vstack([heavy, light])
    mean = weights @ modes

    def mixture(k, robot):
        return mean, None, modes[None], weights[None]

    ends = {radius: _drive(HedgeController(HedgeConfig(huber_radius=radius, clip_target=False), robot_cfg),
                           robot_cfg, [0.0, 0.1], 0.5, mixture)[1] for radius in (0.05, 5.0)}
    assert np.linalg.norm(ends[0.05] - heavy) <= 0.05
    assert np.linalg.norm(ends[5.0] - mean) <= 0.01


# -- collapse onto the point MPC ------------------------------------------------------------
@ROBOTS
@pytest.mark.parametrize("cov", [None, 1e-12], ids=["none", "tiny"])
def test_without_spread_the_hedge_gives_the_point_mpc_command(robot_cfg, cov):
    """No covariance (or a vanishing one) and a Huber radius beyond every miss: the scenarios
    collapse and the QP is the point MPC's, so the commands agree to the solvers' tolerance
    (tight here, so the comparison is sharp; the inputs are the same for both every tick)."""
    tight = dict(eps_abs=1e-5, eps_rel=1e-5, max_iter=100000)
    hedge = HedgeController(HedgeConfig(huber_radius=5.0, **tight), robot_cfg)
    point = MPCController(MPCConfig(**tight), robot_cfg)
    robot = Robot(robot_cfg, np.array([[0.1, -0.3]]))
    hedge.reset(1)
    point.reset(1)
    target, t_go = np.array([0.6, 0.2]), 0.7
    cov_in = None if cov is None else (cov * np.eye(2))[None]
    diff = []
    for k in range(int(round(t_go / robot_cfg.dt))):
        moving = target + 0.05 * np.array([np.sin(0.1 * k), np.cos(0.07 * k)])  # a prediction that moves
        u_h = hedge.command(_inp(robot, moving, t_go - k * robot_cfg.dt, cov_in))
        u_p = point.command(_inp(robot, moving, t_go - k * robot_cfg.dt))
        diff.append(np.abs(u_h - u_p).max())
        robot.step(u_p)
    # m/s: at these tolerances the largest gap (the paper robot's arrival tick) is 5-8 mm/s, the
    # typical one 1e-5-1e-4 m/s; a QP that differed would give decimetres per second
    assert max(diff) < 0.02 and np.median(diff) < 1e-4
    assert hedge.fallbacks == point.fallbacks == 0 and hedge.faults == 0


# -- the scenario tree ----------------------------------------------------------------------
def _plan_positions(plan: np.ndarray, ctrl: HedgeController, p0: np.ndarray, v0: np.ndarray) -> np.ndarray:
    """Node positions ``(N, 2)`` of a stage-velocity plan under the accel-limited ramp of the model."""
    pos, prev, out = p0.copy(), v0.copy(), []
    for k, (u, m) in enumerate(zip(plan, ctrl.config.stage_ticks, strict=True)):
        pos = pos + ctrl.tau[k] * ((m + 1) / (2 * m) * u + (m - 1) / (2 * m) * prev)
        out.append(pos.copy())
        prev = u
    return np.array(out)


def test_scenarios_share_the_first_stages_then_each_reaches_its_own_point():
    """Non-anticipativity and recourse: with a broad covariance and time to spare, every scenario's
    plan has the same first K stage velocities and then ends at its own sigma point, while the
    most probable scenario's plan (the mean) ends at the prediction."""
    cfg = HedgeConfig()
    ctrl = HedgeController(cfg, QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    ctrl.reset(1)
    target, cov, t_go = np.array([0.3, 0.1]), np.array([[0.02, 0.005], [0.005, 0.01]]), 1.0
    ctrl.command(_inp(robot, target, t_go, cov[None]))
    plans = ctrl.scenario_plans(0)
    k_sh = cfg.shared_stages
    assert plans.shape == (5, ctrl.n_stages, 2)
    np.testing.assert_array_equal(plans[:, :k_sh], np.broadcast_to(plans[0, :k_sh], plans[:, :k_sh].shape))
    assert np.abs(plans[:, k_sh:] - plans[0, k_sh:]).max() > 0.1  # the continuations differ
    points, _ = sigma_points(target, cov, cfg)
    node = ctrl.impact_node(t_go - QUADRUPED.delay_ticks * QUADRUPED.dt)
    for plan, point in zip(plans, points, strict=True):
        end = _plan_positions(plan, ctrl, np.zeros(2), np.zeros(2))[node - 1]
        assert np.linalg.norm(end - point) < 0.01
    np.testing.assert_array_equal(ctrl.plan(0), plans[0])


@pytest.mark.parametrize(("start", "t_go", "sigma"), [([-0.7, 0.0], 0.8, 0.3), ([-0.5, 0.3], 1.0, 0.4),
                                                   ([0.3, 0.6], 0.9, 0.2)])
def test_a_broad_shrinking_covariance_commits_later_and_still_lands(start, t_go, sigma):
    """Under the acceleration limit, a broad covariance early (sigma points decimetres around the
    point, shrinking to nothing at the impact, as a filter's does) keeps the hedge's approach for
    later: at three quarters of the flight it is farther from the point than the point MPC, which
    is already closing in on the early estimate, and it still ends on the point."""
    def shrinking(k, robot):
        s = sigma * (1.0 - k * QUADRUPED.dt / t_go)
        return np.zeros(2), (s**2 * np.diag([1.0, 0.5]))[None], None, None

    ends, late = {}, {}
    controllers = {"hedge": HedgeController(HedgeConfig(), QUADRUPED), "point": MPCController(MPCConfig(), QUADRUPED)}
    for name, ctrl in controllers.items():
        robot = Robot(QUADRUPED, np.array([start], dtype=float))
        ctrl.reset(1)
        n = int(round(t_go / QUADRUPED.dt))
        for k in range(n):
            target, cov, _, _ = shrinking(k, robot)
            robot.step(ctrl.command(_inp(robot, target, t_go - k * QUADRUPED.dt, cov)))
            if k == 3 * n // 4:
                late[name] = np.linalg.norm(robot.position[0])
        ends[name] = np.linalg.norm(robot.position[0])
    assert late["hedge"] > late["point"] + 0.02
    assert ends["hedge"] < 0.01 and ends["point"] < 0.01


def test_sigma_points_match_the_covariance():
    cfg = HedgeConfig()
    mean, cov = np.array([1.0, -2.0]), np.array([[0.04, -0.012], [-0.012, 0.01]])
    points, weights = sigma_points(mean, cov, cfg)
    assert weights.sum() == pytest.approx(1.0) and weights[0] == pytest.approx(1 / 3)
    np.testing.assert_allclose(weights @ points, mean, atol=1e-12)
    spread = points - mean
    np.testing.assert_allclose((weights[:, None] * spread).T @ spread, cov, atol=1e-12)
    # the first pair lies along the major axis
    major = np.linalg.eigh(cov)[1][:, -1]
    assert abs(abs(spread[1] @ major) - np.linalg.norm(spread[1])) < 1e-12
    collapsed, _ = sigma_points(mean, None, cfg)
    np.testing.assert_array_equal(collapsed, np.tile(mean, (5, 1)))
    three, w3 = sigma_points(mean, cov, HedgeConfig(n_scenarios=3))
    assert three.shape == (3, 2)
    assert w3 @ np.sum((three - mean) ** 2, axis=1) == pytest.approx(np.linalg.eigvalsh(cov)[-1])


def test_a_short_mixture_fills_the_slots_without_changing_it():
    points, weights = np.array([[0.0, 1.0], [2.0, 3.0]]), np.array([0.75, 0.25])
    slots, split = fill_slots(points, weights, 5)
    np.testing.assert_array_equal(slots, points[[0, 1, 0, 1, 0]])
    np.testing.assert_allclose(split, [0.25, 0.125, 0.25, 0.125, 0.25])
    with pytest.raises(ValueError, match="n_scenarios >= 6"):
        fill_slots(np.zeros((6, 2)), np.full(6, 1 / 6), 5)
    ctrl = HedgeController(HedgeConfig(), PAPER)
    robot = Robot(PAPER, np.zeros((1, 2)))
    with pytest.raises(ValueError, match="n_scenarios >= 6"):
        ctrl.command(_inp(robot, [0.3, 0.0], 0.5, None, np.zeros((1, 6, 2)), np.full((1, 6), 1 / 6)))


# -- failures and bad inputs ----------------------------------------------------------------
@pytest.mark.parametrize("failure", ["max_iter", "nan"])
@pytest.mark.parametrize("has_plan", [False, True])
def test_solver_failure_gives_a_finite_safe_command_and_is_counted(failure, has_plan):
    ctrl = HedgeController(HedgeConfig(max_iter=1000, accept_max_iter=False), QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    ctrl.reset(1)
    target, cov = np.array([0.5, 0.3]), np.diag([0.04, 0.01])[None]
    if has_plan:
        robot.step(ctrl.command(_inp(robot, target, 0.6, cov)))
    plan, first_solver = ctrl.plan(0), ctrl._solver
    bad_x = np.full(ctrl.n_var, np.nan) if failure == "nan" else None
    status = osqp.SolverStatus.OSQP_MAX_ITER_REACHED if failure == "max_iter" else osqp.SolverStatus.OSQP_SOLVED
    ctrl._qp = SolverProxy(ctrl._qp, status=status, x=bad_x)
    v0 = robot.preview_velocities()[-1, 0]
    u = ctrl.command(_inp(robot, target, 0.6 - QUADRUPED.dt, cov))
    assert ctrl.fallbacks == 1
    assert np.isfinite(u).all() and np.linalg.norm(u) <= QUADRUPED.max_speed
    assert np.linalg.norm(u[0] - v0) <= QUADRUPED.max_dv * (1 + 1e-12)
    assert np.isfinite(ctrl._x).all() and np.isfinite(ctrl._y).all()
    if failure == "nan":
        assert ctrl._solver is not first_solver  # set up afresh: no non-finite iterate carried on
    if has_plan:  # the previous plan, shifted by one tick
        np.testing.assert_array_equal(ctrl.plan(0), np.vstack([plan[1:], plan[-1:]]))
        np.testing.assert_allclose(u[0], plan[1], atol=QUADRUPED.max_dv)
    robot.step(u)
    if isinstance(ctrl._qp, SolverProxy):
        ctrl._qp = ctrl._qp._qp
    u = ctrl.command(_inp(robot, target, 0.6 - 2 * QUADRUPED.dt, cov))  # the real solver again
    assert ctrl.fallbacks == 1 and np.isfinite(u).all()


def test_a_solve_stopped_at_the_iteration_limit_gives_its_iterate():
    """A solve at ``max_iter`` is the plan (counted inexact, no fallback), within the limits,
    and the base moves on the iterates."""
    assert HedgeConfig().accept_max_iter and HedgeConfig().max_iter == 100
    ctrl = HedgeController(HedgeConfig(max_iter=5, check_termination=1), QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    ctrl.reset(1)
    target, cov = np.array([0.7, -0.3]), np.diag([0.02, 0.005])[None]
    for k in range(30):
        v0 = robot.preview_velocities()[-1, 0]
        u = ctrl.command(_inp(robot, target, 0.9 - k * QUADRUPED.dt, cov))
        assert ctrl.last_info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED
        assert np.linalg.norm(u[0] - v0) <= QUADRUPED.max_dv * (1 + 1e-12)
        assert np.linalg.norm(u[0]) <= QUADRUPED.max_speed * (1 + 1e-12)
        np.testing.assert_array_equal(ctrl.plan(0), ctrl._scenario_plan(ctrl._x[0], 0))  # the iterate
        robot.step(u)
    assert (ctrl.inexact, ctrl.fallbacks, ctrl.solves) == (30, 0, 30)
    assert np.linalg.norm(robot.position[0] - target) < np.linalg.norm(target) - 0.05  # on its way to the point


def test_the_default_iteration_limit_still_ends_at_the_point():
    """With the default limit some solves stop there; each trial's next solve goes on from the
    iterate, and a static approach still ends at the point, with no fallback."""
    ctrl = HedgeController(HedgeConfig(), QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    ctrl.reset(1)
    target, cov, t_go = np.array([0.6, -0.2]), np.diag([1e-4, 4e-4])[None], 0.75
    for k in range(int(round(t_go / QUADRUPED.dt))):
        robot.step(ctrl.command(_inp(robot, target, t_go - k * QUADRUPED.dt, cov)))
    assert ctrl.inexact > 0 and ctrl.fallbacks == 0
    assert np.linalg.norm(robot.position[0] - target) < 0.03  # measured 17 mm (7 mm solved to the tolerance)


@pytest.mark.parametrize("field", ["target", "time_to_go", "position", "pending"])
def test_non_finite_state_is_a_counted_fault_with_a_safe_command(field):
    ctrl = HedgeController(HedgeConfig(), QUADRUPED)
    robot = Robot(QUADRUPED, np.zeros((1, 2)))
    ctrl.reset(1)
    target, cov, t_go = np.array([0.6, -0.2]), np.diag([1e-4, 4e-4])[None], 0.75
    for k in range(int(round(t_go / QUADRUPED.dt))):
        inp = _inp(robot, target, t_go - k * QUADRUPED.dt, cov)
        if k in (0, 30):
            arr = getattr(inp, field)
            arr.reshape(-1)[-1] = np.nan
        u = ctrl.command(inp)
        assert np.isfinite(u).all() and np.linalg.norm(u[0]) <= QUADRUPED.max_speed * (1 + 1e-12)
        if k == 0:
            np.testing.assert_array_equal(u, 0.0)  # no plan yet: a safe stop from rest
        robot.step(u)
    assert ctrl.faults == 2 and ctrl.fallbacks == 2
    assert np.linalg.norm(robot.position[0] - target) < 0.02  # and the catch still lands (14 mm)


@pytest.mark.parametrize("kind", ["cov_nan", "cov_indefinite", "mixture_nan", "mixture_negative_weight",
                                  "mixture_zero_weights"])
def test_invalid_covariance_or_mixture_is_a_fault_planned_as_absent(kind):
    spoiled, absent = HedgeController(HedgeConfig(), QUADRUPED), HedgeController(HedgeConfig(), QUADRUPED)
    robot = Robot(QUADRUPED, np.array([[-0.4, 0.3]]))
    spoiled.reset(1)
    absent.reset(1)
    target = np.array([0.5, 0.2])
    two = np.array([[[0.5, 0.2], [0.1, 0.1]]])
    bad = {
        "cov_nan": dict(cov=np.array([[[np.nan, 0.0], [0.0, 0.01]]])),
        "cov_indefinite": dict(cov=np.diag([0.01, -0.5])[None]),
        "mixture_nan": dict(scenarios=np.where([[[False, True], [False, False]]], np.nan, two),
                            weights=np.array([[0.5, 0.5]])),
        "mixture_negative_weight": dict(scenarios=two, weights=np.array([[1.5, -0.5]])),
        "mixture_zero_weights": dict(scenarios=two, weights=np.zeros((1, 2))),
    }[kind]
    for k in range(40):
        t_go = 0.6 - k * QUADRUPED.dt
        u = spoiled.command(_inp(robot, target, t_go, **bad))
        np.testing.assert_array_equal(u, absent.command(_inp(robot, target, t_go)))
        robot.step(u)
    assert spoiled.faults == 40 and absent.faults == 0 and spoiled.fallbacks == 0


@ROBOTS
def test_a_trial_after_others_is_solved_as_by_a_fresh_controller(robot_cfg):
    """After reset a trial's first solve starts from OSQP's set-up state: its commands do not
    depend on the trials solved before it (the offline loop and the online catcher agree)."""
    rng = np.random.default_rng(5)
    cov = np.diag([0.03, 0.01])[None]

    def approach(ctrl, start, target):
        return _drive(ctrl, robot_cfg, start, 0.5, lambda k, robot: (target, cov, None, None))[0]

    used = HedgeController(HedgeConfig(), robot_cfg)
    approach(used, rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2))
    start, target = rng.uniform(-1, 1, 2), rng.uniform(-1, 1, 2)
    np.testing.assert_array_equal(approach(used, start, target),
                                  approach(HedgeController(HedgeConfig(), robot_cfg), start, target))


# -- configuration --------------------------------------------------------------------------
def test_protocol_builds_the_hedge_from_its_section_on_top_of_mpc():
    assert "mpc-hedge" in CONTROLLERS
    for name in ("paper", "quadruped"):
        protocol = load_protocol(name)
        assert "mpc-hedge" in protocol
        ctrl = make_controller("mpc-hedge", RobotConfig(), protocol)
        assert isinstance(ctrl, HedgeController) and ctrl.name == "mpc-hedge"
    protocol = copy.deepcopy(load_protocol("quadruped"))
    protocol["mpc"]["coarse_stages"] = 10
    protocol["mpc-hedge"]["shared_stages"] = 3
    ctrl = make_controller("mpc-hedge", QUADRUPED, protocol)
    assert ctrl.n_stages == 18 and ctrl.config.shared_stages == 3


def test_unknown_keys_in_the_hedge_section_raise_naming_them():
    protocol = copy.deepcopy(load_protocol("quadruped"))
    protocol["mpc-hedge"]["shared_stage"] = 4
    protocol["mpc-hedge"]["huber"] = 0.1
    with pytest.raises(ValueError, match=r"\[mpc-hedge\].*\['huber', 'shared_stage'\]"):
        make_controller("mpc-hedge", QUADRUPED, protocol)


@pytest.mark.parametrize(("changes", "match"), [
    (dict(n_scenarios=4), "n_scenarios"),
    (dict(shared_stages=0), "shared_stages"),
    (dict(shared_stages=25), "shared_stages"),
    (dict(huber_radius=0.0), "huber_radius"),
    (dict(huber_radius=float("inf")), "huber_radius"),
    (dict(huber_sides=7), "huber_sides"),
    (dict(sigma_scale=1.0), "weight"),
    (dict(center_weight=1.5), "weight"),
    (dict(center_weight=0.0), "weight"),
    (dict(sigma_scale=1.4), "weight"),
    (dict(fine_stages=0), "fine_stages"),
])
def test_bad_config_raises(changes, match):
    with pytest.raises(ValueError, match=match):
        HedgeConfig(**changes)


# -- the online catcher ---------------------------------------------------------------------
@pytest.mark.parametrize("protocol_name", ["paper", "quadruped"])
def test_catcher_with_the_hedge_gives_the_offline_loop_commands(protocol_name):
    """EKF-physics (a native covariance) through the runtime catcher: the offline closed loop's
    predictions, and a base that ends where the offline loop puts it (the covariance moves the
    scenario points by its round-off, which can flip OSQP's iteration count, so the commands are
    compared by their outcome, as for the point MPC with round-off-equal predictions)."""
    from oipp_ctrl.runtime.catcher import Catcher
    from oipp_est.ekf import EKFConfig
    from oipp_est.world.builtin import generate
    from tests.ctrl.test_runtime import check_equal, limits_hold

    ds = generate(1, seed=3)
    throws = [ds[i] for i in (0, 9)]
    check_equal("ekf-physics", "mpc-hedge", protocol_name, throws, EKFConfig.preset("sim"), tol=None, point_tol=1e-9,
                miss_tol=5e-3)
    catcher = Catcher.from_names("ekf-physics", "mpc-hedge", protocol_name, ekf=EKFConfig.preset("sim"))
    catcher.reset(base_position=throws[0].p[-1, :2] + 0.5)
    cmds = [catcher.step(t, p) for t, p in zip(throws[0].t, throws[0].p, strict=True)]
    limits_hold(cmds, catcher.robot)
    assert catcher.events["controller_fault"] == 0 and any(np.linalg.norm(c.velocity) > 0 for c in cmds)
