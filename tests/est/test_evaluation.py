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
from oipp_est.types import DT, Dataset
from tests.est.helpers import PLANE, drag_throw, trajectory


def _dataset(rng, objects=(("heavy", 0.02), ("light", 0.4)), n=10):
    trajs = []
    for name, kd in objects:
        for i in range(n):
            v0 = np.array([rng.uniform(2.5, 3.5), rng.uniform(-0.5, 0.5), rng.uniform(3.0, 4.0)])
            p, _ = drag_throw(kd, v0=v0, n=160)
            z = p + 0.002 * rng.standard_normal(p.shape)
            trajs.append(trajectory(np.arange(p.shape[0]) * DT, z, name, i))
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
    assert set(CLASSICAL_PREDICTORS) == {"newton", "svr", "ekf-physics"}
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
