"""Portable kernels: a training run gives the same bytes on a processor with other instruction sets."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import warnings
from dataclasses import replace
from pathlib import Path

import pytest
import torch

import oipp_learn.train as train
from oipp_est.data.split import make_split
from oipp_learn import kernels
from tests.synth import TINY, truth_observe

ROOT = Path(__file__).resolve().parents[2]

RUN = """
import hashlib, tempfile
from dataclasses import replace
import oipp_learn.train as train
from oipp_est.data.split import make_split
from tests.learn.conftest import flights
from tests.synth import TINY, truth_observe
ds = flights.__wrapped__()
cfg = replace(TINY, max_epochs=3, windows_per_epoch=64, batch_size=16)
data = train.prepare_data(ds, make_split(ds, ("ball", "box"), ("leaf",), seed=0), cfg, seed=0, observe=truth_observe)
out = tempfile.mkdtemp() + "/m.pt"
train.train_model(data, "dpe", cfg, out, seed=0, progress=False)
print(hashlib.sha256(open(out, "rb").read()).hexdigest())
"""

OLDER_PROCESSOR = {"ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2"}
"""What a processor without AVX gets from oneDNN and MKL (both dispatch on these caps)."""


def _checkpoint_hash(mode: str, extra: dict[str, str]) -> str:
    env = {k: v for k, v in os.environ.items() if k not in (*kernels.PORTABLE_ENV, *OLDER_PROCESSOR)}
    env.update(kernels.PORTABLE_ENV, **extra, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    env[kernels.KERNELS_ENV] = mode  # native: oneDNN left on, the kernels of the processor
    done = subprocess.run([sys.executable, "-W", "ignore", "-c", RUN], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.split()[-1]


def _one_epoch(flights):
    """A one-epoch config and its training data on the synthetic flights."""
    cfg = replace(TINY, max_epochs=1)
    return cfg, train.prepare_data(flights, make_split(flights, ("ball", "box"), ("leaf",), seed=0), cfg, seed=0,
                                   observe=truth_observe)


def _train_without_warnings(data, cfg, out) -> dict:
    """A DPE run whose warnings are errors; its summary."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return train.train_model(data, "dpe", cfg, out, seed=0, progress=False)


@pytest.mark.parametrize("mode", ["portable", "native"])
def test_portable_training_gives_the_same_bytes_on_an_older_processor(mode):
    """Portable: the same checkpoint with oneDNN and MKL held to SSE4; native (oneDNN on), the
    caps change it: the check has the power to see another processor's kernels."""
    same = _checkpoint_hash(mode, {}) == _checkpoint_hash(mode, OLDER_PROCESSOR)
    assert same == (mode == "portable")


def test_the_tests_train_on_portable_kernels():
    with kernels.training_kernels() as report:
        assert report == {"onednn": False, "mkl": "COMPATIBLE", "aten": "AVX2", "portable": True,
                          "requested": "portable"}
    assert torch.backends.mkldnn.enabled  # restored after the block


def test_a_run_records_its_kernels_and_warns_when_they_are_not_portable(flights, tmp_path, monkeypatch):
    cfg, data = _one_epoch(flights)
    summary = _train_without_warnings(data, cfg, tmp_path / "a.pt")
    assert summary["kernels"]["portable"]
    assert json.loads((tmp_path / "a.json").read_text())["kernels"] == summary["kernels"]
    unpinned = {"onednn": False, "mkl": "AUTO", "aten": "AVX512", "portable": False, "requested": "portable"}
    monkeypatch.setattr(train, "training_kernels", lambda: contextlib.nullcontext(unpinned))
    with pytest.warns(RuntimeWarning, match="not portable .*MKL mode AUTO.*MKL_CBWR=COMPATIBLE"):
        summary = train.train_model(data, "dpe", cfg, tmp_path / "b.pt", seed=0, progress=False)
    assert summary["kernels"] == unpinned


def test_request_portable_keeps_what_the_environment_set(monkeypatch):
    monkeypatch.setenv("MKL_CBWR", "AUTO")
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    kernels.request_portable()
    assert os.environ["MKL_CBWR"] == "AUTO" and os.environ["ATEN_CPU_CAPABILITY"] == "avx2"


def test_native_kernels_leave_onednn_on_and_train_without_a_warning(flights, tmp_path, monkeypatch):
    monkeypatch.setenv(kernels.KERNELS_ENV, "native")
    before = torch.backends.mkldnn.enabled
    assert before  # torch's default: the native choice must leave it so
    with kernels.training_kernels() as report:
        assert torch.backends.mkldnn.enabled and report["onednn"] and report["requested"] == "native"
        assert not report["portable"]
    cfg, data = _one_epoch(flights)
    summary = _train_without_warnings(data, cfg, tmp_path / "n.pt")
    assert summary["kernels"]["requested"] == "native"


def test_native_kernels_set_nothing_and_a_bad_choice_names_the_variable(monkeypatch):
    monkeypatch.setenv(kernels.KERNELS_ENV, "native")
    for key in kernels.PORTABLE_ENV:
        monkeypatch.delenv(key, raising=False)
    kernels.request_portable()
    assert not any(key in os.environ for key in kernels.PORTABLE_ENV)
    monkeypatch.setenv(kernels.KERNELS_ENV, "fast")
    with pytest.raises(ValueError, match="OIPP_KERNELS='fast': expected one of portable, native"):
        kernels.kernel_choice()
    with pytest.raises(ValueError, match="OIPP_KERNELS"):
        kernels.request_portable()


def test_train_command_passes_its_kernel_choice_to_the_run(flights, tmp_path, monkeypatch):
    from oipp_ctrl.cli import main
    from oipp_est.data.store import save_dataset
    from tests.synth import toml_of

    monkeypatch.setenv(kernels.KERNELS_ENV, "portable")  # restored after the test, as the command changes it
    save_dataset(flights, tmp_path / "data")
    (tmp_path / "tiny.toml").write_text(toml_of(replace(TINY, max_epochs=1)))
    common = ["train", "--data", str(tmp_path / "data"), "--format", "oipp", "--model", "dpe", "--config",
              str(tmp_path / "tiny.toml"), "--seen", "ball,box", "--unseen", "leaf"]
    assert main([*common, "--out", str(tmp_path / "n.pt"), "--kernels", "native"]) == 0
    assert json.loads((tmp_path / "n.json").read_text())["kernels"]["requested"] == "native"
    assert os.environ[kernels.KERNELS_ENV] == "native"  # what the workers inherit


def test_ray_workers_get_the_kernel_choice_of_the_command(monkeypatch):
    from oipp_ctrl import parallel

    monkeypatch.setenv(kernels.KERNELS_ENV, "native")
    monkeypatch.setenv("MKL_CBWR", "COMPATIBLE")
    env = parallel.ray_worker_env()
    assert env[kernels.KERNELS_ENV] == "native" and env["MKL_CBWR"] == "COMPATIBLE"
    assert env["OMP_NUM_THREADS"] == "1"
    monkeypatch.delenv(kernels.KERNELS_ENV)
    assert kernels.KERNELS_ENV not in parallel.ray_worker_env()
