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
    """Its key is the one of the training throws of ``oipp catch/evaluate --format sim`` (seed 0):
    the SVR of those commands is read from it, not fitted."""
    from oipp_est.baselines import svr

    train, val, ekf = _main_job_svr_inputs()
    shipped = svr.SVRPredictor.load(catch_table.shipped_svr_fit())
    assert shipped.key == svr.fit_key(train, val, svr.SVRConfig(seed=0), ekf)
    assert shipped.config == svr.SVRConfig(seed=0)


@pytest.mark.slow
def test_the_shipped_svr_fit_is_a_fresh_fit_to_the_bit(monkeypatch):
    from oipp_est.baselines import svr

    monkeypatch.setattr(svr, "KNOWN_FITS", [])
    train, val, ekf = _main_job_svr_inputs()
    fresh = svr.SVRPredictor.fit(train, val, svr.SVRConfig(seed=0), ekf)
    assert fresh.to_dict() == svr.SVRPredictor.load(catch_table.shipped_svr_fit()).to_dict()
