"""Loaders for the real recordings and the project's own format, with strict checks.

Formats (``fmt``):

- ``"oipp-csv"``: the OIPP authors' folders ``<root>/<object>/<object>_<k>.csv``, rows
  ``t,x,y,z`` (s, m), y up, UTF-8 (a byte-order mark is allowed), no header line (one header
  line whose cells are all non-numeric is accepted).
- ``"nae-npz"``: the NAE dataset's folders ``<root>/trimmed_<Object>_<n>/trimmed_<Object>_<k>.npz``
  with real-valued keys ``time_step (N,)`` and ``position (N, 3)``, y up.
- ``"oipp"``: the project format of :mod:`oipp_est.data.store` (already z up).
- ``"sim"``: the built-in simulated dataset of :mod:`oipp_est.world.builtin` (``path`` unused).

Recordings with y up are turned into the z-up world frame as (x, y, z)_yup -> (x, -z, y).
Times are rebased so that each trajectory starts at t = 0. A malformed file raises
:class:`~oipp_est.types.DataError` naming the file and the row or field: unreadable, binary or
non-UTF-8 files, missing or extra columns, non-numeric, non-finite or complex values, times that
do not increase, coordinates beyond :data:`MAX_COORDINATE` (other units than metres), a median
sample period outside :data:`SAMPLE_PERIOD_RANGE` or a flight longer than :data:`MAX_DURATION`
(times in other units than seconds). Single long steps (missing frames) are kept and reported
as :class:`Gap`; the recordings' timing glitches (samples off their uniform stamps) are data,
not errors. A throw that never crosses the catching plane (when ``plane_height`` is given) is
excluded with a warning naming it.
"""

from __future__ import annotations

import csv
import re
import warnings
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oipp_est.data.formats import format_profile
from oipp_est.impact import crossing_index
from oipp_est.types import DT, DataError, Dataset, Trajectory

MIN_SAMPLES = 15
"""Fewest samples a throw may have: one history of T = 15 samples."""

GAP_FACTOR = 1.5
"""A step longer than this many nominal periods is reported as a gap."""

MAX_COORDINATE = 100.0
"""Largest accepted |coordinate|, m: a hand throw stays within a few metres of the capture
volume's origin (the real recordings within 4 m); a larger value is a unit error (mm) or junk."""

SAMPLE_PERIOD_RANGE = (1e-3, 0.1)
"""Accepted median time step, s (1 kHz to 10 Hz; nominal 1/120 s): outside it the time stamps
are not in seconds (a 120 Hz recording stamped in milliseconds has a median step of 8.3)."""

MAX_DURATION = 10.0
"""Longest accepted recording, s: a throw from 100 m up lasts 4.5 s (the real ones 0.4-1.5 s)."""

NPZ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)
"""What ``np.load`` raises on empty, truncated or corrupt archives."""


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


def check_positions(where: str | Path, p: np.ndarray, rows: np.ndarray | None = None) -> None:
    """Raise :class:`DataError` unless positions (N, 3) are finite and within :data:`MAX_COORDINATE`.

    ``where`` names the file in the message, ``rows`` maps sample indices to the file's row
    numbers (default: the indices).
    """
    rows = np.arange(len(p)) if rows is None else rows
    if not np.isfinite(p).all():
        bad = int(np.flatnonzero(~np.isfinite(p).all(axis=1))[0])
        raise DataError(f"{where}: row {rows[bad]}: NaN or infinite position in {p[bad].tolist()}")
    if p.size and np.abs(p).max() > MAX_COORDINATE:
        far = int(np.flatnonzero((np.abs(p) > MAX_COORDINATE).any(axis=1))[0])
        raise DataError(f"{where}: row {rows[far]}: coordinate beyond {MAX_COORDINATE:g} m in "
                        f"{p[far].tolist()} (positions must be in metres)")


def check_times(where: str | Path, t: np.ndarray, rows: np.ndarray | None = None) -> None:
    """Raise :class:`DataError` unless times (N,) are finite, strictly increasing, with a median
    step within :data:`SAMPLE_PERIOD_RANGE` and a span of at most :data:`MAX_DURATION`
    (arguments as in :func:`check_positions`)."""
    rows = np.arange(t.size) if rows is None else rows
    if not np.isfinite(t).all():
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise DataError(f"{where}: row {rows[bad]}: NaN or infinite time {t[bad]!r}")
    steps = np.diff(t)
    if not (steps > 0).all():
        bad = int(np.flatnonzero(steps <= 0)[0])
        kind = "duplicated" if steps[bad] == 0 else "non-monotonic"
        raise DataError(f"{where}: row {rows[bad + 1]}: {kind} time {t[bad + 1]!r} after {t[bad]!r}")
    lo, hi = SAMPLE_PERIOD_RANGE
    if steps.size and not lo <= float(np.median(steps)) <= hi:
        raise DataError(f"{where}: median time step {float(np.median(steps)):.6g}, outside {lo:g}-{hi:g} s "
                        f"(nominal {DT:.6f} s): times must be in seconds")
    if t[-1] - t[0] > MAX_DURATION:
        longest = int(np.argmax(steps))
        raise DataError(f"{where}: lasts {t[-1] - t[0]:.6g} s, more than {MAX_DURATION:g} s (longest step "
                        f"{steps[longest]:.6g} s before row {rows[longest + 1]}): times must be in seconds")


def check_samples(where: str | Path, t: np.ndarray, p: np.ndarray, rows: np.ndarray | None = None) -> None:
    """:func:`check_positions` and :func:`check_times` of one recording: times (N,), positions (N, 3)."""
    check_positions(where, p, rows)
    check_times(where, t, rows)


def _parses(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def read_oipp_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and y-up positions (N, 3) of one OIPP CSV file, strictly checked.

    Rows are numbered from 0 as lines of the file (blank lines count).
    """
    values: list[list[float]] = []
    rows: list[int] = []
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            for i, row in enumerate(csv.reader(fh)):
                if any("\x00" in c for c in row):
                    raise DataError(f"{path}: row {i}: NUL byte: a binary or UTF-16 file, not a UTF-8 CSV")
                while row and not row[-1].strip():
                    row = row[:-1]  # trailing separators
                if not row:
                    continue
                if len(row) != 4:
                    raise DataError(f"{path}: row {i}: expected 4 columns t,x,y,z, got {len(row)}")
                try:
                    values.append([float(c) for c in row])
                except ValueError:
                    if not values and not rows and not any(_parses(c) for c in row):
                        rows.append(-1)  # the one header line
                        continue
                    raise DataError(f"{path}: row {i}: non-numeric value in {row}") from None
                rows.append(i)
    except UnicodeDecodeError as exc:
        raise DataError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason}): a binary or UTF-16 file?") from None
    except csv.Error as exc:
        raise DataError(f"{path}: not a readable CSV ({exc})") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not values:
        raise DataError(f"{path}: no data rows")
    arr = np.array(values)
    check_samples(path, arr[:, 0], arr[:, 1:4], np.array([r for r in rows if r >= 0]))
    return arr[:, 0], arr[:, 1:4]


def _real_array(path: Path, npz, key: str) -> np.ndarray:
    arr = npz[key]
    if arr.dtype.kind not in "iuf":
        raise DataError(f"{path}: field {key!r} has dtype {arr.dtype} (expected real numbers)")
    return arr.astype(float)


def read_nae_npz(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) and y-up positions (N, 3) of one NAE npz file, strictly checked."""
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise DataError(f"{path}: a single .npy array, not an npz archive")
        with archive as npz:
            for key in ("time_step", "position"):
                if key not in npz.files:
                    raise DataError(f"{path}: missing field {key!r} (has {sorted(npz.files)})")
            t = _real_array(path, npz, "time_step")
            p = _real_array(path, npz, "position")
    except NPZ_ERRORS as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"{path}: unreadable npz ({type(exc).__name__}: {exc})") from None
    if t.ndim == 2 and t.shape[1] == 1:
        t = t[:, 0]
    if t.ndim != 1:
        raise DataError(f"{path}: field 'time_step' has shape {t.shape}, expected (N,)")
    if p.ndim != 2 or p.shape != (t.size, 3):
        raise DataError(f"{path}: field 'position' has shape {p.shape}, expected ({t.size}, 3)")
    check_samples(path, t, p)
    return t, p


@dataclass(frozen=True)
class RecordingLayout:
    """How a folder of recordings is laid out: one folder per object, one file per throw."""

    folders: str
    """Glob of the object folders below the dataset folder."""
    suffix: str
    """Suffix of the recording files in an object folder."""
    object_name: Callable[[str], str]
    """Object name from the folder name."""
    read: Callable[[Path], tuple[np.ndarray, np.ndarray]]
    """Reader of one file: times (N,) s and positions (N, 3) m in the file's axes, checked."""


def _nae_object(folder: str) -> str:
    return re.sub(r"^trimmed_(.+?)(_\d+)?$", r"\1", folder)


LAYOUTS = {
    "oipp-csv": RecordingLayout("*", ".csv", str, read_oipp_csv),
    "nae-npz": RecordingLayout("trimmed_*", ".npz", _nae_object, read_nae_npz),
}
"""The formats that are folders of recordings, by name (the others: ``oipp`` and ``sim``)."""


def _files(root: Path, fmt: str) -> list[tuple[str, Path]]:
    """(object name, file) pairs of a recordings folder, sorted by object then throw."""
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    layout = LAYOUTS[fmt]
    suffix = layout.suffix
    out = []
    for folder in sorted(p for p in root.glob(layout.folders) if p.is_dir()):
        name = layout.object_name(folder.name)
        files = sorted(folder.glob(f"*{suffix}"), key=lambda f: (_throw_id(f.stem, 10**9), f.name))
        for f in files:
            if not f.is_file():
                raise DataError(f"{f}: not a file (a folder or broken link named like a {suffix} recording)")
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
        One of :data:`oipp_est.data.formats.FORMATS`.
    up_axis : {"y", "z"} or None
        Vertical axis of the files; default per format (:mod:`oipp_est.data.formats`).
    plane_height : float or None
        When given, throws that never cross z = h descending are excluded (with a warning).
    min_samples : int
        Fewest samples a throw may have; shorter files raise :class:`DataError`.
    """
    up = up_axis or format_profile(fmt).up_axis
    if up not in ("y", "z"):
        raise DataError(f"up_axis must be 'y' or 'z', got {up!r}")
    if path is None and format_profile(fmt).needs_folder:
        raise DataError(f"format {fmt!r} needs a dataset folder (only 'sim' is built in)")
    if fmt == "sim":
        from oipp_est.world.builtin import load_builtin

        trajs = list(load_builtin())
    elif fmt == "oipp":
        from oipp_est.data.store import load_dataset

        trajs = list(load_dataset(path))
    else:
        trajs = []
        for i, (name, file) in enumerate(_files(Path(path), fmt)):
            t, p = LAYOUTS[fmt].read(file)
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
