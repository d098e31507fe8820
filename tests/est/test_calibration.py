"""Error models, Mahalanobis distances, ellipse coverage and the calibrated predictor."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from oipp_est.calibration import (
    CHI2_95_2D,
    TTI_EDGES,
    CalibratedPredictor,
    ErrorModel,
    chi2_quantile_1d,
    chi2_quantile_2d,
    coverage,
    fit_error_model,
    gaussian_nll,
    interval_coverage,
    mahalanobis2,
    sigma_radius,
)
from oipp_est.types import ImpactBatch, ImpactEstimate, Observation

TRUE_COV = np.array([[0.04, 0.012], [0.012, 0.01]])  # m^2, correlated, anisotropic


def _gaussian(rng, n, cov):
    points = rng.uniform(-1, 1, (n, 3))
    truth = points.copy()
    truth[:, :2] += rng.multivariate_normal(np.zeros(2), cov, size=n)
    return points, truth


def test_chi2_constant_and_closed_form():
    assert chi2_quantile_2d(0.95) == pytest.approx(CHI2_95_2D, rel=1e-12)
    assert chi2_quantile_2d(0.5) == pytest.approx(2 * math.log(2))
    with pytest.raises(ValueError, match="level"):
        chi2_quantile_2d(1.0)


def test_coverage_of_the_true_covariance_is_the_level(rng):
    points, truth = _gaussian(rng, 20_000, TRUE_COV)
    cov = np.broadcast_to(TRUE_COV, (20_000, 2, 2))
    assert coverage(points, cov, truth) == pytest.approx(0.95, abs=0.01)
    assert coverage(points, cov, truth, level=0.5) == pytest.approx(0.5, abs=0.015)


def test_overconfident_covariance_is_flagged(rng):
    points, truth = _gaussian(rng, 20_000, TRUE_COV)
    frac = coverage(points, TRUE_COV / 4, truth)
    # expected 1 - exp(-CHI2_95_2D / 8) = 0.527: far below the nominal 95 %
    assert frac < 0.9
    assert frac == pytest.approx(1 - math.exp(-CHI2_95_2D / 8), abs=0.015)
    under = coverage(points, TRUE_COV * 4, truth)
    assert under > 0.99  # an under-confident one covers more than the level


def test_mahalanobis_matches_the_inverse_and_flags_bad_rows(rng):
    points, truth = _gaussian(rng, 5, TRUE_COV)
    covs = np.stack([TRUE_COV * (i + 1) for i in range(5)])
    r = truth[:, :2] - points[:, :2]
    expect = np.einsum("qi,qij,qj->q", r, np.linalg.inv(covs), r)
    np.testing.assert_allclose(mahalanobis2(points, covs, truth), expect, rtol=1e-12)
    covs[1] = [[1.0, 1.0], [1.0, 1.0]]  # singular
    covs[2, 0, 0] = np.nan
    covs[3] = -np.eye(2)  # not positive definite
    pts = points.copy()
    pts[4, 0] = np.inf
    d2 = mahalanobis2(pts, covs, truth)
    assert np.isfinite(d2[0]) and np.isnan(d2[1:]).all()
    assert np.isnan(coverage(pts[1:], covs[1:], truth[1:]))


def test_fit_recovers_a_known_covariance_per_bin(rng):
    edges = (0.0, 0.2, 0.5, float("inf"))
    covs = [np.diag([0.0004, 0.0001]), TRUE_COV / 4, TRUE_COV]
    tti, points, truth = [], [], []
    for (lo, hi), cov in zip([(0.0, 0.2), (0.2, 0.5), (0.5, 1.5)], covs, strict=True):
        p, t = _gaussian(rng, 8000, cov)
        points.append(p)
        truth.append(t)
        tti.append(rng.uniform(lo, hi, 8000))
    model = fit_error_model(np.concatenate(points), np.concatenate(tti), np.concatenate(truth), edges)
    assert model.counts == (8000, 8000, 8000)
    for b, cov in enumerate(covs):
        np.testing.assert_allclose(model.cov[b], cov, rtol=0.06, atol=0.03 * cov.max())
    q = model.covariance(np.array([0.1, 0.3, 0.9, 7.0, -1.0, np.nan]))
    np.testing.assert_array_equal(q, model.cov[[0, 1, 2, 2, 0, 0]])


def test_mean_residual_is_kept_and_floor_added():
    bias = np.array([0.3, -0.1])
    points = np.zeros((20, 2))
    truth = np.tile(bias, (20, 1))
    model = fit_error_model(points, np.full(20, 0.05), truth, floor=1e-4, level=None)
    np.testing.assert_allclose(model.cov[0], np.outer(bias, bias) + 1e-4 * np.eye(2))


def test_sparse_bin_borrows_its_nearest_neighbours(rng):
    edges = (0.0, 1.0, 2.0, 3.0, 4.0)
    n = np.array([30, 3, 30, 30])
    tti = np.concatenate([rng.uniform(b, b + 1, k) for b, k in enumerate(n)])
    res = rng.normal(0, 1, (tti.size, 2)) * np.repeat([1.0, 5.0, 2.0, 3.0], n)[:, None]
    model = fit_error_model(np.zeros((tti.size, 2)), tti, res, edges, min_count=10, floor=0.0, level=None)
    assert model.counts == (30, 3, 30, 30)
    second = lambda r: r.T @ r / r.shape[0]  # noqa: E731
    own = [res[(tti >= b) & (tti < b + 1)] for b in range(4)]
    np.testing.assert_allclose(model.cov[0], second(own[0]))  # enough rows: its own
    np.testing.assert_allclose(model.cov[1], second(np.vstack(own[:3])))  # borrowed both neighbours
    # fewer rows than min_count in total: every bin uses all rows
    few = fit_error_model(np.zeros((4, 2)), [0.5, 1.5, 2.5, 3.5], res[:4], edges, min_count=10, floor=0.0,
                          level=None)
    for b in range(4):
        np.testing.assert_allclose(few.cov[b], second(res[:4]))


def test_matched_ellipses_cover_their_level_of_a_scale_mixture(rng):
    """Residuals of objects with different error scales: the second moment's 95 % ellipse holds
    too few of them, the matched one 95 % (on the fit rows exactly, on fresh draws to noise)."""
    def draw(n):
        scale = np.where(rng.uniform(size=n) < 0.7, 0.3, 2.0)  # most objects easy, some hard
        return rng.normal(0, 1, (n, 2)) * scale[:, None], rng.uniform(0, 1, n)

    res, tti = draw(20000)
    zeros = np.zeros_like(res)
    plain = fit_error_model(zeros, tti, res, level=None)
    matched = fit_error_model(zeros, tti, res)
    assert coverage(zeros, plain.covariance(tti), res) < 0.93
    assert abs(coverage(zeros, matched.covariance(tti), res) - 0.95) < 1e-3
    fresh, t_fresh = draw(20000)
    assert abs(coverage(np.zeros_like(fresh), matched.covariance(t_fresh), fresh) - 0.95) < 0.01
    assert abs(coverage(zeros, fit_error_model(zeros, tti, res, level=0.8).covariance(tti), res, level=0.8) - 0.8) \
        < 1e-3
    with pytest.raises(ValueError, match="coverage level must lie in"):
        fit_error_model(zeros, tti, res, level=1.0)


def test_out_of_object_matching_sizes_the_ellipse_for_a_new_object(rng):
    """Eight objects whose error scales are drawn at random: matched on its own rows, the
    ellipse covers fewer than 95 % of the errors of new objects from the same population (the
    few objects fitted miss the scales' tail); matched out of object, about 95 % on average."""
    edges = (0.0, float("inf"))
    within, foreign, t_within, t_foreign = [], [], [], []
    for _ in range(150):
        scale = np.repeat(np.exp(rng.normal(0.0, 0.8, 8)), 100)
        res = rng.normal(0.0, 1.0, (scale.size, 3)) * scale[:, None]
        objects = np.repeat([f"object{i}" for i in range(8)], 100)
        tti, zeros = np.full(scale.size, 0.5), np.zeros((scale.size, 2))
        fit = dict(truth_tti=tti + 0.1 * res[:, 2])
        plain = fit_error_model(zeros, tti, res[:, :2], edges, **fit)
        grouped = fit_error_model(zeros, tti, res[:, :2], edges, groups=objects, **fit)
        assert grouped.counts == plain.counts
        new = rng.normal(0.0, 1.0, (2000, 3)) * np.exp(rng.normal(0.0, 0.8, 2000))[:, None]
        t_new = np.full(2000, 0.5)
        for model, point_cov, time_cov in ((plain, within, t_within), (grouped, foreign, t_foreign)):
            point_cov.append(coverage(np.zeros((2000, 2)), model.covariance(t_new), new[:, :2]))
            time_cov.append(interval_coverage(t_new, model.time_variance(t_new), t_new + 0.1 * new[:, 2]))
    assert np.mean(within) < 0.935 and np.mean(t_within) < 0.94
    assert abs(np.mean(foreign) - 0.95) < 0.015 and abs(np.mean(t_foreign) - 0.95) < 0.015


def test_out_of_object_matching_needs_two_objects_and_one_label_per_row(rng):
    res = rng.normal(0.0, 1.0, (400, 2)) * np.repeat([0.1, 1.0], 200)[:, None]
    tti, zeros = rng.uniform(0.0, 1.0, 400), np.zeros((400, 2))
    plain = fit_error_model(zeros, tti, res)
    assert fit_error_model(zeros, tti, res, groups=np.full(400, "ball")) == plain
    two = np.repeat(["ball", "carpet"], 200)
    grouped = fit_error_model(zeros, tti, res, groups=two)
    order = rng.permutation(400)
    shuffled = fit_error_model(zeros[order], tti[order], res[order], groups=two[order])
    np.testing.assert_allclose(shuffled.cov, grouped.cov, rtol=1e-12)  # the rows' order does not matter
    assert not np.allclose(grouped.cov, plain.cov)
    with pytest.raises(ValueError, match="groups: 3 labels for 400 points"):
        fit_error_model(zeros, tti, res, groups=["a", "b", "c"])


def test_fit_ignores_non_finite_rows_and_needs_one(rng):
    points, truth = _gaussian(rng, 50, TRUE_COV)
    tti = rng.uniform(0, 1, 50)
    clean = fit_error_model(points, tti, truth)
    points[3, 1] = np.nan
    tti[7] = np.nan
    truth[9, 0] = np.inf
    dirty = fit_error_model(points, tti, truth)
    assert sum(dirty.counts) == 47 and sum(clean.counts) == 50
    with pytest.raises(ValueError, match="no finite row"):
        fit_error_model(np.full((3, 2), np.nan), [0.1, 0.2, 0.3], np.zeros((3, 2)))
    with pytest.raises(ValueError, match="tti"):
        fit_error_model(np.zeros((3, 2)), [0.1, 0.2], np.zeros((3, 2)))


def test_dict_round_trip_through_strict_json(rng):
    points, truth = _gaussian(rng, 200, TRUE_COV)
    model = fit_error_model(points, rng.uniform(0, 1, 200), truth)
    text = json.dumps(model.as_dict(), allow_nan=False)
    back = ErrorModel.from_dict(json.loads(text))
    assert back == model and back.edges == TTI_EDGES


@pytest.mark.parametrize(("change", "field"), [
    ({"cov": [[[1.0, 0.0], [0.0, 1.0]]]}, "cov"),
    ({"counts": [1, 2, 3]}, "counts"),
    ({"counts": [1.5, 2]}, "counts"),
    ({"edges": [0.0, 0.5, 0.2, "inf"]}, "edges"),
    ({"cov": "x"}, "cov"),
])
def test_from_dict_rejects_bad_shapes(change, field):
    good = ErrorModel((0.0, 0.5, float("inf")), np.stack([np.eye(2)] * 2), (3, 4)).as_dict()
    with pytest.raises(ValueError, match=field):
        ErrorModel.from_dict({**good, **change})
    missing = dict(good)
    missing.pop(field)
    with pytest.raises(ValueError, match=f"missing field '{field}'"):
        ErrorModel.from_dict(missing)


class _Fixed:
    """A stand-in predictor: fixed points and times to impact, a native covariance of 1 m^2."""

    name = "fixed"

    def __init__(self, tti):
        self.tti = np.asarray(tti, dtype=float)

    def predict_many(self, queries, plane_height):
        n = len(queries)
        return ImpactBatch(np.full((n, 3), [1.0, 2.0, plane_height]), self.tti[:n], np.stack([np.eye(2)] * n))

    def predict(self, obs, end, plane_height):
        return ImpactEstimate(np.array([1.0, 2.0, plane_height]), float(self.tti[end]), None, np.eye(2))


def test_calibrated_predictor_uses_the_model_at_the_bases_tti():
    model = ErrorModel(TTI_EDGES, np.stack([np.eye(2) * (b + 1) * 1e-3 for b in range(7)]), (1,) * 7)
    tti = np.array([0.05, 0.25, 0.7, 5.0, np.nan])
    base = _Fixed(tti)
    cal = CalibratedPredictor(base, model)
    obs = Observation(np.arange(5.0), np.zeros((5, 3)), np.zeros((5, 9)))
    queries = [(obs, i) for i in range(5)]
    batch = cal.predict_many(queries, 0.63)
    np.testing.assert_array_equal(batch.points, base.predict_many(queries, 0.63).points)
    np.testing.assert_array_equal(batch.time_to_impact, tti)
    np.testing.assert_allclose(batch.cov[:, 0, 0], [1e-3, 3e-3, 6e-3, 7e-3, 1e-3])
    one = cal.predict(obs, 2, 0.63)
    np.testing.assert_allclose(one.cov, model.cov[5])
    assert one.time_to_impact == 0.7 and cal.name == "fixed+cal"
    assert CalibratedPredictor(base, model, name="x").name == "x"
    np.testing.assert_allclose(sigma_radius(batch.cov), np.sqrt(batch.cov[:, 0, 0]))
    assert batch.tti_var is None and one.tti_var is None  # a model fitted without true times
    timed = ErrorModel(TTI_EDGES, model.cov, model.counts, np.arange(1.0, 8.0) * 1e-4)
    batch = CalibratedPredictor(base, timed).predict_many(queries, 0.63)
    np.testing.assert_allclose(batch.tti_var, [1e-4, 3e-4, 6e-4, 7e-4, 1e-4])
    assert CalibratedPredictor(base, timed).predict(obs, 2, 0.63).tti_var == pytest.approx(6e-4)
    assert batch[1].tti_var == pytest.approx(3e-4)


def test_time_variance_is_fitted_per_bin_and_its_interval_covers_its_level(rng):
    """Gaussian time residuals of two known spreads: the fitted variances recover them, their
    95 % intervals cover 95 % of fresh draws, a quarter of the variance (over-confident) far less."""
    edges = (0.0, 0.3, float("inf"))
    n = 20000
    tti = np.concatenate([rng.uniform(0.0, 0.3, n), rng.uniform(0.3, 1.0, n)])
    sd = np.repeat([0.01, 0.05], n)

    def draw():
        return tti + rng.normal(0, 1, 2 * n) * sd

    points, truth = _gaussian(rng, 2 * n, TRUE_COV)
    model = fit_error_model(points, tti, truth, edges, truth_tti=draw())
    np.testing.assert_allclose(model.tti_var, [0.01**2, 0.05**2], rtol=0.05)
    var = model.time_variance(tti)
    assert abs(interval_coverage(tti, var, draw()) - 0.95) < 0.01
    assert interval_coverage(tti, var / 4, draw()) < 0.7
    assert chi2_quantile_1d(0.95) == pytest.approx(1.959963984540054**2, rel=1e-12)
    assert fit_error_model(points, tti, truth, edges).tti_var is None
    assert model.time_variance(np.array([0.1]))[0] == model.tti_var[0]
    assert math.isnan(interval_coverage([0.1], [np.nan], [0.1]))
    with pytest.raises(ValueError, match="truth_tti: 3 values"):
        fit_error_model(points, tti, truth, edges, truth_tti=[0.1, 0.2, 0.3])


def test_time_variance_round_trips_and_is_checked():
    cov = np.stack([np.eye(2) * 1e-3] * 2)
    model = ErrorModel((0.0, 0.3, float("inf")), cov, (5, 5), np.array([1e-4, 4e-4]))
    back = ErrorModel.from_dict(json.loads(json.dumps(model.as_dict(), allow_nan=False)))
    assert back == model and back != ErrorModel(model.edges, cov, (5, 5))
    old = {k: v for k, v in model.as_dict().items() if k != "tti_var"}  # written before time variances
    assert ErrorModel.from_dict(old).tti_var is None
    for bad in ([1e-4], [1e-4, -1.0], [1e-4, float("nan")]):
        with pytest.raises(ValueError, match="ErrorModel.tti_var"):
            ErrorModel(model.edges, cov, (5, 5), np.array(bad))
    with pytest.raises(ValueError, match="ErrorModel.tti_var: not a numeric"):
        ErrorModel.from_dict({**model.as_dict(), "tti_var": [[1e-4], "x"]})


def test_a_forecast_residual_scale_is_found_and_covers_every_kind_of_throw(rng):
    """Errors whose spread grows with the throw's forecast residual (sigma ~ e, so gamma = 2):
    the fit finds gamma = 2, and its ellipses cover 95 % of the easy and of the hard throws
    alike, where the lead-time-only model over-covers the easy ones and under-covers the hard."""
    def draw(n):
        e = np.exp(rng.normal(np.log(0.03), 0.5, n))  # residuals, m: 3 cm median
        return rng.normal(0, 1, (n, 2)) * (4.0 * e)[:, None], rng.uniform(0, 1, n), e

    res, tti, e = draw(20000)
    zeros = np.zeros_like(res)
    scaled = fit_error_model(zeros, tti, res, residual=e)
    plain = fit_error_model(zeros, tti, res)
    assert scaled.scale_exponent == 2.0 and scaled.scale_reference == pytest.approx(0.03, rel=0.05)
    assert not plain.scaled and plain.scale_reference == 0.0
    fresh, t_fresh, e_fresh = draw(20000)
    z0 = np.zeros_like(fresh)
    hard, easy = e_fresh > np.quantile(e_fresh, 0.8), e_fresh < np.quantile(e_fresh, 0.2)
    for rows in (hard, easy, np.ones_like(hard)):
        assert abs(coverage(z0[rows], scaled.covariance(t_fresh[rows], e_fresh[rows]), fresh[rows]) - 0.95) < 0.02
    assert coverage(z0[hard], plain.covariance(t_fresh[hard]), fresh[hard]) < 0.85
    assert coverage(z0[easy], plain.covariance(t_fresh[easy]), fresh[easy]) > 0.99
    # without the residual, or with a NaN one, the scaled model answers its unscaled bins
    bins = np.searchsorted(TTI_EDGES, t_fresh[:5]) - 1
    np.testing.assert_array_equal(scaled.covariance(t_fresh[:5]), scaled.cov[bins])
    np.testing.assert_array_equal(scaled.covariance(t_fresh[:5], np.full(5, np.nan)), scaled.covariance(t_fresh[:5]))
    # the ratio is clipped: a residual 100 times the reference scales like 4 times it
    far = scaled.covariance([0.5, 0.5], [100 * scaled.scale_reference, 4 * scaled.scale_reference])
    np.testing.assert_allclose(far[0], far[1])


def test_an_uninformative_residual_is_not_used(rng):
    res, tti = rng.normal(0, 0.1, (20000, 2)), rng.uniform(0, 1, 20000)
    model = fit_error_model(np.zeros_like(res), tti, res, residual=np.exp(rng.normal(np.log(0.03), 0.5, 20000)))
    assert model.scale_exponent == 0.0 and not model.scaled
    assert fit_error_model(np.zeros_like(res), tti, res, residual=np.full(20000, np.nan)) == \
        fit_error_model(np.zeros_like(res), tti, res)
    with pytest.raises(ValueError, match="residual"):
        fit_error_model(np.zeros_like(res), tti, res, residual=np.ones(3))
    with pytest.raises(ValueError, match="exponents"):
        fit_error_model(np.zeros_like(res), tti, res, residual=np.ones(20000) * 0.03, exponents=(0.0, -1.0))


def test_a_scaled_model_round_trips_and_its_fields_are_checked(rng):
    res, tti, e = rng.normal(0, 1, (2000, 2)), rng.uniform(0, 1, 2000), np.exp(rng.normal(-3.5, 0.5, 2000))
    res *= (e / 0.03)[:, None]
    model = fit_error_model(np.zeros_like(res), tti, res, residual=e, lag=10, start=5)
    assert model.scaled and model.scale_lag == 10 and model.scale_start == 5
    back = ErrorModel.from_dict(json.loads(json.dumps(model.as_dict(), allow_nan=False)))
    assert back == model and back != ErrorModel(model.edges, model.cov, model.counts)
    good = ErrorModel((0.0, float("inf")), np.eye(2)[None], (1,))
    assert "scale" not in good.as_dict()
    with pytest.raises(ValueError, match="reference positive exactly when"):
        ErrorModel(good.edges, good.cov, good.counts, scale_exponent=2.0)
    with pytest.raises(ValueError, match="reference positive exactly when"):
        ErrorModel(good.edges, good.cov, good.counts, tti_scale_exponent=1.0)
    with pytest.raises(ValueError, match="must be finite and >= 0"):
        ErrorModel(good.edges, good.cov, good.counts, scale_exponent=-1.0, scale_reference=0.03)
    with pytest.raises(ValueError, match="lag"):
        ErrorModel(good.edges, good.cov, good.counts, scale_lag=0)
    with pytest.raises(ValueError, match="ErrorModel.scale"):
        ErrorModel.from_dict({**good.as_dict(), "scale": {"exponent": "x"}})


def _flight_queries(n: int, ends: tuple[int, ...]):
    """A drag-and-lift flight of ``n`` samples filtered by the default EKF, asked at ``ends``."""
    from oipp_est.dynamics import rk4_step
    from oipp_est.ekf import EKFConfig, observe_many
    from oipp_est.types import DT, Trajectory

    xs = [np.array([0.0, 0.0, 1.6, 4.0, 0.3, 3.0, 0.08, 0.0, 0.0, 0.05])]
    for _ in range(n - 1):
        xs.append(rk4_step(xs[-1], DT))
    p = np.array(xs)[:, :3] + np.random.default_rng(1).normal(0, 0.002, (n, 3))
    obs = observe_many([Trajectory(np.arange(n) * DT, p, "flight", 0)], EKFConfig())[0]
    return obs, [(obs, end) for end in ends]


def test_the_calibrated_predictor_scales_by_the_queries_forecast_residual():
    from oipp_est.forecast import query_residuals

    obs, queries = _flight_queries(60, (10, 30, 59))
    model = ErrorModel(TTI_EDGES, np.stack([np.eye(2) * 1e-2] * 7), (1,) * 7, scale_exponent=2.0,
                       scale_reference=0.01)
    batch = CalibratedPredictor(_Fixed(np.full(60, 0.5)), model).predict_many(queries, 0.63)
    np.testing.assert_allclose(batch.cov, model.covariance(np.full(3, 0.5), query_residuals(queries)))
    assert batch.cov[0, 0, 0] == pytest.approx(1e-2)  # no residual before the lag: unscaled
    one = CalibratedPredictor(_Fixed(np.full(60, 0.5)), model).predict(obs, 30, 0.63)
    np.testing.assert_allclose(one.cov, batch.cov[1])


def test_the_physics_lead_reads_the_bins_at_the_rollouts_time_not_the_bases():
    from oipp_est.baselines.physics import PhysicsPredictor
    from oipp_est.calibration import physics_leads
    from oipp_est.forecast import query_residuals

    obs, queries = _flight_queries(80, (20, 40, 60))
    phys = PhysicsPredictor().predict_many(queries, 0.63).time_to_impact
    lead, residual = physics_leads(queries, 0.63)
    np.testing.assert_allclose(lead, phys)
    np.testing.assert_allclose(residual, query_residuals(queries))
    cov = np.stack([np.eye(2) * (b + 1) * 1e-3 for b in range(7)])
    bins = np.searchsorted(TTI_EDGES, phys, side="right") - 1
    assert len(set(bins)) == 3  # three different bins, none of them the base's (beyond 0.8 s)
    base = _Fixed(np.full(80, 5.0))
    for scaled in (False, True):
        extra = {"scale_exponent": 2.0, "scale_reference": 0.01} if scaled else {}
        model = ErrorModel(TTI_EDGES, cov, (1,) * 7, np.arange(1.0, 8.0) * 1e-4, lead="physics", **extra)
        cal = CalibratedPredictor(base, model)
        batch = cal.predict_many(queries, 0.63)
        np.testing.assert_array_equal(batch.time_to_impact, np.full(3, 5.0))  # the base's own times
        np.testing.assert_allclose(batch.cov, model.covariance(phys, residual if scaled else None))
        np.testing.assert_allclose(batch.tti_var, model.time_variance(phys, residual if scaled else None))
        one = cal.predict(obs, 40, 0.63)
        np.testing.assert_allclose(one.cov, batch.cov[1])
        assert one.tti_var == pytest.approx(batch.tti_var[1])
    own = CalibratedPredictor(base, ErrorModel(TTI_EDGES, cov, (1,) * 7)).predict_many(queries, 0.63)
    np.testing.assert_allclose(own.cov, np.stack([cov[6]] * 3))  # the own lead: the base's 5 s, the last bin
    # EKF-physics as the base on the same filter: its answers are the lead, from the same filter run
    model = ErrorModel(TTI_EDGES, cov, (1,) * 7, lead="physics")
    batch = CalibratedPredictor(PhysicsPredictor(), model).predict_many(queries, 0.63)
    np.testing.assert_allclose(batch.time_to_impact, phys)
    np.testing.assert_allclose(batch.cov, cov[bins])


def test_the_lead_is_stored_checked_and_fitted():
    model = ErrorModel(TTI_EDGES, np.stack([np.eye(2)] * 7), (1,) * 7, lead="physics")
    back = ErrorModel.from_dict(json.loads(json.dumps(model.as_dict())))
    assert back == model and back.lead == "physics"
    plain = ErrorModel(TTI_EDGES, model.cov, model.counts)
    assert "lead" not in plain.as_dict() and ErrorModel.from_dict(plain.as_dict()).lead == "own"
    assert plain != model
    with pytest.raises(ValueError, match="ErrorModel.lead"):
        ErrorModel(TTI_EDGES, model.cov, model.counts, lead="newton")
    with pytest.raises(ValueError, match="ErrorModel.lead"):
        ErrorModel.from_dict({**model.as_dict(), "lead": "tti"})
    with pytest.raises(ValueError, match="lead must be one of"):
        fit_error_model(np.zeros((3, 2)), np.ones(3), np.ones((3, 2)), lead="x")
    # the bins follow the lead, the time variance the predictor's own times
    lead = np.array([0.05] * 20 + [0.7] * 20)
    truth = np.zeros((40, 2))
    points = np.concatenate([np.full((20, 2), 0.01), np.full((20, 2), 0.3)])
    own = lead + np.concatenate([np.full(20, 0.01), np.full(20, 0.1)])
    fitted = fit_error_model(points, lead, truth, truth_tti=lead, predicted_tti=own, level=None, floor=0.0,
                             min_count=1, lead="physics")
    assert fitted.lead == "physics"
    assert fitted.cov[0, 0, 0] == pytest.approx(1e-4) and fitted.cov[5, 0, 0] == pytest.approx(0.09)
    assert fitted.tti_var[0] == pytest.approx(1e-4) and fitted.tti_var[5] == pytest.approx(1e-2)


def test_gaussian_nll_by_hand_and_it_prefers_the_true_covariance(rng):
    nll = gaussian_nll(np.zeros((3, 2)), np.stack([np.eye(2), 4 * np.eye(2), np.eye(2)]),
                       np.array([[1.0, 0.0], [2.0, 0.0], [np.nan, 0.0]]))
    np.testing.assert_allclose(nll[:2], [0.5 + math.log(2 * math.pi), 0.5 + math.log(4.0) + math.log(2 * math.pi)])
    assert np.isnan(nll[2])
    points, truth = _gaussian(rng, 20000, TRUE_COV)
    right = np.mean(gaussian_nll(points, TRUE_COV, truth))
    for wrong in (TRUE_COV * 0.25, TRUE_COV * 4.0, np.eye(2) * np.trace(TRUE_COV) / 2):
        assert np.mean(gaussian_nll(points, wrong, truth)) > right + 0.05


def test_the_time_variance_reads_the_residual_on_its_own_exponent(rng):
    """Time errors that grow with the residual (sd ~ e^0.5, gamma_t = 1) and point errors that do
    not: the fit scales the time variance only, and its intervals cover hard and easy throws alike."""
    n = 20000
    e = np.exp(rng.normal(np.log(0.03), 0.5, n))
    res, tti = rng.normal(0, 0.1, (n, 2)), rng.uniform(0, 1, n)
    t_err = rng.normal(0, 1, n) * 0.05 * np.sqrt(e / 0.03)
    model = fit_error_model(np.zeros_like(res), tti, res, truth_tti=tti + t_err, residual=e)
    assert model.scale_exponent == 0.0 and model.tti_scale_exponent == 1.0 and model.scaled
    np.testing.assert_array_equal(model.covariance(tti[:3], e[:3]), model.covariance(tti[:3]))
    var = model.time_variance(tti, e)
    for rows in (e > np.quantile(e, 0.8), e < np.quantile(e, 0.2)):
        assert abs(interval_coverage(tti[rows], var[rows], (tti + t_err)[rows]) - 0.95) < 0.02
    plain = model.time_variance(tti)
    assert interval_coverage(tti[e > np.quantile(e, 0.8)], plain[e > np.quantile(e, 0.8)],
                             (tti + t_err)[e > np.quantile(e, 0.8)]) < 0.92
    back = ErrorModel.from_dict(json.loads(json.dumps(model.as_dict())))
    assert back == model and back.tti_scale_exponent == 1.0
