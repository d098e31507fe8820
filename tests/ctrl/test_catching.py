"""Closed loop on synthetic parabolas: oracle reaches every reachable target, seeds, batching."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_ctrl.catching import (
    CatchConfig,
    ThrowPredictions,
    adapted_predictions,
    bound_rates,
    handover_name,
    handover_predictions,
    oracle_predictions,
    predict_cases,
    prediction_errors,
    prepare_case,
    run_controller,
    smooth_predictions,
    success_rates,
    tick_posteriors,
    trial_starts,
)
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.pid import PIDController, paper_pid
from oipp_est.impact import path_impact
from oipp_est.types import ImpactBatch
from tests.synth import parabola

SAMPLES = 192
"""1.6 s of flight at 120 Hz, of which each throw keeps the samples above 0.2 m."""


class StandIn:
    """Stand-in predictor: the true parabola's impact seen through a bias that shrinks to zero."""

    name = "stand-in"

    def __init__(self, bias: float) -> None:
        self.bias = bias
        self.calls = 0

    def predict_many(self, queries, plane_height):
        self.calls += 1
        pts, tti = [], []
        for obs, end in queries:
            imp = path_impact(obs.t, obs.p, plane_height)
            left = imp.time - obs.t[end]
            pts.append(imp.point + np.array([self.bias * left, 0.0, 0.0]))
            tti.append(left)
        return ImpactBatch(np.array(pts), np.array(tti))


class Obs:
    def __init__(self, traj):
        self.t, self.p = traj.t, traj.p


def _cases(config, n=3):
    flights = [parabola(SAMPLES, p0=(0.0, 0.0, 1.6), v0=(2.5 + 0.3 * i, 0.4 * i, 2.0)).above(0.2) for i in range(n)]
    trajs = [fl.trajectory("ball" if i % 2 == 0 else "box", i, truth=True) for i, fl in enumerate(flights)]
    groups = ["seen" if i % 2 == 0 else "unseen" for i in range(n)]
    return trajs, [prepare_case(tr, g, config) for tr, g in zip(trajs, groups, strict=True)]


@pytest.mark.parametrize("accel", [None, 4.0])
def test_oracle_mpc_catches_every_reachable_trial(accel):
    from oipp_ctrl.robot import RobotConfig

    robot = RobotConfig(accel_limit=accel)
    config = CatchConfig(trials_per_object=16, start_radius=1.5 if accel else 2.0)
    _, cases = _cases(config)
    preds = [oracle_predictions(c) for c in cases]
    starts = trial_starts(cases, config)
    res = run_controller(cases, preds, starts, lambda: MPCController(MPCConfig(), robot), robot)
    from oipp_ctrl.catching import physical_bound

    # the planning frame puts a polygon vertex on the straight approach: only the polygons'
    # safety shrink (speed_margin) of the acceleration limit is given up
    cfg = MPCConfig()
    plan_robot = robot if accel is None else RobotConfig(accel_limit=accel * (1 - cfg.speed_margin))
    for case, st, miss in zip(cases, starts, res["miss"], strict=True):
        bound = physical_bound(case, st, plan_robot, (0.05,))[:, 0]
        # a 2 m disc holds unreachable trials too: the check must see both kinds
        assert np.all(miss[bound] <= 0.05)
    all_bound = np.concatenate([physical_bound(c, s, robot, (0.05,))[:, 0] for c, s in zip(cases, starts, strict=True)])
    assert 0.2 < all_bound.mean() < 1.0
    assert res["fallbacks"] <= 0.1 * res["solves"]


def test_pid_speed_limited_trials_match_distance_over_time():
    from oipp_ctrl.robot import RobotConfig

    robot = RobotConfig()
    config = CatchConfig(trials_per_object=30, start_radius=0.3)
    _, cases = _cases(config)
    preds = [oracle_predictions(c) for c in cases]
    starts = trial_starts(cases, config)
    res = run_controller(cases, preds, starts, lambda: PIDController(paper_pid(), robot), robot)
    rates = success_rates(cases, res["miss"], config.radii)
    # 0.3 m at 2.5 m/s takes 0.12 s of ~0.7 s: the paper PID with the oracle always catches
    assert rates["seen"]["0.05"] == 1.0 and rates["unseen"]["0.05"] == 1.0
    assert bound_rates(cases, starts, robot, config.radii)["seen"]["0.05"] == 1.0


def test_predictions_computed_once_and_deterministic():
    from oipp_ctrl.robot import RobotConfig

    robot = RobotConfig(accel_limit=4.0, latency=0.03)
    config = CatchConfig(trials_per_object=10, start_radius=1.0, seed=7)
    trajs, cases = _cases(config)
    stand_in = StandIn(bias=0.5)
    preds = predict_cases(stand_in, cases, [Obs(tr) for tr in trajs], config.plane_height)
    assert stand_in.calls == 1
    runs = [run_controller(cases, preds, trial_starts(cases, config),
                           lambda: MPCController(MPCConfig(), robot), robot) for _ in range(2)]
    for a, b in zip(runs[0]["miss"], runs[1]["miss"], strict=True):
        np.testing.assert_array_equal(a, b)
    other = trial_starts(cases, CatchConfig(trials_per_object=10, start_radius=1.0, seed=8))
    assert not np.allclose(other[0], trial_starts(cases, config)[0])


def test_biased_prediction_misses_more_than_oracle():
    from oipp_ctrl.robot import RobotConfig

    robot = RobotConfig()
    config = CatchConfig(trials_per_object=20)
    trajs, cases = _cases(config)
    starts = trial_starts(cases, config)
    make = lambda: PIDController(paper_pid(), robot)  # noqa: E731
    late = predict_cases(StandIn(bias=3.0), cases, [Obs(tr) for tr in trajs], config.plane_height)
    good = run_controller(cases, [oracle_predictions(c) for c in cases], starts, make, robot)
    bad = run_controller(cases, late, starts, make, robot)
    assert np.mean(np.concatenate(bad["miss"])) > np.mean(np.concatenate(good["miss"]))


def test_short_throw_is_skipped_with_warning():
    tr = parabola(SAMPLES, p0=(0.0, 0.0, 0.7), v0=(1.0, 0.0, -3.0)).above(0.2).trajectory("ball", truth=True)
    with pytest.warns(UserWarning, match="skipped"):
        assert prepare_case(tr, "seen", CatchConfig()) is None


def test_prediction_errors_are_zero_for_the_oracle_and_measure_a_bias():
    config = CatchConfig()
    trajs, cases = _cases(config)
    oracle = prediction_errors(cases, [oracle_predictions(c) for c in cases])
    assert oracle["point"] == pytest.approx(0.0, abs=1e-12) and oracle["time"] == pytest.approx(0.0, abs=1e-12)
    biased = prediction_errors(cases, predict_cases(StandIn(bias=0.5), cases, [Obs(tr) for tr in trajs],
                                                    config.plane_height))
    # the stand-in's bias is 0.5 m per second left: its mean over the ticks is 0.5 * mean(time left)
    left = np.concatenate([c.t_impact - c.t_ticks for c in cases])
    assert biased["point"] == pytest.approx(0.5 * left.mean(), rel=0.05)


def test_target_smoothing_keeps_a_steady_prediction_and_lags_a_step_by_tau():
    _, cases = _cases(CatchConfig())
    case = cases[0]
    oracle = oracle_predictions(case)
    same = smooth_predictions(case, oracle, 0.05)
    np.testing.assert_allclose(same.points, oracle.points, atol=1e-12)
    np.testing.assert_allclose(same.time_to_go, oracle.time_to_go, atol=1e-12)  # a steady impact instant
    assert smooth_predictions(case, oracle, 0.0) is oracle
    k = case.ticks.size
    points = np.zeros((k, 2))
    points[k // 2 :] = [1.0, 0.0]  # the prediction jumps by 1 m half-way; the first 3 ticks are invalid
    valid = np.arange(k) >= 3
    step = ThrowPredictions(points, oracle.time_to_go, valid)
    out = smooth_predictions(case, step, 0.05)
    elapsed = case.t_ticks[k // 2 :] - case.t_ticks[k // 2 - 1]
    np.testing.assert_allclose(out.points[k // 2 :, 0], 1.0 - np.exp(-elapsed / 0.05), atol=1e-9)
    np.testing.assert_array_equal(out.valid, valid)
    with pytest.raises(ValueError):
        CatchConfig(target_smoothing=-1.0)


@pytest.mark.parametrize("with_cov", [False, True])
def test_a_handover_gives_the_truth_on_its_side_of_the_time_and_the_predictions_on_the_other(with_cov):
    _, cases = _cases(CatchConfig())
    case = cases[0]
    k = case.ticks.size
    rng = np.random.default_rng(3)
    cov = np.tile(np.eye(2) * 0.04, (k, 1, 1)) if with_cov else None
    valid = np.arange(k) >= 5
    pred = ThrowPredictions(case.impact + rng.normal(0.0, 0.3, (k, 2)), rng.uniform(0.1, 1.0, k), valid, cov)
    true_ttg = case.t_impact - case.t_ticks
    at = float(np.median(true_ttg))
    early = handover_predictions(case, pred, at, truth_early=True)
    late = handover_predictions(case, pred, at, truth_early=False)
    first = true_ttg >= at
    assert 0 < first.sum() < k
    for out, truth in ((early, first), (late, ~first)):
        np.testing.assert_array_equal(out.points[truth], np.tile(case.impact, (truth.sum(), 1)))
        np.testing.assert_array_equal(out.time_to_go[truth], true_ttg[truth])
        np.testing.assert_array_equal(out.points[~truth], pred.points[~truth])
        np.testing.assert_array_equal(out.time_to_go[~truth], pred.time_to_go[~truth])
        np.testing.assert_array_equal(out.valid, valid | truth)
        if with_cov:
            assert (out.cov[truth] == 0).all()
            np.testing.assert_array_equal(out.cov[~truth], cov[~truth])
        else:
            assert out.cov is None
    assert pred.points[first].std() > 0  # the input is untouched
    # at 0 s the truth-early variant is the oracle, the truth-late one the predictor
    zero = handover_predictions(case, pred, 0.0, truth_early=True)
    np.testing.assert_array_equal(zero.points, oracle_predictions(case).points)
    np.testing.assert_array_equal(handover_predictions(case, pred, 0.0, truth_early=False).points, pred.points)
    assert handover_name("ekf-physics", 0.25, True) == "ekf-physics+truth-early@0.25"
    assert handover_name("dpe", 0.4, False) == "dpe+truth-late@0.4"
    for bad in (-0.1, np.inf, np.nan):
        with pytest.raises(ValueError, match="handover time"):
            handover_predictions(case, pred, bad, truth_early=True)


def _uneven_cases(config, n=4):
    """Throws of different flight times (so of different tick counts), of two objects."""
    flights = [parabola(SAMPLES, p0=(0.0, 0.0, 1.6), v0=(2.5, 0.3 * i, 1.4 + 0.4 * i)).above(0.2) for i in range(n)]
    cases = [prepare_case(fl.trajectory("ball" if i % 2 == 0 else "box", i, truth=True),
                          "seen" if i % 2 == 0 else "unseen", config) for i, fl in enumerate(flights)]
    assert len({c.ticks.size for c in cases}) == n
    return cases


def _noisy_predictions(cases, rng, cov=False):
    """Per-tick predictions that wander around the truth, invalid for the first ticks, one target not finite."""
    out = []
    for i, case in enumerate(cases):
        k = case.ticks.size
        points = case.impact + rng.normal(0.0, 0.2, (k, 2)) * np.linspace(1.0, 0.0, k)[:, None]
        valid = np.arange(k) >= 2 + i
        if i == 1:
            points[k // 2] = np.nan  # a bad target: the PID's safe stop for that tick
        if i == 0:
            points[-1] = np.inf  # at the last tick of a throw shorter than others
        covs = np.tile(np.eye(2) * 0.01, (k, 1, 1)) if cov else None
        out.append(ThrowPredictions(points, case.t_impact - case.t_ticks + rng.normal(0.0, 0.01, k), valid, covs))
    return out


@pytest.mark.parametrize("robot_kw", [{}, {"accel_limit": 4.0, "latency": 0.03}])
@pytest.mark.parametrize("controller", ["pid", "pid-paper", "p"])
def test_trials_of_several_throws_in_one_batch_are_the_per_throw_outcomes_to_the_bit(controller, robot_kw):
    from oipp_ctrl.catching import rows_independent, simulate_throw, simulate_throws
    from oipp_ctrl.protocol import load_protocol
    from oipp_ctrl.registry import make_controller
    from oipp_ctrl.robot import RobotConfig

    robot, protocol = RobotConfig(**robot_kw), load_protocol("quadruped" if robot_kw else "paper")
    config = CatchConfig(trials_per_object=7, start_radius=0.8)
    cases = _uneven_cases(config)
    starts = trial_starts(cases, config)
    preds = _noisy_predictions(cases, np.random.default_rng(2))
    make = lambda: make_controller(controller, robot, protocol)  # noqa: E731
    assert rows_independent(make())
    together = simulate_throws(cases, preds, make(), robot, starts)
    for case, pred, st, out in zip(cases, preds, starts, together, strict=True):
        alone = simulate_throw(case, pred, make(), robot, st)
        np.testing.assert_array_equal(out.miss, alone.miss)
        np.testing.assert_array_equal(out.path, alone.path)
        assert out.path.shape == (case.ticks.size + 1, st.shape[0], 2)
    # run_controller takes the batched path for the PID, and counts the same faults
    batched, single = make(), make()
    res = run_controller(cases, preds, starts, lambda: batched, robot, keep_paths=2)
    for case, pred, st, miss in zip(cases, preds, starts, res["miss"], strict=True):
        np.testing.assert_array_equal(miss, simulate_throw(case, pred, single, robot, st).miss)
    assert batched.faults == single.faults > 0
    assert [p.shape for p in res["paths"]] == [(c.ticks.size + 1, 2) for c in cases[:2]]


def test_the_mpc_keeps_one_batch_per_throw():
    from oipp_ctrl.catching import rows_independent
    from oipp_ctrl.robot import RobotConfig

    assert not rows_independent(MPCController(MPCConfig(), RobotConfig()))


def test_tick_inputs_of_one_throw_are_its_predictions_for_every_trial():
    from oipp_ctrl.catching import _tick_inputs

    cases = _uneven_cases(CatchConfig(), n=2)
    preds = _noisy_predictions(cases, np.random.default_rng(3), cov=True)
    sizes = np.array([c.ticks.size for c in cases])
    owner = np.array([0, 1, 1])
    targets, ttg, valid, cov = _tick_inputs(preds, sizes, owner, int(sizes.max()))
    for r, j in enumerate(owner):
        k = sizes[j]
        np.testing.assert_array_equal(targets[:k, r], preds[j].points)
        np.testing.assert_array_equal(ttg[:k, r], preds[j].time_to_go)
        np.testing.assert_array_equal(valid[:k, r], preds[j].valid)
        np.testing.assert_array_equal(cov[:k, r], preds[j].cov)
        assert (targets[k:, r] == preds[j].points[-1]).all()  # past its end a throw repeats its last tick,
        assert not valid[k:, r].any()  # without target
    assert sizes[0] != sizes[1]


def test_adapted_predictions_move_each_valid_tick_along_its_own_velocity():
    from oipp_est.adaptation import AdaptationPrior
    from oipp_est.types import Observation

    _, cases = _cases(CatchConfig())
    case = cases[0]
    k = case.ticks.size
    n_samples = int(case.ticks.max()) + 1
    states = np.zeros((n_samples, 9))
    states[:, 4] = 2.0  # flying along +y: its left is -x
    obs = Observation(np.arange(n_samples) / 120.0, np.zeros((n_samples, 3)), states)
    edges, eye = (0.0, 0.5, float("inf")), np.broadcast_to(np.eye(3), (2, 3, 3))
    prior = AdaptationPrior(edges, np.array([0.25, 0.75]), np.ones(2, dtype=int), 0.04 * eye, 0.01 * eye,
                            0.02 * eye, np.ones(2), np.ones(2))
    mean = np.array([[0.1, 0.2, 0.03], [0.1, 0.2, 0.03]])  # the same beyond the first centre
    cov = np.broadcast_to(0.001 * np.eye(3), (2, 3, 3))
    valid = np.arange(k) >= 3
    ttg = np.full(k, 0.6)
    pred = ThrowPredictions(np.tile(case.impact, (k, 1)), ttg, valid)
    out = adapted_predictions(case, pred, obs, prior, mean, cov)
    np.testing.assert_allclose(out.points[valid], np.tile(case.impact + [-0.2, 0.1], (valid.sum(), 1)))
    np.testing.assert_allclose(out.time_to_go[valid], 0.63)
    np.testing.assert_allclose(out.cov[valid], np.tile(0.021 * np.eye(2), (valid.sum(), 1, 1)))
    np.testing.assert_array_equal(out.points[~valid], pred.points[~valid])
    np.testing.assert_array_equal(out.time_to_go[~valid], ttg[~valid])
    np.testing.assert_array_equal(out.valid, valid)
    # without a landed throw the posterior mean is zero: the answers stay, a covariance comes with them
    none = adapted_predictions(case, pred, obs, prior, *prior.posterior([])[:2])
    np.testing.assert_array_equal(none.points, pred.points)
    assert np.isfinite(none.cov).all()


def test_tick_posteriors_learn_each_object_from_its_earlier_throws_in_recording_order():
    """Throws handed over out of order are learned in recording order, per object: a throw's
    posterior is the prior's before its object's first throw, then the closed form of the errors
    of the earlier throws' valid ticks (points a constant 0.3 m right of the flight, times 20 ms
    short); invalid ticks, whatever they hold, teach nothing."""
    from oipp_est.adaptation import AdaptationPrior, ObjectMemory
    from oipp_est.types import Observation

    _, cases = _cases(CatchConfig(), n=5)  # ball #0, #2, #4 and box #1, #3
    edges, eye = (0.0, 0.3, float("inf")), np.broadcast_to(np.eye(3), (2, 3, 3))
    prior = AdaptationPrior(edges, np.array([0.15, 0.6]), np.ones(2, dtype=int), 0.04 * eye, 0.01 * eye,
                            0.02 * eye, np.ones(2), np.ones(2))
    preds, observations, hand = [], [], []
    for case in cases:
        k = case.ticks.size
        states = np.zeros((int(case.ticks.max()) + 1, 9))
        states[:, 4] = 2.0  # flying along +y: its left is -x
        observations.append(Observation(np.arange(states.shape[0]) / 120.0, np.zeros((states.shape[0], 3)), states))
        valid = np.arange(k) >= 4
        ttg = case.t_impact - case.t_ticks - 0.02
        points = np.tile(case.impact + [0.3, 0.0], (k, 1))
        points[~valid], ttg[~valid] = 50.0, 9.0  # garbage where there is no answer
        preds.append(ThrowPredictions(points, ttg, valid))
        hand.append((np.tile([0.0, 0.3, 0.02], (int(valid.sum()), 1)), ttg[valid]))
    order = [4, 1, 2, 0, 3]  # not the recording order
    got = tick_posteriors(prior, [cases[i] for i in order], [preds[i] for i in order],
                          [observations[i] for i in order])
    assert set(got) == {c.label for c in cases}
    for name, throws in (("ball", [0, 2, 4]), ("box", [1, 3])):
        memory = ObjectMemory(prior)
        for i in throws:
            mean, cov = got[cases[i].label]
            want_mean, want_cov, _ = memory.posterior(name)
            np.testing.assert_allclose(mean, want_mean, atol=1e-12)
            np.testing.assert_allclose(cov, want_cov, atol=1e-12)
            memory.record(name, *hand[i])
    assert not got[cases[0].label][0].any() and not got[cases[1].label][0].any()  # each object's first throw
    later = got[cases[4].label][0]  # ball's third throw: two landed: to the left, later
    assert (later[:, 1] > 0.1).all() and (later[:, 2] > 0.005).all()
    fixed = adapted_predictions(cases[4], preds[4], observations[4], prior, *got[cases[4].label])
    early = preds[4].valid & (preds[4].time_to_go >= 0.15)  # beyond the first bin's centre: the whole correction
    assert early.sum() > 20 and (np.abs(fixed.points[early, 0] - cases[4].impact[0]) < 0.05).all()
    limited = tick_posteriors(prior, cases, preds, observations, window=1)
    np.testing.assert_allclose(limited[cases[4].label][0], got[cases[2].label][0], atol=1e-12)  # one throw kept
    with pytest.raises(ValueError, match="2 cases, 1 predictions"):
        tick_posteriors(prior, cases[:2], preds[:1], observations[:2])


class Gappy:
    """Stand-in predictor: the true impact point and time to go of a throw, no answer at some ticks."""

    def __init__(self, case, missing) -> None:
        self.case, self.missing = case, set(missing)

    def predict_many(self, queries, plane_height):
        points, tti = [], []
        for i, _ in enumerate(queries):
            gone = i in self.missing
            points.append(np.full(3, np.nan) if gone else [*self.case.impact, plane_height])
            tti.append(np.nan if gone else self.case.t_impact - self.case.t_ticks[i])
        return ImpactBatch(np.array(points), np.array(tti))


def test_a_tick_without_an_answer_keeps_the_last_point_and_impact_instant():
    """As the online catcher keeps its target: the point of the last answer, and its impact
    instant, so that the time to go shrinks with the ticks (not the last answer's time to go)."""
    from oipp_est.types import Observation

    _, cases = _cases(CatchConfig())
    case = cases[0]
    missing = [0, 1, 20, 21, 22]
    obs = Observation(np.arange(case.ticks.max() + 1) / 120.0, np.zeros((case.ticks.max() + 1, 3)),
                      np.zeros((case.ticks.max() + 1, 9)))
    pred = predict_cases(Gappy(case, missing), [case], [obs], 0.63)[0]
    np.testing.assert_array_equal(pred.valid, np.arange(case.ticks.size) >= 2)
    np.testing.assert_allclose(pred.time_to_go[2:], case.t_impact - case.t_ticks[2:], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(pred.points[2:], np.tile(case.impact, (case.ticks.size - 2, 1)))
