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
import hashlib, sys, tempfile, contextlib
from dataclasses import replace
import oipp_learn.train as train
from oipp_est.data.split import make_split
from oipp_learn.kernels import kernel_report
from tests.learn.conftest import flights
from tests.synth import TINY, truth_observe
if sys.argv[1] == "native":  # oneDNN left on: the kernels of the processor
    train.training_kernels = lambda: contextlib.nullcontext(kernel_report())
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
    done = subprocess.run([sys.executable, "-W", "ignore", "-c", RUN, mode], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.split()[-1]


@pytest.mark.parametrize("mode", ["portable", "native"])
def test_portable_training_gives_the_same_bytes_on_an_older_processor(mode):
    """Portable: the same checkpoint with oneDNN and MKL held to SSE4; native (oneDNN on), the
    caps change it: the check has the power to see another processor's kernels."""
    same = _checkpoint_hash(mode, {}) == _checkpoint_hash(mode, OLDER_PROCESSOR)
    assert same == (mode == "portable")


def test_the_tests_train_on_portable_kernels():
    with kernels.training_kernels() as report:
        assert report == {"onednn": False, "mkl": "COMPATIBLE", "aten": "AVX2", "portable": True}
    assert torch.backends.mkldnn.enabled  # restored after the block


def test_a_run_records_its_kernels_and_warns_when_they_are_not_portable(flights, tmp_path, monkeypatch):
    cfg = replace(TINY, max_epochs=1)
    data = train.prepare_data(flights, make_split(flights, ("ball", "box"), ("leaf",), seed=0), cfg, seed=0,
                              observe=truth_observe)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        summary = train.train_model(data, "dpe", cfg, tmp_path / "a.pt", seed=0, progress=False)
    assert summary["kernels"]["portable"]
    assert json.loads((tmp_path / "a.json").read_text())["kernels"] == summary["kernels"]
    unpinned = {"onednn": False, "mkl": "AUTO", "aten": "AVX512", "portable": False}
    monkeypatch.setattr(train, "training_kernels", lambda: contextlib.nullcontext(unpinned))
    with pytest.warns(RuntimeWarning, match="not portable .*MKL mode AUTO.*MKL_CBWR=COMPATIBLE"):
        summary = train.train_model(data, "dpe", cfg, tmp_path / "b.pt", seed=0, progress=False)
    assert summary["kernels"] == unpinned


def test_request_portable_keeps_what_the_environment_set(monkeypatch):
    monkeypatch.setenv("MKL_CBWR", "AUTO")
    monkeypatch.delenv("ATEN_CPU_CAPABILITY", raising=False)
    kernels.request_portable()
    assert os.environ["MKL_CBWR"] == "AUTO" and os.environ["ATEN_CPU_CAPABILITY"] == "avx2"
