"""The project's own dataset format: one ``.npz`` per object plus ``manifest.json``.

Round-trips a :class:`~oipp_est.types.Dataset` exactly (float64 arrays stored as they are) and
writes byte-identical files for identical input (fixed zip time stamps, sorted keys).

Layout of ``DIR``::

    manifest.json           {"format": "oipp-dataset", "version": 1, "name": ..., "meta": {...},
                             "objects": {"<object>": {"file": "<object>.npz",
                                          "trajectories": [[throw_id, copy_id, n, source], ...]}}}
    <object>.npz            t (sum n,), p (sum n, 3) and, where every trajectory of the object
                            has truth, p_true / v_true / a_true (sum n, 3)
"""

from __future__ import annotations

import io
import json
import re
import zipfile
from pathlib import Path

import numpy as np

from oipp_est.types import DataError, Dataset, Trajectory

FORMAT_NAME = "oipp-dataset"
FORMAT_VERSION = 1
_TRUTH = ("p_true", "v_true", "a_true")
_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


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
        objects[name] = {"file": fname, "trajectories": rows}
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "name": ds.name,
                "meta": meta or {}, "objects": objects}
    path = out / "manifest.json"
    path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    return path


def read_manifest(data_dir: str | Path) -> dict:
    """The manifest of a project-format folder, checked for format and version."""
    path = Path(data_dir) / "manifest.json"
    if not path.is_file():
        raise DataError(f"{path}: no manifest.json (not a project-format dataset folder)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: invalid JSON ({exc})") from exc
    if manifest.get("format") != FORMAT_NAME or manifest.get("version") != FORMAT_VERSION:
        raise DataError(f"{path}: format {manifest.get('format')!r} version {manifest.get('version')!r}, "
                        f"expected {FORMAT_NAME!r} version {FORMAT_VERSION}")
    return manifest


def load_dataset(data_dir: str | Path) -> Dataset:
    """Read a folder written by :func:`save_dataset`."""
    root = Path(data_dir)
    manifest = read_manifest(root)
    trajectories: list[Trajectory] = []
    for name, entry in manifest["objects"].items():
        path = root / entry["file"]
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {key: npz[key] for key in npz.files}
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise DataError(f"{path}: unreadable ({exc})") from exc
        for key in ("t", "p"):
            if key not in arrays:
                raise DataError(f"{path}: missing field {key!r}")
        total = sum(row[2] for row in entry["trajectories"])
        for key, arr in arrays.items():
            if arr.shape[0] != total:
                raise DataError(f"{path}: field {key!r} has {arr.shape[0]} rows, manifest says {total}")
        start = 0
        for throw_id, copy_id, n, source in entry["trajectories"]:
            sl = slice(start, start + n)
            truth = {key: arrays[key][sl] for key in _TRUTH if key in arrays}
            trajectories.append(Trajectory(arrays["t"][sl], arrays["p"][sl], name, int(throw_id),
                                           int(copy_id), source, **truth))
            start += n
    return Dataset(tuple(trajectories), manifest.get("name", root.name))
