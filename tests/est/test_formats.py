"""Format profiles: one place for what each data format implies, used by the loader and the commands."""

from __future__ import annotations

import pytest

from oipp_est.data import formats
from oipp_est.data.loaders import LAYOUTS, load
from oipp_est.ekf import EKFConfig
from oipp_est.types import DataError


def test_every_format_has_a_profile_and_a_way_to_load():
    assert formats.FORMATS == ("oipp-csv", "nae-npz", "oipp", "sim")
    assert set(LAYOUTS) <= set(formats.FORMATS)
    assert set(formats.FORMATS) - set(LAYOUTS) == {"oipp", "sim"}  # the project store and the simulator
    assert [p.name for p in formats.PROFILES.values()] == list(formats.FORMATS)


def test_profile_values():
    assert formats.plane_height("oipp-csv") == formats.PAPER_PLANE_HEIGHT == 0.63
    assert formats.plane_height("nae-npz") == 1.5
    assert formats.plane_height("nae-npz", 1.0) == 1.0
    assert formats.ekf_config("sim") == EKFConfig.preset("sim")
    assert formats.ekf_config("oipp-csv") == EKFConfig.preset("real") == EKFConfig()
    assert formats.ekf_config("sim", "real") == EKFConfig.preset("real")
    assert {f: formats.format_profile(f).up_axis for f in formats.FORMATS} == {
        "oipp-csv": "y", "nae-npz": "y", "oipp": "z", "sim": "z"}
    assert [f for f in formats.FORMATS if not formats.format_profile(f).needs_folder] == ["sim"]


def test_unknown_format_and_missing_folder_are_data_errors():
    with pytest.raises(DataError, match="unknown format 'csv'; choose one of"):
        formats.format_profile("csv")
    with pytest.raises(DataError, match="unknown format 'csv'"):
        load("x", "csv")
    with pytest.raises(DataError, match="format 'oipp-csv' needs a dataset folder"):
        load(None, "oipp-csv")
