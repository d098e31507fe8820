"""``oipp train`` and ``oipp tsne`` end to end on a tiny project-format dataset (real EKF)."""

from __future__ import annotations

import json

import pytest

from oipp_ctrl.cli import main
from oipp_est.data.store import save_dataset
from oipp_learn.checkpoint import load_checkpoint
from tests.synth import TINY, toml_of

TINY_TOML = toml_of(TINY)


def test_train_and_tsne_commands(flights, tmp_path, capsys):
    data = tmp_path / "data"
    save_dataset(flights, data)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    out = tmp_path / "run" / "oipp-nae.pt"
    rc = main(["train", "--data", str(data), "--format", "oipp", "--model", "oipp-nae", "--config", str(cfg),
               "--out", str(out), "--seen", "ball,box", "--unseen", "leaf", "--seed", "1"])
    assert rc == 0
    assert "best validation IE" in capsys.readouterr().out
    model, window, payload = load_checkpoint(out, expect_model="oipp-nae")
    assert payload["split"]["seen"] == ["ball", "box"] and payload["seed"] == 1
    assert payload["data"]["format"] == "oipp" and payload["data"]["ekf"].startswith("default")
    assert json.loads(out.with_suffix(".json").read_text())["epochs"] == 2
    assert out.with_suffix(".png").stat().st_size > 0
    png = tmp_path / "tsne.png"
    assert main(["tsne", "--data", str(data), "--format", "oipp", "--checkpoint", str(out), "--out", str(png)]) == 0
    assert png.stat().st_size > 0


def test_train_with_another_filter_preset_stores_and_reads_it(flights, tmp_path):
    from oipp_est.ekf import EKFConfig
    from oipp_learn.checkpoint import filter_config_of
    from oipp_learn.predictor import load_predictor

    data = tmp_path / "data"
    save_dataset(flights, data)
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY_TOML)
    out = tmp_path / "dpe.pt"
    assert main(["train", "--data", str(data), "--format", "oipp", "--model", "dpe", "--config", str(cfg),
                 "--out", str(out), "--seen", "ball,box", "--unseen", "leaf", "--ekf-preset", "sim"]) == 0
    _, _, payload = load_checkpoint(out, expect_model="dpe")
    assert payload["data"]["ekf"].startswith("custom")
    assert filter_config_of(payload, out) == EKFConfig.preset("sim") != EKFConfig()
    assert load_predictor(str(out)).filter_config == EKFConfig.preset("sim")
    with pytest.raises(SystemExit):
        main(["train", "--data", str(data), "--format", "oipp", "--model", "dpe", "--out", str(tmp_path / "x.pt"),
              "--ekf-preset", "fast"])


def test_train_rejects_unknown_model(tmp_path):
    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path), "--format", "oipp", "--model", "gpt", "--out", str(tmp_path / "x")])
