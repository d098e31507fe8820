"""Few-shot object adaptation: frames, the random-effects posterior, the fitted prior and the replay."""

from __future__ import annotations

import json

import numpy as np
import pytest

from oipp_est.adaptation import (
    AdaptationPrior,
    ObjectMemory,
    fit_adaptation_prior,
    replay,
    track_errors,
)
from oipp_est.calibration import inside_ellipse, inside_interval
from oipp_est.drift import track_frame

EDGES = (0.0, 0.2, 0.5, float("inf"))


def _prior(t=0.04, s=0.01, v=0.02, centres=(0.1, 0.35, 0.7), scale=1.0) -> AdaptationPrior:
    n = len(centres)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    return AdaptationPrior(EDGES, np.array(centres), np.ones(n, dtype=int), t * eye.copy(), s * eye.copy(),
                           v * eye.copy(), np.full(n, scale), np.full(n, scale))


def test_track_frame_is_along_then_left():
    f = track_frame(np.array([[2.0, 0.0, -1.0], [0.0, 3.0, 0.0], [0.0, 0.0, 5.0]]))
    np.testing.assert_allclose(f[0], [[1, 0], [0, 1]])  # columns: along +x, left +y
    np.testing.assert_allclose(f[1], [[0, -1], [1, 0]])  # along +y, left -x
    np.testing.assert_allclose(f[2], [[1, 0], [0, 1]])  # no horizontal velocity: the world x axis
    np.testing.assert_allclose(np.einsum("qij,qik->qjk", f, f), np.broadcast_to(np.eye(2), (3, 2, 2)), atol=1e-15)


def test_track_errors_read_a_known_offset():
    frame = track_frame(np.array([[0.0, 1.0]]))  # flying along +y: left is -x
    truth = np.array([[1.0, 2.0, 0.6]])
    point = truth - np.array([[-0.3, 0.5, 0.0]])  # truth is 0.5 m further along and 0.3 m to the left
    e = track_errors(point, np.array([0.4]), truth, np.array([0.45]), frame)
    np.testing.assert_allclose(e, [[0.5, 0.3, 0.05]], atol=1e-12)


def test_posterior_is_nil_without_throws_and_the_closed_form_after():
    prior = _prior(t=0.04, s=0.01)
    mean, cov, n = prior.posterior([])
    assert not mean.any() and (n == 0).all()
    np.testing.assert_allclose(cov, prior.between)
    bias = np.array([0.2, -0.1, 0.03])
    throws = [{0: bias, 2: 2 * bias}, {0: bias}, {1: -bias}]
    mean, cov, n = prior.posterior(throws)
    np.testing.assert_array_equal(n, [2, 1, 1])
    # scalar case: m = n t / (s + n t) * mean of the throw means, C = t s / (s + n t)
    np.testing.assert_allclose(mean[0], 2 * 0.04 / (0.01 + 2 * 0.04) * bias)
    np.testing.assert_allclose(mean[1], 0.04 / (0.01 + 0.04) * -bias)
    np.testing.assert_allclose(mean[2], 0.04 / (0.01 + 0.04) * 2 * bias)
    np.testing.assert_allclose(cov[0], 0.04 * 0.01 / (0.01 + 2 * 0.04) * np.eye(3))


def test_shift_is_zero_at_zero_lead_and_linear_between_centres():
    prior = _prior(centres=(0.1, 0.35, 0.7))
    mean = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    lead = np.array([0.0, 0.05, 0.1, 0.225, 0.7, 2.0, np.nan])
    got = prior.shift(lead, np.broadcast_to(mean, (len(lead), 3, 3)))[:, 0]
    np.testing.assert_allclose(got, [0.0, 0.5, 1.0, 1.5, 4.0, 4.0, 0.0])
    # a bin without fit queries is no anchor: the line runs from the first bin's centre to the last's
    gap = AdaptationPrior(**{**prior.__dict__, "counts": np.array([1, 0, 1])})
    got = gap.shift(np.array([0.1, 0.4, 0.7]), np.broadcast_to(mean, (3, 3, 3)))[:, 0]
    np.testing.assert_allclose(got, [1.0, 2.5, 4.0])


def test_apply_moves_the_point_in_the_query_frame_and_reports_the_covariance():
    prior = _prior(t=0.04, s=0.01, v=0.02, scale=2.0)
    mean = np.zeros((3, 3))
    mean[1] = [0.2, 0.1, 0.05]  # bin of leads 0.2 - 0.5, centre 0.35
    cov = np.broadcast_to(0.001 * np.eye(3), (3, 3, 3))
    points = np.array([[1.0, 1.0, 0.6], [0.0, 0.0, 0.6]])
    frame = track_frame(np.array([[0.0, 1.0], [1.0, 0.0]]))
    p, t, pc, tv = prior.apply(points, np.array([0.35, np.nan]), frame, mean, cov)
    np.testing.assert_allclose(p[0], [1.0 - 0.1, 1.0 + 0.2, 0.6])  # along +y by 0.2, left (-x) by 0.1
    np.testing.assert_allclose(t[0], 0.35 + 0.05)
    np.testing.assert_allclose(pc[0], 2.0 * 0.021 * np.eye(2))
    np.testing.assert_allclose(tv[0], 2.0 * 0.021)
    np.testing.assert_array_equal(p[1], points[1])  # no lead: unchanged, no covariance
    assert np.isnan(t[1]) and np.isnan(pc[1]).all() and np.isnan(tv[1])


def test_memory_window_keeps_the_latest_throws_and_skips_unusable_ones():
    memory = ObjectMemory(_prior(), window=2)
    for value in (1.0, 2.0, 3.0):
        memory.record("disc", np.full((2, 3), value), np.array([0.1, 0.15]))
    memory.record("disc", np.full((1, 3), np.nan), np.array([0.1]))  # nothing usable: not a throw
    assert memory.n_throws("disc") == 2 and memory.n_throws("ball") == 0
    mean, _, n = memory.posterior("disc")
    assert n[0] == 2
    expected = _prior().posterior([{0: np.full(3, 2.0)}, {0: np.full(3, 3.0)}])[0]
    np.testing.assert_allclose(mean, expected)
    with pytest.raises(ValueError, match="2 errors but 1 leads"):
        memory.record("disc", np.zeros((2, 3)), np.zeros(1))
    with pytest.raises(ValueError, match="window must be >= 0"):
        ObjectMemory(_prior(), window=-1)


def _synthetic(rng, n_objects, n_throws, tau=0.3, sigma_throw=0.05, sigma_query=0.03):
    """Errors of a random-effects world: a bias per object (std ``tau`` in every component)."""
    rows = []
    for o in range(n_objects):
        bias = rng.normal(0.0, tau, 3)
        for j in range(n_throws):
            eta = rng.normal(0.0, sigma_throw, 3)
            for lead in (0.3, 0.35, 0.4):
                rows.append((f"obj{o}", j, lead, bias + eta + rng.normal(0.0, sigma_query, 3)))
    obj = np.array([r[0] for r in rows])
    throw = np.array([r[1] for r in rows])
    lead = np.array([r[2] for r in rows])
    errors = np.array([r[3] for r in rows])
    return errors, lead, obj, throw


def test_fitted_prior_recovers_the_spreads_and_the_replay_removes_the_bias():
    rng = np.random.default_rng(0)
    errors, lead, obj, throw = _synthetic(rng, 40, 12)
    prior = fit_adaptation_prior(errors, lead, obj, throw, edges=EDGES)
    b = 1  # every lead falls in 0.2 - 0.5
    np.testing.assert_allclose(np.diag(prior.between[b]), 0.3 ** 2, rtol=0.35)
    np.testing.assert_allclose(np.diag(prior.within[b]), 0.05 ** 2 + 0.03 ** 2 / 3, rtol=0.2)
    np.testing.assert_allclose(np.diag(prior.query[b]), 0.05 ** 2 + 0.03 ** 2, rtol=0.2)
    assert prior.centres[b] == pytest.approx(0.35)
    # new objects: the first throw is answered as by the plain predictor, later ones lose the bias
    test = _synthetic(np.random.default_rng(1), 30, 12)
    mean, cov, n = replay(prior, *test)
    first, later = n == 0, n >= 3
    res = test[0] - prior.shift(test[1], mean)
    assert np.abs(res[first]).mean() == pytest.approx(np.abs(test[0][first]).mean())
    assert np.abs(res[later]).mean() < 0.4 * np.abs(test[0][later]).mean()
    # and its covariance is calibrated on them: about 95 % inside, far less if over-confident
    points, truth = np.zeros((len(res), 2)), res[:, :2]
    frame = track_frame(np.tile([1.0, 0.0], (len(res), 1)))
    _, tti, pc, tv = prior.apply(np.zeros((len(res), 3)), test[1], frame, mean, cov)
    assert 0.92 <= inside_ellipse(points, pc, truth).mean() <= 0.98
    assert 0.92 <= inside_interval(tti, tv, test[1] + test[0][:, 2]).mean() <= 0.98
    assert inside_ellipse(points, pc / 9.0, truth).mean() < 0.6


def test_replay_uses_only_earlier_throws_of_the_same_object():
    prior = _prior()
    errors = np.array([[1.0, 0, 0], [5.0, 0, 0], [2.0, 0, 0], [7.0, 0, 0]])
    lead = np.full(4, 0.1)
    obj = np.array(["a", "b", "a", "a"])
    throw = np.array([3, 1, 1, 2])  # a's order: throw 1 (row 2), 2 (row 3), 3 (row 0)
    mean, _, n = replay(prior, errors, lead, obj, throw)
    np.testing.assert_array_equal(n, [2, 0, 0, 1])
    np.testing.assert_allclose(mean[0], prior.posterior([{0: errors[2]}, {0: errors[3]}])[0])
    np.testing.assert_allclose(mean[3], prior.posterior([{0: errors[2]}])[0])
    assert not mean[1].any() and not mean[2].any()


def test_prior_round_trips_and_names_bad_fields():
    prior = fit_adaptation_prior(*_synthetic(np.random.default_rng(2), 6, 5), edges=EDGES)
    back = AdaptationPrior.from_dict(json.loads(json.dumps(prior.as_dict())))
    for key in ("centres", "between", "within", "query", "point_scale", "time_scale"):
        np.testing.assert_array_equal(getattr(back, key), getattr(prior, key))
    assert back.edges == prior.edges and back.level == prior.level
    d = prior.as_dict()
    del d["within"]
    with pytest.raises(ValueError, match="missing field 'within'"):
        AdaptationPrior.from_dict(d)
    d = prior.as_dict() | {"between": [[0.0]]}
    with pytest.raises(ValueError, match=r"AdaptationPrior.between: expected finite values of shape \(3, 3, 3\)"):
        AdaptationPrior.from_dict(d)
    with pytest.raises(ValueError, match="no lead bin has 10 answers from 2 objects"):
        fit_adaptation_prior(np.zeros((30, 3)), np.full(30, 0.3), np.array(["a"] * 30), np.arange(30), edges=EDGES)
    with pytest.raises(ValueError, match="one row per query"):
        fit_adaptation_prior(np.zeros((3, 3)), np.full(2, 0.3), np.array(["a"] * 3), np.arange(3), edges=EDGES)


def test_a_bin_with_too_few_answers_borrows_its_neighbours_matrices_and_scales():
    errors, lead, obj, throw = _synthetic(np.random.default_rng(3), 10, 6)
    few = np.arange(6)  # six answers at a lead of 0.7 s: too few for the last bin's own matrices
    lead = lead.copy()
    lead[few] = 0.7
    prior = fit_adaptation_prior(errors, lead, obj, throw, edges=EDGES)
    assert prior.counts[2] == 0 and prior.counts[1] == len(lead) - 6 and prior.counts[0] == 0
    for key in ("between", "within", "query", "point_scale", "time_scale"):
        np.testing.assert_array_equal(getattr(prior, key)[2], getattr(prior, key)[1])
        np.testing.assert_array_equal(getattr(prior, key)[0], getattr(prior, key)[1])
    mean = np.zeros((1, 3, 3))
    mean[0, 1] = [0.2, 0.0, 0.0]
    # only the own bin anchors the correction: 0 at a zero lead, the bin's value from its centre on
    got = prior.shift(np.array([prior.centres[1], 0.7, 1.5]), np.repeat(mean, 3, axis=0))[:, 0]
    np.testing.assert_allclose(got, 0.2)


def test_a_memory_round_trips_and_names_its_bad_fields():
    memory = ObjectMemory(_prior(), window=3)
    for value in (1.0, 2.0):
        memory.record("disc", np.full((2, 3), value), np.array([0.1, 0.3]))
    memory.record("ball", np.full((1, 3), 0.5), np.array([0.7]))
    back = ObjectMemory.from_dict(json.loads(json.dumps(memory.as_dict())))
    assert back.window == 3 and back.n_throws("disc") == 2 and back.n_throws("ball") == 1
    for obj in ("disc", "ball", "new"):
        for a, b in zip(memory.posterior(obj), back.posterior(obj), strict=True):
            np.testing.assert_array_equal(a, b)
    d = memory.as_dict()
    d["throws"]["disc"][1] = {"0": [1.0, 2.0]}
    with pytest.raises(ValueError, match=r"ObjectMemory.throws\['disc'\]\[1\]\['0'\]: expected a bin below 3"):
        ObjectMemory.from_dict(d)
    d["throws"]["disc"][1] = {"7": [1.0, 2.0, 3.0]}
    with pytest.raises(ValueError, match=r"\['disc'\]\[1\]\['7'\]"):
        ObjectMemory.from_dict(d)
    with pytest.raises(ValueError, match="ObjectMemory.window: expected an integer >= 0"):
        ObjectMemory.from_dict(memory.as_dict() | {"window": -2})
    with pytest.raises(ValueError, match="with 'prior' and 'throws'"):
        ObjectMemory.from_dict({"throws": {}})
