"""The fused predictor: blend weights by hand, the fit, the NaN fallbacks, training, loading, online form."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from oipp_est.calibration import ErrorModel
from oipp_est.data.split import make_split
from oipp_est.ekf import EKFConfig, observe_many
from oipp_est.ekf_online import OnlineEKF
from oipp_est.types import CheckpointError, ImpactBatch
from oipp_learn.checkpoint import read_checkpoint
from oipp_learn.fusion import (
    FUSION_NAME,
    FusionPredictor,
    FusionTable,
    blend_weight,
    combine,
    combine_one,
    fit_table,
    inner_groups,
    inner_split,
)
from oipp_learn.predictor import load_predictor
from oipp_learn.train import prepare_data, train_model
from tests.synth import TINY as TINY_BASE
from tests.synth import truth_observe

TINY = replace(TINY_BASE, fusion_groups=2)


def test_blend_weight_by_hand():
    one = np.array([[1.0], [-1.0]])
    assert blend_weight(one, np.array([[1.0], [1.0]])) == pytest.approx(0.5)  # a = b = 1, c = 0
    z = np.array([[1.0, 0.0], [0.0, 2.0]])
    assert blend_weight(2 * z, z) == 0.0  # the same error, twice as large: all on the other one
    assert blend_weight(z, 2 * z) == 1.0
    rng = np.random.default_rng(0)
    e1, e2 = rng.normal(0, 1, 200_000), rng.normal(0, 2, 200_000)  # independent, variances 1 and 4
    assert blend_weight(e1, e2) == pytest.approx(0.8, abs=0.01)  # Gaussian: the variance-minimising weight
    assert blend_weight(e1, e1) == 0.5


def test_blend_weight_minimises_the_mean_error_not_the_mean_square():
    """The network exact on 3 of 4 queries and 3 off on the fourth, physics 1 off on all: the
    mean error 1 - w/4 is least at w = 1 (0.75), where the squared form's weight 1/7 gives 27/28."""
    e_net, e_phys = np.array([0.0, 0.0, 0.0, 3.0]), np.ones(4)
    assert blend_weight(e_net, e_phys) == 1.0
    a, b, c = np.mean(e_net**2), np.mean(e_phys**2), np.mean(e_net * e_phys)
    assert (b - c) / (a + b - 2 * c) == pytest.approx(1 / 7)  # the variance-minimising weight
    w = 1 / 7
    assert np.mean(np.abs(w * e_net + (1 - w) * e_phys)) == pytest.approx(27 / 28)
    # 2-D: the minimiser of a convex mean norm inside (0, 1), against a grid
    rng = np.random.default_rng(1)
    e_n, e_p = rng.standard_t(2, (400, 2)), rng.normal(0, 1.5, (400, 2))
    grid = np.linspace(0, 1, 100_001)
    means = [np.mean(np.linalg.norm(e_p + g * (e_n - e_p), axis=1)) for g in grid[::100]]
    coarse = grid[::100][int(np.argmin(means))]
    assert 0 < blend_weight(e_n, e_p) < 1 and abs(blend_weight(e_n, e_p) - coarse) <= 1e-3


def _table(pw, tw) -> FusionTable:
    edges = (0.0, 0.2, 0.4, float("inf"))
    cov = np.stack([np.eye(2) * s for s in (0.01, 0.04, 0.09)])
    return FusionTable(edges, np.array(pw, float), np.array(tw, float), ErrorModel(edges, cov, (5, 5, 5)), (5, 5, 5))


def test_combine_blends_and_falls_back_to_the_member_that_answered():
    table = _table([0.0, 0.5, 1.0], [0.0, 0.5, 1.0])
    net = ImpactBatch(np.array([[1.0, 0, 0], [1.0, 0, 0], [np.nan, 0, 0], [1.0, 1, 0]]), np.array([0.1, 0.9, 0.3, 1]))
    phys = ImpactBatch(np.array([[0.0, 0, 0], [0.0, 0, 0], [0.0, 2, 0], [np.nan, 0, 0]]), np.array([0.1, 0.7, 0.3, 1]))
    out = combine(net, phys, table, 0.63)
    np.testing.assert_allclose(out.points[0], [0.0, 0.0, 0.63])  # tau 0.1: below the first centre, all physics
    np.testing.assert_allclose(out.points[1], [1.0, 0.0, 0.63])  # tau 0.7: beyond the last centre, all network
    np.testing.assert_allclose(out.points[2], [0.0, 2.0, 0.63])  # network NaN: physics alone
    np.testing.assert_allclose(out.points[3], [1.0, 1.0, 0.63])  # physics NaN: network alone
    assert out.time_to_impact[1] == pytest.approx(0.9)
    np.testing.assert_allclose(out.cov[0], 0.01 * np.eye(2))
    np.testing.assert_allclose(out.cov[1], 0.09 * np.eye(2))
    mid = combine(ImpactBatch(np.array([[1.0, 0, 0]]), np.array([0.3])),
                  ImpactBatch(np.array([[0.0, 0, 0]]), np.array([0.3])), table, 0.63)
    np.testing.assert_allclose(mid.points[0, 0], 0.5)  # tau 0.3 = centre of the middle bin


def test_combine_one_is_combine_to_the_bit():
    """The online form's single-query blend: every row of a batch with NaN members, times on and
    between the bin centres, beyond them, NaN and infinite, with a residual-scaled error model."""
    edges = (0.0, 0.2, 0.4, float("inf"))
    cov = np.stack([np.array([[s, 0.3 * s], [0.3 * s, 2 * s]]) for s in (0.01, 0.04, 0.09)])
    error = ErrorModel(edges, cov, (5, 5, 5), np.array([1e-4, 4e-4, 9e-4]), 1.5, 0.02, 2.0)
    table = FusionTable(edges, np.array([0.1, 0.45, 0.8]), np.array([0.2, 0.5, 0.7]), error, (5, 5, 5))
    rng = np.random.default_rng(3)
    q = 64
    net_pts, phys_pts = rng.normal(0, 1, (q, 3)), rng.normal(0, 1, (q, 3))
    net_tt, phys_tt = rng.uniform(-0.1, 0.9, q), rng.uniform(-0.1, 0.9, q)
    phys_tt[:6] = (0.1, 0.3, 0.5, 0.7, np.nan, np.inf)
    net_pts[8:12, rng.integers(0, 2, 4)] = np.nan
    phys_pts[12:16, 1] = np.nan
    net_pts[16:18, 0], phys_pts[16:18, 0] = np.nan, np.nan  # neither answers
    net_tt[18] = np.nan
    residual = rng.uniform(0.0, 0.08, q)
    residual[20:24] = np.nan
    for scale in (residual, None):
        batch = combine(ImpactBatch(net_pts, net_tt), ImpactBatch(phys_pts, phys_tt), table, 0.63, scale)
        for i in range(q):
            one = combine_one(ImpactBatch(net_pts, net_tt)[i], ImpactBatch(phys_pts, phys_tt)[i], table, 0.63,
                              None if scale is None else float(scale[i]))
            np.testing.assert_array_equal(one.point, batch.points[i])
            np.testing.assert_array_equal(one.cov, batch.cov[i])
            assert one.time_to_impact == batch.time_to_impact[i] or np.isnan(batch.time_to_impact[i])
            assert np.isnan(one.time_to_impact) == np.isnan(batch.time_to_impact[i])
            assert one.tti_var == batch.tti_var[i]


def test_fit_table_trusts_each_member_where_it_is_better():
    rng = np.random.default_rng(1)
    q = 4000
    tau = rng.uniform(0.0, 1.2, q)
    truth = np.zeros((q, 3))
    late = tau < 0.3
    net_err = np.where(late, 0.10, 0.05)[:, None] * rng.normal(size=(q, 2))
    phys_err = np.where(late, 0.01, 0.30)[:, None] * rng.normal(size=(q, 2))
    net = ImpactBatch(np.c_[net_err, np.zeros(q)], tau + 0.01)
    phys = ImpactBatch(np.c_[phys_err, np.zeros(q)], tau)
    table = fit_table(net, phys, truth, tau)
    assert table.point_weight[0] < 0.05 and table.point_weight[-1] > 0.9
    assert np.all((table.point_weight >= 0) & (table.point_weight <= 1))
    assert sum(table.counts) == q
    fused = combine(net, phys, table, 0.0)
    err = np.linalg.norm(fused.points[:, :2], axis=1)
    assert err.mean() < min(np.linalg.norm(net_err, axis=1).mean(), np.linalg.norm(phys_err, axis=1).mean())
    assert FusionTable.from_dict(table.as_dict()).point_weight.tolist() == table.point_weight.tolist()
    bad = table.as_dict() | {"point_weight": [2.0] * len(table.counts)}
    with pytest.raises(ValueError, match="point_weight"):
        FusionTable.from_dict(bad)


def test_the_blended_time_gets_a_variance_that_covers_its_level():
    """Both members' times noisy, the network's more so early: the fused time's 95 % interval
    (the table's time variance at tau) holds 95 % of the true times of fresh queries."""
    from oipp_est.calibration import interval_coverage

    rng = np.random.default_rng(2)

    def draw(q):
        tau = rng.uniform(0.0, 1.2, q)
        net = ImpactBatch(np.c_[rng.normal(0, 0.1, (q, 2)), np.zeros(q)], tau + rng.normal(0, 0.04, q))
        phys_t = tau + rng.normal(0, 1, q) * (0.01 + 0.05 * tau)
        phys = ImpactBatch(np.c_[rng.normal(0, 0.1, (q, 2)), np.zeros(q)], phys_t)
        return net, phys, tau

    net, phys, tau = draw(8000)
    table = fit_table(net, phys, np.zeros((8000, 3)), tau)
    assert table.error.tti_var is not None and table.error.tti_var[-1] > table.error.tti_var[0]
    net, phys, tau = draw(8000)
    fused = combine(net, phys, table, 0.0)
    assert fused.tti_var.shape == (8000,) and np.all(fused.tti_var > 0)
    assert abs(interval_coverage(fused.time_to_impact, fused.tti_var, tau) - 0.95) < 0.02
    assert fused[0].tti_var == fused.tti_var[0]


def test_the_time_weights_ignore_biases_that_cancel_only_among_the_fitting_objects():
    """Two objects on which the members' time biases are opposite (+-40 ms, the network's
    mirrored): pooled, a weight near 1/2 cancels them; within each object the network is only
    noisier (sd 40 against 10 ms), so the weight fitted with the objects' labels stays small,
    and on a new object whose biases do not cancel it beats the pooled one."""
    from oipp_learn.fusion import within_group

    rng = np.random.default_rng(4)
    q = 4000
    tau = rng.uniform(0.0, 1.2, q)
    objects = np.where(np.arange(q) % 2 == 0, "disc", "can")
    bias = np.where(objects == "disc", 0.04, -0.04)
    t_phys, t_net = tau + bias + rng.normal(0, 0.01, q), tau - bias + rng.normal(0, 0.04, q)
    pts = np.zeros((q, 3))
    net, phys = ImpactBatch(pts, t_net), ImpactBatch(pts, t_phys)
    pooled = fit_table(net, phys, pts, tau)
    within = fit_table(net, phys, pts, tau, groups=objects)
    assert np.all(pooled.tti_weight > 0.35)
    assert np.all(within.tti_weight < 0.15)
    np.testing.assert_array_equal(within.point_weight, pooled.point_weight)  # the points' weights stay pooled
    new_t = tau + 0.04  # a new object: the rollout late by 40 ms, the network by as much
    new_net = ImpactBatch(pts, new_t + rng.normal(0, 0.04, q))
    new_phys = ImpactBatch(pts, new_t + rng.normal(0, 0.01, q))
    err = {name: np.mean(np.abs(combine(new_net, new_phys, table, 0.0).time_to_impact - tau))
           for name, table in (("pooled", pooled), ("within", within))}
    assert err["within"] < err["pooled"]
    # within_group by hand
    np.testing.assert_allclose(within_group(np.array([1.0, 3.0, 10.0]), np.array(["a", "a", "b"])), [-1.0, 1.0, 0.0])
    np.testing.assert_allclose(within_group(np.array([1.0, 3.0]), None), [1.0, 3.0])


def test_inner_groups_and_split_hold_objects_out():
    groups = inner_groups(("c", "a", "b", "d"), 2, seed=0)
    assert sorted(sum(groups, ())) == ["a", "b", "c", "d"] and all(len(g) == 2 for g in groups)
    assert inner_groups(("d", "c", "b", "a"), 2, seed=0) == groups
    with pytest.raises(ValueError, match="fusion_groups"):
        inner_groups(("a",), 2, seed=0)


def test_the_error_model_is_matched_out_of_object():
    """Labelled with their objects, the blended residuals' error model is the out-of-object
    matched one of :func:`fit_error_model`, not the one matched on its own rows."""
    from oipp_est.calibration import fit_error_model

    rng = np.random.default_rng(3)
    q = 3000
    tau = rng.uniform(0.0, 1.2, q)
    objects = rng.choice(["ball", "carpet", "leaf", "box"], q)
    scale = np.select([objects == "carpet", objects == "leaf"], [0.4, 0.2], 0.05)[:, None]
    net = ImpactBatch(np.c_[scale * rng.normal(size=(q, 2)), np.zeros(q)], tau)
    phys = ImpactBatch(np.c_[scale * rng.normal(size=(q, 2)), np.zeros(q)], tau)
    table = fit_table(net, phys, np.zeros((q, 3)), tau, groups=objects)
    fused = combine(net, phys, table, 0.0)
    expect = fit_error_model(fused.points, tau, np.zeros((q, 3)), edges=table.edges, truth_tti=tau,
                             predicted_tti=fused.time_to_impact, groups=objects)
    np.testing.assert_allclose(table.error.cov, expect.cov)
    assert not np.allclose(fit_table(net, phys, np.zeros((q, 3)), tau).error.cov, expect.cov)


def test_train_load_and_online(flights, tmp_path, monkeypatch):
    import oipp_learn.train as train

    split = make_split(flights, ("ball", "box", "leaf"), (), seed=0)
    inner = inner_split(split, ("leaf",))
    assert inner.seen == ("ball", "box") and "leaf" not in inner.train
    data = prepare_data(flights, split, TINY, seed=0, observe=lambda trs: observe_many(trs, EKFConfig()))
    out = tmp_path / "fusion.pt"
    fitted = []
    monkeypatch.setattr(train, "fit_table", lambda *a, **kw: fitted.append(kw["groups"]) or fit_table(*a, **kw))
    summary = train_model(data, "recommended", TINY, out, seed=0, progress=False)
    assert summary["model"] == FUSION_NAME and len(summary["inner"]) == 2 and summary["fit_queries"] > 0
    # the fit's answers are labelled with the held-out objects they come from
    assert len(fitted[0]) == summary["fit_queries"] and set(fitted[0]) == {"ball", "box", "leaf"}
    assert {o for g in summary["inner"] for o in g["held_out"]} == {"ball", "box", "leaf"}
    pred = load_predictor(str(out), expect_model="recommended")
    assert isinstance(pred, FusionPredictor)
    with pytest.raises(CheckpointError, match="expected 'dpe'"):
        load_predictor(str(out), expect_model="dpe")
    obs = observe_many([flights[0]], EKFConfig())[0]
    queries = [(obs, end) for end in range(20, 60, 5)]
    batch = pred.predict_many(queries, 0.63)
    assert np.all(np.isfinite(batch.points)) and batch.cov.shape == (len(queries), 2, 2)
    assert np.all(np.linalg.eigvalsh(batch.cov) > 0)
    online = pred.online()
    assert online.physics.covariance is False  # the blend reads only the late member's point and time
    ekf = OnlineEKF(online.filter_config)
    for i in range(60):
        post = ekf.step(obs.t[i], obs.p[i])
        online.update(obs.t[i], obs.p[i], post)
        if i in range(20, 60, 5):
            est = online.predict(0.63)
            ref = batch[(i - 20) // 5]
            np.testing.assert_allclose(est.point, ref.point, atol=1e-4)
            np.testing.assert_allclose(est.cov, ref.cov)
    # a table whose covariance reads the forecast residual: the same ellipses online and offline
    error = replace(pred.table.error, scale_exponent=2.0, tti_scale_exponent=1.0, scale_reference=0.005)
    scaled = FusionPredictor(pred.net, replace(pred.table, error=error), pred.physics, pred.filter_config)
    batch = scaled.predict_many(queries, 0.63)
    plain = pred.predict_many(queries, 0.63)
    assert not np.allclose(batch.cov, plain.cov) and np.array_equal(batch.points, plain.points)
    online, ekf = scaled.online(), OnlineEKF(pred.filter_config)
    for i in range(60):
        online.update(obs.t[i], obs.p[i], ekf.step(obs.t[i], obs.p[i]))
        if i in range(20, 60, 5):
            est, ref = online.predict(0.63), batch[(i - 20) // 5]
            np.testing.assert_allclose(est.cov, ref.cov, rtol=1e-6)
            assert est.tti_var == pytest.approx(ref.tti_var, rel=1e-6)


def test_inner_networks_never_saw_their_held_out_objects(flights, tmp_path):
    split = make_split(flights, ("ball", "box", "leaf"), (), seed=0)
    data = prepare_data(flights, split, TINY, seed=0, observe=truth_observe)
    data = replace(data, observe=lambda trs: observe_many(trs, EKFConfig()))
    summary = train_model(data, FUSION_NAME, TINY, tmp_path / "f.pt", seed=0, progress=False)
    for g, group in enumerate(summary["inner"]):
        stored = read_checkpoint(tmp_path / "f.members" / f"inner{g}.pt")["split"]
        assert set(group["held_out"]).isdisjoint(stored["seen"]) and set(group["held_out"]) == set(stored["unseen"])
    assert read_checkpoint(tmp_path / "f.pt")["split"]["seen"] == ["ball", "box", "leaf"]


def test_a_learned_late_member_is_trained_and_stored(flights, tmp_path):
    split = make_split(flights, ("ball", "box", "leaf"), (), seed=0)
    cfg = replace(TINY, fusion_late="residual")
    data = prepare_data(flights, split, cfg, seed=0, observe=lambda trs: observe_many(trs, EKFConfig()))
    summary = train_model(data, FUSION_NAME, cfg, tmp_path / "f.pt", seed=0, progress=False)
    assert summary["late"] == "residual"
    assert sorted(p.name for p in (tmp_path / "f.members").glob("*.pt") if ".state" not in p.name) == [
        "inner0.pt", "inner1.pt", "late.pt", "late_inner0.pt", "late_inner1.pt", "net.pt"]
    pred = load_predictor(str(tmp_path / "f.pt"))
    assert pred.physics.model.spec.name == "residual"
    obs = observe_many([flights[0]], EKFConfig())[0]
    queries = [(obs, end) for end in (20, 40, 60)]
    late = load_predictor(str(tmp_path / "f.members" / "late.pt")).predict_many(queries, 0.63)
    np.testing.assert_allclose(pred.members(queries, 0.63)[1].points, late.points)
    online = pred.online()
    ekf = OnlineEKF(online.filter_config)
    for i in range(61):
        online.update(obs.t[i], obs.p[i], ekf.step(obs.t[i], obs.p[i]))
    np.testing.assert_allclose(online.predict(0.63).point, pred.predict_many(queries, 0.63).points[2], atol=1e-4)


def test_a_drifting_late_member_is_fitted_without_each_held_out_group(flights, tmp_path):
    import torch

    from oipp_est.baselines.physics import PhysicsConfig, PhysicsPredictor
    from oipp_est.data.split import subset

    def drift_of(split_) -> float:  # the side drift fitted on a split's seen training throws
        return PhysicsPredictor.with_side_drift(subset(flights, split_, "train", "seen"),
                                                PhysicsConfig(ekf=EKFConfig())).config.side_drift

    split = make_split(flights, ("ball", "box", "leaf"), (), seed=0)
    cfg = replace(TINY, fusion_late="ekf-drift")
    data = prepare_data(flights, split, cfg, seed=0, observe=lambda trs: observe_many(trs, EKFConfig()))
    summary = train_model(data, FUSION_NAME, cfg, tmp_path / "f.pt", seed=0, progress=False)
    assert summary["late"] == "ekf-drift" and summary["side_drift"] == drift_of(split) != 0.0
    for group in summary["inner"]:  # each inner answer's drift was fitted without its held-out objects
        assert group["side_drift"] == drift_of(inner_split(split, group["held_out"])) != summary["side_drift"]
    payload = read_checkpoint(tmp_path / "f.pt")
    assert payload["fusion_side_drift"] == summary["side_drift"]
    pred = load_predictor(str(tmp_path / "f.pt"))
    assert pred.physics.name == "ekf-drift" and pred.physics.config.side_drift == summary["side_drift"]
    obs = observe_many([flights[0]], EKFConfig())[0]
    queries = [(obs, end) for end in (20, 40, 60)]
    alone = PhysicsPredictor(PhysicsConfig(ekf=EKFConfig(), side_drift=summary["side_drift"]))
    np.testing.assert_array_equal(pred.members(queries, 0.63)[1].points, alone.predict_many(queries, 0.63).points)
    online, ekf = pred.online(), OnlineEKF(pred.filter_config)
    for i in range(61):
        online.update(obs.t[i], obs.p[i], ekf.step(obs.t[i], obs.p[i]))
    np.testing.assert_allclose(online.predict(0.63).point, pred.predict_many(queries, 0.63).points[2], atol=1e-4)
    raw = torch.load(tmp_path / "f.pt", weights_only=True)
    raw["fusion_side_drift"] = "left"
    torch.save(raw, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="fusion_side_drift must be a finite number"):
        load_predictor(str(tmp_path / "bad.pt"))
