"""The online catcher: the same commands as the offline closed loop, re-arming, faults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from oipp_ctrl.catching import CatchConfig, predict_cases, prepare_case, simulate_throw, smooth_predictions
from oipp_ctrl.protocol import load_protocol, robot_config
from oipp_ctrl.registry import make_controller, make_predictor
from oipp_ctrl.robot import Robot
from oipp_ctrl.runtime.catcher import CATCHING, DONE, TRACKING, Catcher, CatcherConfig
from oipp_est.data.loaders import load
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.types import DT, ImpactEstimate, stack_estimates
from oipp_est.world.builtin import generate

PLANE = 0.63


class Recorder:
    """Wraps a controller and keeps every command it gave (batch 1)."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.commands = inner, inner.name, []

    def reset(self, batch: int) -> None:
        self.inner.reset(batch)

    def command(self, inp):
        u = self.inner.command(inp)
        self.commands.append(u[0].copy())
        return u


@pytest.fixture(scope="module")
def sim_throws():
    """Four simulated throws of different objects (truth known, measurement noise and glitches)."""
    ds = generate(1, seed=3)
    return [ds[i] for i in (0, 4, 9, 17)]


def offline_commands(predictor, ctrl_name, protocol, trajs, config, ekf, rng):
    """The offline closed loop's commands per throw (batched predictions, one trial each)."""
    robot = robot_config(protocol)
    cases = [prepare_case(tr, "seen", config) for tr in trajs]
    obs = observe_many(trajs, ekf)
    preds = predict_cases(predictor, cases, obs, config.plane_height)
    out = []
    for case, pred in zip(cases, preds, strict=True):
        pred = smooth_predictions(case, pred, config.target_smoothing)
        start = case.impact + rng.uniform(-0.5, 0.5, 2)
        rec = Recorder(make_controller(ctrl_name, robot, protocol))
        simulate_throw(case, pred, rec, robot, start[None])
        out.append((case, start, np.array(rec.commands), pred.points))
    return out


def catcher_commands(predictor, ctrl_name, protocol, traj, case, start, config, ekf):
    """The catcher's commands and targets at the offline ticks of one throw (simulated base from ``start``)."""
    robot = robot_config(protocol)
    catcher = Catcher(predictor, make_controller(ctrl_name, robot, protocol), robot,
                      CatcherConfig(plane_height=config.plane_height, history=config.history,
                                    target_smoothing=config.target_smoothing, ekf=ekf))
    catcher.reset(base_position=start)
    got, points = {}, {}
    for k in range(traj.n):
        cmd = catcher.step(traj.t[k], traj.p[k])
        if cmd.status == CATCHING:
            got[k], points[k] = cmd.velocity, cmd.impact[:2]
        if cmd.status == DONE:
            break
    ticks = [k for k in case.ticks if k in got]
    return np.array([got[k] for k in ticks]), len(ticks), np.array([points[k] for k in ticks])


CLASSICAL = ["newton", "ekf-physics"]
LEARNED = ["nae", "dpe", "oipp-nae", "oipp-dpe", "oipp-nae-fc", "oipp-nae-tr", "residual"]


@pytest.mark.parametrize("ctrl_name", ["pid", "pid-paper", "p", "mpc"])
@pytest.mark.parametrize("protocol_name", ["paper", "quadruped"])
def test_catcher_commands_equal_offline_loop_ekf_physics(sim_throws, ctrl_name, protocol_name):
    """EKF-physics with every controller under both protocols: the same predictions and covariances
    and the same commands to 1e-9 (measured: bit for bit, since the online and the batched
    covariance pass are the same arithmetic)."""
    check_equal("ekf-physics", ctrl_name, protocol_name, sim_throws, EKFConfig.preset("sim"), tol=1e-9,
                point_tol=1e-9)


SVR = pytest.param("svr", marks=pytest.mark.slow)
"""The SVR through the catcher takes the longest; the other predictors run the same checks quickly."""


@pytest.mark.parametrize("name", ["newton", SVR] + LEARNED)
def test_catcher_commands_equal_offline_loop_every_predictor(sim_throws, name, svr_train):
    """Every predictor through the quadruped PID: its online predictions and the commands equal the offline ones.

    Classical predictions agree to round-off (commands to 1e-9); the learned ones to float32
    round-off (1e-4 m), which the PID's gain carries into the command.
    """
    tol = 1e-9 if name in ("newton", "svr") else 1e-3
    check_equal(name, "pid", "quadruped", sim_throws, EKFConfig.preset("sim"), tol=tol, train=svr_train,
                point_tol=1e-9 if name in ("newton", "svr") else 1e-4)


@pytest.mark.parametrize("name", [SVR, "oipp-nae", "oipp-dpe"])
def test_catcher_catches_as_the_offline_loop_with_mpc(sim_throws, name, svr_train):
    """With the MPC, predictions equal only to round-off (SVR's 1e-14, the networks' float32) can flip
    the solver's discrete choices (iteration count, impact node), so the commands are compared by
    their outcome: the base ends within 5 mm of where the offline loop puts it."""
    check_equal(name, "mpc", "quadruped", sim_throws, EKFConfig.preset("sim"), tol=None, train=svr_train,
                miss_tol=5e-3)


@pytest.fixture(scope="module")
def svr_train():
    return generate(1, seed=11)


def check_equal(name, ctrl_name, protocol_name, trajs, ekf, tol, train=None, smoothing=0.0, point_tol=None,
                miss_tol=None):
    protocol = load_protocol(protocol_name)
    config = CatchConfig(plane_height=PLANE, target_smoothing=smoothing)
    kwargs = {"train": train} if name == "svr" else {}
    predictor = make_predictor(name, ekf=ekf, **kwargs)
    rng = np.random.default_rng(0)
    offline = offline_commands(predictor, ctrl_name, protocol, trajs, config, ekf, rng)
    for traj, (case, start, ref, ref_points) in zip(trajs, offline, strict=True):
        got, covered, points = catcher_commands(predictor, ctrl_name, protocol, traj, case, start, config, ekf)
        if point_tol is not None:
            np.testing.assert_allclose(points, ref_points[: points.shape[0]], atol=point_tol, rtol=0)
        assert covered >= case.ticks.size - 1, f"{traj.label}: catcher stopped early ({covered}/{case.ticks.size})"
        if tol is not None:
            np.testing.assert_allclose(got, ref[: got.shape[0]], atol=tol, rtol=0, err_msg=f"{name} {traj.label}")
        if miss_tol is not None:
            assert abs(end_miss(case, start, got, protocol) - end_miss(case, start, ref, protocol)) < miss_tol


def end_miss(case, start, commands, protocol):
    """Distance to the true impact at the impact instant of a base driven by ``commands`` (one per tick)."""
    robot = robot_config(protocol)
    base = Robot(robot, start[None])
    path = [base.position[0].copy()]
    for u in commands:
        path.append(base.step(u[None])[0])
    frac = np.clip((case.t_impact - case.t_ticks[len(commands) - 1]) / robot.dt, 0.0, 1.0)
    return float(np.linalg.norm(path[-2] + frac * (path[-1] - path[-2]) - case.impact))


def test_catcher_equal_offline_with_target_smoothing(sim_throws):
    check_equal("newton", "mpc", "quadruped", sim_throws, EKFConfig.preset("sim"), tol=1e-9, smoothing=0.05)


@pytest.mark.slow  # the same check on simulated throws is in the quick run above
@pytest.mark.filterwarnings("ignore:excluded")
def test_catcher_equal_offline_on_real_recordings(oipp_real):
    """Real-format throws (y-up CSV, timing glitches): same commands as the offline loop."""
    ds = load(oipp_real, "oipp-csv", plane_height=PLANE).dataset
    trajs = [ds[i] for i in np.linspace(0, len(ds) - 1, 4).round().astype(int)]
    for name in ("newton", "ekf-physics"):
        check_equal(name, "mpc", "quadruped", trajs, EKFConfig(), tol=1e-9, point_tol=1e-9)
    check_equal("oipp-nae", "pid", "quadruped", trajs, EKFConfig(), tol=1e-3, point_tol=1e-4)


def stream(catcher, traj, offset=0.0):
    return [catcher.step(t + offset, p) for t, p in zip(traj.t, traj.p, strict=True)]


def test_catcher_rearms_between_throws(sim_throws):
    """Two throws streamed back to back: each is tracked, caught and ended; the second as by a fresh catcher."""
    catcher = Catcher.from_names("newton", "pid", "paper")
    catcher.reset(base_position=np.zeros(2))
    first = stream(catcher, sim_throws[0])
    between = catcher.base
    offset = sim_throws[0].t[-1] + 1.0
    second = stream(catcher, sim_throws[1], offset=offset)
    for cmds in (first, second):
        statuses = [c.status for c in cmds]
        assert statuses[0] == TRACKING and DONE in statuses
        assert statuses.index(CATCHING) == 14
    assert first[0].throw == 1 and second[0].throw == 2 and catcher.throws == 2
    assert np.array_equal(between[1], np.zeros(2))
    fresh = Catcher.from_names("newton", "pid", "paper")
    fresh.reset(base_position=between[0])
    again = stream(fresh, sim_throws[1], offset=offset)
    np.testing.assert_array_equal([c.velocity for c in again], [c.velocity for c in second])


class Raising:
    name = "raising"

    def __init__(self, every: int) -> None:
        self.every, self.calls = every, 0

    def predict(self, obs, end, plane_height):
        self.calls += 1
        if self.calls % self.every == 0:
            raise RuntimeError("boom")
        if self.calls % self.every == 1:
            return ImpactEstimate(np.full(3, np.nan), np.nan)
        return ImpactEstimate(np.array([obs.p[end, 0] + 0.5, obs.p[end, 1], PLANE]), 0.4)

    def predict_many(self, queries, plane_height):
        return stack_estimates([self.predict(obs, end, plane_height) for obs, end in queries])


def limits_hold(cmds, robot):
    for c in cmds:
        assert np.isfinite(c.velocity).all()
        assert np.linalg.norm(c.velocity) <= robot.max_speed + 1e-12


@pytest.mark.parametrize("ctrl_name", ["pid", "mpc"])
@pytest.mark.parametrize("protocol_name", ["paper", "quadruped"])
def test_faults_never_stop_or_poison_the_catcher(sim_throws, ctrl_name, protocol_name):
    protocol = load_protocol(protocol_name)
    robot = robot_config(protocol)
    traj = sim_throws[0]
    rng = np.random.default_rng(1)
    t, p = traj.t.copy(), traj.p.copy()
    p[20] = np.nan  # missing frame
    p[22] = [np.inf, 0, 1]  # infinite
    p[24] = [1e3, 0, 1]  # absurd
    p[30] += [5.0, 0, 0]  # outlier
    catcher = Catcher(make_predictor("ekf-physics", ekf=EKFConfig.preset("sim")),
                      make_controller(ctrl_name, robot, protocol), robot, CatcherConfig(ekf=EKFConfig.preset("sim")))
    catcher.reset(base_position=traj.p[-1, :2] + rng.uniform(-0.5, 0.5, 2))
    cmds = []
    for k in range(traj.n):
        cmds.append(catcher.step(t[k], p[k]))
        if k == 26:
            cmds.append(catcher.step(t[k], p[k]))  # duplicated stamp
            cmds.append(catcher.step(t[k - 3], p[k - 3]))  # out of order
    limits_hold(cmds, robot)
    ev = catcher.events
    assert ev["bad_sample"] == 3 and ev["stale_stamp"] == 2
    assert DONE in [c.status for c in cmds]
    # a predictor that raises or answers NaN, and NaN base states, on a measured base
    catcher = Catcher(Raising(5), make_controller(ctrl_name, robot, protocol), robot)
    cmds = []
    for k in range(traj.n):
        base = (np.full(2, np.nan), np.zeros(2)) if k == 40 else (np.zeros(2), np.zeros(2))
        cmds.append(catcher.step(t[k], p[k], *base))
    limits_hold(cmds, robot)
    assert catcher.events["predictor_fault"] > 0 and catcher.events["predictor_nan"] > 0
    assert catcher.events["bad_base"] == 1
    assert any(c.status == CATCHING and np.linalg.norm(c.velocity) > 0 for c in cmds)


class Failing:
    name = "failing"

    def reset(self, batch):
        pass

    def command(self, inp):
        raise np.linalg.LinAlgError("solver failed")


def test_controller_failure_gives_a_stop_command(sim_throws):
    robot = robot_config(load_protocol("quadruped"))
    catcher = Catcher(make_predictor("newton"), Failing(), robot)
    catcher.reset(base_position=np.zeros(2))
    cmds = stream(catcher, sim_throws[0])
    assert catcher.events["controller_fault"] > 0
    assert all(np.array_equal(c.velocity, np.zeros(2)) for c in cmds)


def test_no_base_state_means_stand():
    catcher = Catcher.from_names("newton", "pid", "paper")
    t = np.arange(40) / 120
    p = np.column_stack([t, 0 * t, 2.0 - t])
    cmds = [catcher.step(tk, pk) for tk, pk in zip(t, p, strict=True)]
    assert catcher.events["no_base"] == 40 - 14
    assert all(np.array_equal(c.velocity, np.zeros(2)) for c in cmds)


def test_timing_split_and_config_errors():
    with pytest.raises(ValueError, match="history"):
        CatcherConfig(history=1)
    with pytest.raises(ValueError, match="max_gap"):
        CatcherConfig(max_gap=float("nan"))
    catcher = Catcher.from_names("ekf-physics", "mpc", "quadruped")
    catcher.reset(base_position=np.zeros(2))
    t = np.arange(40) / 120
    p = np.column_stack([t, 0 * t, 2.0 - t])
    cmd = [catcher.step(tk, pk) for tk, pk in zip(t, p, strict=True)][-1]
    assert cmd.status == CATCHING and cmd.timing.predict_ms > 0 and cmd.timing.control_ms > 0
    assert cmd.timing.total_ms >= cmd.timing.filter_ms + cmd.timing.predict_ms + cmd.timing.control_ms
    assert cmd.cov is not None and cmd.cov.shape == (2, 2)
    assert cmd.tti_var is None  # EKF-physics gives no time variance of its own


def test_the_command_carries_the_predictors_time_variance(sim_throws):
    """The shipped recommended predictor's error model gives the time to impact a variance: the
    catcher passes on the one of the estimate it plans with."""
    catcher = Catcher.from_names("recommended", "mpc", "quadruped")
    traj = sim_throws[0]
    catcher.reset(base_position=traj.p[-1, :2])
    cmds, planned = [], []
    for tk, pk in zip(traj.t, traj.p, strict=True):
        cmds.append(catcher.step(tk, pk))
        if cmds[-1].status == CATCHING:  # the estimate of this tick, asked again of the online form
            planned.append(catcher.online.predict(catcher.config.plane_height).tti_var)
    catching = [c for c in cmds if c.status == CATCHING]
    assert catching and all(c.tti_var is not None and c.tti_var > 0 for c in catching)
    assert [c.tti_var for c in catching] == pytest.approx(planned, rel=1e-12)
    table = catcher.online.table.error  # scaled per throw by its forecast residual: not only the bins' values
    assert table.tti_scale_exponent > 0 and not {c.tti_var for c in catching} <= set(table.tti_var.tolist())
    assert all(c.tti_var is None for c in cmds if c.status not in (CATCHING, DONE))


def test_missing_frames_are_held_and_jitter_is_not_a_gap(sim_throws):
    """A dropped frame: the base held the last command through it; a jittered stamp is no gap."""
    traj = sim_throws[0]
    keep = np.ones(traj.n, dtype=bool)
    keep[[30, 31]] = False
    catcher = Catcher.from_names("newton", "pid", "paper")
    catcher.reset(base_position=traj.p[-1, :2] + 0.4)
    for k in np.flatnonzero(keep)[:31]:  # samples 0..29, then 32
        cmd = catcher.step(traj.t[k], traj.p[k])
        if k == 29:
            before, held = catcher.base[0], cmd.velocity
    assert catcher.events["frame_gap"] == 1
    # after sample 32: ticks 30 and 31 held the command of 29, then tick 32's own command
    np.testing.assert_allclose(catcher.base[0], before + 2 * held * DT + cmd.velocity * DT, atol=1e-12)
    jittered = Catcher.from_names("newton", "pid", "paper")
    jittered.reset(base_position=np.zeros(2))
    noise = np.random.default_rng(0).uniform(-0.4, 0.4, traj.n) * DT
    for k in range(traj.n):
        jittered.step(traj.t[k] + noise[k], traj.p[k])
    assert jittered.events["frame_gap"] == 0


def test_a_missed_frame_is_commanded_from_the_prediction_and_its_late_sample_revises_it(sim_throws):
    """``step(t, None)``: the frame did not come; the tick is commanded (not held) and the filter
    predicts through it. Its sample arriving afterwards does not take the command back, but
    becomes the frame's measurement: the estimates from then on are those of a catcher that got
    it in time, to the bit."""
    traj = sim_throws[0]
    protocol = load_protocol("quadruped")
    robot = robot_config(protocol)
    ekf = EKFConfig.preset("sim")
    catchers = [Catcher(make_predictor("ekf-physics", ekf=ekf), make_controller("mpc", robot, protocol), robot,
                        CatcherConfig(ekf=ekf)) for _ in range(3)]
    start = traj.p[-1, :2] + 0.5
    for c in catchers:
        c.reset(base_position=start)
    missed, nan, on_time = catchers
    cmd = None
    for k in range(traj.n):
        if k == 40:
            a = missed.step(traj.t[k] + 0.2 * DT, None)  # the watchdog's stamp is the frame's due time
            b = nan.step(traj.t[k] + 0.2 * DT, np.full(3, np.nan))  # the same as a sample without position
            assert a.status == CATCHING and "missed_frame" in a.events and "bad_sample" in b.events
            np.testing.assert_array_equal(a.velocity, b.velocity)
            assert np.linalg.norm(a.velocity - cmd.velocity) > 0  # a new command, not the held one
            late = missed.step(traj.t[k], traj.p[k])  # the frame's own sample, too late
            assert late.events == ("late_sample", "late_update") and np.array_equal(late.velocity, a.velocity)
            assert missed.step(traj.t[k], traj.p[k]).events == ("stale_stamp",)  # once only
            on_time.step(traj.t[k], traj.p[k])
            continue
        cmd = missed.step(traj.t[k], traj.p[k])
        ref = on_time.step(traj.t[k], traj.p[k])
        assert nan.step(traj.t[k], traj.p[k]).status == cmd.status
        if cmd.status == DONE:
            break
        if k > 40:
            np.testing.assert_array_equal(cmd.impact, ref.impact)
            np.testing.assert_array_equal(cmd.cov, ref.cov)
    assert k > 60 and ref.status == DONE
    assert missed.events["missed_frame"] == 1 and missed.events["late_update"] == 1
    assert "frame_gap" not in missed.events and "late_sample" not in nan.events


class _NoRevise:
    """An online form without ``revise`` (a user's): its late samples are ignored."""

    def __init__(self, inner) -> None:
        self.inner, self.name, self.filter_config = inner, inner.name, inner.filter_config

    def reset(self) -> None:
        self.inner.reset()

    def update(self, t, z, post) -> None:
        self.inner.update(t, z, post)

    def predict(self, plane_height):
        return self.inner.predict(plane_height)


@pytest.mark.parametrize("name", ["newton", "oipp-nae", "recommended", "no-revise"])
def test_a_late_sample_revises_every_online_form(sim_throws, name):
    """Newton's and the networks' growing history, the fusion's two members; a late sample after the
    next frame came, or for a form that cannot revise, is ignored."""
    from oipp_est.online import online_form

    traj = sim_throws[1]
    protocol = load_protocol("quadruped")
    robot = robot_config(protocol)
    ekf = EKFConfig.preset("sim")
    predictor = make_predictor("ekf-physics" if name == "no-revise" else name, ekf=ekf)

    def form():  # each catcher its own online form
        return _NoRevise(online_form(predictor)) if name == "no-revise" else predictor

    late, on_time, too_late = (Catcher(form(), make_controller("pid", robot, protocol), robot,
                                       CatcherConfig(ekf=ekf)) for _ in range(3))
    for c in (late, on_time, too_late):
        c.reset(base_position=traj.p[-1, :2] + 0.5)
    for k in range(50):
        if k == 30:
            late.step(traj.t[k], None)
            events = late.step(traj.t[k], traj.p[k]).events
            assert events == (("late_sample",) if name == "no-revise" else ("late_sample", "late_update"))
            too_late.step(traj.t[k], None)
            on_time.step(traj.t[k], traj.p[k])
            continue
        got, ref, too = (c.step(traj.t[k], traj.p[k]) for c in (late, on_time, too_late))
        if k == 31:
            assert too_late.step(traj.t[30], traj.p[30]).events == ("late_sample",)  # frame 31 came before it
        if k > 31:
            assert got.status == ref.status == CATCHING
            same, other = (too, ref) if name == "no-revise" else (ref, too)
            np.testing.assert_array_equal(got.impact, same.impact)
            if k < 35:  # (Newton's window forgets the sample later)
                assert not np.array_equal(got.impact, other.impact)


class ScheduledEndpoint:
    """A catcher endpoint in memory on a simulated clock: item k (a sample's stamp and position, or
    a time and an object name) arrives at its stamp, a poll
    that finds nothing due moves the clock to the next arrival or by its timeout, and stepping the
    catcher takes no time, so what ``serve`` does depends on the stamps alone, not on the load."""

    def __init__(self, samples) -> None:
        self.pending, self.commands = list(samples), []
        self.now = self.pending[0][0]

    def clock(self) -> float:
        return self.now

    def poll(self, timeout):
        from oipp_ctrl.runtime.transport import Sample
        if not self.pending or self.pending[0][0] > self.now:
            self.now = min(self.now + timeout, self.pending[0][0] if self.pending else math.inf)
        due = [s for s in self.pending if s[0] <= self.now]
        self.pending = self.pending[len(due):]
        from oipp_ctrl.runtime.transport import ObjectName  # an item (t, "name") is an object name
        return [ObjectName(p, self.now) if isinstance(p, str) else Sample(t, p, k, self.now)
                for k, (t, p) in enumerate(due)]

    def publish_command(self, stamp, velocity, seq):
        self.commands.append((stamp, velocity.copy()))

    def publish_impact(self, stamp, point, time_to_impact):
        pass


class CollectorWatch(ScheduledEndpoint):
    """Records, at every poll, whether the collector runs and how many objects are frozen out of it."""

    def __init__(self, samples) -> None:
        super().__init__(samples)
        self.seen = []

    def poll(self, timeout):
        import gc

        self.seen.append((gc.isenabled(), gc.get_freeze_count()))
        return super().poll(timeout)


def test_serve_keeps_the_collector_off_the_objects_it_started_with(sim_throws):
    import gc

    from oipp_ctrl.runtime.serve import serve

    traj = sim_throws[0]
    catcher = Catcher.from_names("newton", "pid", "quadruped", ekf=EKFConfig.preset("sim"))
    catcher.reset(base_position=traj.p[-1, :2])
    endpoint = CollectorWatch([(traj.t[k], traj.p[k]) for k in range(20)])
    before = gc.isenabled(), gc.get_freeze_count()
    serve(catcher, endpoint, measured_base=False, idle_exit=0.2, clock=endpoint.clock)
    assert all(not enabled and frozen > 1000 for enabled, frozen in endpoint.seen)
    assert (gc.isenabled(), gc.get_freeze_count()) == before  # as it was, after


@pytest.mark.parametrize("watchdog", [True, False])
def test_serve_watchdog_commands_the_frames_that_did_not_come(sim_throws, watchdog):
    """Frames 40 and 41 never arrive: with the watchdog each gets a command stamped one period
    after the previous frame, as ``step(t, None)`` gives it; without, the next sample bridges the gap."""
    from oipp_ctrl.runtime.serve import serve

    traj = sim_throws[0]
    drop = {40, 41}
    samples = [(traj.t[k], traj.p[k]) for k in range(traj.n) if k not in drop]
    start = traj.p[-1, :2] + 0.5
    catcher = Catcher.from_names("ekf-physics", "pid", "quadruped", ekf=EKFConfig.preset("sim"))
    catcher.reset(base_position=start)
    endpoint = ScheduledEndpoint(samples)
    stats = serve(catcher, endpoint, measured_base=False, frame_timeout=0.003 if watchdog else None, idle_exit=0.3,
                  clock=endpoint.clock)
    stamps = [s for s, _ in endpoint.commands]
    assert stats.samples == len(samples)
    if not watchdog:
        assert stats.missed_frames == 0 and catcher.events["frame_gap"] == 1 and len(stamps) == len(samples)
        return
    assert stats.missed_frames == 2 and catcher.events["missed_frame"] == 2 and "frame_gap" not in catcher.events
    np.testing.assert_allclose([stamps[40], stamps[41]], [traj.t[39] + DT, traj.t[39] + 2 * DT], atol=1e-12)
    ref = Catcher.from_names("ekf-physics", "pid", "quadruped", ekf=EKFConfig.preset("sim"))
    ref.reset(base_position=start)
    expected = [ref.step(stamps[k], None if k in drop else traj.p[k]).velocity for k in range(len(stamps))]
    np.testing.assert_array_equal(np.array([v for _, v in endpoint.commands]), np.array(expected))


class Biased:
    """Stand-in predictor: the measured impact of one throw, 0.3 m off in x, with the exact time to go."""

    name = "biased"

    def __init__(self, traj, offset: float) -> None:
        from oipp_est.impact import trajectory_impact

        imp = trajectory_impact(traj, PLANE, truth=False)
        self.point, self.instant, self.t0, self.offset = imp.point, imp.time, traj.t[0], offset

    def predict(self, obs, end, plane_height):
        t = obs.t[end] - obs.t[0] + self.t0  # the stream's stamps may be shifted: time since the throw began
        return ImpactEstimate(self.point + np.array([self.offset, 0.0, 0.0]), self.instant - t)

    def predict_many(self, queries, plane_height):
        return stack_estimates([self.predict(obs, end, plane_height) for obs, end in queries])


def test_the_catcher_learns_an_objects_bias_from_its_landed_throws(sim_throws):
    """The first throw of an object is answered as without adaptation; once it lands, the memory
    holds its errors against the impact measured at the plane, and the next throw's targets lose
    the bias, as the posterior's closed form says. Other objects, dropped throws and the warm-up
    teach nothing."""
    from oipp_est.adaptation import AdaptationPrior, ObjectMemory

    traj = sim_throws[0]
    eye = np.eye(3)[None]
    prior = AdaptationPrior((0.0, math.inf), np.array([1e-6]), np.ones(1, dtype=int), 0.04 * eye, 1e-4 * eye,
                            1e-4 * eye, np.ones(1), np.ones(1))
    memory = ObjectMemory(prior)
    robot = robot_config(load_protocol("quadruped"))
    catcher = Catcher(Biased(traj, 0.3), make_controller("pid", robot, load_protocol("quadruped")), robot,
                      CatcherConfig(plane_height=PLANE, ekf=EKFConfig.preset("sim")), memory=memory)
    plain = Catcher(Biased(traj, 0.3), make_controller("pid", robot, load_protocol("quadruped")), robot,
                    CatcherConfig(plane_height=PLANE, ekf=EKFConfig.preset("sim")))
    catcher.warm_up()
    assert memory.n_throws("") == 0
    catcher.object_name = "disc"
    truth = Biased(traj, 0.0).point[:2]
    for c in (catcher, plain):
        c.reset(base_position=truth + [0.4, -0.2])
    first, alone = stream(catcher, traj), stream(plain, traj)
    np.testing.assert_array_equal([c.velocity for c in first], [c.velocity for c in alone])
    assert memory.n_throws("disc") == 1
    (means,) = memory.throw_means("disc")
    # 0.3 m, in the throw's own frame; the catcher's crossing is between the samples its filter accepted
    np.testing.assert_allclose(np.linalg.norm(means[0][:2]), 0.3, atol=1e-4)
    np.testing.assert_allclose(means[0][2], 0.0, atol=1e-4)  # the time to go was exact
    offset = traj.t[-1] + 1.0
    second = stream(catcher, traj, offset=offset)
    shrink = 0.04 / (0.04 + 1e-4)  # n T / (S + n T) with n = 1
    for cmds, left in ((first, 0.3), (second, 0.3 * (1.0 - shrink))):
        aimed = np.array([c.impact[:2] for c in cmds if c.status == CATCHING])
        # x as the closed form says; y within the spread of the filter's heading over the throw (the
        # bias is learned and applied in each tick's frame of the filtered velocity)
        np.testing.assert_allclose(aimed[:, 0] - truth[0], left, atol=1e-3)
        np.testing.assert_allclose(aimed[:, 1] - truth[1], 0.0, atol=0.01)
    catching = [c for c in second if c.status == CATCHING]
    assert all(c.cov is not None and np.isfinite(c.cov).all() and c.tti_var > 0 for c in catching)
    assert memory.n_throws("disc") == 2
    catcher.object_name = "ball"  # another object starts from the prior: no correction
    third = stream(catcher, traj, offset=2 * offset)
    aimed = np.array([c.impact[:2] for c in third if c.status == CATCHING])
    np.testing.assert_allclose(aimed - truth, np.tile([0.3, 0.0], (len(aimed), 1)), atol=1e-9)
    half = traj.n // 2  # a throw dropped on a gap: nothing learned
    for k in range(half):
        catcher.step(3 * offset + traj.t[k], traj.p[k])
    catcher.step(3 * offset + traj.t[half] + 1.0, traj.p[half])
    assert memory.n_throws("ball") == 1 and memory.n_throws("disc") == 2


def test_serve_flags_give_the_catcher_a_memory_from_a_prior_file_or_a_cv_json(tmp_path):
    import json

    from oipp_ctrl.cli import build_parser
    from oipp_ctrl.cli.catcher_args import build_catcher, load_adaptation_prior
    from oipp_est.adaptation import AdaptationPrior

    eye = np.eye(3)[None]
    prior = AdaptationPrior((0.0, math.inf), np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye,
                            0.02 * eye, np.ones(1), np.ones(1))
    bare, cv_json = tmp_path / "prior.json", tmp_path / "cv.json"
    bare.write_text(json.dumps(prior.as_dict()))
    cv_json.write_text(json.dumps({"predictors": {"ekf-physics": {"adapted": {"prior": prior.as_dict()}},
                                                  "svr": {"ie": {}}}}))
    for path in (bare, cv_json):
        args = build_parser().parse_args(["serve", "--predictor", "ekf-physics", "--controller", "pid",
                                          "--adapt", str(path), "--object", "frisbee", "--adapt-window", "5"])
        catcher = build_catcher(args)
        assert catcher.object_name == "frisbee" and catcher.memory.window == 5
        np.testing.assert_array_equal(catcher.memory.prior.between, prior.between)
    assert build_catcher(build_parser().parse_args(["serve", "--controller", "pid"])).memory is None
    with pytest.raises(SystemExit, match=r"no adapted prior of predictor 'svr'"):
        load_adaptation_prior(str(cv_json), "svr")
    (tmp_path / "bad.json").write_text(json.dumps({"edges": [0, "inf"]}))
    with pytest.raises(SystemExit, match="missing field 'centres'"):
        load_adaptation_prior(str(tmp_path / "bad.json"), "ekf-physics")
    with pytest.raises(SystemExit, match="cannot read a JSON file"):
        load_adaptation_prior(str(tmp_path / "none.json"), "ekf-physics")


def test_serve_keeps_the_memory_in_a_file_across_runs(tmp_path):
    import json

    from oipp_ctrl.cli import build_parser
    from oipp_ctrl.cli.catcher_args import adaptation_memory
    from oipp_est.adaptation import AdaptationPrior, ObjectMemory

    eye = np.eye(3)[None]
    prior = AdaptationPrior((0.0, math.inf), np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye,
                            0.02 * eye, np.ones(1), np.ones(1))
    other = AdaptationPrior(**{**prior.__dict__, "between": 0.09 * eye})
    for name, p in (("prior.json", prior), ("other.json", other)):
        (tmp_path / name).write_text(json.dumps(p.as_dict()))
    store = tmp_path / "memory.json"

    def parse(*flags):
        return build_parser().parse_args(["serve", "--controller", "pid", "--object", "disc", *flags])

    with pytest.raises(SystemExit, match="does not exist yet: give --adapt the prior"):
        adaptation_memory(parse("--adapt-memory", str(store)))
    fresh = adaptation_memory(parse("--adapt", str(tmp_path / "prior.json"), "--adapt-memory", str(store)))
    assert fresh.n_throws("disc") == 0
    fresh.record("disc", np.full((2, 3), 0.1), np.array([0.2, 0.4]))
    store.write_text(json.dumps(fresh.as_dict()))  # what serve writes on exit
    with_prior = ("--adapt", str(tmp_path / "prior.json"), "--adapt-memory", str(store))
    for flags in (("--adapt-memory", str(store)), with_prior):
        again = adaptation_memory(parse(*flags))
        assert isinstance(again, ObjectMemory) and again.n_throws("disc") == 1
    with pytest.raises(SystemExit, match="learned under another prior"):
        adaptation_memory(parse("--adapt", str(tmp_path / "other.json"), "--adapt-memory", str(store)))
    store.write_text(json.dumps({"prior": prior.as_dict(), "throws": {"disc": [{"9": [0, 0, 0]}]}}))
    with pytest.raises(SystemExit, match=r"--adapt-memory .*memory.json: ObjectMemory.throws\['disc'\]\[0\]\['9'\]"):
        adaptation_memory(parse("--adapt-memory", str(store)))


def test_serve_writes_its_memory_on_exit(tmp_path):
    import json
    import socket

    from oipp_ctrl.cli import main
    from oipp_est.adaptation import AdaptationPrior

    eye = np.eye(3)[None]
    prior = AdaptationPrior((0.0, math.inf), np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye,
                            0.02 * eye, np.ones(1), np.ones(1))
    (tmp_path / "prior.json").write_text(json.dumps(prior.as_dict()))
    ports = []
    for _ in range(2):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            ports.append(str(s.getsockname()[1]))
    store = tmp_path / "memory.json"
    assert main(["serve", "--controller", "pid", "--transport", "udp", "--catcher-port", ports[0], "--source-port",
                 ports[1], "--sim-base", "--idle-exit", "0.2", "--adapt", str(tmp_path / "prior.json"),
                 "--object", "disc", "--adapt-memory", str(store)]) == 0
    saved = json.loads(store.read_text())
    assert saved["throws"] == {} and saved["prior"] == json.loads(json.dumps(prior.as_dict()))


def test_the_catchers_memory_is_what_the_offline_tick_posteriors_learn(sim_throws):
    """Two throws of one object, measured only (no truth: both sides score against the measured
    crossing): after the first lands, the online catcher's memory holds what
    ``tick_posteriors`` learns offline from the same throw's ticks, and its posterior for the
    second throw is the one the offline catch of ``--adapt`` applies."""
    from oipp_ctrl.catching import tick_posteriors
    from oipp_est.adaptation import AdaptationPrior, ObjectMemory
    from oipp_est.types import Trajectory

    eye = np.broadcast_to(np.eye(3), (3, 3, 3))
    prior = AdaptationPrior((0.0, 0.2, 0.5, math.inf), np.array([0.1, 0.35, 0.7]), np.ones(3, dtype=int),
                            0.04 * eye, 0.01 * eye, 0.02 * eye, np.ones(3), np.ones(3))
    trajs = [Trajectory(tr.t, tr.p, "disc", i) for i, tr in enumerate(sim_throws[:2])]
    ekf = EKFConfig.preset("sim")
    config = CatchConfig(plane_height=PLANE)
    cases = [prepare_case(tr, "unseen", config) for tr in trajs]
    observations = observe_many(trajs, ekf)
    preds = predict_cases(make_predictor("ekf-physics", ekf=ekf), cases, observations, PLANE)
    offline = tick_posteriors(prior, cases, preds, observations)

    memory = ObjectMemory(prior)
    catcher = Catcher.from_names("ekf-physics", "pid", "quadruped", ekf=ekf)
    catcher.memory, catcher.object_name = memory, "disc"
    catcher.reset(base_position=cases[0].impact + 0.3)
    assert DONE in [c.status for c in stream(catcher, trajs[0])]
    assert memory.n_throws("disc") == 1
    mean, cov, _ = memory.posterior("disc")
    assert np.abs(mean).max() > 1e-3  # it learned something
    np.testing.assert_allclose(mean, offline[cases[1].label][0], rtol=0, atol=1e-12)  # measured: 2e-17
    np.testing.assert_allclose(cov, offline[cases[1].label][1], rtol=1e-9, atol=1e-12)
    assert not offline[cases[0].label][0].any()


def test_serve_applies_an_object_name_from_the_next_throw_on():
    """Names arrive on the transport between (and once during) throws: each throw learns under
    the name it started with, a name given mid-throw applies to the throw after it."""
    from oipp_ctrl.runtime.serve import serve
    from oipp_est.adaptation import AdaptationPrior, ObjectMemory

    ds = generate(3, seed=3)
    throws = list(ds.select([ds.objects[0]]))[:3]
    eye = np.eye(3)[None]
    prior = AdaptationPrior((0.0, math.inf), np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye,
                            0.02 * eye, np.ones(1), np.ones(1))
    items, offset = [], 0.0
    for i, tr in enumerate(throws):
        if i != 1:
            items.append((offset + tr.t[0] - 0.5, "a" if i == 0 else "b"))
        samples = [(offset + t, p) for t, p in zip(tr.t, tr.p, strict=True)]
        if i == 1:  # a name during the second throw: for the third
            samples.insert(len(samples) // 2, (samples[len(samples) // 2][0], "c"))
        items += samples
        offset += tr.t[-1] - tr.t[0] + 2.0
    # "b" comes before the third throw, after "c": the third throw is b's
    endpoint = ScheduledEndpoint(items)
    catcher = Catcher.from_names("ekf-physics", "pid", "quadruped", ekf=EKFConfig.preset("sim"))
    catcher.memory = ObjectMemory(prior)
    catcher.reset(base_position=throws[0].p[-1, :2])
    stats = serve(catcher, endpoint, measured_base=False, idle_exit=3.0, clock=endpoint.clock)
    assert stats.object_names == ["a", "c", "b"] and catcher.throws == 3
    memory = catcher.memory
    assert (memory.n_throws("a"), memory.n_throws("b"), memory.n_throws("c")) == (2, 1, 0)
    assert catcher.object_name == "b"
    report = stats.to_dict(catcher)
    assert report["object_names"] == ["a", "c", "b"] and report["memory"] == {"a": 2, "b": 1}

