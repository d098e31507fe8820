"""Tasks on a local pool and on Ray (``--ray``): the same results as in one process, failures
reported with their inputs, the sweep command, and Ray kept on the loopback interface.

The Ray tests share one embedded Ray of 2 CPUs started once for the module (about 5 s) and skip
where Ray is not installed; the rest runs without Ray.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from oipp_ctrl import parallel
from oipp_ctrl.cli import main
from oipp_est.data.store import save_dataset
from oipp_est.types import Dataset
from tests.synth import PLANE, drag_flight, drag_throw, parabola, random_velocity, toml_of

REPO = Path(__file__).resolve().parents[2]
LOOPBACK_ENV_BEFORE = os.environ.get(parallel._LOOPBACK_ENV)
TIMING_KEYS = {"timing", "seconds", "minutes", "out_dir", "checkpoint"}
"""JSON fields that differ between two runs of the same command: wall times and where files went."""


def _square(x):
    return x * x


def _fail(what):
    raise ValueError(f"no good: {what}")


def _fail_once(marker: str, value):
    """Fails on its first call (writes ``marker``), returns ``value`` on the next."""
    with open(marker, "a") as fh:
        fh.write("call\n")
    if len(Path(marker).read_text().splitlines()) == 1:
        raise RuntimeError("transient failure")
    return value


def _node(_):
    import ray

    time.sleep(1.0)  # long enough that the second node's worker has started before the head ran them all
    return ray.get_runtime_context().get_node_id()


def _without(x, keys=TIMING_KEYS):
    """``x`` without the run-time fields, recursively."""
    if isinstance(x, dict):
        return {k: _without(v, keys) for k, v in x.items() if k not in keys}
    if isinstance(x, list):
        return [_without(v, keys) for v in x]
    return x


# -- data ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def catch_data(tmp_path_factory):
    """The catch command tests' tiny dataset: ten throws of ``ball``, two of ``box``."""
    rng = np.random.default_rng(3)
    trajs = [parabola(180, p0=(0.0, 0.0, 1.6), v0=np.array([2.4, 0.3, 2.0]) + rng.normal(0.0, 0.2, 3)).above(0.3)
             .trajectory(name, i, noise=0.002, rng=rng, truth=True, source="synthetic")
             for name, count in (("ball", 10), ("box", 2)) for i in range(count)]
    out = tmp_path_factory.mktemp("catch_data")
    save_dataset(Dataset(tuple(trajs), "tiny"), out)
    return out


@pytest.fixture(scope="module")
def eval_data(tmp_path_factory):
    """The evaluation tests' dataset: a light-drag and a heavy-drag object, ten throws each."""
    rng = np.random.default_rng(12345)
    trajs = [drag_throw(kd, n=160, v0=random_velocity(rng)).trajectory(name, i, noise=0.002, rng=rng)
             for name, kd in (("heavy", 0.02), ("light", 0.4)) for i in range(10)]
    out = tmp_path_factory.mktemp("eval_data")
    save_dataset(Dataset(tuple(trajs), "synthetic"), out)
    return out


@pytest.fixture(scope="module")
def cv_data(tmp_path_factory):
    """The cross-validation tests' dataset (three objects of ten drag flights) and the tiny training config."""
    from tests.synth import TINY

    root = tmp_path_factory.mktemp("cv_data")
    rng = np.random.default_rng(7)
    trajs = [drag_flight(rng, name, i, drag) for name, drag in (("ball", 0.0), ("box", 0.1), ("leaf", 0.3))
             for i in range(10)]
    save_dataset(Dataset(tuple(trajs), "synthetic"), root / "data")
    (root / "tiny.toml").write_text(toml_of(TINY))
    return root


def _catch(data, out: Path, *extra) -> dict:
    args = ["catch", "--data", str(data), "--format", "oipp", "--predictors", "oracle,ekf-physics,newton",
            "--controllers", "pid,mpc", "--trials", "3", "--seen", "ball", "--unseen", "box",
            "--json", str(out), "--force", *extra]
    assert main(args) == 0
    return json.loads(out.read_text())


def _evaluate(data, out: Path, *extra) -> dict:
    assert main(["evaluate", "--data", str(data), "--format", "oipp", "--predictors", "newton,ekf-physics,svr",
                 "--seen", "heavy", "--unseen", "light", "--ks", "60,30,10", "--json", str(out), "--force",
                 "--throws-per-task", "3", *extra]) == 0
    return json.loads(out.read_text())


def _cv(root: Path, name: str, *extra) -> tuple[dict, dict]:
    js = root / name / "cv.json"
    assert main(["cv", "--data", str(root / "data"), "--format", "oipp", "--folds", "3", "--predictors",
                 "ekf-physics,dpe", "--out-dir", str(root / name / "out"), "--json", str(js), "--config",
                 str(root / "tiny.toml"), "--ks", "60,30,10", "--resamples", "300", "--catch", "paper",
                 "--controllers", "pid", "--trials", "2", "--throws-per-task", "1", *extra]) == 0
    with np.load(js.with_suffix(".queries.npz")) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(js.read_text()), arrays


# -- without Ray ---------------------------------------------------------------------------------------
def test_open_executor_with_a_local_process_pool():
    with parallel.open_executor(2) as ex:
        assert ex.kind == "processes" and ex.workers == 2
        data = [1, 2, 3]
        assert ex.put(data) is data  # the identity: a local pool has no object store
        assert ex.submit(_square, 7).result() == 49
        assert ex.map(_square, [(i,) for i in range(6)], progress=False) == [0, 1, 4, 9, 16, 25]
        with pytest.raises(parallel.TaskError) as info:
            ex.submit(_fail, "fold 2", task={"fold": 2, "model": "dpe"}).result()
        pool = ex._pool
    err = info.value
    assert err.task == {"fold": 2, "model": "dpe"} and err.stage == "fail"
    assert isinstance(err.cause, ValueError) and "no good: fold 2" in str(err.cause)
    assert str(err) == "task fail(fold=2, model=dpe) failed: ValueError: no good: fold 2"
    with pytest.raises(RuntimeError):  # the pool is shut down on leaving
        pool.submit(_square, 1)


def test_one_process_runs_tasks_in_place_and_names_a_failed_one():
    with parallel.open_executor(1) as ex:
        assert ex.kind == "inline" and ex.workers == 1
        assert ex.map(_square, [(3,), (4,)], progress=False) == [9, 16]
        fut = ex.submit(_fail, "x", task={"predictor": "svr", "throws": "0-15"})
        assert isinstance(fut.exception(), parallel.TaskError)
        assert fut.exception().where == "fail(predictor=svr, throws=0-15)"
    assert parallel.chunks(5, 2) == [slice(0, 2), slice(2, 4), slice(4, 5)]
    assert parallel.chunks(5, 0) == [slice(0, 5)] and parallel.chunks(0, 3) == []


def test_building_the_parser_does_not_import_ray():
    code = "import sys; from oipp_ctrl.cli import build_parser; build_parser(); print('ray' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


def test_ray_flag_without_ray_is_a_one_line_usage_error(catch_data, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails as if it were not installed
    monkeypatch.delenv("OIPP_DEBUG", raising=False)
    code = main(["catch", "--data", str(catch_data), "--format", "oipp", "--predictors", "oracle",
                 "--controllers", "pid", "--trials", "2", "--seen", "ball", "--unseen", "box", "--ray"])
    err = capsys.readouterr().err
    assert code == 2
    assert err == 'oipp catch: error: --ray needs Ray, which is not installed: pip install ".[ray]"\n'


def test_a_user_error_inside_a_task_is_one_line_naming_the_task(catch_data, tmp_path, capsys, monkeypatch):
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"not a checkpoint")
    monkeypatch.delenv("OIPP_DEBUG", raising=False)
    code = main(["catch", "--data", str(catch_data), "--format", "oipp", "--predictors", "oracle,dpe",
                 "--checkpoint", f"dpe={bad}", "--controllers", "pid", "--trials", "2", "--seen", "ball",
                 "--unseen", "box", "--jobs", "2"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("oipp catch:")]  # the rest: the progress bar
    assert code == 1 and len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith(f"oipp catch: error: {bad}: not a readable checkpoint")
    assert lines[0].endswith("(in task build_predictor(predictor=dpe, build=by name))")


SWEEP = """\
[sweep]
format = "oipp"
data = "{data}"
protocol = "quadruped"
seen = ["ball"]
unseen = ["box"]
split = "train"
per_object = 3
trials = 4
seed = 1

[grid.pid]
kp = [2.0, 8.0]
ki = [0.0, 0.3]
"""


def test_sweep_table_on_a_two_by_two_grid(catch_data, tmp_path, capsys):
    from oipp_ctrl.catching import predict_cases, prepare_case, run_controller, trial_starts
    from oipp_ctrl.pid import PIDConfig, PIDController
    from oipp_ctrl.protocol import catch_config, load_protocol, robot_config
    from oipp_ctrl.registry import make_predictor
    from oipp_est.data.formats import ekf_config
    from oipp_est.data.loaders import load
    from oipp_est.data.split import make_split, subset
    from oipp_est.ekf import observe_many

    cfg = tmp_path / "grid.toml"
    cfg.write_text(SWEEP.format(data=catch_data))
    out = tmp_path / "sweep"
    assert main(["sweep", "--config", str(cfg), "--json", str(out / "s.json"), "--table", str(out / "s.md"),
                 "--plot", str(out / "s.png")]) == 0
    printed = capsys.readouterr().out
    res = json.loads((out / "s.json").read_text())
    assert res["parameters"] == ["pid.kp", "pid.ki"]
    assert [p["params"] for p in res["points"]] == [{"pid.kp": kp, "pid.ki": ki} for kp in (2.0, 8.0)
                                                    for ki in (0.0, 0.3)]
    assert res["throws"] == 3 and res["score"]["radii"] == [0.05, 0.10, 0.15, 0.20]
    config = json.loads((out / "s.config.json").read_text())
    assert config.pop("schema_version") == 1 and config.pop("oipp_version") == res["oipp_version"]
    assert config.pop("libraries") == res["libraries"]
    assert config == res["config"] and config["grid"] == {"pid.kp": [2.0, 8.0], "pid.ki": [0.0, 0.3]}
    table = (out / "s.md").read_text()
    assert table in printed
    rows = [ln for ln in table.splitlines() if ln.startswith("| ") and not ln.startswith(("| pid.kp", "| ---"))]
    assert len(rows) == 4 and rows[0].startswith("| 2 | 0 | ")
    best = res["best"]
    assert best["score"] == max(p["score"] for p in res["points"]) and f"**{best['score']:.4f}**" in table
    assert (out / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # one point scored by hand: the same throws, starts and PID
    protocol = load_protocol("quadruped")
    base, _ = catch_config(protocol, PLANE, 1, trials_per_object=4)
    ds = load(str(catch_data), "oipp", plane_height=PLANE).dataset
    train = list(subset(ds, make_split(ds, ("ball",), ("box",), seed=1), "train", "seen"))[:3]
    cases = [prepare_case(tr, "seen", base) for tr in train]
    ekf = ekf_config("oipp")
    preds = predict_cases(make_predictor("ekf-physics", ekf=ekf), cases, observe_many(train, ekf), PLANE)
    robot = robot_config(protocol)
    gains = PIDConfig(**{**protocol["pid"], "kp": (8.0, 8.0), "ki": (0.3, 0.3)})
    miss = np.concatenate(run_controller(cases, preds, trial_starts(cases, base),
                                         lambda: PIDController(gains, robot), robot)["miss"])
    point = res["points"][3]
    assert point["detail"] == {f"{r:.2f}": float(np.mean(miss <= r)) for r in base.radii}
    assert point["score"] == pytest.approx(np.mean([np.mean(miss <= r) for r in base.radii]))


def test_sweep_of_the_filter_scores_impact_error(eval_data, tmp_path):
    from dataclasses import replace

    from oipp_ctrl.registry import make_predictor
    from oipp_est.data.formats import ekf_config
    from oipp_est.data.loaders import load
    from oipp_est.data.split import make_split, subset
    from oipp_est.evaluation import EvalConfig, build_queries, impact_errors

    cfg = tmp_path / "ekf.toml"
    cfg.write_text(f'[sweep]\nformat = "oipp"\ndata = "{eval_data}"\nseen = ["heavy"]\nunseen = ["light"]\n'
                   'score = "ie"\nk = [30, 10]\nsplit = "unseen"\nper_object = 4\n\n'
                   '[grid.ekf]\naccel_std = [4.0, 16.0]\n')
    assert main(["sweep", "--config", str(cfg), "--json", str(tmp_path / "e.json")]) == 0
    res = json.loads((tmp_path / "e.json").read_text())
    assert res["score"]["better"] == "lower" and [p["params"] for p in res["points"]] == [
        {"ekf.accel_std": 4.0}, {"ekf.accel_std": 16.0}]
    ds = load(str(eval_data), "oipp", plane_height=PLANE).dataset
    light = list(subset(ds, make_split(ds, ("heavy",), ("light",)), "test", "unseen"))[:4]
    ekf = replace(ekf_config("oipp"), accel_std=16.0)
    qs = build_queries({"unseen": light}, EvalConfig(plane_height=PLANE, ks=(30, 10)), ekf)
    err = impact_errors(make_predictor("ekf-physics", ekf=ekf), qs, PLANE)
    assert res["points"][1]["detail"] == {str(k): float(err[qs.k == k].mean()) for k in (30, 10)}
    assert res["best"]["index"] == int(np.argmin([p["score"] for p in res["points"]]))


@pytest.mark.parametrize(("text", "where"), [
    ('[grid.pid]\nkq = [1.0]\n', "[grid.pid]: unknown key 'kq'"),
    ('[grid.pdi]\nkp = [1.0]\n', "unknown section [grid.pdi]"),
    ('[sweep]\nscor = "ie"\n[grid.pid]\nkp = [1.0]\n', "[sweep]: unknown key(s) ['scor']"),
    ('[sweeps]\nformat = "sim"\n', "unknown table or key 'sweeps'"),
    ('[sweep]\nscore = "ie"\n[grid.pid]\nkp = [1.0]\n', "[grid.pid]: score 'ie' depends on the filter only"),
    ('[grid.mpc]\nterminal_weight = [1.0]\n', "[grid.mpc]: does not change controller 'pid'"),
    ('[grid.ekf]\naccel_std = [-1.0]\n', "[grid] point ekf.accel_std=-1"),
])
def test_a_bad_sweep_file_is_one_line_naming_file_section_and_key(text, where, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("OIPP_DEBUG", raising=False)
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    assert main(["sweep", "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"oipp sweep: error: {cfg}") and where in err and err.count("\n") == 1, err


def test_the_packaged_tuning_sweeps_load():
    from oipp_ctrl.sweep import load_sweep

    pid = load_sweep("tune_pid")
    assert [p.name for p in pid.parameters] == ["pid.kp", "pid.ki", "pid.kd"] and len(pid.points()) == 120
    assert pid.points()[0] == {"pid": {"kp": [1.5, 1.5], "ki": [0.0, 0.0], "kd": [0.0, 0.0]}}
    assert (pid.settings.protocol, pid.settings.split, pid.settings.seed) == ("quadruped", "train", 1)
    ekf = load_sweep("tune_ekf")
    assert ekf.settings.score == "ie" and [p.section for p in ekf.parameters] == ["ekf", "ekf"]
    assert len(ekf.points()) == 25
    horizon = load_sweep("mpc_horizon")
    assert [p.name for p in horizon.parameters] == ["mpc.coarse_stages"]
    assert [pt["mpc"]["coarse_stages"] for pt in horizon.points()] == [0, 2, 4, 8, 12, 16]
    assert (horizon.settings.protocol, horizon.settings.controller, horizon.settings.split) == ("paper", "mpc", "train")


def test_train_needs_a_path_per_run(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("OIPP_DEBUG", raising=False)
    assert main(["train", "--format", "sim", "--model", "dpe,nae", "--out", str(tmp_path / "m.pt")]) == 2
    assert "several models need {model} in the path" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--format", "sim", "--model", "dpe,gpt", "--out", str(tmp_path / "{model}.pt")])
    assert "invalid choice: gpt" in capsys.readouterr().err


# -- on Ray ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_module():
    """Ray (skipped without it); the module's embedded Ray is shut down at the end."""
    ray = pytest.importorskip("ray", reason="Ray is not installed (pip install \".[ray]\")")
    yield ray
    if ray.is_initialized():
        ray.shutdown()


@pytest.fixture
def local_ray(ray_module):
    """The module's embedded Ray: 2 CPUs on 127.0.0.1, started on first use (once per module)."""
    if not ray_module.is_initialized():
        parallel.start_local_ray(2)
    return ray_module


def test_ray_binds_loopback_only(local_ray):
    nodes = [n for n in local_ray.nodes() if n["Alive"]]
    assert nodes and all(n["NodeManagerAddress"] == "127.0.0.1" for n in nodes)
    assert local_ray.get_runtime_context().gcs_address.startswith("127.0.0.1:")


def test_open_executor_on_ray_puts_once_and_leaves_a_running_ray_alone(local_ray):
    big = np.arange(100_000.0)
    with parallel.open_executor(1, "local") as ex:
        assert ex.kind == "ray" and ex.workers == 2 and not ex.started
        ref = ex.put(big)
        assert isinstance(ref, local_ray.ObjectRef)
        assert ex.submit(np.sum, ref).result() == big.sum()  # a top-level ref arrives as its value
        assert ex.map(_square, [(i,) for i in range(5)], progress=False) == [0, 1, 4, 9, 16]
    assert local_ray.is_initialized()


def test_a_failing_ray_task_is_retried_once_then_reported_with_its_inputs(local_ray, tmp_path):
    marker = tmp_path / "calls.txt"
    with parallel.open_executor(1, "local") as ex:
        assert ex.submit(_fail_once, str(marker), 42, task={"point": "kp=2"}).result() == 42
        assert len(marker.read_text().splitlines()) == 2  # failed once, retried once
        with pytest.raises(parallel.TaskError) as info:
            ex.submit(_fail, "fold 1", task={"fold": 1, "model": "dpe"}).result()
    err = info.value
    assert err.task == {"fold": 1, "model": "dpe"} and type(err.cause) is ValueError
    assert str(err) == "task fail(fold=1, model=dpe) failed: ValueError: no good: fold 1"


def test_catch_on_ray_gives_the_same_json(local_ray, catch_data, tmp_path):
    alone = _catch(catch_data, tmp_path / "alone.json", "--throws-per-task", "1")
    on_ray = _catch(catch_data, tmp_path / "ray.json", "--throws-per-task", "1", "--ray")
    assert on_ray["timing"]["executor"] == "ray" and alone["timing"]["executor"] == "inline"
    assert _without(on_ray) == _without(alone)
    assert set(alone["results"]) == {f"{p}/{c}" for p in ("oracle", "ekf-physics", "newton") for c in ("pid", "mpc")}


def test_evaluate_on_ray_gives_the_same_json(local_ray, eval_data, tmp_path):
    alone = _evaluate(eval_data, tmp_path / "alone.json")
    on_ray = _evaluate(eval_data, tmp_path / "ray.json", "--ray", "local")
    assert _without(on_ray) == _without(alone)
    assert alone["predictors"]["svr"]["unseen"]["30"] > 0 and alone["config"]["throws_per_task"] == 3


def test_cv_on_ray_gives_the_same_json_and_arrays(local_ray, cv_data):
    alone, arrays = _cv(cv_data, "alone")
    on_ray, ray_arrays = _cv(cv_data, "ray", "--ray")
    assert _without(on_ray) == _without(alone)
    assert all(not t["reused"] for t in on_ray["predictors"]["dpe"]["training"].values())
    assert arrays.keys() == ray_arrays.keys()
    for key, value in arrays.items():
        np.testing.assert_array_equal(ray_arrays[key], value, err_msg=key)
    assert on_ray["catch"]["trials"] == 6


def test_train_several_models_on_ray_gives_each_checkpoint_it_gives_alone(local_ray, cv_data, tmp_path):
    import torch

    common = ["train", "--data", str(cv_data / "data"), "--format", "oipp", "--config", str(cv_data / "tiny.toml"),
              "--seen", "ball,box", "--unseen", "leaf"]
    assert main([*common, "--model", "dpe", "--seed", "1", "--out", str(tmp_path / "alone" / "dpe.pt")]) == 0
    assert main([*common, "--model", "dpe,nae", "--seed", "1,2", "--out", str(tmp_path / "ray" / "{model}-{seed}.pt"),
                 "--ray"]) == 0
    assert sorted(p.name for p in (tmp_path / "ray").glob("*-?.pt")) == ["dpe-1.pt", "dpe-2.pt", "nae-1.pt", "nae-2.pt"]
    alone = torch.load(tmp_path / "alone" / "dpe.pt", weights_only=True)
    on_ray = torch.load(tmp_path / "ray" / "dpe-1.pt", weights_only=True)
    other_seed = torch.load(tmp_path / "ray" / "dpe-2.pt", weights_only=True)
    weights = [k for k, v in alone["state_dict"].items() if torch.is_tensor(v)]
    assert weights and all(torch.equal(alone["state_dict"][k], on_ray["state_dict"][k]) for k in weights)
    assert not all(torch.equal(alone["state_dict"][k], other_seed["state_dict"][k]) for k in weights)


@pytest.mark.slow
def test_catch_on_a_two_node_cluster_gives_the_same_json(ray_module, catch_data, tmp_path):
    """The same check as test_catch_on_ray_gives_the_same_json, on a head and a worker node (127.0.0.1)."""
    from ray.cluster_utils import Cluster

    alone = _catch(catch_data, tmp_path / "alone.json", "--throws-per-task", "1")
    if ray_module.is_initialized():
        ray_module.shutdown()  # the module's single node: the cluster's driver connects below
    with parallel.loopback_only():
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "node_ip_address": "127.0.0.1",
                                                                "include_dashboard": False})
        try:
            cluster.add_node(num_cpus=1, node_ip_address="127.0.0.1")
            on_cluster = _catch(catch_data, tmp_path / "cluster.json", "--throws-per-task", "1",
                                "--ray", cluster.address)
            assert not ray_module.is_initialized()  # joined by address, left again
            with parallel.open_executor(1, cluster.address) as ex:
                assert ex.workers == 2 and all(n["NodeManagerAddress"] == "127.0.0.1" for n in ray_module.nodes())
                assert len(set(ex.map(_node, [(i,) for i in range(6)], progress=False))) == 2  # both nodes worked
        finally:
            if ray_module.is_initialized():
                ray_module.shutdown()
            cluster.shutdown()
    assert on_cluster["timing"]["executor"] == "ray" and on_cluster["timing"]["workers"] == 2
    assert _without(on_cluster) == _without(alone)


def test_the_environment_of_this_process_is_left_as_it_was():
    assert os.environ.get(parallel._LOOPBACK_ENV) == LOOPBACK_ENV_BEFORE
