"""Leave-objects-out cross-validation: folds, fold reuse, intervals, cross-fitting, ``oipp cv``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from oipp_ctrl.cli import main
from oipp_est.adaptation import throw_numbers
from oipp_est.calibration import fit_error_model
from oipp_est.data.store import save_dataset
from oipp_est.ekf import EKFConfig
from oipp_learn import cv
from oipp_learn.checkpoint import read_checkpoint
from oipp_learn.cv import (
    FoldMismatchError,
    best_per_k,
    bootstrap_ci,
    check_checkpoint,
    coverage_by_object_ci,
    cross_fit_error_models,
    cross_fitted_covariance,
    fold_split,
    make_folds,
    train_fold_model,
)
from oipp_learn.train import TrainConfig, prepare_data
from tests.synth import TINY, drag_flight, toml_of, truth_observe

TINY_TOML = toml_of(TINY)
OBJECTS = [f"obj{i:02d}" for i in range(12)]


@pytest.mark.parametrize("k", [2, 4, 5, 12])
def test_folds_deal_every_object_to_exactly_one_fold(k):
    folds = make_folds(list(reversed(OBJECTS)) + OBJECTS[:3], k, seed=3)  # order and repeats do not matter
    assert len(folds) == k
    flat = [o for f in folds for o in f]
    assert sorted(flat) == OBJECTS  # every object once
    sizes = [len(f) for f in folds]
    assert max(sizes) - min(sizes) <= 1
    assert folds == make_folds(OBJECTS, k, seed=3)
    if k < 12:
        assert folds != make_folds(OBJECTS, k, seed=4)


def test_fold_counts_are_checked():
    for bad in (1, 13):
        with pytest.raises(ValueError, match="--folds"):
            make_folds(OBJECTS, bad)


def test_fold_split_holds_the_fold_out_whole(flights):
    folds = make_folds(flights.objects, 3, seed=0)
    for unseen in folds:
        split = fold_split(flights, unseen, seed=0)
        assert split.unseen == unseen
        assert set(split.seen) == set(flights.objects) - set(unseen)
        for o in unseen:
            assert split.train[o] == () and split.val[o] == () and len(split.test[o]) == 10
        for o in split.seen:
            assert len(split.train[o]) == 8 and len(split.val[o]) == 1 and len(split.test[o]) == 1


def test_bootstrap_interval_contains_the_mean_and_shrinks(rng):
    small = rng.lognormal(-2, 0.8, 40)
    large = rng.lognormal(-2, 0.8, 4000)
    a, b = bootstrap_ci(small, seed=1), bootstrap_ci(large, seed=1)
    for ci, v in ((a, small), (b, large)):
        assert ci["lo"] <= ci["mean"] <= ci["hi"] and ci["mean"] == pytest.approx(v.mean())
    assert (b["hi"] - b["lo"]) < 0.3 * (a["hi"] - a["lo"])  # ~ 1/sqrt(100) = 0.1
    # the normal-theory width is the right size: 2 * 1.96 * std / sqrt(n)
    expect = 2 * 1.96 * large.std() / np.sqrt(large.size)
    assert b["hi"] - b["lo"] == pytest.approx(expect, rel=0.15)
    assert bootstrap_ci(small, seed=1) == a  # seeded
    with_nan = bootstrap_ci(np.append(small, np.nan), seed=1)
    assert with_nan["n"] == 40 and with_nan["mean"] == pytest.approx(a["mean"])
    assert np.isnan(bootstrap_ci([0.3])["lo"]) and bootstrap_ci([])["n"] == 0


def test_coverage_interval_resamples_whole_objects():
    # band 1-10: object a all 10 inside, b 1 of 30, c no usable query; band 61-80: a alone
    obj = np.array(["a"] * 10 + ["b"] * 30 + ["c"] * 5 + ["a"] * 4)
    k = np.array([5] * 45 + [70] * 4)
    inside = np.concatenate([np.ones(10), np.r_[1.0, np.zeros(29)], np.full(5, np.nan), [1.0, 0.0, 1.0, 1.0]])
    ci = coverage_by_object_ci(inside, k, obj, resamples=500, seed=3)
    assert set(ci) == {"1-10", "61-80"}
    assert ci["1-10"]["mean"] == pytest.approx(11 / 40) and ci["1-10"]["objects"] == 2
    # two objects: a resample is {a, a} (1.0), {b, b} (1/30) or a mix (11/40), a quarter each
    lo, hi = ci["1-10"]["lo"], ci["1-10"]["hi"]
    assert lo == pytest.approx(1 / 30) and hi == pytest.approx(1.0)
    assert ci["61-80"] == {"mean": 0.75, "lo": ci["61-80"]["lo"], "hi": ci["61-80"]["hi"], "objects": 1}
    assert np.isnan(ci["61-80"]["lo"]) and np.isnan(ci["61-80"]["hi"])  # one object: no interval
    assert coverage_by_object_ci(inside, k, obj, resamples=500, seed=3)["1-10"] == ci["1-10"]  # seeded
    same = coverage_by_object_ci(np.tile([1.0, 1.0, 1.0, 0.0], 30), np.full(120, 20), np.repeat(list("abcdef"), 20))
    assert same["11-30"]["lo"] == pytest.approx(0.75) and same["11-30"]["hi"] == pytest.approx(0.75)
    with pytest.raises(ValueError, match="resamples"):
        coverage_by_object_ci(inside, k, obj, resamples=0)


def test_cross_fitted_calibration_never_uses_the_scored_fold(rng):
    n = 300
    fold = np.repeat([0, 1, 2], n)
    scale = np.repeat([1.0, 0.01, 0.01], n)  # fold 0 is 100x worse than the others
    points = np.zeros((3 * n, 3))
    truth = points.copy()
    truth[:, :2] = rng.normal(0, 1, (3 * n, 2)) * scale[:, None]
    tti = rng.uniform(0, 1, 3 * n)
    models = cross_fit_error_models(points, tti, truth, fold)
    assert sorted(models) == [0, 1, 2]
    # the model scoring fold 0 saw only folds 1 and 2: centimetre errors
    assert models[0].cov[:, 0, 0].max() < 5e-4
    # those scoring folds 1 and 2 include fold 0's metre errors
    assert models[1].cov[:, 0, 0].min() > 0.1 and models[2].cov[:, 0, 0].min() > 0.1
    other = fold != 1
    np.testing.assert_allclose(models[1].cov, fit_error_model(points[other], tti[other], truth[other]).cov)
    cov = cross_fitted_covariance(models, tti, fold)
    np.testing.assert_array_equal(cov[fold == 0], models[0].covariance(tti[fold == 0]))
    assert np.isnan(cross_fitted_covariance({0: models[0]}, tti, fold)[fold == 1]).all()


def test_best_per_k_and_overlap():
    ie = {"a": {"10": {"mean": 0.1, "lo": 0.08, "hi": 0.12}, "30": {"mean": 0.3, "lo": 0.2, "hi": 0.4}},
          "b": {"10": {"mean": 0.2, "lo": 0.15, "hi": 0.25}, "30": {"mean": 0.25, "lo": 0.2, "hi": 0.3}}}
    best = best_per_k(ie)
    assert best["10"] == {"predictor": "a", "mean": 0.1, "runner_up": "b", "runner_up_mean": 0.2, "overlap": False}
    assert best["30"]["predictor"] == "b" and best["30"]["overlap"] is True


def test_fold_checkpoint_is_reused_and_another_split_refused(flights, tmp_path):
    folds = make_folds(flights.objects, 3, seed=0)
    split = fold_split(flights, folds[0], seed=0)
    calls = []

    def data_fn():
        calls.append(1)
        return prepare_data(flights, split, TINY, 0, truth_observe, "truth")

    out = tmp_path / "fold0" / "dpe.pt"
    first = train_fold_model(data_fn, split, "dpe", TINY, out, seed=0, progress=False)
    assert not first["reused"] and first["summary"]["epochs"] == 2 and calls == [1]
    stat, data = out.stat().st_mtime_ns, out.read_bytes()
    again = train_fold_model(data_fn, split, "dpe", TINY, out, seed=0, progress=False)
    assert again["reused"] and calls == [1]  # no data prepared, nothing trained
    assert out.stat().st_mtime_ns == stat and out.read_bytes() == data
    other = fold_split(flights, folds[1], seed=0)
    with pytest.raises(FoldMismatchError, match="another split"):
        train_fold_model(data_fn, other, "dpe", TINY, out, seed=0, progress=False)
    reshuffled = fold_split(flights, folds[0], seed=1)  # same objects, other throw ids
    with pytest.raises(FoldMismatchError, match="another split"):
        check_checkpoint(out, reshuffled)
    with pytest.raises(FoldMismatchError, match="max_epochs"):
        check_checkpoint(out, split, TrainConfig(**{**TINY.__dict__, "max_epochs": 3}))
    with pytest.raises(FoldMismatchError, match="seed"):
        check_checkpoint(out, split, TINY, seed=5)
    with pytest.raises(FoldMismatchError, match="model"):
        check_checkpoint(out, split, TINY, 0, model="oipp-dpe")
    with pytest.raises(FoldMismatchError, match="another filter"):  # trained on truth states, not this filter's
        check_checkpoint(out, split, TINY, 0, model="dpe", filter_config=EKFConfig.preset("sim"))
    assert out.read_bytes() == data and not check_checkpoint(tmp_path / "none.pt", split)
    payload = torch.load(out, weights_only=True)
    del payload["train_config"]["fusion_late"]  # a checkpoint written before that field existed
    torch.save(payload, tmp_path / "older.pt")
    assert check_checkpoint(tmp_path / "older.pt", split, TINY, 0, model="dpe")
    # a network does not read the fusion's fields; a fusion does
    other_late = TrainConfig(**{**TINY.__dict__, "fusion_late": "residual", "fusion_groups": 2})
    assert check_checkpoint(tmp_path / "older.pt", split, other_late, 0, model="dpe")
    payload["model"] = "oipp-fusion"  # a fusion written before the late member was a field: EKF-physics
    torch.save(payload, tmp_path / "fusion.pt")
    physics_late = TrainConfig(**{**TINY.__dict__, "fusion_late": "ekf-physics"})
    assert check_checkpoint(tmp_path / "fusion.pt", split, physics_late, 0, model="oipp-fusion")
    with pytest.raises(FoldMismatchError, match=r"\['fusion_late'\]"):
        check_checkpoint(tmp_path / "fusion.pt", split, TINY, 0, model="oipp-fusion")
    with pytest.raises(FoldMismatchError, match=r"\['fusion_groups', 'fusion_late'\]"):
        check_checkpoint(tmp_path / "fusion.pt", split, other_late, 0, model="oipp-fusion")


def test_an_interrupted_fold_run_is_continued(flights, tmp_path):
    folds = make_folds(flights.objects, 3, seed=0)
    split = fold_split(flights, folds[0], seed=0)
    out = tmp_path / "dpe.pt"
    train_fold_model(lambda: prepare_data(flights, split, TINY, 0, truth_observe, "truth"), split, "dpe",
                     TrainConfig(**{**TINY.__dict__, "max_epochs": 1}), out, seed=0, progress=False)
    out.unlink()  # killed before the checkpoint was written: only the resume state is left
    run = train_fold_model(lambda: prepare_data(flights, split, TINY, 0, truth_observe, "truth"), split, "dpe",
                           TINY, out, seed=0, progress=False)
    assert run["summary"]["epochs"] == 2 and [h["epoch"] for h in read_checkpoint(out)["history"]] == [0, 1]


@pytest.fixture(scope="module")
def cv_run(tmp_path_factory):
    from oipp_est.types import Dataset

    root = tmp_path_factory.mktemp("cv")
    rng = np.random.default_rng(7)
    trajs = [drag_flight(rng, name, i, drag) for name, drag in (("ball", 0.0), ("box", 0.1), ("leaf", 0.3))
             for i in range(10)]
    save_dataset(Dataset(tuple(trajs), "synthetic"), root / "data")
    (root / "tiny.toml").write_text(TINY_TOML)

    def run(*extra, name="cv.json", code=0):
        args = ["cv", "--data", str(root / "data"), "--format", "oipp", "--folds", "3", "--predictors",
                "ekf-physics,dpe", "--out-dir", str(root / "out"), "--json", str(root / name), "--config",
                str(root / "tiny.toml"), "--ks", "60,30,10", "--resamples", "300", *extra]
        assert main(args) == code
        return json.loads((root / name).read_text()) if code == 0 else None

    first = run("--catch", "paper", "--controllers", "pid", "--trials", "2")
    return root, run, first


def test_cv_json_layout(cv_run):
    root, _, res = cv_run
    cfg = res["config"]
    assert cfg["folds"] == 3 and sorted(o for f in cfg["objects_per_fold"] for o in f) == ["ball", "box", "leaf"]
    assert json.loads((root / "cv.config.json").read_text()) == cfg
    assert cfg["train_config"]["max_epochs"] == 2 and cfg["seed"] == 0
    assert [f["unseen"] for f in res["folds"]] == cfg["objects_per_fold"]
    assert res["ci"]["resamples"] == 300 and "bootstrap" in res["ci"]["method"]
    for name in ("ekf-physics", "dpe"):
        e = res["predictors"][name]
        assert set(e["ie"]) == {"60", "30", "10"}
        for c in e["ie"].values():
            assert c["lo"] <= c["mean"] <= c["hi"] and c["n"] == 30
        assert set(e["objects"]) == {"ball", "box", "leaf"} and set(e["folds"]) == {"0", "1", "2"}
        assert set(e["coverage"]) == {"1-10", "11-30", "31-60"}
        assert all(0.0 <= v <= 1.0 for v in e["coverage"].values())
        assert set(e["error_models"]) == {"0", "1", "2"}
        assert set(e["nll"]) == set(e["coverage"]) and all(np.isfinite(v) for v in e["nll"].values())
        assert set(e["coverage_objects"]) == {"ball", "box", "leaf"}
        assert set(e["coverage_ci"]) == set(e["coverage"])
        for band, c in e["coverage_ci"].items():  # the same share, with an interval over the three objects
            assert c["mean"] == pytest.approx(e["coverage"][band]) and c["objects"] == 3
            assert c["lo"] <= c["mean"] <= c["hi"]
        assert all(set(c) <= set(e["coverage"]) for c in e["coverage_objects"].values())
    assert "coverage_native" in res["predictors"]["ekf-physics"]
    assert "coverage_native" not in res["predictors"]["dpe"]
    for e in res["predictors"].values():  # the time to impact's interval, from the cross-fitted models
        assert set(e["tti_coverage"]) == set(e["coverage"]) and all(0.0 <= v <= 1.0 for v in e["tti_coverage"].values())
        assert all(v > 0 for v in e["tti_sigma"].values())
        assert {b: c["mean"] for b, c in e["tti_coverage_ci"].items()} == pytest.approx(e["tti_coverage"])
    assert all(not t["reused"] for t in res["predictors"]["dpe"]["training"].values())
    assert set(res["best"]) == {"60", "30", "10"}
    c = res["catch"]
    assert set(c["results"]) == {"ekf-physics/pid", "dpe/pid"} and c["calibrated"] is True
    assert set(c["results"]["dpe/pid"]) == {"unseen"} and list(c["bound"]["unseen"]) == ["0.05", "0.10", "0.15", "0.20"]
    assert c["trials"] == 6 and set(c["folds"]) == {"0", "1", "2"}
    assert set(c["objects"]["dpe/pid"]) == {"ball", "box", "leaf"}
    for key, per in c["objects"].items():  # the per-object rates pool to the group's (2 trials per object)
        for r, rate in c["results"][key]["unseen"].items():
            assert rate == pytest.approx(np.mean([per[o][r] for o in per]))
    for suffix in (".png", ".coverage.png", ".md", ".queries.npz"):
        assert (root / "cv.json").with_suffix(suffix).stat().st_size > 0
    assert "| ekf-physics |" in (root / "cv.md").read_text() and "Time to impact" in (root / "cv.md").read_text()


def test_cv_records_each_folds_fitted_side_drift(cv_run):
    from oipp_ctrl import registry
    from oipp_est.data.formats import ekf_config
    from oipp_est.data.loaders import load
    from oipp_est.data.split import augment, subset
    from oipp_learn.cv import fold_split, make_folds

    root, run, _ = cv_run
    res = run("--predictors", "ekf-drift", name="drift.json")
    ds = load(str(root / "data"), "oipp", plane_height=0.63).dataset
    folds = make_folds(ds.objects, 3, 0)
    drifts = res["predictors"]["ekf-drift"]["training"]
    assert set(drifts) == {"0", "1", "2"}
    for f, unseen in enumerate(folds):  # fitted on the fold's seen training throws only
        split = fold_split(ds, unseen, 0)
        train = augment(subset(ds, split, "train", "seen"), rng=0)
        ekf = ekf_config("oipp", res["config"]["ekf_preset"])
        expected = registry.make_predictor("ekf-drift", train=train, ekf=ekf).config.side_drift
        assert drifts[str(f)]["side_drift"] == expected
    assert len({d["side_drift"] for d in drifts.values()}) == 3


def test_cv_coverage_is_cross_fitted(cv_run):
    root, _, res = cv_run
    z = np.load(root / "cv.queries.npz")
    fold, tti, pts, truth, residual = z["fold"], z["dpe__tti"], z["dpe__points"], z["truth"], z["residual"]
    assert np.isfinite(residual).mean() > 0.5 and np.nanmin(residual) >= 0
    lead = z["lead"]  # the default lead: the EKF-physics rollout's time to impact of each query
    np.testing.assert_allclose(lead, z["ekf-physics__tti"])
    assert res["config"]["calibration_lead"] == "physics"
    for f in range(3):
        other, own = fold != f, fold == f
        model = fit_error_model(pts[other], lead[other], truth[other], truth_tti=z["truth_tti"][other],
                                residual=residual[other], groups=z["obj"][other], predicted_tti=tti[other],
                                lead="physics")
        np.testing.assert_allclose(z["dpe__cov_cv"][own], model.covariance(lead[own], residual[own]))
        np.testing.assert_allclose(z["dpe__tti_var_cv"][own], model.time_variance(lead[own], residual[own]))
        assert model.as_dict() == res["predictors"]["dpe"]["error_models"][str(f)]
        assert model.lead == "physics"
        # every object scored in fold f is absent from the rows its calibration used
        assert not set(z["obj"][fold == f]) & set(z["obj"][other])


def test_cv_rerun_reuses_the_fold_checkpoints(cv_run, capsys):
    root, run, first = cv_run
    ckpts = sorted((root / "out").glob("fold*/dpe.pt"))
    assert len(ckpts) == 3
    before = [(p.stat().st_mtime_ns, p.read_bytes()) for p in ckpts]
    again = run(name="again.json")
    assert [(p.stat().st_mtime_ns, p.read_bytes()) for p in ckpts] == before
    assert all(t["reused"] for t in again["predictors"]["dpe"]["training"].values())
    assert again["predictors"]["dpe"]["ie"] == first["predictors"]["dpe"]["ie"]
    capsys.readouterr()
    run("--seed", "1", name="other.json", code=2)  # other folds and throw ids: never reused
    assert "another split" in capsys.readouterr().err
    assert [(p.stat().st_mtime_ns, p.read_bytes()) for p in ckpts] == before
    assert not (root / "other.json").exists()


def test_cv_refuses_unknown_predictors(cv_run, capsys):
    _, run, _ = cv_run
    run("--predictors", "ekf-physics,gpt", name="bad.json", code=2)
    assert "unknown predictor(s) ['gpt']" in capsys.readouterr().err


def test_throw_numbers_read_the_recording_order_and_name_a_bad_label():
    np.testing.assert_array_equal(throw_numbers(["ball#12.0", "a#b#3.0", "box#7.0"]), [12.0, 3.0, 7.0])
    with pytest.raises(ValueError, match=r"throw label 1 \('ball'\)"):
        throw_numbers(["ball#1.0", "ball"])


def test_cross_fitted_adaptation_scores_each_fold_with_a_prior_of_the_others():
    """Fold 0's prior never reads fold 0's answers; each object's first throw keeps its answers,
    later ones lose most of the object's bias."""
    rng = np.random.default_rng(5)
    rows = []
    for o in range(8):
        bias = rng.normal(0.0, 0.3, 2)
        for j in range(8):
            for lead in (0.35, 0.7):  # at the centres of their bins: the whole bias is read there
                rows.append((o % 4, f"obj{o}", j, lead, bias + rng.normal(0.0, 0.03, 2)))
    fold = np.array([r[0] for r in rows])
    obj = np.array([r[1] for r in rows])
    throw = np.array([r[2] for r in rows], dtype=float)
    tti = np.array([r[3] for r in rows])
    offset = np.array([r[4] for r in rows])
    velocity = np.tile([0.0, 3.0, -1.0], (len(rows), 1))  # along +y, left -x
    truth = np.zeros((len(rows), 3))
    points = truth.copy()
    points[:, 0] = offset[:, 1]  # so that truth - point is offset[:, 0] along +y and offset[:, 1] along -x
    points[:, 1] = -offset[:, 0]
    priors, out = cv.cross_fit_adaptation(points, tti, truth, tti, velocity, fold, obj, throw)
    assert sorted(priors) == [0, 1, 2, 3]
    moved = points.copy()
    moved[fold == 0] += 5.0  # fold 0's answers far off: its own prior does not change
    priors_moved, _ = cv.cross_fit_adaptation(moved, tti, truth, tti, velocity, fold, obj, throw)
    np.testing.assert_array_equal(priors_moved[0].between, priors[0].between)
    assert not np.array_equal(priors_moved[1].between, priors[1].between)
    first, later = out["n"] == 0, out["n"] >= 3
    np.testing.assert_array_equal(out["points"][first], points[first])
    before = np.linalg.norm(points[:, :2] - truth[:, :2], axis=1)
    after = np.linalg.norm(out["points"][:, :2] - truth[:, :2], axis=1)
    assert after[later].mean() < 0.3 * before[later].mean()
    assert np.isfinite(out["cov"]).all() and np.isfinite(out["tti_var"]).all()
    assert out["posterior_mean"].shape == (len(rows), 7, 3)


def test_cv_adapt_scores_and_catches_the_few_shot_correction(cv_run):
    root, run, first = cv_run
    res = run("--adapt", "--catch", "paper", "--controllers", "pid", "--trials", "2", name="adapt.json")
    z = np.load(root / "adapt.queries.npz")
    for name in ("ekf-physics", "dpe"):
        a = res["predictors"][name]["adapted"]
        assert set(a["ie"]) == {"60", "30", "10"} and set(a["ie_after"]) == {"1", "3", "10"}
        assert set(a["priors"]) == {"0", "1", "2"} and set(a["coverage"]) == set(res["predictors"][name]["coverage"])
        assert res["predictors"][name]["ie"] == first["predictors"][name]["ie"]  # the plain scores are untouched
        priors, out = cv.cross_fit_adaptation(z[f"{name}__points"], z[f"{name}__tti"], z["truth"], z["truth_tti"],
                                              z["velocity"], z["fold"], z["obj"], throw_numbers(z["label"]))
        np.testing.assert_array_equal(z[f"{name}__adapted_points"], out["points"])
        np.testing.assert_array_equal(z[f"{name}__adapted_n"], out["n"])
        assert {f: p.as_dict() for f, p in priors.items()} == {int(f): p for f, p in a["priors"].items()}
        err = np.linalg.norm(out["points"][:, :2] - z["truth"][:, :2], axis=1)
        assert a["ie"]["60"]["mean"] == pytest.approx(np.mean(err[z["k"] == 60]))
    assert set(res["catch"]["results"]) == {"ekf-physics/pid", "dpe/pid", "ekf-physics+adapted/pid", "dpe+adapted/pid"}
    assert res["config"]["adapt"] is True and "Few-shot adaptation" in (root / "adapt.md").read_text()
    table = res["predictors"]["ekf-physics"]["adapted"]["by_landed"]
    assert set(table) == {"60", "30"} and list(table["60"])[0] == "0-0"
    first = table["60"]["0-0"]  # each object's first throw is answered as without adaptation
    assert first["adapted"] == pytest.approx(first["plain"]) and first["queries"] == 3
    assert sum(g["queries"] for g in table["60"].values()) == int((z["k"] == 60).sum())
    assert (root / "adapt.adapt.png").stat().st_size > 0


def test_cv_refuses_a_negative_adapt_window(cv_run, capsys):
    _, run, _ = cv_run
    run("--adapt", "--adapt-window", "-1", name="neg.json", code=2)
    assert "--adapt-window must be >= 0, got -1" in capsys.readouterr().err
