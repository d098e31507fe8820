"""The compiled LSTM recurrences (oipp_learn.fused_lstm): accuracy, compiled once, cached on disk."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numba
import numpy as np
import pytest
import torch
from numba.core import caching

from oipp_learn import fused_lstm
from oipp_learn.fast_models import F32, _Arena, _Layer, _Sequence, fast_engine
from oipp_learn.models import MODEL_SPECS, build_model
from oipp_learn.windows import Normalizer

KERNELS = (fused_lstm.sequence, fused_lstm.decoded_input_loop, fused_lstm.feedback_loop)
ROOT = Path(__file__).resolve().parents[2]


@numba.njit
def _tanh_all(x, out):
    for i in range(x.size):
        out[i] = fused_lstm._tanh(x[i])


def test_tanh_within_1_34_ulp_on_every_range():
    positive = np.arange(0, 0x41300000, 509, dtype=np.uint32).view(F32)  # every 509th float32 in [0, 11)
    x = np.concatenate([positive, -positive, F32([9.5, 20.0, 1e30, np.inf, -np.inf, 0.625, -0.625])])
    got = np.empty_like(x)
    _tanh_all(x, got)
    exact = np.tanh(x.astype(np.float64))
    ulp = np.abs(got - exact) / np.spacing(np.abs(exact).astype(F32)).astype(np.float64)
    assert ulp.max() <= 1.34, x[np.argmax(ulp)]
    assert np.array_equal(got[: positive.size], -got[positive.size : 2 * positive.size])  # odd
    assert got[0] == 0.0 and list(got[-7:-2]) == [1.0, 1.0, 1.0, 1.0, -1.0]


def test_sequence_equals_a_float64_torch_lstm():
    torch.manual_seed(0)
    H, L = 32, 9
    lstm = torch.nn.LSTM(5, H, batch_first=True)
    x = torch.randn(1, L, 5)
    with torch.no_grad():
        out, (h, c) = lstm.double()(x.double())
    seq = _Sequence(_Layer.own(lstm.float(), 0, 1.0, _Arena()), L, _Arena())
    seq.run(np.hstack([x[0].numpy(), np.ones((L, 1), F32)]))
    assert np.allclose(seq.out[:, 16 : 16 + H], 2 * out[0].numpy(), atol=2e-6, rtol=0)  # h~ = 2 h, every sample
    assert np.allclose(seq.c_last, c[0, 0].numpy(), atol=2e-6, rtol=0)
    seq.run(np.hstack([x[0].numpy(), np.ones((L, 1), F32)]))  # from the zero state again
    assert np.allclose(seq.c_last, c[0, 0].numpy(), atol=2e-6, rtol=0)


def test_kernels_are_compiled_at_import_and_never_at_a_call():
    norm = Normalizer(np.zeros(9), np.ones(9), np.zeros(3), np.ones(3), 0.5, 0.2)
    hist = np.random.default_rng(0).normal(size=(15, 9)).astype(F32)
    for name in sorted(n for n, spec in MODEL_SPECS.items() if spec.kind == "rollout"):
        engine = fast_engine(build_model(name, norm).eval())
        engine.rollout(hist, 30)
        engine.rollout(hist[:4], 3, plane=0.0)
    assert all(len(k.signatures) == 1 for k in KERNELS)
    rows = np.zeros((4, 16), dtype=np.float64)  # another dtype: refused, not compiled
    with pytest.raises(TypeError, match="No matching definition"):
        fused_lstm.sequence(rows, rows, 0, rows, rows[0], rows[0])
    assert all(len(k.signatures) == 1 for k in KERNELS)


def _import_in_child(cache_dir: Path) -> str:
    """Import the module in a fresh interpreter with ``NUMBA_CACHE_DIR``; its kernels' cache hits / misses."""
    code = ("from oipp_learn import fused_lstm as f; ks = (f.sequence, f.decoded_input_loop, f.feedback_loop); "
            "print(sum(k.stats.cache_hits.total() for k in ks), sum(k.stats.cache_misses.total() for k in ks))")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.split()


def test_cache_goes_to_numba_cache_dir_and_is_loaded_again(tmp_path):
    assert _import_in_child(tmp_path) == ["0", "3"]  # compiled, written there
    assert any(tmp_path.rglob("fused_lstm.sequence-*.nbi"))
    assert _import_in_child(tmp_path) == ["3", "0"]  # loaded, not compiled


def test_no_writable_cache_directory_compiles_in_memory(monkeypatch):
    monkeypatch.setattr(caching.CacheImpl, "_locator_classes", [])
    with pytest.warns(UserWarning, match="no writable cache directory"):
        twice = fused_lstm._njit("float32(float32)")(lambda x: x + x)
    assert twice(F32(1.5)) == 3.0
