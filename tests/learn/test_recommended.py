"""``recommended`` resolves to the fused predictor in every command and in the runtime."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from oipp_ctrl.cli import main
from oipp_ctrl.cli.train import TRAINABLE
from oipp_ctrl.registry import make_predictor
from oipp_ctrl.runtime.catcher import Catcher
from oipp_est.data.store import save_dataset
from oipp_est.ekf import EKFConfig
from oipp_est.types import CheckpointError, Dataset
from oipp_learn.fusion import FusionPredictor
from oipp_learn.models import MODEL_SPECS
from tests.synth import TINY, drag_flight, toml_of

TINY_TOML = toml_of(replace(TINY, max_epochs=1, windows_per_epoch=16, val_windows=8, fusion_groups=2))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A project-format dataset of four objects and a tiny fused checkpoint trained on three of them."""
    root = tmp_path_factory.mktemp("rec")
    rng = np.random.default_rng(5)
    trajs = [drag_flight(rng, name, i, drag) for name, drag in (("ball", 0.0), ("box", 0.1), ("cup", 0.2),
                                                                  ("leaf", 0.3)) for i in range(10)]
    save_dataset(Dataset(tuple(trajs), "four"), root / "data")
    (root / "tiny.toml").write_text(TINY_TOML)
    ckpt = root / "rec.pt"
    assert main(["train", "--data", str(root / "data"), "--format", "oipp", "--model", "recommended",
                 "--config", str(root / "tiny.toml"), "--out", str(ckpt), "--seen", "ball,box,cup",
                 "--unseen", "leaf"]) == 0
    return root, ckpt


def test_train_offers_every_model_and_the_alias():
    assert set(TRAINABLE) == set(MODEL_SPECS) | {"oipp-fusion", "recommended"}


def test_registry_and_runtime_resolve_recommended(tiny):
    root, ckpt = tiny
    pred = make_predictor("recommended", checkpoints={"recommended": str(ckpt)})
    assert isinstance(pred, FusionPredictor)
    assert isinstance(make_predictor("oipp-fusion", checkpoints={"oipp-fusion": str(ckpt)}), FusionPredictor)
    with pytest.raises(CheckpointError, match="expected 'dpe'"):
        make_predictor("dpe", checkpoints={"dpe": str(ckpt)})
    catcher = Catcher.from_names("recommended", "mpc", "quadruped", checkpoints={"recommended": str(ckpt)})
    assert catcher.online.name == "oipp-fusion" and catcher.online.filter_config == EKFConfig()


def test_evaluate_and_catch_accept_recommended(tiny, tmp_path):
    root, ckpt = tiny
    common = ["--data", str(root / "data"), "--format", "oipp", "--seen", "ball,box,cup", "--unseen", "leaf",
              "--checkpoint", f"recommended={ckpt}"]
    assert main(["evaluate", *common, "--predictors", "ekf-physics,recommended", "--ks", "10,30",
                 "--json", str(tmp_path / "e.json")]) == 0
    res = json.loads((tmp_path / "e.json").read_text())
    assert "recommended" in res["predictors"] and res["predictors"]["recommended"]["unseen"]
    assert main(["catch", *common, "--predictors", "recommended", "--controllers", "pid", "--trials", "2",
                 "--json", str(tmp_path / "c.json"), "--table", str(tmp_path / "c.md"),
                 "--plot-dir", str(tmp_path / "plots")]) == 0
    assert "recommended/pid" in json.loads((tmp_path / "c.json").read_text())["results"]


def test_cv_trains_recommended_per_fold(tiny, tmp_path):
    root, _ = tiny
    assert main(["cv", "--data", str(root / "data"), "--format", "oipp", "--folds", "2", "--predictors",
                 "recommended", "--config", str(root / "tiny.toml"), "--ks", "10,30",
                 "--out-dir", str(tmp_path / "cv"), "--json", str(tmp_path / "cv.json")]) == 0
    assert sorted(p.name for p in (tmp_path / "cv").glob("fold*/recommended.pt")) == ["recommended.pt"] * 2
    assert "recommended" in json.loads((tmp_path / "cv.json").read_text())["predictors"]
