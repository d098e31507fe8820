"""EKF-physics: the drag-plus-lift filter's current estimate rolled forward with its own model.

Not in the paper; the strong classical baseline. For a query ``(obs, end)`` the filter of
:mod:`oipp_est.ekf` is run (causally, once per observed throw, vectorised over throws) on
the measured positions ``obs.p``; its augmented posterior ``[p, v, k_d, c]`` at ``end`` is
then integrated with RK4 until the path crosses the plane z = h descending (linear
interpolation between steps, as :mod:`oipp_est.impact`). The state covariance carried
along, ``P <- F P F^T + Q``, is mapped to the horizontal impact point by the first-order
crossing rule

.. math::

    \\delta x_{xy} = \\delta p_{xy} - \\frac{v_{xy}}{v_z} \\delta p_z ,

so ``cov = G P_pp G^T`` with ``G = [I_2, -v_{xy}/v_z]`` at the first step past the plane. It
is computed backwards on the two rows of ``G`` (:func:`impact_covariance`), never as the
forward 10 x 10 recursion: the same arithmetic for one state and for a batch, so the online
loop's covariance is bitwise the batch's.
The filter's augmented states are needed (k_d and c are not in ``Observation.states``),
which is why the predictor re-runs the filter instead of reading ``obs.states``.

With ``PhysicsConfig.side_drift`` (EKF-drift, :meth:`PhysicsPredictor.with_side_drift`) the
crossing is moved sideways by :func:`oipp_est.drift.side_drift_offset` of the clipped start
state and the rolled-out time; the covariance is the filter's.

:func:`rollout_single` (and :meth:`PhysicsPredictor.predict_state`) is the one-state fast path
of the 120 Hz online loop: the same rollout on casadi SX functions, several RK4 steps per
call (the same arithmetic as numpy's: the same states bit for bit), and the same covariance
pass; it equals :func:`rollout_to_plane` bit for bit.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from oipp_est import dynamics as dyn
from oipp_est.baselines.newton import parabola_impact
from oipp_est.drift import fit_side_drift, side_drift_offset, side_drift_offset_single
from oipp_est.ekf import EKFConfig, process_noise
from oipp_est.ekf_batch import run_filter_batch
from oipp_est.forecast import FORECAST_LAG, FORECAST_START, forecast_starts, residuals_from_states
from oipp_est.types import DT, GRAVITY, ImpactBatch, ImpactEstimate, Observation, Query


@dataclass(frozen=True)
class PhysicsConfig:
    """Settings of the EKF-physics rollout."""

    ekf: EKFConfig = field(default_factory=EKFConfig)
    """Filter that supplies the state to roll forward."""
    step: float = DT
    """RK4 step of the rollout, s."""
    horizon: float = 3.0
    """Longest rollout, s; a path that has not crossed by then falls back to the ballistic
    parabola from the current position and velocity (its covariance stays NaN)."""
    chunk: int = 4096
    """Queries rolled out together (bounds memory: chunk x 10 x 10 covariances)."""
    max_drag: float = 2.0
    """The rolled-out drag coefficient is clipped to [0, max_drag], 1/m (a negative or huge
    filter estimate early in a throw would make the quadratic law explode)."""
    max_lift: float = 2.0
    """The rolled-out lift vector's norm is clipped to this, 1/m (same reason)."""
    side_drift: float = 0.0
    """Side drift coefficient ``beta`` of :mod:`oipp_est.drift` (dimensionless, > 0 drifts left;
    fitted by :func:`oipp_est.drift.fit_side_drift`): the impact point is moved sideways by
    ``beta ||c|| ||v||^2 tau^2``. 0: the filter's model alone."""


def clip_parameters(x: np.ndarray, config: PhysicsConfig) -> np.ndarray:
    """A copy of augmented states (B, 10) with k_d in [0, max_drag] and |c| <= max_lift."""
    x = x.copy()
    x[:, dyn.DRAG] = np.clip(x[:, dyn.DRAG], 0.0, config.max_drag)
    norm = np.linalg.norm(x[:, dyn.LIFT], axis=1, keepdims=True)
    x[:, dyn.LIFT] *= np.minimum(1.0, config.max_lift / np.maximum(norm, 1e-300))
    return x


def rollout_to_plane(
    x: np.ndarray, P: np.ndarray | None, plane_height: float, config: PhysicsConfig
) -> ImpactBatch:
    """Roll B augmented states forward to the plane.

    Parameters
    ----------
    x : (B, 10) float
        Augmented states [p, v, k_d, c].
    P : (B, 10, 10) float or None
        Their covariances; when given the impact covariance is returned.
    plane_height : float
        Plane height h, m.
    config : PhysicsConfig
        Step, horizon.

    Returns
    -------
    ImpactBatch
        Points (B, 3), times to impact (B,) s, and (B, 2, 2) covariances when P is given.
        A state already at or below the plane gives its own horizontal position, time 0.
    """
    x = clip_parameters(x, config)
    B = x.shape[0]
    points = np.full((B, 3), np.nan)
    tti = np.full(B, np.nan)
    cov = np.full((B, 2, 2), np.nan) if P is not None else None
    below = x[:, 2] <= plane_height
    points[below] = x[below, :3]
    points[below, 2] = plane_height
    tti[below] = 0.0
    todo = np.flatnonzero(~below)
    cur = x[todo].copy()
    steps = [(todo, cur)]  # with P: the states of the rows still rolling, after each step
    n_steps = int(np.ceil(config.horizon / config.step))
    for i in range(n_steps):
        if todo.size == 0:
            break
        nxt = dyn.rk4_step(cur, config.step)
        hit = nxt[:, 2] <= plane_height
        if hit.any():
            z0, z1 = cur[hit, 2], nxt[hit, 2]
            w = (z0 - plane_height) / (z0 - z1)
            rows = todo[hit]
            points[rows] = cur[hit, :3] + w[:, None] * (nxt[hit, :3] - cur[hit, :3])
            points[rows, 2] = plane_height
            tti[rows] = (i + w) * config.step
            if P is not None:  # each row's path x_0 .. x_{i+1}, gathered from the steps
                paths = np.stack([st[np.searchsorted(idx, rows)] for idx, st in steps] + [nxt[hit]], axis=1)
                roll = _single_rollout(config)
                for r, path in zip(rows.tolist(), paths, strict=True):
                    cov[r] = impact_covariance(roll, path, P[r])
        keep = ~hit
        todo, cur = todo[keep], nxt[keep]
        if P is not None:
            steps.append((todo, cur))
    if todo.size:
        points[todo], tti[todo] = parabola_impact(x[todo, :3], x[todo, 3:6], plane_height)
    if config.side_drift:
        points[:, :2] += side_drift_offset(x, tti, config.side_drift)
    return ImpactBatch(points, tti, cov)


STATE_CHUNK = 32
"""RK4 steps that :func:`rollout_single` advances per casadi call before it looks for the
crossing (the steps past the crossing in the last call are wasted, the calls cost ~1 us each)."""


def _sx_stage(x: ca.SX) -> tuple[list, ca.SX]:
    """Derivative (list of 10 SX scalars) and continuous Jacobian A (10, 10) at a symbolic
    augmented state x (10, 1): the arithmetic of :func:`oipp_est.dynamics.derivative` and
    :func:`oipp_est.dynamics.derivative_jacobian`, with ``u = v / |v|`` set to 0 at rest."""
    v0, v1, v2, kd, c0, c1, c2 = (x[i] for i in range(3, 10))
    s = ca.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    w0, w1, w2 = c1 * v2 - c2 * v1, c2 * v0 - c0 * v2, c0 * v1 - c1 * v0  # c x v
    ks = kd * s
    g0, g1, g2 = (float(g) for g in GRAVITY)
    k = [v0, v1, v2, g0 - ks * v0 + s * w0, g1 - ks * v1 + s * w1, g2 - ks * v2 + s * w2, 0.0, 0.0, 0.0, 0.0]
    u0, u1, u2 = (ca.if_else(s > 0, vi / s, 0.0) for vi in (v0, v1, v2))
    nk, ns = -kd, -s
    rows = [  # d a_i / d [v0, v1, v2, k_d, c0, c1, c2]
        [nk * (s + v0 * u0) + w0 * u0, nk * (v0 * u1) + w0 * u1 - s * c2, nk * (v0 * u2) + w0 * u2 + s * c1,
         ns * v0, None, ns * -v2, ns * v1],
        [nk * (v1 * u0) + w1 * u0 + s * c2, nk * (s + v1 * u1) + w1 * u1, nk * (v1 * u2) + w1 * u2 - s * c0,
         ns * v1, ns * v2, None, ns * -v0],
        [nk * (v2 * u0) + w2 * u0 - s * c1, nk * (v2 * u1) + w2 * u1 + s * c0, nk * (s + v2 * u2) + w2 * u2,
         ns * v2, ns * -v1, ns * v0, None],
    ]
    A = ca.SX(dyn.AUG_DIM, dyn.AUG_DIM)  # structurally sparse: dp/dt = v, dv/dt = a(v, k_d, c)
    for i in range(3):
        A[i, 3 + i] = 1.0
        for j, e in enumerate(rows[i]):
            if e is not None:
                A[3 + i, 3 + j] = e
    return k, A


def _sx_rk4(x: ca.SX, h: float) -> tuple[ca.SX, list[ca.SX]]:
    """One symbolic RK4 step (the arithmetic of :func:`oipp_est.dynamics.rk4_step`): the next
    state (10, 1) and the continuous Jacobians A (10, 10) at the four stage states."""
    k1, A1 = _sx_stage(x)
    k2, A2 = _sx_stage(ca.vertcat(*[x[i] + 0.5 * h * k1[i] for i in range(dyn.AUG_DIM)]))
    k3, A3 = _sx_stage(ca.vertcat(*[x[i] + 0.5 * h * k2[i] for i in range(dyn.AUG_DIM)]))
    k4, A4 = _sx_stage(ca.vertcat(*[x[i] + h * k3[i] for i in range(dyn.AUG_DIM)]))
    nxt = ca.vertcat(*[x[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) for i in range(dyn.AUG_DIM)])
    return nxt, [A1, A2, A3, A4]


class _Evaluator:
    """A casadi Function called through its buffer (no per-call conversions) on fixed numpy
    arrays: ``args`` and ``results`` are (re)filled in place, ``__call__`` evaluates."""

    def __init__(self, fun: ca.Function) -> None:
        self.args = [np.zeros(fun.size_in(i)[::-1]) for i in range(fun.n_in())]
        self.results = [np.zeros(fun.size_out(i)[::-1]) for i in range(fun.n_out())]
        self._buffer, self._eval = fun.buffer()
        for i, a in enumerate(self.args):  # casadi is column-major: the arrays are transposed
            self._buffer.set_arg(i, memoryview(a))
        for i, r in enumerate(self.results):
            self._buffer.set_res(i, memoryview(r))

    def __call__(self) -> None:
        self._eval()


class _SingleRollout:
    """Compiled pieces of :func:`rollout_single` for one step length and process noise.

    - ``states``: ``STATE_CHUNK`` RK4 steps from a state (10,); the states after each step
      (STATE_CHUNK, 10).
    - ``adjoint(m)``: the impact covariance ``R P_N R^T`` (``R = [G, 0]``, 2 x 10) accumulated
      backwards over m steps, ``C += R Q R^T``, ``R <- R F_k``, with ``R F_k`` by the reverse
      chain rule through the four RK4 stages (2 rows instead of the forward ``F P F^T`` on
      10 x 10). Inputs ``R`` (2, 10), ``C`` = [c_xx, c_xy, c_yy] and the m states ``x_{k-1}``
      (m, 10) in backward order; outputs after each step (only the last is used). Built for
      the powers of two that sum to the number of steps.

    The evaluators own their buffers: each thread builds its own (:func:`_single_rollout`).
    """

    def __init__(self, h: float, Q: np.ndarray) -> None:
        x = ca.SX.sym("x", dyn.AUG_DIM)
        nxt, A = _sx_rk4(x, h)
        step = ca.Function("rk4_step", [x], [nxt])
        self.states = _Evaluator(step.mapaccum("rk4_chunk", STATE_CHUNK))
        # backward step: Rt = R^T (10, 2), whose column-major storage is R (2, 10) row-major
        Rt, C = ca.SX.sym("Rt", dyn.AUG_DIM, 2), ca.SX.sym("C", 3)
        R = Rt.T
        RQ = R @ ca.sparsify(ca.DM(Q))
        C_next = C + ca.vertcat(ca.dot(RQ[0, :], R[0, :]), ca.dot(RQ[0, :], R[1, :]), ca.dot(RQ[1, :], R[1, :]))
        L4 = R @ A[3]
        L3 = (2.0 * R + h * L4) @ A[2]
        L2 = (2.0 * R + 0.5 * h * L3) @ A[1]
        L1 = (R + 0.5 * h * L2) @ A[0]
        RF = R + h / 6.0 * (L4 + L3 + L2 + L1)
        self._adjoint_step = ca.Function("adjoint_step", [Rt, C, x], [RF.T, C_next])
        self._adjoint: dict[int, _Evaluator] = {}

    def adjoint(self, m: int) -> _Evaluator:
        """The backward covariance pass over m steps (built on first use)."""
        if m not in self._adjoint:
            self._adjoint[m] = _Evaluator(self._adjoint_step.mapaccum(f"adjoint_{m}", m, 2))
        return self._adjoint[m]


class _StampedRollout:
    """A compiled RK4 path of one state over L steps of given lengths (:func:`stamped_positions`)."""

    def __init__(self, steps: int) -> None:
        x, h = ca.SX.sym("x", dyn.AUG_DIM), ca.SX.sym("h")
        step = ca.Function("rk4_stamped_step", [x, h], [_sx_rk4(x, h)[0]])
        self.path = _Evaluator(step.mapaccum("rk4_stamped", steps))


def stamped_positions(x0: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Positions ``(L, 3)`` m of one augmented state ``x0`` (10,) rolled forward with the model, one
    RK4 step per entry of ``steps`` (L,) s: :func:`oipp_est.forecast.forecast_positions` of one
    state, compiled (casadi SX, built once per L and thread), equal to round-off."""
    cache = _THREAD.__dict__.setdefault("stamped", {})
    n = int(np.shape(steps)[0])
    if n not in cache:
        cache[n] = _StampedRollout(n)
    path = cache[n].path
    path.args[0][:] = x0
    path.args[1][:, 0] = steps
    path()
    return path.results[0][:, :3].copy()


_THREAD = threading.local()
"""Per-thread caches: :class:`_SingleRollout` by (filter config, step) (~15 ms to build one), and
:class:`_StampedRollout` by its number of steps."""


def _single_rollout(config: PhysicsConfig) -> _SingleRollout:
    """This thread's cached :class:`_SingleRollout` of a configuration's filter (process noise) and step."""
    cache = _THREAD.__dict__.setdefault("rollouts", {})
    key = (config.ekf, float(config.step))
    if key not in cache:
        cache[key] = _SingleRollout(float(config.step), process_noise(config.ekf, config.step))
    return cache[key]


def rollout_single(
    x: np.ndarray, P: np.ndarray | None, plane_height: float, config: PhysicsConfig
) -> tuple[np.ndarray, float, np.ndarray | None]:
    """:func:`rollout_to_plane` of one state (fast path for the online loop, equal to round-off).

    The path is advanced ``STATE_CHUNK`` RK4 steps per call of a casadi SX function (built
    once per step length and process noise, called through its buffer) until it crosses the
    plane; the crossing is interpolated as in :func:`rollout_to_plane`. The impact covariance ``G P_N G^T`` (``P_N``
    the covariance after the step that crosses) is then accumulated backwards,

    .. math::

        G P_N G^T = \\sum_{k=1}^{N} R_k Q R_k^T + R_0 P R_0^T, \\qquad
        R_N = [G, 0], \\quad R_{k-1} = R_k F_k ,

    which is the forward ``P <- F P F^T + Q`` on 2 rows instead of 10.

    Parameters
    ----------
    x : (10,) float
        Augmented state [p, v, k_d, c]; k_d and c are clipped as in :func:`clip_parameters`.
    P : (10, 10) float or None
        Its covariance; when given the impact covariance is returned.
    plane_height : float
        Plane height h, m.
    config : PhysicsConfig
        Step, horizon, clipping, process noise.

    Returns
    -------
    point : (3,) float
        Impact point, m (z = h).
    time_to_impact : float
        Time to impact, s (0 for a state at or below the plane).
    cov : (2, 2) float or None
        Horizontal impact covariance, m^2, when P is given; NaN for a state at or below the
        plane and past the horizon (the parabola fallback), as in :func:`rollout_to_plane`.
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (dyn.AUG_DIM,):
        raise ValueError(f"rollout_single: state of shape ({dyn.AUG_DIM},) expected, got {x.shape}")
    if P is not None:
        P = np.asarray(P, dtype=float)
        if P.shape != (dyn.AUG_DIM, dyn.AUG_DIM):
            raise ValueError(f"rollout_single: covariance of shape (10, 10) expected, got {P.shape}")
    x = x.copy()  # clip_parameters on Python floats
    x[dyn.DRAG] = min(max(x[dyn.DRAG], 0.0), config.max_drag)
    c0, c1, c2 = x[dyn.LIFT].tolist()
    x[dyn.LIFT] *= min(1.0, config.max_lift / max(math.sqrt(c0 * c0 + c1 * c1 + c2 * c2), 1e-300))
    h = float(plane_height)
    nan_cov = None if P is None else np.full((2, 2), np.nan)
    if x[2] <= h:
        return np.array([x[0], x[1], h]), 0.0, nan_cov
    roll = _single_rollout(config)
    n_steps = int(np.ceil(config.horizon / config.step))
    chunks = [x[None]]  # chunks[0][0] is x_0; the chunks after it hold x_1, x_2, ...
    arg, out = roll.states.args[0], roll.states.results[0]
    arg[:] = x
    done, cross = 0, -1
    while done < n_steps:
        roll.states()
        below = out[:, 2] <= h
        j = int(below.argmax())
        if below[j]:
            if done + j < n_steps:
                cross = done + j + 1  # the state x_N after the step that crosses
                chunks.append(out[: j + 1].copy())
            break
        chunks.append(out.copy())
        arg[:] = out[-1]
        done += STATE_CHUNK
    if cross < 0:
        points, tti = parabola_impact(x[None, :3], x[None, 3:6], h)
        return _drifted(points[0], x, float(tti[0]), config), float(tti[0]), nan_cov
    path = np.concatenate(chunks)
    cur, nxt = path[cross - 1], path[cross]
    w = (cur[2] - h) / (cur[2] - nxt[2])
    point = cur[:3] + w * (nxt[:3] - cur[:3])
    point[2] = h
    tti = float((cross - 1 + w) * config.step)
    point = _drifted(point, x, tti, config)
    if P is None:
        return point, tti, None
    return point, tti, impact_covariance(roll, path[: cross + 1], P)


def _drifted(point: np.ndarray, x: np.ndarray, tti: float, config: PhysicsConfig) -> np.ndarray:
    """``point`` (3,) moved by the side drift of the clipped state ``x`` (10,) and time ``tti`` s
    (the arithmetic of :func:`rollout_to_plane`'s)."""
    if config.side_drift:
        dx, dy = side_drift_offset_single(x, tti, config.side_drift)
        point[0] += dx
        point[1] += dy
    return point


def impact_covariance(roll: _SingleRollout, path: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Horizontal impact covariance ``G P_N G^T`` (2, 2) m^2 of one rolled-out path.

    ``path`` (N + 1, 10) holds the states x_0 .. x_N, x_N the first past the plane; ``P``
    (10, 10) the covariance of x_0. The forward ``P <- F P F^T + Q`` over N steps is accumulated
    backwards on the two rows of ``G`` (the module docstring):

    .. math::

        G P_N G^T = \\sum_{k=1}^{N} R_k Q R_k^T + R_0 P R_0^T, \\qquad
        R_N = [G, 0], \\quad R_{k-1} = R_k F_k .
    """
    cross = path.shape[0] - 1
    nxt = path[cross]
    R = np.zeros((2, dyn.AUG_DIM))
    R[0, 0] = R[1, 1] = 1.0
    R[:, 2] = -nxt[3:5] / nxt[5]
    C = np.zeros(3)
    backward = path[cross - 1 :: -1]  # x_{N-1}, ..., x_0
    lo = 0
    for bit in reversed(range(cross.bit_length())):
        m = 1 << bit
        if not cross & m:
            continue
        ev = roll.adjoint(m)
        ev.args[0][:] = R
        ev.args[1][:] = C
        ev.args[2][:] = backward[lo : lo + m]
        ev()
        R = ev.results[0][-2:].copy()
        C = ev.results[1][-1].copy()
        lo += m
    cov = R @ P @ R.T
    cov += np.array([[C[0], C[1]], [C[1], C[2]]])
    return cov


def _checked(queries: Sequence[Query]) -> list[Query]:
    """The queries as a list; IndexError naming the first whose end lies outside its observation."""
    queries = list(queries)
    for obs, end in queries:
        if not 0 <= end < obs.t.size:
            raise IndexError(f"query end {end} outside the observation of {obs.t.size} samples")
    return queries


DRIFT_NAME = "ekf-drift"
"""Registered name of EKF-physics with a fitted side drift (:meth:`PhysicsPredictor.with_side_drift`)."""


class PhysicsPredictor:
    """EKF-physics predictor (see the module docstring).

    Parameters
    ----------
    config : PhysicsConfig, optional
        Filter and rollout settings.
    name : str
        Its name in tables (``"ekf-drift"`` with a side drift fitted on training throws).
    """

    def __init__(self, config: PhysicsConfig | None = None, name: str = "ekf-physics") -> None:
        self.config = config or PhysicsConfig()
        self.name = name

    @classmethod
    def with_side_drift(cls, train, config: PhysicsConfig | None = None) -> PhysicsPredictor:
        """EKF-drift: this predictor with the side drift (:mod:`oipp_est.drift`) fitted on the
        training throws ``train`` (a Dataset of the seen objects) under ``config``'s filter and
        clipping; its fit is kept as ``drift_fit``."""
        config = config or PhysicsConfig()
        fit = fit_side_drift(train, config.ekf, clip=lambda x: clip_parameters(x, config))
        predictor = cls(replace(config, side_drift=fit.beta), name=DRIFT_NAME)
        predictor.drift_fit = fit
        return predictor

    def filtered_states(self, queries: Sequence[Query]) -> tuple[np.ndarray, np.ndarray]:
        """Augmented posterior (B, 10) and covariance (B, 10, 10) at each query's last sample.

        The filter runs once per distinct observation, on the samples up to the latest
        ``end`` asked of it (the filter is causal, so shorter queries see the same states).
        """
        groups: dict[int, list[int]] = {}
        for b, (obs, _end) in enumerate(queries):
            groups.setdefault(id(obs), []).append(b)
        firsts = [queries[idx[0]][0] for idx in groups.values()]
        last = [max(queries[b][1] for b in idx) for idx in groups.values()]
        runs = run_filter_batch(
            [o.t[: e + 1] for o, e in zip(firsts, last, strict=True)],
            [o.p[: e + 1] for o, e in zip(firsts, last, strict=True)],
            self.config.ekf,
        )
        x = np.empty((len(queries), dyn.AUG_DIM))
        P = np.empty((len(queries), dyn.AUG_DIM, dyn.AUG_DIM))
        for run, idx in zip(runs, groups.values(), strict=True):
            for b in idx:
                x[b], P[b] = run.x[queries[b][1]], run.P[queries[b][1]]
        return x, P

    def predict_many(self, queries: Sequence[Query], plane_height: float) -> ImpactBatch:
        """Impact estimates of many queries, with time to impact and covariance."""
        queries = _checked(queries)
        return self._rollout(*self.filtered_states(queries), plane_height)

    def predict_with_residuals(self, queries: Sequence[Query], plane_height: float, lag: int = FORECAST_LAG,
                               start: int = FORECAST_START) -> tuple[ImpactBatch, np.ndarray]:
        """:meth:`predict_many` and :func:`oipp_est.forecast.query_residuals` of this filter,
        ``(batch, residual (Q,) m)``, from one filter run per observation (the posteriors at
        each query's end and at its forecast start come from the same run)."""
        queries = _checked(queries)
        rows, starts = forecast_starts(queries, lag, start)
        x, P = self.filtered_states(queries + starts)
        n = len(queries)
        return self._rollout(x[:n], P[:n], plane_height), residuals_from_states(queries, rows, x[n:], lag)

    def _rollout(self, x: np.ndarray, P: np.ndarray, plane_height: float) -> ImpactBatch:
        parts = []
        for lo in range(0, len(x), self.config.chunk):
            sl = slice(lo, lo + self.config.chunk)
            parts.append(rollout_to_plane(x[sl], P[sl], plane_height, self.config))
        if not parts:
            return ImpactBatch(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2, 2)))
        return ImpactBatch(
            np.concatenate([b.points for b in parts]),
            np.concatenate([b.time_to_impact for b in parts]),
            np.concatenate([b.cov for b in parts]),
        )

    def predict(self, obs: Observation, end: int, plane_height: float) -> ImpactEstimate:
        """Impact estimate from samples ``0..end`` of ``obs``."""
        return self.predict_many([(obs, end)], plane_height)[0]

    def predict_state(self, x: np.ndarray, P: np.ndarray | None, plane_height: float) -> ImpactEstimate:
        """Impact estimate of one filtered state (the online loop's fast path).

        Parameters
        ----------
        x : (10,) float
            Augmented state [p, v, k_d, c] from the filter.
        P : (10, 10) float or None
            Its covariance.
        plane_height : float
            Plane height h, m.

        Returns
        -------
        ImpactEstimate
            Point (3,) m, time to impact s and, when P is given, the (2, 2) covariance, m^2;
            equal to :meth:`predict_many` on the same state to round-off (:func:`rollout_single`).
        """
        point, tti, cov = rollout_single(x, P, plane_height, self.config)
        return ImpactEstimate(point, tti, None, cov)
