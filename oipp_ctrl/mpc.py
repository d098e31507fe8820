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
vertices, a degenerate QP that is slow for OSQP's ADMM); the terminal term asks to be at r at the
predicted impact time; the last term asks to arrive slowly (so a late correction of the
prediction is still reachable), which with the acceleration limit makes the plan brake in
time. ``W = s^2 (Sigma + s^2 I)^{-1}`` down-weights directions the predictor is unsure of
(``use_cov``); W = I otherwise.

A target farther than the base can travel by the impact node (straight line, accelerating
at the limit from its current speed towards it, then at top speed) is moved onto that disc
before the solve (``clip_target``): the terminal term then asks for a reachable point, so the
QP does not chase an unreachable one until the solver gives up.

Constraints: speed norm as the inscribed regular polygon (:func:`polygon_halfplanes`) on
every u_k; the acceleration limit as the same polygon on ``u_k - u_{k-1}`` scaled by the
stage length (k = 0 against the measured velocity, which itself is not constrained).

Planning frame: each tick the QP is posed in a frame centred on ``p_0`` whose x axis points
at the (clipped) target, so a vertex of each polygon lies on the straight line to the target
(and, with an even number of sides, on the braking direction): the straight approach keeps
the full speed and acceleration, and coarse 8-gons lose at most ``1 - cos(pi/8)`` = 7.6 % only
sideways. The constraint matrix stays constant (the frame turns the data, not the polygons);
``v0``, the target and W are turned in, the plan is turned back, and the warm start is turned
into the new frame (fewer ADMM iterations than finer polygons in world axes, with the same
catches: docs/control.md); the frame turns only while the target is farther than
``heading_min_distance``.

Everything is symbolic once (casadi SX): one casadi Function returns, from the weights, the
Hessian (upper triangle, fixed sparsity) and the gain G of the linear term ``q = G [p0, v0, r]``
(the cost is quadratic, so q is linear in the state); both are evaluated only when the impact
node or W changes, and per tick q is one small matrix product; the constraint matrix is
constant. The states are condensed out (decision = the 2S stage velocities): the sparse form
with node positions as variables and the dynamics as equalities converges far more slowly
under ADMM. OSQP settings: step-size adaptation every
``adaptive_rho_interval`` iterations (fixed, not time-based, so results are reproducible),
no Ruiz scaling (it costs iterations here), tolerances 1e-3 on a cost scaled by 1/dt^2
(millimetre plans: 1 mm at the impact in the closed-loop tests). OSQP is set up once and per
tick only updated (``Px`` when the impact node or the
weight changes, ``q``, ``u``) and warm-started from each trial's previous solution; a trial's
first solve starts from OSQP's set-up state (zero iterate, initial ``rho``), so a trial's
commands never depend on the trials solved before it.
The issued command is projected onto the acceleration and speed norms (the solver meets
the polygons only to its tolerance). The iteration limit bounds the tick time (about 10 us
per ADMM iteration on the quadruped's QP): a solve stopped there gives its last iterate,
which is used as a solution (projected like every command; counted in ``inexact``), since
after ``max_iter`` iterations it is a better plan than the previous one shifted (measured on
300 real throws under the quadruped protocol: the same catches as with 1000 iterations,
docs/control.md). A robot may also bound each solve's wall-clock time (``time_limit``; off by
default, so that commands never depend on the machine's speed or load): a solve stopped there
gives its iterate the same way (counted in ``inexact`` and ``time_limited``).
On any other status than solved, the controller falls back to its previous
plan shifted by one tick (on the first tick, which has none, to the unconverged iterate) and
counts the fallback.

Per-tick cost: a solve of this QP takes tens of microseconds, so the work around it is kept
small. OSQP is driven through its extension object (the Python wrapper rebuilds dictionaries
and namespaces on every ``update`` and ``solve``); the casadi Function is evaluated through
its buffer interface into arrays kept for it (no casadi matrices in or out), and only when the
impact node or W changes; the covariance-free weight's key is known without forming the
rotated weight; the constant upper bounds are not sent again and the moving ones live in one
buffer updated in place; OSQP is not handed back the duals it already holds; the scalar
bookkeeping (impact node, target clipping, projection of the command) runs on Python floats.
Each numerical step that feeds the QP keeps the exact operation of the plain formulation (the
same numpy dot and matrix products, the same casadi evaluation), so the commands are bit for
bit those of forming everything afresh each tick. A cache of the Hessian per impact node would
not hit: the rotated identity weight differs from tick to tick in its last bits, and rounding
it away would give up that identity.

Faults (per trial of the batch, counted in ``faults``; a runtime must never be poisoned by one
bad tick):

* a non-finite entry in the trial's position, velocity, pending velocities, target or time to
  go (or entries so large that their sum overflows): no solve; the command comes from the
  previous plan shifted by one tick, or, without a plan, is a safe stop (towards zero
  velocity, by at most one acceleration step); both count as fallbacks. The plan and the duals
  kept for the warm start stay those of the last good solve (shifted), so no later solve
  starts from a non-finite iterate;
* a covariance that is non-finite or not symmetric positive semi-definite (to round-off) is
  treated as absent: identity weight, and the QP is solved;
* a solve that returns a non-finite iterate counts as failed (fallback) and OSQP is set up
  afresh, so neither its iterate nor its step size carries the non-finite values on;
* OSQP catches SIGINT during a solve (it returns status "interrupted" instead of letting
  Ctrl-C through); the controller re-raises the signal, so the handler in place (by default
  Python's, which raises ``KeyboardInterrupt``) runs as if the solve had not caught it.

Every issued command is finite, inside the speed norm and, with an acceleration limit,
within one acceleration step of the velocity the base will have when it applies (of the
trial's previous command where that velocity is not finite).
"""

from __future__ import annotations

import bisect
import math
import signal
from dataclasses import dataclass

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from oipp_ctrl.interface import ControlInput
from oipp_ctrl.robot import RobotConfig, polygon_halfplanes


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
    on the polygons' vertices, a degenerate QP that is slow for OSQP."""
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
    max_iter: int = 400
    """OSQP iteration limit, which bounds the tick time (~4 ms on the quadruped's QP)."""
    time_limit: float | None = None
    """Wall-clock limit of one solve, s (OSQP's ``time_limit``), for a robot whose tick has a
    deadline; None: no limit (the commands do not depend on the machine's speed)."""
    accept_max_iter: bool = True
    """Use the last iterate of a solve stopped at ``max_iter`` or ``time_limit`` (counted in
    ``inexact``); False: such a solve is a failure (counted fallback, previous plan shifted)."""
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
        if self.time_limit is not None and not self.time_limit > 0:
            raise ValueError(f"MPCConfig.time_limit must be > 0 s (or None: no limit), got {self.time_limit}")


_SETUP_WEIGHT = np.array([[1.0, 0.5], [0.5, 1.0]])
"""Covariance weight used at setup: non-zero off-diagonal so OSQP keeps the full pattern."""

_EYE = np.eye(2)
"""The weight without (or with an invalid) covariance."""

_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_TIME_LIMITED = int(osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED)
_AT_MAX_ITER = (int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE),
                _TIME_LIMITED)
"""Statuses of a solve stopped at ``max_iter`` or ``time_limit`` (OSQP says "inaccurate" when it
meets ten times the tolerances)."""
_NO_TIME_LIMIT = 1e10
"""OSQP's own default ``time_limit`` (it takes no "none"), s."""
_INTERRUPTED = int(osqp.SolverStatus.OSQP_SIGINT)

_NODE_BISECT_LIMIT = 1e3
"""Below this |time to go| (s) a bisection finds exactly the node the argmin over the node
distances finds: no two of them round to the same value there, so the nearest is a neighbour."""

_COV_TOL = 1e-9
"""Relative round-off allowed in a covariance's symmetry and smallest eigenvalue."""

_TINY = float(np.finfo(float).tiny)


def _valid_cov(cov: np.ndarray) -> bool:
    """Whether a (2, 2) covariance is finite, symmetric and positive semi-definite, to round-off."""
    (a, b), (c, d) = np.asarray(cov, dtype=float).tolist()
    if not math.isfinite(a + b + c + d):
        return False
    tol = _COV_TOL * (abs(a) + abs(d))
    if abs(b - c) > tol:
        return False
    # smallest eigenvalue of the symmetric part
    return 0.5 * (a + d) - math.hypot(0.5 * (a - d), 0.5 * (b + c)) >= -tol


def _cov_weight(cov: np.ndarray | None, scale: float) -> np.ndarray | None:
    """Weight matrix ``s^2 (Sigma + s^2 I)^{-1}`` (2, 2); None (identity) without a valid covariance."""
    if cov is None or not _valid_cov(cov):
        return None
    return scale**2 * np.linalg.inv(cov + scale**2 * np.eye(2))


def _saturate(x: float, y: float, limit: float) -> tuple[float, float]:
    """:func:`oipp_ctrl.robot.saturate_norm` of one row, on floats (the same operations, bit for bit)."""
    if limit == math.inf:
        return x, y
    scale = min(1.0, limit / max(math.sqrt(x * x + y * y), _TINY))
    return x * scale, y * scale


class _MatrixEvaluator:
    """Evaluates the casadi Function ``weights -> (Hessian, gain)`` into numpy arrays kept for it.

    Through casadi's buffer interface where it has one (no DM in or out: the conversions cost
    more than the evaluation), else through a plain call; the numbers are the same.
    """

    def __init__(self, function: ca.Function) -> None:
        self._function = function
        self.arg = np.zeros(function.sparsity_in(0).nnz())
        """The weights, to fill before a call."""
        self.hess = np.zeros(function.sparsity_out(0).nnz())
        """Hessian nonzeros (upper triangle, OSQP's order) of the last call."""
        gain = function.sparsity_out(1)
        self._gain_nz = np.zeros(gain.nnz())
        self._gain_at = (np.asarray(gain.row()), np.asarray(gain.get_col()))
        self.gain = np.zeros(gain.shape)
        """Dense gain of the last call (structural zeros stay zero)."""
        self._eval = None
        if hasattr(function, "buffer"):
            self._buffer, self._eval = function.buffer()
            self._buffer.set_arg(0, memoryview(self.arg))
            self._buffer.set_res(0, memoryview(self.hess))
            self._buffer.set_res(1, memoryview(self._gain_nz))

    def __call__(self) -> None:
        if self._eval is not None:
            self._eval()
        else:
            hess, gain = self._function(self.arg)
            self.hess[:] = hess.nonzeros()
            self._gain_nz[:] = gain.nonzeros()
        self.gain[self._gain_at] = self._gain_nz


class _WrapperSolver:
    """The calls the controller makes on OSQP's extension solver, through the public wrapper.

    Used where the wrapper does not expose its extension object (another osqp release).
    """

    def __init__(self, solver: osqp.OSQP) -> None:
        self._solver = solver
        self.info = None
        self.solution = None

    def update_data_vec(self, q, l, u) -> None:  # noqa: E741 (OSQP's names)
        self._solver.update(**{k: v for k, v in (("q", q), ("l", l), ("u", u)) if v is not None})

    def update_data_mat(self, P_x, P_i, A_x, A_i) -> None:  # noqa: N803 (OSQP's names)
        self._solver.update(Px=P_x)

    def warm_start(self, x, y) -> None:
        self._solver.warm_start(x=x, y=y)

    def update_rho(self, rho: float) -> None:
        self._solver.update_settings(rho=rho)

    def solve(self) -> None:
        res = self._solver.solve(raise_error=False)
        self.info, self.solution = res.info, res


def _extension_solver(solver: osqp.OSQP):
    """OSQP's extension solver behind the wrapper (the same C calls without the per-call
    dictionaries and namespaces the wrapper builds), or an adapter over the public wrapper."""
    ext = getattr(solver, "_solver", None)
    needed = ("update_data_vec", "update_data_mat", "warm_start", "update_rho", "solve", "info", "solution")
    if ext is not None and all(hasattr(ext, name) for name in needed):
        return ext
    return _WrapperSolver(solver)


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
        """Commands not taken from a solved QP: failed solves and bad-input ticks (shifted
        previous plan, unconverged iterate or safe stop)."""
        self.solves = 0
        """QP solves attempted."""
        self.inexact = 0
        """Solves stopped at ``max_iter`` or ``time_limit`` whose last iterate was used (``accept_max_iter``)."""
        self.time_limited = 0
        """Solves stopped at ``time_limit``."""
        self.faults = 0
        """Trial ticks with a bad input (non-finite state, target or time to go; invalid covariance)."""
        self.tau = config.stage_ticks * robot.dt
        """Stage lengths, s, ``(S,)``."""
        self.node_times = np.cumsum(self.tau)
        """Time of the nodes p_1..p_S after the plan's start, s, ``(S,)``."""
        self._node_list = self.node_times.tolist()
        self._build()
        self.reset(1)

    @property
    def n_stages(self) -> int:
        """Number of stages S."""
        return int(self.tau.size)

    @property
    def last_info(self):
        """OSQP's info of the latest solve (``iter``, ``solve_time``, ``status_val``, ...)."""
        return self._qp.info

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
        self._lower = np.concatenate(lo)  # the lower bounds (-inf) never change: set once at setup
        self._upper = np.concatenate(hi)
        self._first_accel_rows = slice(self._speed_bound.size * n, self._speed_bound.size * n + cfg.accel_sides)
        # per tick only the first acceleration rows of the upper bounds move (with v0): one buffer
        self._hi = self._upper.copy()
        self._hi_first = self._hi[self._first_accel_rows]
        self._upper_first = self._upper[self._first_accel_rows]
        self._P_setup = _to_csc(self._matrices(self._weights(n, _SETUP_WEIGHT))[0])
        self._state = np.zeros(6)  # [p0, v0, target] in the planning frame (p0 is its origin)
        self._state_v0, self._state_target = self._state[2:4], self._state[4:6]
        self._rot = np.eye(2)
        self._warm = np.zeros((n, 2))  # the warm start turned into the planning frame
        self._identity_keys = [(node, 1.0, 0.0, 0.0, 1.0) for node in range(n + 1)]
        self._evaluate = _MatrixEvaluator(self._matrices)
        self._node_weights = [None] + [self._weights(node, _EYE)[:-3] for node in range(1, n + 1)]
        self._setup_solver()

    def _setup_solver(self) -> None:
        """A fresh OSQP (no iterate, initial step size); the weights are loaded at the next solve."""
        cfg = self.config
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P_setup, np.zeros(self.n_var), self._A, self._lower, self._upper,
            verbose=False, eps_abs=cfg.eps_abs, eps_rel=cfg.eps_rel, max_iter=cfg.max_iter,
            time_limit=_NO_TIME_LIMIT if cfg.time_limit is None else cfg.time_limit,
            polishing=False, warm_starting=True, check_termination=cfg.check_termination,
            scaling=cfg.scaling, rho=cfg.rho, sigma=cfg.sigma, alpha=cfg.alpha,
            adaptive_rho_interval=cfg.adaptive_rho_interval,
        )
        self._qp = _extension_solver(self._solver)
        self._dirty = False  # whether OSQP holds anything but its set-up state
        self._cold_x, self._cold_y = np.zeros(self.n_var), np.zeros(self.n_con)
        self._weights_key: tuple | None = None
        self._last_solved = -1

    # -- per tick -------------------------------------------------------------------------
    def impact_node(self, time_to_go: float) -> int:
        """Node (1..S) whose time is nearest to ``time_to_go``; the last node when it is beyond."""
        if not math.isfinite(time_to_go):
            return self.n_stages
        t = float(time_to_go)
        if -_NODE_BISECT_LIMIT < t < _NODE_BISECT_LIMIT:
            nt = self._node_list
            i = bisect.bisect_right(nt, t)  # nt[i-1] <= t < nt[i]
            if i == 0:
                return 1
            if i == len(nt):
                return i
            return i if abs(nt[i - 1] - t) <= abs(nt[i] - t) else i + 1  # a tie: the earlier node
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

    def _load_weights(self, node: int, weight: np.ndarray, key: tuple) -> None:
        """Give OSQP the Hessian for an impact node and a 2x2 weight, and keep the gain."""
        ev = self._evaluate
        ev.arg[:-3] = self._node_weights[node]
        ev.arg[-3:] = weight[0, 0], weight[0, 1], weight[1, 1]  # what _weights(node, weight) gives
        ev()
        self._qp.update_data_mat(ev.hess, None, None, None)
        self._gain = ev.gain
        self._weights_key = key

    def reset(self, batch: int) -> None:
        """Forget the plans and warm starts; prepare for B trials."""
        self._x = np.zeros((batch, self.n_var))
        self._y = np.zeros((batch, self.n_con))
        self._has_plan = [False] * batch
        self._cos_sin = [(1.0, 0.0)] * batch  # of each trial's heading (x axis of its planning frame)
        self._last_u = [(0.0, 0.0)] * batch
        self._last_solved = -1  # the trial whose solution OSQP holds as its iterate (-1: none)

    def command(self, inp: ControlInput) -> np.ndarray:
        """Velocity commands ``(B, 2)`` m/s: u_0 of each trial's plan (zero without target)."""
        batch = inp.position.shape[0]
        d = inp.pending.shape[0]
        rows = [(0.0, 0.0)] * batch
        for b, has in enumerate(np.asarray(inp.has_target).tolist()):
            if has:
                rows[b] = self._trial(inp, b, d)
        self._last_u = rows
        return np.array(rows, dtype=float).reshape(batch, 2)

    def _start(self, inp: ControlInput, b: int, d: int) -> tuple[tuple[float, float] | None, tuple]:
        """Trial b's inputs and the state its plan starts from, once the pending commands are applied.

        Returns ``(None, (px, py, tx, ty, sx, sy, v0, v0x, v0y, t_go))`` (``s`` the sum of the
        pending velocities, ``v0`` the velocity they leave), or, on a non-finite input, the
        fallback command (a counted fault) and ``()``.
        """
        px, py = inp.position[b].tolist()
        tx, ty = inp.target[b].tolist()
        vx, vy = inp.velocity[b].tolist()
        t_go = float(inp.time_to_go[b])
        sx = sy = 0.0
        if d:
            pending = inp.pending[:, b]
            rows = pending.tolist()
            sx, sy = rows[0]
            for rx, ry in rows[1:]:  # the order of numpy's sum over the first axis
                sx += rx
                sy += ry
            v0 = pending[-1]
            v0x, v0y = rows[-1]
        else:
            v0 = inp.velocity[b]
            v0x, v0y = vx, vy
        if not math.isfinite(px + py + tx + ty + vx + vy + sx + sy + t_go):
            self.faults += 1
            if not math.isfinite(v0x + v0y):
                v0x, v0y = self._last_u[b]
            return self._fallback(b, v0x, v0y), ()
        return None, (px, py, tx, ty, sx, sy, v0, v0x, v0y, t_go)

    def _reach(self, node: int, v0: np.ndarray, offset: np.ndarray, dist: float) -> float:
        """Distance the base can cover towards ``offset`` (``dist`` its length, > 0) by the impact
        node: straight, accelerating at the limit from its speed along it, then at top speed."""
        rob = self.robot
        t = self._node_list[node - 1]
        vmax = rob.max_speed
        s0 = min(max(float(v0.dot(offset)) / dist, 0.0), vmax)
        if rob.accel_limit is None:
            reach = vmax * t
        else:
            t_top = min(t, (vmax - s0) / rob.accel_limit)
            reach = s0 * t_top + 0.5 * rob.accel_limit * (t_top * t_top) + vmax * (t - t_top)
        return reach * self.config.clip_margin

    def _solve(self) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        """One OSQP solve: ``(x, y, finite, solved)``; a Ctrl-C that OSQP caught is
        re-raised, a solver left non-finite is set up again, a failure is counted as a fallback
        (a finite iterate at ``max_iter`` is taken as solved with ``accept_max_iter``)."""
        qp = self._qp
        self._dirty = True
        self.solves += 1
        qp.solve()
        status = qp.info.status_val
        if status == _INTERRUPTED:  # OSQP caught a Ctrl-C: hand it to the handler in place
            signal.raise_signal(signal.SIGINT)
        solution = qp.solution
        x, y = solution.x, solution.y
        finite = math.isfinite(x.dot(x) + y.dot(y))
        if not finite:
            self._setup_solver()
        solved = finite and status == _SOLVED
        self.time_limited += status == _TIME_LIMITED
        if finite and status in _AT_MAX_ITER and self.config.accept_max_iter:
            solved = True
            self.inexact += 1
        if not solved:
            self.fallbacks += 1
        self._last_solved = -1
        return x, y, finite, solved

    def _trial(self, inp: ControlInput, b: int, d: int) -> tuple[float, float]:
        """Command of trial b: from a solve, or from the fallback on a bad input or failed solve."""
        cfg, rob = self.config, self.robot
        dt = rob.dt
        fallback, start = self._start(inp, b, d)
        if fallback is not None:
            return fallback
        px, py, tx, ty, sx, sy, v0, v0x, v0y, t_go = start
        weight_world = None
        if inp.cov is not None and cfg.use_cov:
            weight_world = _cov_weight(inp.cov[b], cfg.cov_scale)
            if weight_world is None:
                self.faults += 1  # an invalid covariance: planned as without one

        p0x, p0y = px + dt * sx, py + dt * sy
        node = self.impact_node(t_go - d * dt)
        ox, oy = tx - p0x, ty - p0y
        offset = np.array((ox, oy))
        dist = math.sqrt(offset.dot(offset))  # np.linalg.norm of a vector
        if cfg.clip_target and dist != 0.0:
            # the target moved onto the disc the base can reach by the impact node, when beyond it
            reach = self._reach(node, v0, offset, dist)
            if not dist <= reach:
                k = reach / dist
                ox, oy = (p0x + ox * k) - p0x, (p0y + oy * k) - p0y
                offset = np.array((ox, oy))
                dist = math.sqrt(offset.dot(offset))
        # plan in a frame whose x axis points at the target, with p0 at its origin
        if dist > cfg.heading_min_distance:
            heading = np.arctan2(oy, ox)
            self._cos_sin[b] = (float(np.cos(heading)), float(np.sin(heading)))
        c, s = self._cos_sin[b]
        rot = self._rot  # world -> planning frame
        rot[0, 0] = c
        rot[0, 1] = s
        rot[1, 0] = -s
        rot[1, 1] = c
        v0_f = np.matmul(rot, v0, out=self._state_v0)
        np.matmul(rot, offset, out=self._state_target)
        if weight_world is None:
            key = self._identity_keys[node]  # the rotated identity always rounds to it
            if key != self._weights_key:
                self._load_weights(node, rot @ _EYE @ rot.T, key)
        else:
            weight = rot @ weight_world @ rot.T
            key = (node, *np.round(weight.ravel(), 12))
            if key != self._weights_key:  # the Hessian and the gain depend on the impact node and W only
                self._load_weights(node, weight, key)
        qp = self._qp
        if self.has_accel:  # the first acceleration rows are relative to v0
            np.add(self._upper_first, self._acc_normals @ v0_f, out=self._hi_first)
            qp.update_data_vec(self._gain @ self._state, None, self._hi)
        else:  # constant upper bounds, given at setup
            qp.update_data_vec(self._gain @ self._state, None, None)
        has_plan = self._has_plan[b]
        if has_plan:
            warm = np.matmul(self._x[b].reshape(-1, 2), rot.T, out=self._warm)
            # the duals need no frame change; they are OSQP's own when this trial was the last solved
            qp.warm_start(warm.ravel(), None if self._last_solved == b else self._y[b])
        elif self._dirty:
            # a trial's first solve starts as a fresh controller's would (zero iterate, initial step
            # size), not from another trial's solution: a trial's commands never depend on the others
            qp.warm_start(self._cold_x, self._cold_y)
            qp.update_rho(cfg.rho)
        x, y, finite, solved = self._solve()
        if solved or (finite and not has_plan):
            # (without a previous plan to shift, take the unconverged iterate: projected below)
            np.matmul(x.reshape(-1, 2), rot, out=self._x[b].reshape(-1, 2))  # back to the world frame
            self._y[b] = y
            self._last_solved = b
            self._has_plan[b] = True
        elif has_plan:
            self._x[b] = _shift_plan(self._x[b])
        else:
            return self._project(0.0, 0.0, v0x, v0y)  # safe stop
        ux, uy = self._x[b, :2].tolist()
        return self._project(ux, uy, v0x, v0y)

    def _fallback(self, b: int, v0x: float, v0y: float) -> tuple[float, float]:
        """Command without a solve: the previous plan shifted by one tick, or a safe stop."""
        self.fallbacks += 1
        if not self._has_plan[b]:
            return self._project(0.0, 0.0, v0x, v0y)
        self._x[b] = _shift_plan(self._x[b])
        ux, uy = self._x[b, :2].tolist()
        return self._project(ux, uy, v0x, v0y)

    def _project(self, ux: float, uy: float, v0x: float, v0y: float) -> tuple[float, float]:
        """The planned velocity within one acceleration step of ``v0`` and within the speed norm."""
        dx, dy = _saturate(ux - v0x, uy - v0y, self.robot.max_dv)
        return _saturate(v0x + dx, v0y + dy, self.robot.max_speed)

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
