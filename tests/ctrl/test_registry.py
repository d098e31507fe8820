"""Predictors and controllers by name: a toy of each, added by one registration, works everywhere."""

from __future__ import annotations

import json

import numpy as np
import pytest

from oipp_ctrl import registry
from oipp_ctrl.cli import main
from oipp_ctrl.protocol import load_protocol, robot_config
from oipp_ctrl.runtime.catcher import Catcher
from oipp_est.data.store import save_dataset
from oipp_est.types import Dataset, ImpactBatch, ImpactEstimate
from tests.synth import parabola, parabola_impact


class AlwaysOrigin:
    """A toy predictor: the impact is always above the origin, 0.5 s ahead."""

    name = "always-origin"

    def predict(self, obs, end, h):
        return ImpactEstimate(np.array([0.0, 0.0, h]), 0.5)

    def predict_many(self, queries, h):
        n = len(queries)
        return ImpactBatch(np.tile([0.0, 0.0, h], (n, 1)), np.full(n, 0.5))


class StandStill:
    """A toy controller: never moves."""

    name = "stand-still"

    def reset(self, batch):
        pass

    def command(self, inp):
        return np.zeros((inp.position.shape[0], 2))


@pytest.fixture
def toys(monkeypatch):
    """Register the toys for one test (the registries are restored afterwards)."""
    monkeypatch.setattr(registry, "PREDICTORS", dict(registry.PREDICTORS))
    monkeypatch.setattr(registry, "CONTROLLERS", dict(registry.CONTROLLERS))
    registry.register_predictor("always-origin", lambda *, train, val, seed, ekf: AlwaysOrigin())
    registry.register_controller("stand-still", lambda robot, protocol: StandStill())


def test_names_and_typed_errors():
    assert set(registry.controller_names()) >= {"pid", "pid-paper", "p", "mpc", "mpc-hedge"}
    assert set(registry.predictor_names()) >= {"newton", "svr", "ekf-physics", "recommended", "oipp-fusion"}
    with pytest.raises(registry.UnknownControllerError, match="unknown controller 'lqr'; choose from pid"):
        registry.make_controller("lqr", robot_config({}), {})
    with pytest.raises(registry.UnknownControllerError, match=r"\['lqr'\]"):
        registry.check_controllers(["pid", "lqr"])
    with pytest.raises(registry.UnknownPredictorError, match="unknown predictor 'gpt'"):
        registry.make_predictor("gpt")
    with pytest.raises(ValueError, match="registered already"):
        registry.register_controller("mpc", lambda robot, protocol: StandStill())
    with pytest.raises(ValueError, match="registered already"):
        registry.register_predictor("oipp-nae", lambda **_: AlwaysOrigin())


def test_toys_are_built_by_name_in_the_runtime(toys):
    protocol = load_protocol("paper")
    catcher = Catcher.from_names("always-origin", "stand-still", "paper")
    t, p, *_ = parabola()
    catcher.reset(base_position=np.array([0.3, 0.0]))
    for ti, xyz in zip(t, p, strict=True):
        cmd = catcher.step(ti, xyz)
    assert cmd.status == "done" and np.allclose(cmd.impact, [0.0, 0.0, 0.63])  # the toy predictor's point
    assert np.array_equal(cmd.velocity, [0.0, 0.0])  # the toy controller never moves
    assert registry.make_controller("stand-still", robot_config(protocol), protocol).name == "stand-still"


def test_toys_in_the_catching_table(toys, tmp_path):
    trajs = [parabola(v0=np.array([3.0, 0.5, 3.5]) + 0.05 * i).trajectory("ball", i) for i in range(6)]
    trajs += [parabola(v0=np.array([2.8, 0.4, 3.4]) + 0.05 * i).trajectory("box", i) for i in range(2)]
    save_dataset(Dataset(trajs, "toy"), tmp_path / "data")
    out = tmp_path / "c.json"
    assert main(["catch", "--data", str(tmp_path / "data"), "--format", "oipp", "--predictors",
                 "always-origin,oracle", "--controllers", "stand-still,pid", "--trials", "2", "--seen", "ball",
                 "--unseen", "box", "--start-radius", "0.2", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert list(res["results"]) == ["always-origin/stand-still", "always-origin/pid", "oracle/stand-still",
                                    "oracle/pid"]
    impact, _ = parabola_impact()
    assert np.hypot(*impact[:2]) > 0.5  # far from the origin: the toy predictor misses with any controller
    assert all(v == 0.0 for g in res["results"]["always-origin/pid"].values() for v in g.values())
    assert all(v == 1.0 for g in res["results"]["oracle/pid"].values() for v in g.values())
