"""Model-predictive catching controller: written once in casadi, solved as a QP by OSQP.

Model (the robot of :mod:`oipp_ctrl.robot`): S stages of lengths ``tau_k`` (a few one-tick
stages, then coarser ones, so a short QP still sees the braking distance), decision vector
``x = [u_0 .. u_{S-1}]`` (planned stage-end velocities, ``(2S,)``; positions are linear
in them and eliminated): ``p_{k+1} = p_k + tau_k u_k`` for the paper's robot (the velocity
jumps), and with an acceleration limit, where the velocity ramps tick by tick over a stage
of m ticks, the exact ``p_{k+1} = p_k + tau_k ((m+1)/(2m) u_k + (m-1)/(2m) u_{k-1})``.
With an actuation delay of d ticks the plan starts from the
state the pending commands will produce (``p_0 = p + dt * sum(pending)``, ``u_{-1}`` = the
last pending velocity, ``t_go`` reduced by ``d dt``), and the issued command is ``u_0``.

Cost, with the predicted impact point r and the predicted impact node n* (the node whose
time is nearest to ``t_go``, at least 1: the horizon shrinks with the predicted time to
impact and is capped at the last node) and W the covariance weight:

.. math::

    J = \\sum_{n<n^*} q_s \\|p_n - r\\|_W^2 + q_f \\|p_{n^*} - r\\|_W^2
        + \\rho_e \\sum_k \\|u_k\\|^2 + \\rho_s \\sum_k \\|u_k - u_{k-1}\\|^2
        + \\rho_v \\sum_{k \\ge n^*-1} \\|u_k\\|^2

The stage term makes the base go early and wait (its weight is 100 times smaller with an
acceleration limit: there a strong go-early term makes the optimum bang-bang on the polygons'
vertices, a degenerate QP on which OSQP's ADMM needs hundreds of iterations); the terminal term asks to be at r at the
predicted impact time; the last term asks to arrive slowly (so a late correction of the
prediction is still reachable), which with the acceleration limit makes the plan brake in
time. ``W = s^2 (Sigma + s^2 I)^{-1}`` down-weights directions the predictor is unsure of
(``use_cov``); W = I otherwise.

A target farther than the base can travel by the impact node (straight line, accelerating
at the limit from its current speed towards it, then at top speed) is moved onto that disc
before the solve (``clip_target``): the terminal term then asks for a reachable point, which
removed the failed solves (721 of 2240 unconverged without it in the oracle test of
``tests/ctrl/test_catching.py``, 0 with it).

Constraints: speed norm as the inscribed regular polygon (:func:`polygon_halfplanes`) on
every u_k; the acceleration limit as the same polygon on ``u_k - u_{k-1}`` scaled by the
stage length (k = 0 against the measured velocity, which itself is not constrained).

Planning frame: each tick the QP is posed in a frame centred on ``p_0`` whose x axis points
at the (clipped) target, so a vertex of each polygon lies on the straight line to the target
(and, with an even number of sides, on the braking direction): the straight approach keeps
the full speed and acceleration, and coarse 8-gons lose at most ``1 - cos(pi/8)`` = 7.6 % only
sideways. The constraint matrix stays constant (the frame turns the data, not the polygons);
``v0``, the target and W are turned in, the plan is turned back, and the warm start is turned
into the new frame. Measured (``benchmarks/bench_mpc.py``, back to back against 32/16-gons in
world axes): under the acceleration limit 45 instead of 80 ADMM iterations (median; p90 85
instead of 255) and 3.4x faster solves, 2.1x on the paper robot, with the same oracle
catches; the frame turns only while the target is farther than ``heading_min_distance``.

Everything is symbolic once (casadi SX): one casadi Function returns, from the weights, the
Hessian (upper triangle, fixed sparsity) and the gain G of the linear term ``q = G [p0, v0, r]``
(the cost is quadratic, so q is linear in the state); both are evaluated only when the impact
node or W changes, and per tick q is one small matrix product; the constraint matrix is
constant. The states are condensed out
(decision = the 2S stage velocities): tried and measured worse, a sparse form with node
positions (and velocity changes) as variables and the dynamics as equalities needed
1000+ ADMM iterations on the accel-limited QP. OSQP settings: step-size adaptation every
``adaptive_rho_interval`` iterations (fixed, not time-based, so results are reproducible),
no Ruiz scaling (measured: more iterations), tolerances 1e-3 on a cost scaled by 1/dt^2
(millimetre plans: 1 mm at the impact in the closed-loop tests). OSQP is set up once and per
tick only updated (``Px`` when the impact node or the
weight changes, ``q``, ``u``) and warm-started from each trial's previous solution.
The issued command is projected onto the acceleration and speed norms (the solver meets
the polygons only to its tolerance). On any status other than solved, the controller falls
back to its previous plan shifted by one tick (on the first tick, which has none, to the
unconverged iterate) and counts the fallback.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.robot import RobotConfig, polygon_halfplanes, saturate_norm


@dataclass(frozen=True)
class MPCConfig:
    """Horizon, weights and solver settings of the catching MPC."""

    fine_stages: int = 8
    """Stages of one tick each at the start of the horizon."""
    coarse_stages: int = 16
    """Stages of ``coarse_ticks`` ticks each after the fine ones."""
    coarse_ticks: int = 5
    """Length of a coarse stage, ticks (8 + 16 * 5 = 88 ticks = 0.73 s by default)."""
    n_sides: int = 8
    """Sides of the inscribed speed polygon; a vertex points at the target (sideways loss <= 1 - cos(pi/n))."""
    accel_sides: int = 8
    """Sides of the inscribed acceleration polygon; vertices on the approach and braking directions."""
    speed_margin: float = 1e-3
    """Relative shrink of the polygons so solver tolerance never crosses the norm, 1."""
    stage_weight: float = 1.0
    """q_s: distance to the target at each node before the impact, per tick, 1/m^2 (no accel limit)."""
    stage_weight_accel: float = 0.01
    """q_s with an acceleration limit, 1/m^2: a large go-early term there makes the plan bang-bang
    on the polygons' vertices and OSQP needs 200+ iterations (measured with world-axis 32/16-gons); 0.01 needs ~90."""
    terminal_weight: float = 100.0
    """q_f: distance to the target at the predicted impact node, 1/m^2."""
    effort_weight: float = 1e-5
    """rho_e: planned speed, s^2/m^2."""
    smooth_weight: float = 1e-6
    """rho_s: change of planned velocity between ticks, s^2/m^2."""
    arrival_weight: float = 1e-3
    """rho_v: planned speed from the tick before the predicted impact on, s^2/m^2."""
    heading_min_distance: float = 1e-3
    """The planning frame turns towards the target only while it is farther than this, m."""
    clip_target: bool = True
    """Move a target beyond the reachable disc onto it (the QP then stays well posed)."""
    clip_margin: float = 1.0
    """Share of the reachable distance the clipped target lies at, 1."""
    use_cov: bool = True
    """Weight the target by the prediction's covariance when it has one."""
    cov_scale: float = 0.05
    """s: standard deviation at which the covariance starts to down-weight a direction, m."""
    eps_abs: float = 1e-3
    """OSQP absolute tolerance."""
    eps_rel: float = 1e-3
    """OSQP relative tolerance."""
    max_iter: int = 1000
    """OSQP iteration limit; reaching it is a failure (counted fallback), which bounds the tick time."""
    scaling: int = 0
    """OSQP Ruiz scaling iterations (0: measured fewer fallbacks on the accel-limited QP)."""
    check_termination: int = 5
    """OSQP checks convergence every this many iterations."""
    rho: float = 0.1
    """OSQP initial ADMM step size."""
    sigma: float = 1e-6
    """OSQP primal regularisation."""
    alpha: float = 1.6
    """OSQP over-relaxation."""
    adaptive_rho_interval: int = 25
    """OSQP iterations between step-size adaptations (fixed, so results do not depend on timing)."""

    @property
    def stage_ticks(self) -> np.ndarray:
        """Length of each stage, ticks, ``(S,)``."""
        return np.array([1] * self.fine_stages + [self.coarse_ticks] * self.coarse_stages)

    def __post_init__(self) -> None:
        if self.fine_stages < 1 or self.coarse_stages < 0 or self.coarse_ticks < 1:
            raise ValueError(
                f"MPCConfig needs fine_stages >= 1, coarse_stages >= 0, coarse_ticks >= 1; got "
                f"{self.fine_stages}, {self.coarse_stages}, {self.coarse_ticks}"
            )
        if min(self.n_sides, self.accel_sides) < 3:
            raise ValueError(f"MPCConfig polygons need >= 3 sides, got {self.n_sides}, {self.accel_sides}")
        if not 0 <= self.speed_margin < 1:
            raise ValueError(f"MPCConfig.speed_margin must be in [0, 1), got {self.speed_margin}")


_SETUP_WEIGHT = np.array([[1.0, 0.5], [0.5, 1.0]])
"""Covariance weight used at setup: non-zero off-diagonal so OSQP keeps the full pattern."""


def _cov_weight(cov: np.ndarray | None, scale: float) -> np.ndarray:
    """Weight matrix ``s^2 (Sigma + s^2 I)^{-1}`` (2, 2), identity without a covariance."""
    if cov is None or not np.isfinite(cov).all():
        return np.eye(2)
    return scale**2 * np.linalg.inv(cov + scale**2 * np.eye(2))


class MPCController:
    """Shrinking-horizon QP catching controller (see the module docstring).

    Parameters
    ----------
    config : MPCConfig
        Stages, weights, solver settings.
    robot : RobotConfig
        Speed and acceleration limits, period and actuation delay.
    name : str
        Label used in reports.
    """

    def __init__(self, config: MPCConfig, robot: RobotConfig, name: str = "mpc") -> None:
        self.config = config
        self.robot = robot
        self.name = name
        self.fallbacks = 0
        """Solves that did not return 'solved' (the shifted previous plan was used)."""
        self.solves = 0
        """QP solves attempted."""
        self.tau = config.stage_ticks * robot.dt
        """Stage lengths, s, ``(S,)``."""
        self.node_times = np.cumsum(self.tau)
        """Time of the nodes p_1..p_S after the plan's start, s, ``(S,)``."""
        self._build()
        self.reset(1)

    @property
    def n_stages(self) -> int:
        """Number of stages S."""
        return int(self.tau.size)

    # -- construction (once) -------------------------------------------------------------
    def _build(self) -> None:
        cfg, rob, n = self.config, self.robot, self.n_stages
        self.n_var = 2 * n
        x = ca.SX.sym("x", self.n_var)
        u = ca.reshape(x, 2, n)  # (2, S) planned velocities
        p0 = ca.SX.sym("p0", 2)
        v0 = ca.SX.sym("v0", 2)
        target = ca.SX.sym("target", 2)
        w_pos = ca.SX.sym("w_pos", n)
        w_vel = ca.SX.sym("w_vel", n)
        wm = ca.SX.sym("W", 3)  # Wxx, Wxy, Wyy
        weight = ca.vertcat(ca.horzcat(wm[0], wm[1]), ca.horzcat(wm[1], wm[2]))
        self.has_accel = rob.accel_limit is not None
        ticks = cfg.stage_ticks
        cost = 0
        prev_u, pos = v0, p0
        for k in range(n):
            if self.has_accel:  # the velocity ramps tick by tick from u_{k-1} to u_k
                m = ticks[k]
                pos = pos + self.tau[k] * ((m + 1) / (2 * m) * u[:, k] + (m - 1) / (2 * m) * prev_u)
            else:  # the velocity jumps to u_k at the stage start
                pos = pos + self.tau[k] * u[:, k]
            e = pos - target
            cost += w_pos[k] * ca.mtimes([e.T, weight, e])
            cost += (cfg.effort_weight + w_vel[k]) * ca.sumsqr(u[:, k])
            cost += cfg.smooth_weight * ca.sumsqr(u[:, k] - prev_u)
            prev_u = u[:, k]
        cost = cost / rob.dt**2  # velocities enter as dt*u: O(1) curvature for OSQP's tolerances
        state = ca.vertcat(p0, v0, target)
        weights = ca.vertcat(w_pos, w_vel, wm)
        hess = ca.triu(ca.hessian(cost, x)[0])
        grad0 = ca.substitute(ca.gradient(cost, x), x, ca.DM.zeros(self.n_var))
        # the linear term is linear in the state: q = G(weights) @ [p0, v0, target]
        gain = ca.jacobian(grad0, state)
        self._matrices = ca.Function("qp_matrices", [weights], [hess, gain])

        normals, offset = polygon_halfplanes(cfg.n_sides, 1.0)
        self._normals = normals
        self._speed_bound = rob.max_speed * offset * (1 - cfg.speed_margin)
        rows = []
        for k in range(n):
            rows.append(ca.mtimes(ca.DM(normals), u[:, k]))
        if self.has_accel:
            acc_normals, acc_offset = polygon_halfplanes(cfg.accel_sides, 1.0)
            self._acc_normals = acc_normals
            for k in range(n):
                rows.append(ca.mtimes(ca.DM(acc_normals), u[:, k] - (u[:, k - 1] if k else 0)))
            self._accel_bound = np.concatenate(
                [rob.accel_limit * t * acc_offset * (1 - cfg.speed_margin) for t in self.tau]
            )
        g = ca.vertcat(*rows)
        jac = ca.Function("constraint_jacobian", [x], [ca.jacobian(g, x)])(ca.DM.zeros(self.n_var))
        self._A = _to_csc(jac)
        self.n_con = self._A.shape[0]

        lo, hi = [np.full(self._speed_bound.size * n, -np.inf)], [np.tile(self._speed_bound, n)]
        if self.has_accel:
            lo.append(np.full(self._accel_bound.size, -np.inf))
            hi.append(self._accel_bound)
        self._upper = np.concatenate(hi)  # the lower bounds (-inf) never change: set once here
        self._first_accel_rows = slice(self._speed_bound.size * n, self._speed_bound.size * n + cfg.accel_sides)
        hess0, _ = self._matrices(self._weights(n, _SETUP_WEIGHT))
        self._solver = osqp.OSQP()
        self._solver.setup(
            _to_csc(hess0), np.zeros(self.n_var), self._A, np.concatenate(lo), self._upper,
            verbose=False, eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
            polishing=False, warm_starting=True, check_termination=cfg.check_termination,
            scaling=cfg.scaling, rho=cfg.rho, sigma=cfg.sigma, alpha=cfg.alpha,
            adaptive_rho_interval=cfg.adaptive_rho_interval,
        )
        self._weights_key: tuple | None = None

    # -- per tick -------------------------------------------------------------------------
    def impact_node(self, time_to_go: float) -> int:
        """Node (1..S) whose time is nearest to ``time_to_go``; the last node when it is beyond."""
        if not np.isfinite(time_to_go):
            return self.n_stages
        return int(np.argmin(np.abs(self.node_times - time_to_go))) + 1

    def _weights(self, node: int, weight: np.ndarray) -> np.ndarray:
        """The cost's weight parameters (w_pos, w_vel, W) for an impact node and a 2x2 weight."""
        cfg, n = self.config, self.n_stages
        w_pos = np.zeros(n)
        stage = cfg.stage_weight_accel if self.has_accel else cfg.stage_weight
        w_pos[: node - 1] = stage * cfg.stage_ticks[: node - 1]
        w_pos[node - 1] = cfg.terminal_weight
        w_vel = np.zeros(n)
        w_vel[node - 1 :] = cfg.arrival_weight
        return np.concatenate([w_pos, w_vel, [weight[0, 0], weight[0, 1], weight[1, 1]]])

    def _upper_bounds(self, v0: np.ndarray) -> np.ndarray:
        """Constraint upper bounds; the first acceleration rows are relative to ``v0``."""
        if not self.has_accel:
            return self._upper
        hi = self._upper.copy()
        hi[self._first_accel_rows] += self._acc_normals @ v0
        return hi

    def _clip_target(self, p0: np.ndarray, v0: np.ndarray, target: np.ndarray, t: float) -> np.ndarray:
        """The target moved onto the disc the base can reach in ``t`` s, when it is beyond it."""
        if not self.config.clip_target:
            return target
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

    def reset(self, batch: int) -> None:
        """Forget the plans and warm starts; prepare for B trials."""
        self._x = np.zeros((batch, self.n_var))
        self._y = np.zeros((batch, self.n_con))
        self._has_plan = np.zeros(batch, dtype=bool)
        self._heading = np.zeros(batch)

    def _frame(self, b: int, offset: np.ndarray) -> np.ndarray:
        """Rotation (2, 2) from the world into trial b's planning frame (x towards the target)."""
        if np.linalg.norm(offset) > self.config.heading_min_distance:
            self._heading[b] = np.arctan2(offset[1], offset[0])
        c, s = np.cos(self._heading[b]), np.sin(self._heading[b])
        return np.array([[c, s], [-s, c]])

    def command(self, inp: ControlInput) -> np.ndarray:
        """Velocity commands ``(B, 2)`` m/s: u_0 of each trial's plan (zero without target)."""
        batch = inp.position.shape[0]
        d = inp.pending.shape[0]
        out = np.zeros((batch, 2))
        for b in np.flatnonzero(inp.has_target):
            p0 = inp.position[b] + self.robot.dt * inp.pending[:, b].sum(axis=0)
            v0 = inp.pending[-1, b] if d else inp.velocity[b]
            cov = None if inp.cov is None or not self.config.use_cov else inp.cov[b]
            node = self.impact_node(float(inp.time_to_go[b]) - d * self.robot.dt)
            target = self._clip_target(p0, v0, inp.target[b], self.node_times[node - 1])
            # plan in a frame whose x axis points at the target, with p0 at its origin
            rot = self._frame(b, target - p0)
            v0_f = rot @ v0
            weight = rot @ _cov_weight(cov, self.config.cov_scale) @ rot.T
            key = (node, *np.round(weight.ravel(), 12))
            if key != self._weights_key:  # the Hessian and the gain depend on the impact node and W only
                hess, gain = self._matrices(self._weights(node, weight))
                self._solver.update(Px=np.asarray(hess.nonzeros()))
                self._gain = np.asarray(gain.full())
                self._weights_key = key
            q = self._gain @ np.concatenate([np.zeros(2), v0_f, rot @ (target - p0)])
            self._solver.update(q=q, u=self._upper_bounds(v0_f))
            if self._has_plan[b]:
                self._solver.warm_start(x=(self._x[b].reshape(-1, 2) @ rot.T).ravel(), y=self._y[b])
            self.solves += 1
            res = self._solver.solve(raise_error=False)
            solved = res.info.status_val == osqp.SolverStatus.OSQP_SOLVED
            if not solved:
                self.fallbacks += 1
            if solved or (not self._has_plan[b] and np.isfinite(res.x).all()):
                # (without a previous plan to shift, take the unconverged iterate: projected below)
                self._x[b] = (res.x.reshape(-1, 2) @ rot).ravel()  # back to the world frame
                self._y[b] = res.y
                self._has_plan[b] = True
            elif self._has_plan[b]:
                self._x[b] = _shift_plan(self._x[b])
            else:
                continue
            # project away the solver's tolerance: inside the acceleration and speed norms
            out[b] = v0 + saturate_norm(self._x[b][:2] - v0, self.robot.max_dv)
        return saturate_norm(out, self.robot.max_speed)

    def plan(self, b: int = 0) -> np.ndarray:
        """Last planned stage velocities of trial b, ``(S, 2)`` m/s."""
        return self._x[b].reshape(self.n_stages, 2).copy()


def _shift_plan(x: np.ndarray) -> np.ndarray:
    """The plan one stage later: drop the first stage's velocity, repeat the last one."""
    u = x.reshape(-1, 2)
    return np.vstack([u[1:], u[-1:]]).ravel()


def _to_csc(m: ca.DM) -> sp.csc_matrix:
    """A casadi sparse matrix as scipy CSC with the same (structural) sparsity."""
    sparsity = m.sparsity()
    return sp.csc_matrix(
        (np.asarray(m.nonzeros(), dtype=float), np.asarray(sparsity.row()), np.asarray(sparsity.colind())),
        shape=m.shape,
    )
