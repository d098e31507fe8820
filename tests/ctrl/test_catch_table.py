"""The catching table's schedule: predictors by name in the workers, one re-filtering per filter,
training throws only where they are read, the shipped SVR fit, the same results in one process and two."""

from __future__ import annotations

import numpy as np
import pytest

from oipp_ctrl import catch_table
from oipp_ctrl.catch_table import ByName, build_predictor, catch_benchmark
from oipp_ctrl.catching import CatchConfig
from oipp_ctrl.protocol import load_protocol, robot_config
from oipp_est.data.split import make_split
from oipp_est.ekf import EKFConfig, observe_many, refilter
from oipp_est.types import Dataset, ImpactBatch
from tests.synth import parabola

NO_DATA = {"train": None, "val": None, "checkpoints": {}, "seed": 0, "ekf": EKFConfig()}


def _throws(n_per_object=6, seed=4):
    rng = np.random.default_rng(seed)
    return Dataset(tuple(
        parabola(180, p0=(0.0, 0.0, 1.6), v0=np.array([2.4, 0.3, 2.0]) + rng.normal(0.0, 0.2, 3)).above(0.3)
        .trajectory(name, i, noise=0.002, rng=rng, truth=True, source="synthetic")
        for name in ("ball", "box") for i in range(n_per_object)), "tiny")


def _benchmark(names, jobs=1, predictors=None, **kw):
    ds = _throws()
    split = make_split(ds, ("ball",), ("box",), seed=0)
    protocol = load_protocol("paper")
    config = CatchConfig(trials_per_object=3)
    return catch_benchmark(ds, split, {"seen": ["ball"], "unseen": ["box"]}, names, ["pid"], protocol,
                           robot_config(protocol), config, EKFConfig(pos_std=0.002), jobs=jobs,
                           predictors=predictors, progress=False, throws_per_task=2, **kw)


def test_a_predictor_kept_by_name_is_built_once_per_run_in_each_process(monkeypatch):
    built = []

    def make(name, **kwargs):
        built.append(name)
        return object()

    monkeypatch.setattr("oipp_ctrl.registry.make_predictor", make)
    predictor, _ = build_predictor("nae", NO_DATA, keep="run1")
    assert isinstance(predictor, ByName) and built == ["nae"]
    first = predictor.get()
    assert predictor.get() is first and built == ["nae"]  # kept: not built again
    assert ByName("dpe", NO_DATA, "run1").get() is not first and built == ["nae", "dpe"]
    # another run forgets the predictors of the one before and builds its own
    assert ByName("nae", NO_DATA, "run2").get() is not first and built == ["nae", "dpe", "nae"]
    assert set(ByName._built) == {("run2", "nae")}
    plain, _ = build_predictor("nae", NO_DATA)  # without keep: the predictor itself, as before
    assert not isinstance(plain, ByName)


class FilterProbe:
    """A predictor with a filter of its own: records the filter of every observation it is handed."""

    name = "probe"

    def __init__(self, filter_config=None):
        self.filter_config = filter_config
        self.seen = []

    def predict_many(self, queries, plane_height):
        self.seen += [obs for obs, _ in queries]
        return ImpactBatch(np.array([obs.p[-1] for obs, _ in queries]), np.full(len(queries), 0.1))


def test_a_predictor_with_its_own_filter_gets_observations_filtered_once_with_it():
    own = EKFConfig()
    probe, plain = FilterProbe(own), FilterProbe(None)
    run = _benchmark(["probe", "plain"], predictors={"probe": probe, "plain": plain})
    assert probe.seen and all(o.filter_config == own for o in probe.seen)
    assert plain.seen and all(o.filter_config == EKFConfig(pos_std=0.002) for o in plain.seen)  # the benchmark's
    # the states are those the predictor would get by filtering the benchmark's observations itself
    handed = list({id(o): o for o in probe.seen}.values())  # in case order (one process)
    redone = refilter(observe_many(run.trajs, EKFConfig(pos_std=0.002)), own)
    assert len(handed) == len(redone) == len(run.cases)
    for got, want in zip(handed, redone, strict=True):
        assert np.array_equal(got.states, want.states)


def test_training_throws_go_only_to_the_builds_that_read_them(monkeypatch):
    from oipp_ctrl import registry

    got = {}

    def probe(name):
        def build(*, train, val, seed, ekf):
            got[name] = train
            return FilterProbe()
        return build

    monkeypatch.setitem(registry.PREDICTORS, "newton", probe("newton"))
    monkeypatch.setitem(registry.PREDICTORS, "svr", probe("svr"))
    monkeypatch.setitem(registry.PREDICTORS, "my-fit", probe("my-fit"))
    _benchmark(["newton", "svr", "my-fit"])
    assert got["newton"] is None
    assert len(got["svr"]) > 0 and got["my-fit"] is got["svr"]


def test_handovers_are_caught_as_predictors_of_their_own():
    """At 0 s before the impact the truth-early variant is the oracle and the truth-late one the
    predictor, trial by trial; a time between changes the misses of both."""
    run = _benchmark(["oracle", "newton"], handovers=(0.0, 0.3))
    out = run.outputs
    names = ["newton+truth-early@0", "newton+truth-late@0", "newton+truth-early@0.3", "newton+truth-late@0.3"]
    assert [k for k in out if k.startswith("newton+")] == [f"{n}/pid" for n in names]
    assert not any(k.startswith("oracle+") for k in out)
    for n in names:
        assert n in run.predictions and n in run.result["prediction_errors"] and f"{n}/pid" in run.result["results"]

    def miss(key):
        return np.concatenate(out[key]["miss"])

    np.testing.assert_array_equal(miss("newton+truth-early@0/pid"), miss("oracle/pid"))
    np.testing.assert_array_equal(miss("newton+truth-late@0/pid"), miss("newton/pid"))
    assert not np.array_equal(miss("newton+truth-early@0.3/pid"), miss("oracle/pid"))
    assert not np.array_equal(miss("newton+truth-early@0.3/pid"), miss("newton/pid"))
    assert run.result["prediction_errors"]["newton+truth-early@0"]["point"] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="handover"):
        _benchmark(["newton"], handovers=(-1.0,))


@pytest.mark.slow
def test_the_same_results_in_one_process_and_in_two():
    """The catches are the same to the trial. The mean errors and misses are compared to 1e-4:
    a network's batched float32 rollout has once (in one CI run of several) given a mean point
    error 1.4e-5 apart in the driver process (NAE: 0.0950794 against 0.0950807 m), the
    catches unchanged."""
    names = ["oracle", "newton", "svr", "nae"]
    one, two = _benchmark(names, jobs=1).result, _benchmark(names, jobs=2).result
    for key in ("results", "bound"):
        assert one[key] == two[key]
    for key in ("prediction_errors", "details"):
        assert one[key].keys() == two[key].keys()
        for name in one[key]:
            assert one[key][name] == pytest.approx(two[key][name], rel=1e-4, abs=1e-9), (key, name)


def _main_job_svr_inputs():
    from oipp_est.data.formats import ekf_config
    from oipp_est.data.loaders import load

    ds = load(None, "sim", plane_height=0.63).dataset
    train, val = catch_table.training_throws(ds, make_split(ds, None, None, seed=0), 0)
    return train, val, ekf_config("sim")


def test_the_shipped_svr_fit_is_the_one_of_the_main_job():
    """Its key, or one of its equivalent keys (the same simulated throws made on another
    processor, at round-off), is the one of the training throws of ``oipp catch/evaluate
    --format sim`` (seed 0) on this machine: the SVR of those commands is read from it, not
    fitted. A processor whose throws have yet another key fails here: check the slow test below
    there, then add the key to the file's ``equivalent_keys``."""
    import json

    from oipp_est.baselines import svr

    train, val, ekf = _main_job_svr_inputs()
    path = catch_table.shipped_svr_fit()
    shipped = svr.SVRPredictor.load(path)
    keys = [shipped.key, *json.loads(path.read_text()).get("equivalent_keys", [])]
    assert svr.fit_key(train, val, svr.SVRConfig(seed=0), ekf) in keys
    assert shipped.config == svr.SVRConfig(seed=0)


@pytest.mark.slow
def test_the_shipped_svr_fit_answers_as_a_fresh_fit(monkeypatch):
    """A fresh fit with the libraries it was made with is the file to the bit; with other numpy /
    scipy / numba releases its training inputs differ at round-off (the scalers' means by ~1e-12
    relative) and libsvm stops at other dual coefficients, within its tolerance: the answers
    differ by 0.4 mm and 0.06 ms at most (measured). Held to 2 mm and 0.5 ms."""
    from oipp_est.baselines import svr

    monkeypatch.setattr(svr, "KNOWN_FITS", [])
    train, val, ekf = _main_job_svr_inputs()
    fresh = svr.SVRPredictor.fit(train, val, svr.SVRConfig(seed=0), ekf)
    shipped = svr.SVRPredictor.load(catch_table.shipped_svr_fit())
    a, b = fresh.to_dict(), shipped.to_dict()
    assert a.keys() == b.keys() and fresh.config == shipped.config
    for scaler in ("x_scaler", "y_scaler"):
        for field in ("mean", "scale"):
            np.testing.assert_allclose(a[scaler][field], b[scaler][field], rtol=1e-9)
    obs = observe_many(list(val)[:40], ekf, covariances=False)
    queries = [(o, k) for o in obs for k in range(15, o.t.size - 1, 5)]
    got, want = fresh.predict_many(queries, 0.63), shipped.predict_many(queries, 0.63)
    np.testing.assert_array_equal(np.isfinite(got.points), np.isfinite(want.points))
    ok = np.isfinite(want.points).all(axis=1)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(got.points[ok], want.points[ok], atol=2e-3, rtol=0)
    np.testing.assert_allclose(got.time_to_impact[ok], want.time_to_impact[ok], atol=5e-4, rtol=0)


def test_an_adaptation_is_caught_as_a_predictor_of_its_own():
    """With a nil posterior the adapted row catches as the predictor does, trial by trial; a shift
    of every throw's answers changes its misses."""
    from oipp_est.adaptation import AdaptationPrior

    edges, eye = (0.0, float("inf")), np.broadcast_to(np.eye(3), (1, 3, 3))
    prior = AdaptationPrior(edges, np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye, 0.02 * eye,
                            np.ones(1), np.ones(1))
    run = _benchmark(["oracle", "newton"], adaptations={"newton": (prior, {}), "oracle": (prior, {})})
    assert [k for k in run.outputs if "+" in k] == ["newton+adapted/pid"]

    def miss(r, key):
        return np.concatenate(r.outputs[key]["miss"])

    np.testing.assert_array_equal(miss(run, "newton+adapted/pid"), miss(run, "newton/pid"))
    labels = [c.label for c in run.cases]
    shifted = {label: (np.array([[0.3, 0.0, 0.0]]), 0.001 * eye) for label in labels}
    moved = _benchmark(["newton"], adaptations={"newton": (prior, shifted)})
    assert not np.array_equal(miss(moved, "newton+adapted/pid"), miss(moved, "newton/pid"))
    errors = moved.result["prediction_errors"]
    assert errors["newton+adapted"]["point"] > run.result["prediction_errors"]["newton"]["point"]


def test_an_adaptation_without_posteriors_learns_them_from_the_runs_own_answers():
    """Posteriors None: once every chunk's answers are in, each throw is corrected by what its
    object's earlier throws taught (``tick_posteriors``), caught as if those posteriors were given."""
    from oipp_ctrl.catching import tick_posteriors
    from oipp_est.adaptation import AdaptationPrior

    edges, eye = (0.0, float("inf")), np.broadcast_to(np.eye(3), (1, 3, 3))
    prior = AdaptationPrior(edges, np.array([0.3]), np.ones(1, dtype=int), 0.04 * eye, 0.01 * eye, 0.02 * eye,
                            np.ones(1), np.ones(1))
    run = _benchmark(["newton"], adaptations={"newton": (prior, None)})
    observations = observe_many(run.trajs, EKFConfig(pos_std=0.002), covariances=False)
    learned = tick_posteriors(prior, run.cases, run.predictions["newton"], observations)
    assert sum(np.abs(m).max() > 1e-4 for m, _ in learned.values()) >= len(run.cases) - 2  # all but the firsts
    given = _benchmark(["newton"], adaptations={"newton": (prior, learned)})
    for key in ("newton/pid", "newton+adapted/pid"):
        np.testing.assert_array_equal(np.concatenate(run.outputs[key]["miss"]),
                                      np.concatenate(given.outputs[key]["miss"]))
    assert not np.array_equal(np.concatenate(run.outputs["newton+adapted/pid"]["miss"]),
                              np.concatenate(run.outputs["newton/pid"]["miss"]))
