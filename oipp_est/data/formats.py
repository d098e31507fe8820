"""Data formats and what follows from each: its vertical axis, catching plane and filter tuning.

One :class:`FormatProfile` per format is the only place these per-format choices are written;
the loaders, every command and the runtime read them from here. Adding a format is one entry
in :data:`PROFILES` plus its reader in :mod:`oipp_est.data.loaders`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from oipp_est.types import DataError

if TYPE_CHECKING:
    from oipp_est.ekf import EKFConfig

PAPER_PLANE_HEIGHT = 0.63
"""The paper's catching plane z = 0.63 m (the OIPP recordings and the simulator), m."""


@dataclass(frozen=True)
class FormatProfile:
    """What a data format implies.

    Attributes
    ----------
    name : str
        The ``--format`` name.
    up_axis : {"y", "z"}
        Vertical axis of the files (y-up files are turned into the z-up world frame).
    plane_height : float
        Default catching plane z = h, m.
    ekf_preset : str
        Preset of :meth:`oipp_est.ekf.EKFConfig.preset` for filtering its throws.
    needs_folder : bool
        Whether loading needs a dataset folder (the built-in simulator does not).
    """

    name: str
    up_axis: str
    plane_height: float
    ekf_preset: str
    needs_folder: bool = True


PROFILES = {p.name: p for p in (
    FormatProfile("oipp-csv", up_axis="y", plane_height=PAPER_PLANE_HEIGHT, ekf_preset="real"),
    # the NAE recordings' trimmed throws end at a median height of 1.3 m: of the 422 in the
    # shared data a 1.0 m plane keeps 64 and 1.5 m keeps 315
    FormatProfile("nae-npz", up_axis="y", plane_height=1.5, ekf_preset="real"),
    FormatProfile("oipp", up_axis="z", plane_height=PAPER_PLANE_HEIGHT, ekf_preset="real"),
    FormatProfile("sim", up_axis="z", plane_height=PAPER_PLANE_HEIGHT, ekf_preset="sim", needs_folder=False),
)}
"""Every format by name."""

FORMATS = tuple(PROFILES)
"""The format names, in the order the help lists them."""


def format_profile(fmt: str) -> FormatProfile:
    """The profile of ``fmt``; :class:`DataError` naming the known formats otherwise."""
    try:
        return PROFILES[fmt]
    except KeyError:
        raise DataError(f"unknown format {fmt!r}; choose one of {FORMATS}") from None


def plane_height(fmt: str, given: float | None = None) -> float:
    """``given`` when set, else the format's default catching plane, m."""
    return format_profile(fmt).plane_height if given is None else float(given)


def ekf_config(fmt: str, preset: str | None = None) -> EKFConfig:
    """The filter for ``fmt``'s throws: ``EKFConfig.preset(preset or the format's preset)``."""
    from oipp_est.ekf import EKFConfig  # here: scipy and filterpy, not needed to parse flags

    return EKFConfig.preset(preset or format_profile(fmt).ekf_preset)
