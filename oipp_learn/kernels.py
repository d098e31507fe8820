"""Portable CPU kernels: training that gives the same floats on every x86-64 machine.

torch chooses its CPU code by the processor: oneDNN (linear and recurrent layers) and MKL
(matrix products) by instruction set and vendor, ATen's own kernels by the capability it
detects (AVX2, AVX-512). Their results differ in the last bits, and a training run amplifies
such a difference into other weights (measured: a 60-epoch DPE run 0.1560 m against 0.1563 m
best validation IE on two machines). Training therefore runs on kernels that do not depend on
the processor:

- oneDNN off for the run (:func:`training_kernels`; about 10 % slower);
- MKL in its conditional-numerical-reproducibility mode ``COMPATIBLE``, the mode it documents
  as giving the same results on every x86-64 processor, Intel or not (about 1.5-2 times slower
  training; its ``AVX2`` mode is not honoured on non-Intel processors);
- ATen's capability pinned to AVX2.

MKL reads its mode once, at its first call, and ATen its capability at its first dispatch, so
both are environment variables (:data:`PORTABLE_ENV`) that must be set before the process's
first torch operation: ``oipp train`` and ``oipp cv`` set them (:func:`request_portable`, a
value already in the environment is kept), and a script does so before it computes anything
with torch. :func:`kernel_report` reads back what is in force (MKL's mode from the library
itself); a training run records it in its JSON (``kernels``) and warns when it is not portable.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
from collections.abc import Iterator
from pathlib import Path

PORTABLE_ENV: dict[str, str] = {"MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "avx2"}
"""Environment of portable kernels: MKL's reproducibility mode and ATen's capability."""

MKL_MODES: dict[int, str] = {0: "off", 1: "unset", 2: "AUTO", 3: "COMPATIBLE", 4: "SSE2", 6: "SSSE3", 7: "SSE4_1",
                             8: "SSE4_2", 9: "AVX", 10: "AVX2", 12: "AVX512", 14: "AVX512_E1"}
"""MKL's ``mkl_cbwr_get(MKL_CBWR_BRANCH)`` codes (``mkl_cbwr.h``) -> the names of ``MKL_CBWR``."""

_MKL_BRANCH = 1
"""``MKL_CBWR_BRANCH``: the code path part of MKL's mode."""


def request_portable() -> None:
    """Put :data:`PORTABLE_ENV` into the environment (values already there are kept); effective
    only before the process's first torch operation."""
    for key, value in PORTABLE_ENV.items():
        os.environ.setdefault(key, value)


def _mkl_mode() -> str | None:
    """MKL's code path mode as a name (None: torch has no MKL here, or it cannot be read)."""
    import torch

    if not torch.backends.mkl.is_available():
        return None
    try:
        lib = ctypes.CDLL(str(Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"))
        code = int(lib.mkl_serv_cbwr_get(ctypes.c_int(_MKL_BRANCH)))
    except (OSError, AttributeError):
        return None
    return MKL_MODES.get(code, str(code))


def kernel_report() -> dict:
    """What the process's torch runs on: ``onednn`` (enabled), ``mkl`` (MKL's mode, None where
    unreadable), ``aten`` (ATen's capability) and ``portable`` (oneDNN off, MKL ``COMPATIBLE``,
    ATen ``AVX2``)."""
    import torch

    report = {"onednn": bool(torch.backends.mkldnn.enabled), "mkl": _mkl_mode(),
              "aten": torch.backends.cpu.get_cpu_capability()}
    report["portable"] = not report["onednn"] and report["mkl"] == "COMPATIBLE" and report["aten"] == "AVX2"
    return report


@contextlib.contextmanager
def training_kernels() -> Iterator[dict]:
    """oneDNN off for the block (restored after it); yields :func:`kernel_report` of it."""
    import torch

    before = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False
    try:
        yield kernel_report()
    finally:
        torch.backends.mkldnn.enabled = before


def not_portable_message(report: dict) -> str:
    """Why a run on ``report``'s kernels is reproducible on this machine only, and the remedy."""
    return (f"training kernels are not portable (MKL mode {report['mkl']}, ATen {report['aten']}): the checkpoint "
            "is reproducible on this machine only; set "
            + " ".join(f"{k}={v}" for k, v in PORTABLE_ENV.items())
            + " before the first torch operation (oipp train and oipp cv do)")
