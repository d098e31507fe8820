"""The project's own dataset format: one ``.npz`` per object plus ``manifest.json``.

Round-trips a :class:`~oipp_est.types.Dataset` exactly (float64 arrays stored as they are) and
writes byte-identical files for identical input (fixed zip time stamps, sorted keys).

Layout of ``DIR``::

    manifest.json           {"format": "oipp-dataset", "version": 1, "name": ..., "meta": {...},
                             "objects": {"<object>": {"file": "<object>.npz", "sha256": "<hex>",
                                          "trajectories": [[throw_id, copy_id, n, source], ...]}}}
    <object>.npz            t (sum n,), p (sum n, 3) and, where every trajectory of the object
                            has truth, p_true / v_true / a_true (sum n, 3)

``sha256`` is :func:`arrays_sha256` of the object's arrays: reading checks it (folders written
before it existed have none and are read unchecked). Every field of the manifest is checked
for its JSON type, ``file`` must name a file inside ``DIR``, the arrays must be float arrays of
the manifest's shapes and the samples pass :func:`oipp_est.data.loaders.check_positions` and
:func:`~oipp_est.data.loaders.check_times` (per trajectory); anything else raises
:class:`~oipp_est.types.DataError` naming the manifest field or the file and row.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import zipfile
from pathlib import Path

import numpy as np

from oipp_est.data.loaders import NPZ_ERRORS, check_positions, check_times
from oipp_est.types import DataError, Dataset, Trajectory

FORMAT_NAME = "oipp-dataset"
FORMAT_VERSION = 1
_TRUTH = ("p_true", "v_true", "a_true")
_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


def arrays_sha256(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 (hex) of named arrays: names, dtypes, shapes and bytes, in name order."""
    digest = hashlib.sha256()
    for key in sorted(arrays):
        arr = np.ascontiguousarray(arrays[key])
        digest.update(f"{key}:{arr.dtype.str}:{arr.shape};".encode())
        digest.update(memoryview(arr).cast("B"))
    return digest.hexdigest()


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An uncompressed npz with fixed time stamps, so equal arrays give equal bytes."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for key in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[key]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(info, buf.getvalue())


def save_dataset(ds: Dataset, out_dir: str | Path, meta: dict | None = None) -> Path:
    """Write ``ds`` to ``out_dir`` in the project format; returns the manifest path.

    ``meta`` (JSON-serialisable, e.g. the generating config) is stored in the manifest.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    objects: dict[str, dict] = {}
    for name, trajs in ds.by_object().items():
        fname = _SAFE.sub("_", name) + ".npz"
        arrays = {"t": np.concatenate([tr.t for tr in trajs]), "p": np.concatenate([tr.p for tr in trajs])}
        if all(tr.has_truth for tr in trajs):
            for key in _TRUTH:
                arrays[key] = np.concatenate([getattr(tr, key) for tr in trajs])
        _write_npz(out / fname, arrays)
        rows = [[tr.throw_id, tr.copy_id, tr.n, tr.source] for tr in trajs]
        objects[name] = {"file": fname, "sha256": arrays_sha256(arrays), "trajectories": rows}
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "name": ds.name,
                "meta": meta or {}, "objects": objects}
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return path


def _expect(path: Path, where: str, value, kind: type, what: str):
    """``value`` if it is of JSON type ``kind`` (a bool is no int), else a DataError naming the field."""
    if not isinstance(value, kind) or isinstance(value, bool):
        raise DataError(f"{path}: field {where}: expected {what}, got {json.dumps(value)[:60]}")
    return value


def _check_objects(path: Path, objects) -> None:
    _expect(path, "objects", objects, dict, "an object of per-object entries")
    for name, entry in objects.items():
        at = f"objects[{json.dumps(name)}]"
        _expect(path, at, entry, dict, "an object with 'file' and 'trajectories'")
        for key in ("file", "trajectories"):
            if key not in entry:
                raise DataError(f"{path}: field {at}: missing {key!r}")
        file = _expect(path, f'{at}["file"]', entry["file"], str, "a file name")
        if file in ("", ".", "..") or Path(file).name != file or "\\" in file:
            raise DataError(f'{path}: field {at}["file"]: {file!r} is not a file name inside {path.parent}')
        if "sha256" in entry:
            _expect(path, f'{at}["sha256"]', entry["sha256"], str, "a hex digest")
        rows = _expect(path, f'{at}["trajectories"]', entry["trajectories"], list, "a list of rows")
        for i, row in enumerate(rows):
            where = f'{at}["trajectories"][{i}]'
            _expect(path, where, row, list, "[throw_id, copy_id, n, source]")
            if len(row) != 4:
                raise DataError(f"{path}: field {where}: expected [throw_id, copy_id, n, source], got {len(row)} items")
            for j, (what, kind) in enumerate((("throw_id", int), ("copy_id", int), ("n", int), ("source", str))):
                _expect(path, f"{where}[{j}]", row[j], kind, f"{what} ({kind.__name__})")
            if row[2] < 2:
                raise DataError(f"{path}: field {where}[2]: n = {row[2]}, a trajectory needs at least 2 samples")


def read_manifest(data_dir: str | Path) -> dict:
    """The manifest of a project-format folder, checked for format, version and the type of every field."""
    path = Path(data_dir) / "manifest.json"
    if not path.is_file():
        raise DataError(f"{path}: no manifest.json (not a project-format dataset folder)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: unreadable ({exc})") from exc
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON ({exc})") from exc
    _expect(path, "(top level)", manifest, dict, "a JSON object")
    if manifest.get("format") != FORMAT_NAME or manifest.get("version") != FORMAT_VERSION:
        raise DataError(f"{path}: format {manifest.get('format')!r} version {manifest.get('version')!r}, "
                        f"expected {FORMAT_NAME!r} version {FORMAT_VERSION}")
    if "name" in manifest:
        _expect(path, "name", manifest["name"], str, "a string")
    if "meta" in manifest:
        _expect(path, "meta", manifest["meta"], dict, "an object")
    if "objects" not in manifest:
        raise DataError(f"{path}: missing field 'objects'")
    _check_objects(path, manifest["objects"])
    return manifest


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DataError(f"{path}: missing (named in manifest.json)")
    try:
        archive = np.load(path, allow_pickle=False)
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise DataError(f"{path}: a single .npy array, not an npz archive")
        with archive as npz:
            arrays = {key: npz[key] for key in npz.files}
    except NPZ_ERRORS as exc:
        if isinstance(exc, DataError):
            raise
        raise DataError(f"{path}: unreadable ({type(exc).__name__}: {exc})") from exc
    for key, arr in arrays.items():
        if arr.dtype.kind != "f":
            raise DataError(f"{path}: field {key!r} has dtype {arr.dtype} (expected floats)")
    return arrays


def load_dataset(data_dir: str | Path, require_checksums: bool = False) -> Dataset:
    """Read a folder written by :func:`save_dataset`.

    Parameters
    ----------
    data_dir : str or Path
        The folder.
    require_checksums : bool
        Raise :class:`DataError` for an object entry without ``sha256`` (default: read it unchecked).
    """
    root = Path(data_dir)
    manifest = read_manifest(root)
    manifest_path = root / "manifest.json"
    trajectories: list[Trajectory] = []
    for name, entry in manifest["objects"].items():
        path = root / entry["file"]
        arrays = _read_arrays(path)
        if "sha256" in entry:
            if arrays_sha256(arrays) != entry["sha256"]:
                raise DataError(f"{path}: arrays do not match the sha256 in {manifest_path} "
                                f"(the file was changed after it was written)")
        elif require_checksums:
            raise DataError(f"{manifest_path}: field objects[{json.dumps(name)}]: missing 'sha256'")
        for key in ("t", "p"):
            if key not in arrays:
                raise DataError(f"{path}: missing field {key!r}")
        total = sum(row[2] for row in entry["trajectories"])
        for key, arr in arrays.items():
            expected = (total,) if key == "t" else (total, 3)
            if key in ("t", "p", *_TRUTH) and arr.shape != expected:
                raise DataError(f"{path}: field {key!r} has shape {arr.shape}, expected {expected} "
                                f"(manifest says {total} rows)")
        check_positions(path, arrays["p"])
        rows = np.arange(total)
        start = 0
        for throw_id, copy_id, n, source in entry["trajectories"]:
            sl = slice(start, start + n)
            check_times(path, arrays["t"][sl], rows[sl])
            truth = {key: arrays[key][sl] for key in _TRUTH if key in arrays}
            trajectories.append(Trajectory(arrays["t"][sl], arrays["p"][sl], name, throw_id, copy_id, source,
                                           **truth))
            start += n
    return Dataset(tuple(trajectories), manifest.get("name", root.name))
