"""Loaders for the real recordings and the project's own format, with strict checks.

Formats (``fmt``):

- ``"oipp-csv"``: the OIPP authors' folders ``<root>/<object>/<object>_<k>.csv``, rows
  ``t,x,y,z`` (s, m), y up, no header line (one header line is accepted).
- ``"nae-npz"``: the NAE dataset's folders ``<root>/trimmed_<Object>_<n>/trimmed_<Object>_<k>.npz``
  with keys ``time_step (N,)`` and ``position (N, 3)``, y up.
- ``"oipp"``: the project format of :mod:`oipp_est.data.store` (already z up).
- ``"sim"``: the built-in simulated dataset of :mod:`oipp_est.world.builtin` (``path`` unused).

Recordings with y up are turned into the z-up world frame as (x, y, z)_yup -> (x, -z, y).
Times are rebased so that each trajectory starts at t = 0. A malformed file raises
:class:`~oipp_est.types.DataError` naming the file and row; a throw that never crosses the
catching plane (when ``plane_height`` is given) is excluded with a warning naming it.
"""

from __future__ import annotations

import csv
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oipp_est.impact import crossing_index
from oipp_est.types import DT, DataError, Dataset, Trajectory

FORMATS = ("oipp-csv", "nae-npz", "oipp", "sim")
DEFAULT_UP_AXIS = {"oipp-csv": "y", "nae-npz": "y", "oipp": "z", "sim": "z"}
DEFAULT_PLANE_HEIGHT = {"oipp-csv": 0.63, "nae-npz": 1.5, "oipp": 0.63, "sim": 0.63}
"""Catching plane per format, m: 0.63 m for OIPP data and the simulator; 1.5 m for the NAE
recordings, whose trimmed throws end at a median height of 1.3 m (of the 422 recordings in the
shared data, a 1.0 m plane keeps 64 and 1.5 m keeps 315)."""

MIN_SAMPLES = 15
"""Fewest samples a throw may have: one history of T = 15 samples."""

GAP_FACTOR = 1.5
"""A step longer than this many nominal periods is reported as a gap."""


@dataclass(frozen=True)
class Gap:
    """A step of the time stamps longer than ``GAP_FACTOR * DT``."""

    label: str
    index: int
    step: float


@dataclass
class LoadResult:
    """A loaded dataset with what was left out and what looked odd.

    Attributes
    ----------
    dataset : Dataset
        The usable trajectories.
    excluded : list of (label, reason)
        Throws left out (never cross the plane), each named.
    gaps : list of Gap
        Time gaps found (kept in the data).
    """

    dataset: Dataset
    excluded: list[tuple[str, str]] = field(default_factory=list)
    gaps: list[Gap] = field(default_factory=list)


def y_up_to_z_up(p: np.ndarray) -> np.ndarray:
    """Positions (N, 3) from a y-up frame to the z-up world frame: (x, y, z) -> (x, -z, y)."""
    p = np.asarray(p, dtype=float)
    return np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)


def _throw_id(stem: str, fallback: int) -> int:
    m = re.search(r"_(\d+)$", stem)
    return int(m.group(1)) if m else fallback


def _check_times(path: Path, t: np.ndarray) -> None:
    steps = np.diff(t)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        kind = "duplicated" if steps[bad[0]] == 0 else "non-monotonic"
        raise DataError(f"{path}: row {bad[0] + 1}: {kind} time {t[bad[0] + 1]!r} after {t[bad[0]]!r}")


def read_oipp_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and y-up positions (N, 3) of one OIPP CSV file, strictly checked."""
    rows: list[list[float]] = []
    with open(path, newline="") as fh:
        for i, row in enumerate(csv.reader(fh)):
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < 4:
                raise DataError(f"{path}: row {i}: expected 4 columns t,x,y,z, got {len(row)}")
            try:
                values = [float(c) for c in row[:4]]
            except ValueError:
                if i == 0 and not rows:
                    continue  # header line
                raise DataError(f"{path}: row {i}: non-numeric value in {row[:4]}") from None
            if not np.isfinite(values).all():
                raise DataError(f"{path}: row {i}: NaN or infinite value in {row[:4]}")
            rows.append(values)
    if not rows:
        raise DataError(f"{path}: no data rows")
    arr = np.array(rows)
    _check_times(path, arr[:, 0])
    return arr[:, 0], arr[:, 1:4]


def read_nae_npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and y-up positions (N, 3) of one NAE npz file, strictly checked."""
    try:
        with np.load(path, allow_pickle=False) as npz:
            for key in ("time_step", "position"):
                if key not in npz.files:
                    raise DataError(f"{path}: missing field {key!r} (has {sorted(npz.files)})")
            t = np.asarray(npz["time_step"], dtype=float).reshape(-1)
            p = np.asarray(npz["position"], dtype=float)
    except (OSError, ValueError) as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"{path}: unreadable npz ({exc})") from exc
    if p.ndim != 2 or p.shape != (t.size, 3):
        raise DataError(f"{path}: field 'position' has shape {p.shape}, expected ({t.size}, 3)")
    for name, arr in (("time_step", t[:, None]), ("position", p)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
        if bad.size:
            raise DataError(f"{path}: field {name!r} row {bad[0]}: NaN or infinite value")
    _check_times(path, t)
    return t, p


def _files(root: Path, fmt: str) -> list[tuple[str, Path]]:
    """(object name, file) pairs of a recordings folder, sorted by object then throw."""
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    pattern, suffix = ("*", ".csv") if fmt == "oipp-csv" else ("trimmed_*", ".npz")
    out = []
    for folder in sorted(p for p in root.glob(pattern) if p.is_dir()):
        name = folder.name if fmt == "oipp-csv" else re.sub(r"^trimmed_(.+?)(_\d+)?$", r"\1", folder.name)
        files = sorted(folder.glob(f"*{suffix}"), key=lambda f: (_throw_id(f.stem, 10**9), f.name))
        out.extend((name, f) for f in files)
    if not out:
        raise DataError(f"{root}: no {suffix} files in object folders (format {fmt!r})")
    return out


def load(path: str | Path | None, fmt: str, up_axis: str | None = None, plane_height: float | None = None,
         min_samples: int = MIN_SAMPLES) -> LoadResult:
    """Load a dataset folder of format ``fmt``; see the module docstring.

    Parameters
    ----------
    path : str, Path or None
        Dataset folder (unused for ``"sim"``).
    fmt : str
        One of :data:`FORMATS`.
    up_axis : {"y", "z"} or None
        Vertical axis of the files; default per format (:data:`DEFAULT_UP_AXIS`).
    plane_height : float or None
        When given, throws that never cross z = h descending are excluded (with a warning).
    min_samples : int
        Fewest samples a throw may have; shorter files raise :class:`DataError`.
    """
    if fmt not in FORMATS:
        raise DataError(f"unknown format {fmt!r}; choose one of {FORMATS}")
    up = up_axis or DEFAULT_UP_AXIS[fmt]
    if up not in ("y", "z"):
        raise DataError(f"up_axis must be 'y' or 'z', got {up!r}")
    if fmt == "sim":
        from oipp_est.world.builtin import load_builtin

        trajs = list(load_builtin())
    elif fmt == "oipp":
        from oipp_est.data.store import load_dataset

        trajs = list(load_dataset(path))
    else:
        reader = read_oipp_csv if fmt == "oipp-csv" else read_nae_npz
        trajs = []
        for i, (name, file) in enumerate(_files(Path(path), fmt)):
            t, p = reader(file)
            if t.size < min_samples:
                raise DataError(f"{file}: {t.size} samples, fewer than one history of {min_samples}")
            p = y_up_to_z_up(p) if up == "y" else p
            trajs.append(Trajectory(t - t[0], p, name, _throw_id(file.stem, i), 0, str(file)))
    gaps = [Gap(tr.label, int(j) + 1, float(s)) for tr in trajs
            for j, s in enumerate(np.diff(tr.t)) if s > GAP_FACTOR * DT]
    excluded: list[tuple[str, str]] = []
    if plane_height is not None:
        keep = []
        for tr in trajs:
            if crossing_index(tr.p[:, 2], plane_height) is None:
                reason = f"never descends through the plane z = {plane_height} m (ends at z = {tr.p[-1, 2]:.2f} m)"
                warnings.warn(f"excluded {tr.label} ({tr.source}): {reason}", stacklevel=2)
                excluded.append((tr.label, reason))
            else:
                keep.append(tr)
        trajs = keep
    name = fmt if path is None else Path(path).name
    return LoadResult(Dataset(tuple(trajs), name), excluded, gaps)
