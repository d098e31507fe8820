"""Hedging catching MPC: one plan per scenario of the predicted impact, sharing the first stages.

The point MPC (:mod:`oipp_ctrl.mpc`) plans for the latest estimate of the impact point and
commits to it; early estimates are wrong by decimetres. This controller plans under the
predicted distribution instead, as a multi-stage (scenario-tree) QP.

Scenarios: S impact points ``r_s`` with weights ``w_s`` (summing to 1), drawn deterministically
from the prediction. From a covariance ``Sigma = sum_i lambda_i e_i e_i^T`` (eigenvalues
descending) and the predicted point ``m``: the mean and the sigma points
``m +- c sqrt(lambda_i) e_i`` along the major axis (S = 3) or both axes (S = 5); the
centre keeps ``w_0`` and the others share ``1 - w_0`` equally. By default
``w_0 = 1 - (S - 1) / (2 c^2)``, which matches the covariance (``sum_s w_s (r_s - m)(r_s - m)^T
= Sigma``); ``c = sqrt(3)`` also matches a Gaussian's fourth moment along each axis (the
unscented transform in two dimensions). Without a (valid) covariance every scenario is the
point ``m``. An explicit mixture (``ControlInput.scenarios`` and ``scenario_weights``) replaces
the sigma points; one with fewer points than the QP holds fills the slots by repeating its
points with their weights split among the copies (the same optimum).

Decision vector, in the planning frame of the point MPC (origin at the plan's start ``p_0``,
x axis towards the most probable scenario's clipped target: the mean for sigma points):

.. math::

    x = [u_0 .. u_{K-1},\\; u^1_K .. u^1_{N-1},\\; ..,\\; u^S_K .. u^S_{N-1},\\; \\lambda_1 .. \\lambda_S]

The first K = ``shared_stages`` stage velocities are common to all scenarios
(non-anticipativity: which scenario is true is learned only later), each scenario then has
its own continuation ``u^s``. The stage layout, the dynamics (velocity jump, or the
tick-by-tick ramp under an acceleration limit), the actuation-delay compensation and the
impact node n* are those of the point MPC. Cost, with ``p^s_n`` the positions of scenario s's
plan:

.. math::

    J = \\sum_s w_s \\Big[ \\sum_{n<n^*} q_s \\|p^s_n - r_s\\|^2
        + q_f H_M(p^s_{n^*} - r_s)
        + \\rho_e \\sum_k \\|u^s_k\\|^2 + \\rho_s \\sum_k \\|u^s_k - u^s_{k-1}\\|^2
        + \\rho_v \\sum_{k \\ge n^*-1} \\|u^s_k\\|^2 \\Big]

i.e. the point MPC's cost towards each scenario, weighted, with the terminal term made
robust: ``H_M(e) = ||e||^2`` for ``||e|| <= M`` and ``2 M ||e|| - M^2`` beyond (M =
``huber_radius``, about the basket radius). Minimising the expected *squared* miss aims at
the mean (certainty equivalence), which with two modes lies between them and catches
neither; beyond M the Huber cost grows only linearly, so a far mode pulls with a bounded force
and the plan commits to the heavier mode. As a QP, with non-negative slack variables
``lambda_s`` (m per scenario) carrying the linear part of the miss:

.. math::

    H_M(e) = \\min_{\\lambda \\ge 0} \\|e - dt\\, V \\lambda\\|^2 + 2 M\\, dt \\sum_j \\lambda_j

with V the m unit vertices of a regular polygon (``huber_sides``, one on the frame's x axis):
``dt V lambda`` is the linear part of the miss and ``sum lambda`` its polygon gauge, which
overestimates the norm by at most ``1 / cos(pi/m)``. The slacks are scaled by dt like the
velocities (O(1) curvature), and every constraint on them is a simple bound, so the constraint
matrix is constant and a miss inside M (all slacks at zero) is a non-degenerate vertex; the
norm as a maximum over half-planes (``t >= n_j^T (e - z)``) instead puts all m rows of a
scenario active on three variables there, on which OSQP's ADMM crawls.
The speed polygon holds on every stage velocity of every scenario's plan, the acceleration
polygon on every change (the first scenario stage against the last shared one).

With ``Sigma -> 0`` the scenarios collapse onto ``m``, every scenario plan is the same, and
with ``M`` beyond every terminal miss the QP is the point MPC's (identity weight): the same
command up to OSQP's tolerance (tested). The point MPC's covariance weight (``use_cov``) is not
used here: the covariance enters through the scenarios.

Every scenario's target is clipped to the disc the base can reach by the impact node, as the
point MPC clips its target (``clip_target``). The issued command is u_0, projected onto the
acceleration step and the speed norm as in the point MPC.

Solver: the QP is written once in casadi; one Function gives the Hessian, the gain G and the
constant c of the linear term ``q = G [p_0, v_0, r_1 .. r_S] + c`` from the weights (per-node
weights, a one-hot selector of the impact node, the scenario weights); the constraint matrix is
constant. OSQP is set up once; per tick ``q`` (and, under an acceleration limit, the first
acceleration bounds, which move with v_0) is updated, the Hessian only when the impact node or
the scenario weights change, and each trial warm-starts from its previous solution (turned into
the new frame), its first solve from OSQP's set-up state, as the point MPC does. Upper bounds
sent in an update are finite (OSQP's 1e30 for "none"): OSQP clamps infinite bounds at setup
only, and an infinite one in an update stalls its dual residual.

Faults and fallbacks follow the point MPC: a non-finite state, target or time to go is not
solved (the previous plan of the most probable scenario shifted by one tick, or a safe stop;
counted in ``faults`` and ``fallbacks``); an invalid covariance or mixture (non-finite, not
positive semi-definite, negative or zero weights) counts a fault and is planned as absent; a
solve stopped at the iteration limit gives its iterate, as the point MPC's does (``inexact``;
with ``accept_max_iter`` False it falls back like any other unconverged solve); a solve that
does not converge falls back to the shifted plan (the first tick of a trial to the unconverged
iterate, projected), a non-finite iterate sets OSQP up afresh; a Ctrl-C caught by
OSQP is re-raised. A mixture with more points than the QP holds raises ValueError.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.mpc import (
    MPCConfig,
    MPCController,
    _shift_plan,
    _to_csc,
    _valid_cov,
)
from oipp_ctrl.robot import RobotConfig, polygon_halfplanes

_OSQP_INFTY = 1e30
"""OSQP's infinity: an upper bound sent in a per-tick update must not be ``inf`` (OSQP clamps
only at setup, and an infinite bound in an update stalls its residuals)."""

_SCENARIO_COUNTS = (1, 3, 5)
"""Scenario counts the sigma points support: the mean, plus the major axis, plus both axes."""


@dataclass(frozen=True)
class HedgeConfig(MPCConfig):
    """The point MPC's horizon, weights and solver settings, and the scenario tree's."""

    n_scenarios: int = 5
    """S: scenario plans in the QP (sigma points: 1 mean only, 3 the major axis, 5 both axes);
    an explicit mixture may have at most S points."""
    sigma_scale: float = math.sqrt(3.0)
    """c: sigma points at ``m +- c sqrt(lambda_i) e_i``, 1."""
    center_weight: float | None = None
    """w_0 of the mean, in (0, 1); None: ``1 - (S - 1) / (2 c^2)``, which matches the covariance."""
    shared_stages: int = 8
    """K: leading stages whose velocity all scenarios share (8 = the fine stages, 67 ms)."""
    huber_radius: float = 0.05
    """M: the terminal miss is penalised quadratically up to this distance, linearly beyond, m."""
    huber_sides: int = 8
    """Vertices of the polygon whose gauge stands in for the norm in the Huber term's linear part
    (even, so the gauge is symmetric, a norm)."""
    max_iter: int = 100
    """OSQP iteration limit, which bounds the tick time (about 40 us per ADMM iteration on the
    quadruped's scenario QP, five plans in one): about half of its solves stop here; each
    trial's next solve goes on from the iterate, so the plan keeps converging from tick to tick."""
    accept_max_iter: bool = True
    """Use the last iterate of a solve stopped at ``max_iter`` (counted in ``inexact``): the same
    catches as solving to the tolerance with a limit of 1000, within the binomial noise;
    False: such a solve falls back to the shifted plan."""

    def __post_init__(self) -> None:
        super().__post_init__()
        n = self.fine_stages + self.coarse_stages
        if self.n_scenarios not in _SCENARIO_COUNTS:
            raise ValueError(f"HedgeConfig.n_scenarios must be one of {_SCENARIO_COUNTS}, got {self.n_scenarios}")
        if not 1 <= self.shared_stages <= n:
            raise ValueError(f"HedgeConfig.shared_stages must be in [1, {n}] (the stages), got {self.shared_stages}")
        if not (math.isfinite(self.huber_radius) and self.huber_radius > 0):
            raise ValueError(f"HedgeConfig.huber_radius must be finite and > 0, got {self.huber_radius}")
        if self.huber_sides < 4 or self.huber_sides % 2:
            raise ValueError(f"HedgeConfig.huber_sides must be even and >= 4, got {self.huber_sides}")
        if not (math.isfinite(self.sigma_scale) and self.sigma_scale > 0):
            raise ValueError(f"HedgeConfig.sigma_scale must be finite and > 0, got {self.sigma_scale}")
        w0 = self.mean_weight
        if self.n_scenarios > 1 and not 0 < w0 < 1:
            # a scenario of weight zero leaves its plan without a cost: a degenerate QP
            raise ValueError(f"HedgeConfig: the mean's weight {w0} is outside (0, 1) (center_weight "
                             f"{self.center_weight}, sigma_scale {self.sigma_scale}, n_scenarios {self.n_scenarios}; "
                             f"moment matching needs sigma_scale > sqrt((S - 1) / 2))")

    @property
    def mean_weight(self) -> float:
        """w_0: the weight of the mean among the sigma points."""
        if self.n_scenarios == 1:
            return 1.0
        if self.center_weight is not None:
            return float(self.center_weight)
        return 1.0 - (self.n_scenarios - 1) / (2.0 * self.sigma_scale**2)


def sigma_points(mean: np.ndarray, cov: np.ndarray | None, config: HedgeConfig) -> tuple[np.ndarray, np.ndarray]:
    """The deterministic scenarios of a predicted point and its covariance.

    Parameters
    ----------
    mean : (2,) float
        Predicted impact point, m.
    cov : (2, 2) float or None
        Its covariance, m^2; None (or invalid): every scenario is the mean.
    config : HedgeConfig

    Returns
    -------
    points : (S, 2) float
        The mean, then ``+-`` along the major axis, then ``+-`` along the minor axis.
    weights : (S,) float
        Summing to 1.
    """
    s = config.n_scenarios
    w0 = config.mean_weight
    weights = np.full(s, (1.0 - w0) / max(s - 1, 1))
    weights[0] = w0
    points = np.tile(np.asarray(mean, dtype=float), (s, 1))
    if s == 1 or cov is None or not _valid_cov(cov):
        return points, weights
    (a, b), (_, d) = np.asarray(cov, dtype=float).tolist()
    mid, rad = 0.5 * (a + d), math.hypot(0.5 * (a - d), b)
    angle = 0.5 * math.atan2(2.0 * b, a - d)  # of the major axis
    axes = ((math.cos(angle), math.sin(angle)), (-math.sin(angle), math.cos(angle)))
    for i, lam in enumerate((mid + rad, mid - rad)[: (s - 1) // 2]):
        step = config.sigma_scale * math.sqrt(max(lam, 0.0))
        ex, ey = axes[i]
        points[1 + 2 * i] += (step * ex, step * ey)
        points[2 + 2 * i] -= (step * ex, step * ey)
    return points, weights


def fill_slots(points: np.ndarray, weights: np.ndarray, slots: int) -> tuple[np.ndarray, np.ndarray]:
    """A mixture of ``k <= slots`` points spread over ``slots`` scenarios: its points repeated in
    turn, each one's weight split equally among its copies (the QP's optimum is unchanged)."""
    k = points.shape[0]
    if k > slots:
        raise ValueError(f"a mixture of {k} points needs n_scenarios >= {k}; the QP holds {slots}")
    owner = np.arange(slots) % k
    copies = np.bincount(owner, minlength=k)
    return points[owner], weights[owner] / copies[owner]


class HedgeController(MPCController):
    """Scenario-tree catching MPC (see the module docstring).

    Parameters
    ----------
    config : HedgeConfig
        The point MPC's stages, weights and solver settings, and the scenario tree's.
    robot : RobotConfig
        Speed and acceleration limits, period and actuation delay.
    name : str
        Label used in reports.
    """

    config: HedgeConfig

    def __init__(self, config: HedgeConfig, robot: RobotConfig, name: str = "mpc-hedge") -> None:
        super().__init__(config, robot, name)

    # -- construction (once) -------------------------------------------------------------
    def _build(self) -> None:
        cfg, rob, n = self.config, self.robot, self.n_stages
        n_s, k_sh, m_h = cfg.n_scenarios, cfg.shared_stages, cfg.huber_sides
        self.n_slots = n_s
        n_rest = n - k_sh
        self._n_pairs = k_sh + n_s * n_rest  # the stage velocities (2-vectors) in x
        self.n_var = 2 * self._n_pairs + n_s * m_h
        x = ca.SX.sym("x", self.n_var)
        shared = ca.reshape(x[: 2 * k_sh], 2, k_sh)
        rest_at = 2 * k_sh
        lam_at = rest_at + 2 * n_s * n_rest
        p0 = ca.SX.sym("p0", 2)
        v0 = ca.SX.sym("v0", 2)
        targets = ca.SX.sym("targets", 2, n_s)
        w_pos = ca.SX.sym("w_pos", n)
        w_vel = ca.SX.sym("w_vel", n)
        sel = ca.SX.sym("sel", n)  # one-hot: the impact node
        w_scn = ca.SX.sym("w_scn", n_s)
        self.has_accel = rob.accel_limit is not None
        ticks, dt = cfg.stage_ticks, rob.dt
        angles = 2 * np.pi * np.arange(m_h) / m_h
        self._huber_vertices = np.column_stack([np.cos(angles), np.sin(angles)])  # one on the frame's x axis
        vertices = ca.DM(self._huber_vertices.T)  # (2, m)
        cost = 0
        plans = []
        for s in range(n_s):
            rest = ca.reshape(x[rest_at + 2 * s * n_rest: rest_at + 2 * (s + 1) * n_rest], 2, n_rest)
            u = ca.horzcat(shared, rest)
            plans.append(u)
            r = targets[:, s]
            prev_u, pos, miss = v0, p0, 0
            for k in range(n):
                if self.has_accel:
                    m = ticks[k]
                    pos = pos + self.tau[k] * ((m + 1) / (2 * m) * u[:, k] + (m - 1) / (2 * m) * prev_u)
                else:
                    pos = pos + self.tau[k] * u[:, k]
                e = pos - r
                cost += w_scn[s] * w_pos[k] * ca.sumsqr(e)
                cost += w_scn[s] * (cfg.effort_weight + w_vel[k]) * ca.sumsqr(u[:, k])
                cost += w_scn[s] * cfg.smooth_weight * ca.sumsqr(u[:, k] - prev_u)
                miss = miss + sel[k] * e
                prev_u = u[:, k]
            lam = x[lam_at + m_h * s: lam_at + m_h * (s + 1)]
            # H_M(miss) = min ||miss - w||^2 + 2 M |w|_P, w = dt V lam, lam >= 0 (scaled like the velocities)
            linear = dt * ca.mtimes(vertices, lam)
            huber = ca.sumsqr(miss - linear) + 2 * cfg.huber_radius * dt * ca.sum1(lam)
            cost += w_scn[s] * cfg.terminal_weight * huber
        cost = cost / dt**2
        state = ca.vertcat(p0, v0, ca.vec(targets))
        weights = ca.vertcat(w_pos, w_vel, sel, w_scn)
        hess = ca.triu(ca.hessian(cost, x)[0])
        grad0 = ca.substitute(ca.gradient(cost, x), x, ca.DM.zeros(self.n_var))
        gain = ca.jacobian(grad0, state)
        const = ca.substitute(grad0, state, ca.DM.zeros(state.shape[0]))
        self._matrices = ca.Function("hedge_qp_matrices", [weights], [hess, gain, const])

        normals, offset = polygon_halfplanes(cfg.n_sides, 1.0)
        self._normals = normals
        self._speed_bound = rob.max_speed * offset * (1 - cfg.speed_margin)
        # stage velocities once each: the shared ones, then every scenario's continuation
        stages = [(shared[:, k], self.tau[k], shared[:, k - 1] if k else None) for k in range(k_sh)]
        for u in plans:
            stages += [(u[:, k], self.tau[k], u[:, k - 1]) for k in range(k_sh, n)]
        rows = [ca.mtimes(ca.DM(normals), uk) for uk, _, _ in stages]
        n_speed = len(stages) * normals.shape[0]
        lo, hi = [np.full(n_speed, -np.inf)], [np.tile(self._speed_bound, len(stages))]
        self._first_accel_rows = slice(0, 0)
        if self.has_accel:
            acc_normals, acc_offset = polygon_halfplanes(cfg.accel_sides, 1.0)
            self._acc_normals = acc_normals
            for uk, _, before in stages:
                rows.append(ca.mtimes(ca.DM(acc_normals), uk - (before if before is not None else 0)))
            bound = np.concatenate([rob.accel_limit * tau * acc_offset * (1 - cfg.speed_margin)
                                    for _, tau, _ in stages])
            lo.append(np.full(bound.size, -np.inf))
            hi.append(bound)
            self._first_accel_rows = slice(n_speed, n_speed + cfg.accel_sides)
        rows.append(x[lam_at:])  # lam >= 0
        lo.append(np.zeros(n_s * m_h))
        hi.append(np.full(n_s * m_h, _OSQP_INFTY))
        g = ca.vertcat(*rows)
        jac = ca.Function("hedge_constraint_jacobian", [x], [ca.jacobian(g, x)])(ca.DM.zeros(self.n_var))
        self._A = _to_csc(jac)
        self._lower = np.concatenate(lo)
        self._upper = np.concatenate(hi)
        self.n_con = self._upper.size
        self._hi = self._upper.copy()
        self._hi_first = self._hi[self._first_accel_rows]
        self._upper_first = self._upper[self._first_accel_rows]
        # set up with every weight and node selector non-zero: the full sparsity, no cancelled entries
        self._P_setup = _to_csc(self._matrices(np.ones(weights.shape[0]))[0])
        self._state = np.zeros(4 + 2 * n_s)  # [p0, v0, r_1 .. r_S] in the planning frame (p0 its origin)
        self._state_v0 = self._state[2:4]
        self._state_targets = self._state[4:].reshape(n_s, 2)
        self._rot = np.eye(2)
        self._warm = np.zeros(self.n_var)
        self._node_weights = [None] + [self._node_params(node) for node in range(1, n + 1)]
        self._setup_solver()

    def _node_params(self, node: int) -> np.ndarray:
        """The per-node weight parameters (w_pos, w_vel, sel) for an impact node (terminal in the Huber term)."""
        cfg, n = self.config, self.n_stages
        w_pos = np.zeros(n)
        stage = cfg.stage_weight_accel if self.has_accel else cfg.stage_weight
        w_pos[: node - 1] = stage * cfg.stage_ticks[: node - 1]
        w_vel = np.zeros(n)
        w_vel[node - 1:] = cfg.arrival_weight
        sel = np.zeros(n)
        sel[node - 1] = 1.0
        return np.concatenate([w_pos, w_vel, sel])

    def _load(self, node: int, weights: np.ndarray, key: tuple) -> None:
        """Give OSQP the Hessian for an impact node and scenario weights; keep the linear term's gain."""
        hess, gain, const = self._matrices(np.concatenate([self._node_weights[node], weights]))
        self._qp.update_data_mat(np.asarray(hess.nonzeros(), dtype=float), None, None, None)
        self._gain = np.asarray(gain.full())
        self._const = np.asarray(const.full()).ravel()
        self._weights_key = key

    def reset(self, batch: int) -> None:
        """Forget the plans and warm starts; prepare for B trials."""
        self._x = np.zeros((batch, self.n_var))
        self._y = np.zeros((batch, self.n_con))
        self._plans = np.zeros((batch, self.n_stages, 2))
        self._has_plan = [False] * batch
        self._cos_sin = [(1.0, 0.0)] * batch
        self._last_u = [(0.0, 0.0)] * batch
        self._last_solved = -1

    # -- per tick -------------------------------------------------------------------------
    def _scenarios(self, inp: ControlInput, b: int, target: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """World scenario points ``(S, 2)``, weights ``(S,)`` and the slot of the most probable one."""
        cfg = self.config
        if inp.scenarios is not None:
            points = np.asarray(inp.scenarios[b], dtype=float).reshape(-1, 2)
            if inp.scenario_weights is None:
                weights = np.full(points.shape[0], 1.0 / max(points.shape[0], 1))
            else:
                weights = np.asarray(inp.scenario_weights[b], dtype=float).reshape(-1)
            if weights.shape[0] != points.shape[0]:
                raise ValueError(f"scenario_weights has {weights.shape[0]} entries for {points.shape[0]} scenarios")
            if points.shape[0] > cfg.n_scenarios:
                raise ValueError(f"a mixture of {points.shape[0]} points needs n_scenarios >= {points.shape[0]}; "
                                 f"the QP holds {cfg.n_scenarios}")
            total = float(weights.sum()) if weights.size else 0.0
            if (weights.size and math.isfinite(total) and total > 0 and bool(np.isfinite(points).all())
                    and bool((weights >= 0).all())):
                keep = weights > 0
                points, weights = fill_slots(points[keep], weights[keep] / total, cfg.n_scenarios)
                return points, weights, int(np.argmax(weights))
            self.faults += 1  # an invalid mixture: planned from the covariance or the point
        cov = None
        if inp.cov is not None:
            cov = inp.cov[b]
            if not _valid_cov(cov):
                self.faults += 1
                cov = None
        points, weights = sigma_points(target, cov, cfg)
        return points, weights, 0

    def _trial(self, inp: ControlInput, b: int, d: int) -> tuple[float, float]:
        """Command of trial b: from a solve, or from the fallback on a bad input or failed solve."""
        cfg, rob = self.config, self.robot
        dt = rob.dt
        fallback, start = self._start(inp, b, d)
        if fallback is not None:
            return fallback
        px, py, tx, ty, sx, sy, v0, v0x, v0y, t_go = start
        points, weights, main = self._scenarios(inp, b, np.array((tx, ty)))
        p0 = np.array((px + dt * sx, py + dt * sy))
        node = self.impact_node(t_go - d * dt)
        offsets = points - p0
        if cfg.clip_target:
            for s in range(offsets.shape[0]):
                dist = math.sqrt(offsets[s].dot(offsets[s]))
                if dist != 0.0:
                    reach = self._reach(node, v0, offsets[s], dist)
                    if not dist <= reach:
                        offsets[s] *= reach / dist
        ox, oy = offsets[main].tolist()
        if math.sqrt(ox * ox + oy * oy) > cfg.heading_min_distance:
            heading = np.arctan2(oy, ox)
            self._cos_sin[b] = (float(np.cos(heading)), float(np.sin(heading)))
        c, s_ = self._cos_sin[b]
        rot = self._rot
        rot[0, 0], rot[0, 1], rot[1, 0], rot[1, 1] = c, s_, -s_, c
        v0_f = np.matmul(rot, v0, out=self._state_v0)
        np.matmul(offsets, rot.T, out=self._state_targets)
        key = (node, *weights.tolist())
        if key != self._weights_key:
            self._load(node, weights, key)
        qp = self._qp
        if self.has_accel:  # the first acceleration rows are relative to v0
            np.add(self._upper_first, self._acc_normals @ v0_f, out=self._hi_first)
            qp.update_data_vec(self._gain @ self._state + self._const, None, self._hi)
        else:  # constant bounds, given at setup
            qp.update_data_vec(self._gain @ self._state + self._const, None, None)
        has_plan = self._has_plan[b]
        if has_plan:
            warm = self._warm
            warm[:] = self._x[b]
            pairs = warm[: 2 * self._n_pairs].reshape(-1, 2)
            pairs[:] = pairs @ rot.T
            qp.warm_start(warm, None if self._last_solved == b else self._y[b])
        elif self._dirty:
            qp.warm_start(self._cold_x, self._cold_y)
            qp.update_rho(cfg.rho)
        x, y, finite, solved = self._solve()
        if solved or (finite and not has_plan):
            world = np.array(x, dtype=float)
            pairs = world[: 2 * self._n_pairs].reshape(-1, 2)
            pairs[:] = pairs @ rot  # back to the world frame
            self._x[b] = world
            self._y[b] = y
            self._plans[b] = self._scenario_plan(world, main)
            self._last_solved = b
            self._has_plan[b] = True
        elif has_plan:
            self._plans[b] = _shift_plan(self._plans[b]).reshape(-1, 2)
        else:
            return self._project(0.0, 0.0, v0x, v0y)
        ux, uy = self._plans[b, 0].tolist()
        return self._project(ux, uy, v0x, v0y)

    def _scenario_plan(self, x: np.ndarray, slot: int) -> np.ndarray:
        """Stage velocities ``(N, 2)`` of one scenario's plan in a decision vector: shared, then its own."""
        k_sh, n = self.config.shared_stages, self.n_stages
        n_rest = n - k_sh
        start = 2 * k_sh + 2 * slot * n_rest
        return np.concatenate([x[: 2 * k_sh], x[start: start + 2 * n_rest]]).reshape(n, 2)

    def _fallback(self, b: int, v0x: float, v0y: float) -> tuple[float, float]:
        """Command without a solve: the most probable scenario's plan shifted by one tick, or a safe stop."""
        self.fallbacks += 1
        if not self._has_plan[b]:
            return self._project(0.0, 0.0, v0x, v0y)
        self._plans[b] = _shift_plan(self._plans[b]).reshape(-1, 2)
        ux, uy = self._plans[b, 0].tolist()
        return self._project(ux, uy, v0x, v0y)

    def plan(self, b: int = 0) -> np.ndarray:
        """Last planned stage velocities of trial b's most probable scenario, ``(S, 2)`` m/s."""
        return self._plans[b].copy()

    def scenario_plans(self, b: int = 0) -> np.ndarray:
        """Every scenario's last planned stage velocities of trial b, ``(n_scenarios, N, 2)`` m/s."""
        return np.stack([self._scenario_plan(self._x[b], s) for s in range(self.n_slots)])

