"""Result files: written atomically, and JSON results stamped with their schema and the package version.

Every file a command writes goes to a temporary file beside its target and is renamed over it,
so that a kill leaves the old file or the new one, never half of one. A JSON result (a dict)
carries :data:`SCHEMA_KEY` (the layout's version, :data:`SCHEMA_VERSION`, raised when a layout
changes incompatibly), :data:`VERSION_KEY` (the installed ``oipp`` version) and
:data:`LIBRARIES_KEY` (the installed releases of the libraries the numbers depend on: the same
command gives the same bytes with the same releases, not across them); the layouts are
documented in ``docs/outputs.md``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

SCHEMA_VERSION = 1
"""Version of the JSON result layouts of docs/outputs.md."""

SCHEMA_KEY = "schema_version"
"""Key of the layout version in a JSON result."""

VERSION_KEY = "oipp_version"
"""Key of the package version in a JSON result."""

LIBRARIES_KEY = "libraries"
"""Key of the library releases in a JSON result."""

RESULT_LIBRARIES = ("numpy", "scipy", "numba", "torch", "scikit-learn", "filterpy", "casadi", "osqp")
"""Distributions whose release a result's numbers depend on (round-off in the filter, the fits, the solvers)."""


def _installed_version(distribution: str, absent: str) -> str:
    """The installed version of ``distribution``, or ``absent`` when it is not installed."""
    from importlib import metadata

    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return absent


def package_version() -> str:
    """The installed version of the ``oipp`` distribution (``"unknown"`` when not installed)."""
    return _installed_version("oipp", "unknown")


def library_versions() -> dict[str, str]:
    """The installed release of each of :data:`RESULT_LIBRARIES` (``"missing"`` where absent)."""
    return {name: _installed_version(name, "missing") for name in RESULT_LIBRARIES}


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (parents created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def stamped(payload: dict) -> dict:
    """``payload`` with the schema, package and library versions first (a new dict; the input is unchanged)."""
    stamps = {SCHEMA_KEY: SCHEMA_VERSION, VERSION_KEY: package_version(), LIBRARIES_KEY: library_versions()}
    return {**stamps, **{k: v for k, v in payload.items() if k not in stamps}}


def write_json(path: str | Path, payload: Any, *, default=None, indent: int = 2, stamp: bool = True,
               allow_nan: bool = True, sort_keys: bool = False) -> Path:
    """Write ``payload`` as JSON atomically; a dict is :func:`stamped` unless ``stamp`` is False
    (a layout fixed by others, e.g. one keyed by predictor name). Returns the path."""
    if stamp and isinstance(payload, dict):
        payload = stamped(payload)
    text = json.dumps(payload, indent=indent, default=default, allow_nan=allow_nan, sort_keys=sort_keys)
    return write_text(path, text + "\n")
