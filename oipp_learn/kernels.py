"""Portable CPU kernels: training that gives the same floats on every x86-64 machine.

torch chooses its CPU code by the processor: oneDNN (linear and recurrent layers) and MKL
(matrix products) by instruction set and vendor, ATen's own kernels by the capability it
detects (AVX2, AVX-512). Their results differ in the last bits, and a training run amplifies
such a difference into other weights (measured: a 60-epoch DPE run 0.1560 m against 0.1563 m
best validation IE on two machines). Training therefore runs on kernels that do not depend on
the processor:

- oneDNN off for the run (:func:`training_kernels`);
- MKL in its conditional-numerical-reproducibility mode ``COMPATIBLE``, the mode it documents
  as giving the same results on every x86-64 processor, Intel or not (its ``AVX2`` mode is not
  honoured on non-Intel processors);
- ATen's capability pinned to AVX2.

The price is speed: DPE trains about 2.8 times slower than on the processor's own kernels
(oneDNN off about 1.6 times, ``COMPATIBLE`` the rest). ``OIPP_KERNELS=native`` (``oipp train
--kernels native``, also ``oipp cv``) chooses the processor's own kernels instead, for a run
that need not give the same bytes elsewhere: nothing is set or switched off, and the run
records ``requested: native`` without a warning.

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

KERNELS_ENV: str = "OIPP_KERNELS"
"""Environment variable choosing the training kernels: one of :data:`KERNEL_CHOICES` (unset: portable)."""
KERNEL_CHOICES: tuple[str, ...] = ("portable", "native")
"""``portable``: the same bytes on every x86-64 machine; ``native``: the processor's own, faster kernels."""

MKL_MODES: dict[int, str] = {0: "off", 1: "unset", 2: "AUTO", 3: "COMPATIBLE", 4: "SSE2", 6: "SSSE3", 7: "SSE4_1",
                             8: "SSE4_2", 9: "AVX", 10: "AVX2", 12: "AVX512", 14: "AVX512_E1"}
"""MKL's ``mkl_cbwr_get(MKL_CBWR_BRANCH)`` codes (``mkl_cbwr.h``) -> the names of ``MKL_CBWR``."""

_MKL_BRANCH = 1
"""``MKL_CBWR_BRANCH``: the code path part of MKL's mode."""


def kernel_choice() -> str:
    """The training kernels :data:`KERNELS_ENV` asks for (``portable`` where unset); ValueError
    naming the variable for a value outside :data:`KERNEL_CHOICES`."""
    choice = os.environ.get(KERNELS_ENV, "portable").strip().lower() or "portable"
    if choice not in KERNEL_CHOICES:
        raise ValueError(f"{KERNELS_ENV}={os.environ[KERNELS_ENV]!r}: expected one of {', '.join(KERNEL_CHOICES)}")
    return choice


def request_portable(choice: str | None = None) -> None:
    """Put :data:`PORTABLE_ENV` into the environment (values already there are kept) unless
    :func:`kernel_choice` is ``native``; effective only before the process's first torch operation.

    ``choice`` (one of :data:`KERNEL_CHOICES`; None: the environment's) is first written to
    :data:`KERNELS_ENV`, so that worker processes started after it inherit it."""
    if choice is not None:
        os.environ[KERNELS_ENV] = choice
    if kernel_choice() == "native":
        return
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
    """The kernels of a training block: oneDNN off (restored after it) unless
    :func:`kernel_choice` is ``native``; yields :func:`kernel_report` of it with ``requested``
    (the choice) added."""
    import torch

    choice = kernel_choice()
    before = torch.backends.mkldnn.enabled
    if choice == "portable":
        torch.backends.mkldnn.enabled = False
    try:
        yield {**kernel_report(), "requested": choice}
    finally:
        torch.backends.mkldnn.enabled = before


def not_portable_message(report: dict) -> str:
    """Why a run on ``report``'s kernels is reproducible on this machine only, and the remedy."""
    return (f"training kernels are not portable (MKL mode {report['mkl']}, ATen {report['aten']}): the checkpoint "
            "is reproducible on this machine only; set "
            + " ".join(f"{k}={v}" for k, v in PORTABLE_ENV.items())
            + f" before the first torch operation (oipp train and oipp cv do), or {KERNELS_ENV}=native to choose "
            "the processor's own kernels without this warning")
