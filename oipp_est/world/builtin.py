"""The built-in simulated dataset ("sim"): every catalogue object, truth included, cached.

``load_builtin(throws_per_object, seed)`` simulates ``throws_per_object`` throws of each of the
20 catalogue objects (seen first, then unseen; originals only, copy 0) with the default
:class:`~oipp_est.world.simulation.WorldConfig`, or reads them from the cache. The cache lives
under ``$OIPP_CACHE`` (default ``~/.cache/oipp``) in the project format, in a folder named by a
hash of everything that defines the data (format version, counts, seed, config). Reading it
checks the manifest's ``meta`` against that definition and every object's arrays against the
manifest's sha256; a cache folder that fails a check or cannot be read is rebuilt, with a note
on stderr.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

from oipp_est.types import DataError, Dataset
from oipp_est.world.catalogue import CATALOGUE
from oipp_est.world.simulation import WorldConfig, simulate

DATASET_NAME = "sim"
"""Name of the built-in dataset."""

CACHE_VERSION = 2
"""Bump when the simulator changes what a given config produces, or the cache's layout changes
(invalidates caches). 2: the cache's manifest carries the arrays' sha256."""


def cache_root() -> Path:
    """The cache folder: ``$OIPP_CACHE`` or ``~/.cache/oipp``."""
    return Path(os.environ.get("OIPP_CACHE", Path.home() / ".cache" / "oipp"))


def dataset_meta(throws_per_object: int, seed: int, config: WorldConfig) -> dict:
    """Everything that defines a simulated dataset, as a JSON-ready dict: a change to any object's
    parameters changes the cache key, so the cached dataset is rebuilt."""
    return {"generator": "oipp_est.world", "cache_version": CACHE_VERSION, "objects": list(CATALOGUE),
            "specs": {name: dataclasses.asdict(spec) for name, spec in CATALOGUE.items()},
            "throws_per_object": int(throws_per_object), "seed": int(seed), "config": config.to_dict()}


def cache_key(meta: dict) -> str:
    """Short hash naming the cache folder of ``meta``."""
    return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()[:16]


def generate(throws_per_object: int = 100, seed: int = 0, config: WorldConfig | None = None,
             progress: bool = False) -> Dataset:
    """Simulate the built-in dataset without the cache."""
    if throws_per_object < 1:
        raise ValueError(f"throws_per_object must be >= 1, got {throws_per_object}")
    trajs = simulate(list(CATALOGUE), throws_per_object, seed, config or WorldConfig(), progress)
    return Dataset(tuple(trajs), DATASET_NAME)


def _catalogue_order(ds: Dataset) -> Dataset:
    """``ds`` reordered as generated: catalogue order, then throw id (the store sorts names)."""
    rank = {name: i for i, name in enumerate(CATALOGUE)}
    trajs = sorted(ds, key=lambda tr: (rank.get(tr.object_name, len(rank)), tr.throw_id, tr.copy_id))
    return Dataset(tuple(trajs), DATASET_NAME)


def _discard(folder: Path) -> None:
    """Remove a damaged cache entry (a folder, or a file in its place)."""
    if folder.is_dir() and not folder.is_symlink():
        shutil.rmtree(folder, ignore_errors=True)
    else:
        folder.unlink(missing_ok=True)


def _read_cache(folder: Path, meta: dict) -> Dataset:
    """The cached dataset in ``folder``, verified (raises DataError or OSError when it is not valid)."""
    from oipp_est.data.store import load_dataset, read_manifest

    manifest = read_manifest(folder)
    if manifest.get("meta") != json.loads(json.dumps(meta)):
        raise DataError(f"{folder / 'manifest.json'}: field meta does not describe this cache's dataset")
    return _catalogue_order(load_dataset(folder, require_checksums=True))


def load_builtin(throws_per_object: int = 100, seed: int = 0, use_cache: bool = True) -> Dataset:
    """The built-in simulated dataset (deterministic in ``throws_per_object`` and ``seed``).

    Parameters
    ----------
    throws_per_object : int
        Throws of each of the 20 objects.
    seed : int
        Seed of the simulation.
    use_cache : bool
        Read from / write to the cache folder (see module docstring).
    """
    from oipp_est.data.store import save_dataset

    config = WorldConfig()
    meta = dataset_meta(throws_per_object, seed, config)
    folder = cache_root() / f"sim-{cache_key(meta)}"
    if use_cache and (folder.exists() or folder.is_symlink()):
        try:
            return _read_cache(folder, meta)
        except (OSError, ValueError) as exc:  # DataError is a ValueError
            print(f"oipp: note: rebuilding the simulator cache {folder}: {exc}", file=sys.stderr)
            _discard(folder)
    ds = generate(throws_per_object, seed, config)
    if use_cache:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".sim-", dir=folder.parent))
        save_dataset(ds, tmp, meta)
        try:
            tmp.rename(folder)
        except OSError:  # another process wrote the same cache first
            shutil.rmtree(tmp, ignore_errors=True)
    return ds
