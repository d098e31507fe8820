"""IE evaluation, Wilcoxon marks, the registry and the ``oipp evaluate`` command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import wilcoxon

from oipp_ctrl.cli import main
from oipp_ctrl.registry import CLASSICAL_PREDICTORS, UnknownPredictorError, make_predictor
from oipp_est.data.store import save_dataset
from oipp_est.evaluation import EvalConfig, build_queries, evaluate, impact_errors, summarise, table
from oipp_est.types import Dataset
from tests.synth import PLANE, drag_throw, random_velocity


def _dataset(rng, objects=(("heavy", 0.02), ("light", 0.4)), n=10):
    trajs = [drag_throw(kd, n=160, v0=random_velocity(rng)).trajectory(name, i, noise=0.002, rng=rng)
             for name, kd in objects for i in range(n)]
    return Dataset(tuple(trajs), "synthetic")


def test_queries_sit_k_steps_before_impact(rng):
    ds = _dataset(rng, n=2)
    cfg = EvalConfig(plane_height=PLANE, ks=(60, 10))
    qs = build_queries({"seen": list(ds)}, cfg)
    assert len(qs.queries) == 8
    obs, end = qs.queries[1]
    idx = np.flatnonzero((obs.p[:-1, 2] > PLANE) & (obs.p[1:, 2] <= PLANE))[0] + 1
    assert idx - end == 10 and qs.k[1] == 10


def test_summary_means_and_wilcoxon_match_scipy(rng):
    ds = _dataset(rng)
    cfg = EvalConfig(plane_height=PLANE, ks=(60, 30, 10))
    groups = {"seen": list(ds.select(["heavy"])), "unseen": list(ds.select(["light"]))}
    qs = build_queries(groups, cfg)
    preds = {n: make_predictor(n) for n in ("newton", "ekf-physics")}
    errs = {n: impact_errors(p, qs, PLANE) for n, p in preds.items()}
    res = summarise(errs, qs, cfg)
    sel = (qs.group == "unseen") & (qs.k == 30)
    assert res["predictors"]["newton"]["unseen"]["30"] == pytest.approx(errs["newton"][sel].mean())
    assert res["predictors"]["ekf-physics"]["objects"]["light"]["30"] == pytest.approx(errs["ekf-physics"][sel].mean())
    p = wilcoxon(errs["newton"][sel], errs["ekf-physics"][sel]).pvalue
    assert res["wilcoxon"]["unseen"]["newton|ekf-physics"]["30"] == pytest.approx(p)
    # drag-heavy throws: the drag model wins clearly and significantly
    assert res["best_significant"]["unseen"]["30"] == "ekf-physics"
    assert "ekf-physics" in table(res) and "unseen k=30" in table(res)


def test_evaluate_equal_predictors_marks_nothing(rng):
    ds = _dataset(rng, n=4)
    cfg = EvalConfig(plane_height=PLANE, ks=(30,))
    res = evaluate({"a": make_predictor("newton"), "b": make_predictor("newton")}, {"seen": list(ds)}, cfg)
    assert res["wilcoxon"]["seen"]["a|b"]["30"] == 1.0
    assert res["best_significant"]["seen"] == {}


def test_registry_names_and_errors():
    assert set(CLASSICAL_PREDICTORS) == {"newton", "svr", "ekf-physics", "ekf-drift"}
    with pytest.raises(UnknownPredictorError, match="newton"):
        make_predictor("kalman-magic")
    with pytest.raises(ValueError, match="training throws"):
        make_predictor("svr")


def test_evaluate_command_writes_json_and_plot(rng, tmp_path):
    ds = _dataset(rng, n=10)
    save_dataset(ds, tmp_path / "data")
    out, png = tmp_path / "ie.json", tmp_path / "ie.png"
    code = main(["evaluate", "--data", str(tmp_path / "data"), "--format", "oipp", "--predictors",
                 "newton,ekf-physics", "--seen", "heavy", "--unseen", "light", "--ks", "60,10:30:10,5",
                 "--json", str(out), "--plot", str(png)])
    assert code == 0 and png.stat().st_size > 0
    res = json.loads(out.read_text())
    assert res["plane_height"] == 0.63
    assert set(res["predictors"]["newton"]) >= {"seen", "unseen", "objects"}
    assert set(res["predictors"]["newton"]["unseen"]) == {"60", "30", "20", "10", "5"}
    assert res["config"]["unseen"] == ["light"] and res["config"]["test_throws"]["unseen"] == 10


def test_validation_queries_follow_the_test_query_rules(rng):
    from oipp_est.data.split import make_split, subset
    from oipp_est.evaluation import validation_queries

    ds = _dataset(rng, n=10)
    split = make_split(ds, ("heavy",), ("light",), seed=0)
    cfg = EvalConfig(plane_height=PLANE, ks=(60, 30, 10))
    vq = validation_queries(ds, split, cfg)
    val = list(subset(ds, split, "val", "seen"))
    assert len(val) == 1 and set(vq.group) == {"val"} and set(vq.obj) == {"heavy"}
    direct = build_queries({"val": val}, cfg)
    assert [e for _, e in vq.queries] == [e for _, e in direct.queries]
    np.testing.assert_array_equal(vq.k, direct.k)
    none = validation_queries(ds, make_split(ds, (), ("heavy", "light")), cfg)
    assert none.queries == []


def test_evaluate_reports_coverage_per_group_and_band(rng):
    from oipp_est.evaluation import K_BANDS, coverage_table

    ds = _dataset(rng, n=6)
    cfg = EvalConfig(plane_height=PLANE, ks=(60, 30, 10, 5))
    groups = {"seen": list(ds.select(["heavy"]))[:3], "unseen": list(ds.select(["light"]))}
    calib = build_queries({"val": list(ds.select(["heavy"]))[3:]}, cfg)
    preds = {n: make_predictor(n) for n in ("newton", "ekf-physics")}
    res = evaluate(preds, groups, cfg, calibration=calib)
    bands = {"1-10", "11-30", "31-60"}
    for name in preds:
        entry = res["predictors"][name]
        assert set(entry["coverage"]) == {"seen", "unseen"}
        for g in ("seen", "unseen"):
            assert set(entry["coverage"][g]) == bands
            assert all(0.0 <= v <= 1.0 for v in entry["coverage"][g].values())
            assert all(v > 0 for v in entry["sigma"][g].values())
        assert "error_model" in entry
    assert "coverage_native" in res["predictors"]["ekf-physics"]
    assert "coverage_native" not in res["predictors"]["newton"]
    assert [b for b, _, _ in K_BANDS] == ["1-10", "11-30", "31-60", "61-80"]
    text = coverage_table(res)
    assert "unseen k 31-60" in text and "| newton |" in text and " / -" in text
    # without calibration queries only the native coverage is there
    bare = evaluate(preds, groups, cfg)
    assert "coverage" not in bare["predictors"]["newton"] and "coverage_native" in bare["predictors"]["ekf-physics"]


@pytest.mark.parametrize("lead", ["physics", "own"])
def test_evaluate_coverage_is_the_share_inside_the_ellipse(rng, lead):
    from oipp_est.calibration import coverage, fit_error_model, interval_coverage
    from oipp_est.forecast import query_residuals

    ds = _dataset(rng, objects=(("heavy", 0.02), ("light", 0.4), ("medium", 0.1)), n=6)
    cfg = EvalConfig(plane_height=PLANE, ks=(60, 30, 10), calibration_lead=lead)
    throws = list(ds)
    groups = {"unseen": throws[3:6] + throws[9:12] + throws[12:]}
    calib = build_queries({"val": throws[:3] + throws[6:9]}, cfg)
    pred = make_predictor("newton")
    res = evaluate({"newton": pred}, groups, cfg, calibration=calib)
    physics = make_predictor("ekf-physics")

    def lead_of(batch, queries):  # the bins are read at the physics rollout's time, or at newton's own
        return physics.predict_many(queries, PLANE).time_to_impact if lead == "physics" else batch.time_to_impact

    vb = pred.predict_many(calib.queries, PLANE)
    fit = dict(truth_tti=calib.truth_tti, residual=query_residuals(calib.queries), predicted_tti=vb.time_to_impact,
               lead=lead)
    at = lead_of(vb, calib.queries)
    within = fit_error_model(vb.points, at, calib.truth, **fit)
    foreign = fit_error_model(vb.points, at, calib.truth, groups=calib.obj, **fit)
    assert not np.allclose(within.cov, foreign.cov)
    assert res["predictors"]["newton"]["error_model_unseen"] == foreign.as_dict()
    assert foreign.lead == lead
    qs = build_queries(groups, cfg)
    tb = pred.predict_many(qs.queries, PLANE)
    e = query_residuals(qs.queries)
    at = lead_of(tb, qs.queries)
    # queries of the calibration's objects get the within-object model, the medium ones the other
    new = (qs.obj == "medium")[:, None, None]
    cov = np.where(new, foreign.covariance(at, e), within.covariance(at, e))
    var = np.where(new[:, 0, 0], foreign.time_variance(at, e), within.time_variance(at, e))
    sel = (qs.k >= 11) & (qs.k <= 30)
    expect = coverage(tb.points[sel], cov[sel], qs.truth[sel])
    assert res["predictors"]["newton"]["coverage"]["unseen"]["11-30"] == pytest.approx(expect)
    # the time to impact's interval, from the models' variances fitted on the validation throws' true times
    expect = interval_coverage(tb.time_to_impact[sel], var[sel], qs.truth_tti[sel])
    assert res["predictors"]["newton"]["tti_coverage"]["unseen"]["11-30"] == pytest.approx(expect)
    assert "tti_coverage_native" not in res["predictors"]["newton"]
    # the impact lies between the k-1 th and the k th sample after the query's last one
    dt = np.array([obs.t[end + 1] - obs.t[end] for obs, end in qs.queries])
    assert np.all((qs.truth_tti >= (qs.k - 1) * dt - 1e-9) & (qs.truth_tti <= qs.k * dt + 1e-9))


def test_evaluate_command_outputs_are_optional(rng, tmp_path, capsys):
    ds = _dataset(rng, n=10)
    save_dataset(ds, tmp_path / "data")
    code = main(["evaluate", "--data", str(tmp_path / "data"), "--format", "oipp", "--predictors",
                 "newton,ekf-physics", "--seen", "heavy", "--unseen", "light", "--ks", "60,10"])
    assert code == 0
    out = capsys.readouterr().out
    assert "| newton |" in out and "Coverage of the 95 % ellipse" in out and "wrote nothing" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]
    js = tmp_path / "only.json"
    assert main(["evaluate", "--data", str(tmp_path / "data"), "--format", "oipp", "--predictors", "newton",
                 "--seen", "heavy", "--unseen", "light", "--ks", "60,10", "--json", str(js)]) == 0
    res = json.loads(js.read_text())
    assert set(res["predictors"]["newton"]["coverage"]) == {"seen", "unseen"}
    assert res["config"]["calibration"]["queries"] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "only.json"]
    # the error models are read at the physics lead unless asked for the predictor's own time
    assert res["config"]["calibration"]["lead"] == "physics"
    assert res["predictors"]["newton"]["error_model"]["lead"] == "physics"
    own = tmp_path / "own.json"
    assert main(["evaluate", "--data", str(tmp_path / "data"), "--format", "oipp", "--predictors", "newton",
                 "--seen", "heavy", "--unseen", "light", "--ks", "60,10", "--json", str(own),
                 "--calibration-lead", "own"]) == 0
    res = json.loads(own.read_text())
    assert res["config"]["calibration"]["lead"] == "own" and "lead" not in res["predictors"]["newton"]["error_model"]
    with pytest.raises(SystemExit):
        main(["evaluate", "--format", "sim", "--calibration-lead", "newton"])
    with pytest.raises(ValueError, match="calibration_lead"):
        EvalConfig(plane_height=PLANE, calibration_lead="newton")
