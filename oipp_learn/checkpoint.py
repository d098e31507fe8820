"""Checkpoint files: one ``torch.save`` dict holding everything a trained predictor needs.

Keys (format version :data:`FORMAT_VERSION`):

- ``format_version`` (int), ``model`` (str, the model name), ``spec`` (ModelSpec as dict),
- ``state_dict`` (weights, the normalisation buffers included), ``normalizer`` (dict, the same
  statistics in plain numbers), ``window`` (WindowConfig as dict),
- ``train_config`` (dict), ``split`` (dict: seen, unseen, train / val / test throw ids per
  object), ``data`` (dict: path, format, EKF config), ``history`` (per-epoch losses and
  validation errors), ``epoch`` (int), ``best_val_ie`` (float, m).

Loading checks the version, the keys, the model name against the expectation and the weights
against the architecture, and raises :class:`oipp_est.types.CheckpointError` naming the file
and the problem. Checkpoints are read with ``weights_only=True`` (no pickled code).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from oipp_est.types import CheckpointError
from oipp_learn.models import MODEL_SPECS, ImpactNet, ModelSpec
from oipp_learn.windows import Normalizer, WindowConfig

FORMAT_VERSION = 1
"""Version of the checkpoint layout written by :func:`save_checkpoint`."""

REQUIRED_KEYS = ("format_version", "model", "spec", "state_dict", "normalizer", "window", "train_config", "split")
"""Keys every checkpoint must have."""


def save_checkpoint(path: str | Path, model: ImpactNet, window: WindowConfig, name: str | None = None,
                    **meta: Any) -> Path:
    """Write ``model`` with its window geometry and ``meta`` (train_config, split, data, history...).

    ``name`` is the stored model name (default the network's own; ``"oipp-fusion"`` stores a
    network with its fusion table in ``meta["fusion"]``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    norm = Normalizer(
        state_mean=model.state_mean.numpy().astype(float),
        state_std=model.state_std.numpy().astype(float),
        impact_mean=model.impact_mean.numpy().astype(float),
        impact_std=model.impact_std.numpy().astype(float),
        tti_mean=float(model.tti_stats[0]),
        tti_std=float(model.tti_stats[1]),
    )
    payload = {
        "format_version": FORMAT_VERSION,
        "model": name or model.spec.name,
        "spec": model.spec.to_dict(),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "normalizer": norm.to_dict(),
        "window": asdict(window),
        **meta,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict:
    """The raw checkpoint dict, validated for readability, version and keys."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: checkpoint is a {type(payload).__name__}, expected a dict")
    missing = [k for k in REQUIRED_KEYS if k not in payload]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks key(s) {missing}")
    if payload["format_version"] != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint format version {payload['format_version']!r}, this code reads {FORMAT_VERSION}"
        )
    return payload


def load_checkpoint(path: str | Path, expect_model: str | None = None) -> tuple[ImpactNet, WindowConfig, dict]:
    """Rebuild the model of a checkpoint.

    Parameters
    ----------
    path : str or Path
        Checkpoint file.
    expect_model : str or None
        When given, the checkpoint must hold this model.

    Returns
    -------
    model : ImpactNet
        In eval mode.
    window : WindowConfig
    payload : dict
        The whole checkpoint (split, train config, history...).
    """
    payload = read_checkpoint(path)
    name = payload["model"]
    if expect_model is not None and name != expect_model:
        raise CheckpointError(f"{path}: checkpoint holds model {name!r}, expected {expect_model!r}")
    model, window = model_from_payload(payload, path)
    return model, window, payload


def model_from_payload(payload: dict, path: str | Path) -> tuple[ImpactNet, WindowConfig]:
    """The network and window of a checkpoint dict (or of a network nested in one); ``path`` names
    it in errors."""
    name = payload["model"]
    try:
        spec = ModelSpec(**payload["spec"])
        norm = Normalizer.from_dict(payload["normalizer"])
        window = WindowConfig(**payload["window"])
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: malformed spec / normaliser / window entry ({exc})") from exc
    if name in MODEL_SPECS and spec.head != MODEL_SPECS[name].head:
        expected = MODEL_SPECS[name].head
        raise CheckpointError(f"{path}: model {name!r} stored with head {spec.head!r}, expected {expected!r}")
    model = ImpactNet(spec, norm)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit model {name!r}: {exc}") from exc
    model.eval()
    return model, window
