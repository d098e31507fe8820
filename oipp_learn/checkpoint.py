"""Checkpoint files: one ``torch.save`` dict holding everything a trained predictor needs.

Keys (format version :data:`FORMAT_VERSION`):

- ``format_version`` (int), ``model`` (str, the model name), ``spec`` (ModelSpec as dict),
- ``state_dict`` (weights, the normalisation buffers included), ``normalizer`` (dict, the same
  statistics in plain numbers), ``window`` (WindowConfig as dict),
- ``filter_config`` (dict of the :class:`oipp_est.ekf.EKFConfig` fields the training states were
  filtered with, or None when they came from another source: predictors then filter with the
  default ``EKFConfig()``),
- ``train_config`` (dict), ``split`` (dict: seen, unseen, train / val / test throw ids per
  object), ``data`` (dict: path, format, a description of the filter), ``history`` (per-epoch
  losses and validation errors), ``epoch`` (int), ``best_val_ie`` (float, m).

Loading checks the version, the keys, the stored filter config (through the config loader,
:func:`oipp_est.config.config_from_dict`), the model name against the expectation and the weights
against the architecture, and raises :class:`oipp_est.types.CheckpointError` naming the file
and the problem. Checkpoints are read with ``weights_only=True`` (no pickled code).

Version 1 (:data:`READ_VERSIONS`) is still read: it had no ``filter_config`` and named the filter
only in ``data["ekf"]``, as the text ``"... EKFConfig(name=value, ...)"``; :func:`filter_config_of`
reads that text back (literals only, never evaluated as code) and, where a version-1 file holds
none, gives the default ``EKFConfig()`` that version-1 training always used.
"""

from __future__ import annotations

import ast
import dataclasses
import re
import sys
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from oipp_est.types import CheckpointError
from oipp_learn.models import MODEL_SPECS, ImpactNet, ModelSpec
from oipp_learn.windows import Normalizer, WindowConfig

if TYPE_CHECKING:
    from oipp_est.ekf import EKFConfig

FORMAT_VERSION = 2
"""Version of the checkpoint layout written by :func:`save_checkpoint` (2: ``filter_config`` added)."""

READ_VERSIONS = (1, FORMAT_VERSION)
"""Versions :func:`read_checkpoint` reads (see the module docstring for version 1)."""

REQUIRED_KEYS = ("format_version", "model", "spec", "state_dict", "normalizer", "window", "train_config", "split")
"""Keys every checkpoint must have (version 2 also ``filter_config``)."""

FILTER_KEY = "filter_config"
"""Key of the stored filter config (version 2)."""


def filter_config_dict(config: EKFConfig | Mapping | None) -> dict | None:
    """The filter config as stored: a dict of its fields (a mapping is copied), or None."""
    if config is None:
        return None
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        return asdict(config)
    if isinstance(config, Mapping):
        return dict(config)
    raise TypeError(f"filter_config must be an EKFConfig, a dict of its fields or None, got {type(config).__name__}")


def _canonical(obj: Any) -> Any:
    """``obj`` rebuilt for a file that depends on its content only: every dict, list and tuple a new
    one (no container shared between two places) and every string interned (equal strings one
    object). Pickle writes a second reference to an object it has written as a back-reference,
    so without this a payload read back from a resume state (new string objects) and the same
    payload built fresh (the code's interned literals) are written as different bytes."""
    if isinstance(obj, dict):
        return {_canonical(k): _canonical(v) for k, v in obj.items()}
    if type(obj) is list:
        return [_canonical(v) for v in obj]
    if type(obj) is tuple:  # a named tuple keeps its type (and its sharing)
        return tuple(_canonical(v) for v in obj)
    if type(obj) is str:
        return sys.intern(obj)
    return obj


def save_checkpoint(path: str | Path, model: ImpactNet, window: WindowConfig, name: str | None = None,
                    filter_config: EKFConfig | Mapping | None = None, **meta: Any) -> Path:
    """Write ``model`` with its window geometry and ``meta`` (train_config, split, data, history...).

    ``name`` is the stored model name (default the network's own; ``"oipp-fusion"`` stores a
    network with its fusion table in ``meta["fusion"]``). ``filter_config`` is the
    :class:`oipp_est.ekf.EKFConfig` that made the training states (stored as a dict of its
    fields; None: states from another source, predictors filter with the default).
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
        FILTER_KEY: filter_config_dict(filter_config),
        **meta,
    }
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(_canonical(payload), tmp)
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
    if payload["format_version"] not in READ_VERSIONS:
        raise CheckpointError(
            f"{path}: checkpoint format version {payload['format_version']!r}, this code reads "
            f"{', '.join(map(str, READ_VERSIONS))}"
        )
    if payload["format_version"] >= 2 and FILTER_KEY not in payload:
        raise CheckpointError(f"{path}: checkpoint lacks key(s) {[FILTER_KEY]}")
    filter_config_of(payload, path)
    return payload


_REPR = re.compile(r"EKFConfig\((?P<args>.*)\)", re.DOTALL)
"""The ``EKFConfig(...)`` repr inside a version-1 ``data["ekf"]`` text (its arguments: literals only)."""


def _legacy_filter_fields(payload: dict, path: str | Path) -> dict | None:
    """The filter fields a version-1 checkpoint names in ``data["ekf"]`` (None: it names none)."""
    text = (payload.get("data") or {}).get("ekf") if isinstance(payload.get("data"), dict) else None
    match = _REPR.search(text) if isinstance(text, str) else None
    if match is None:
        return None
    try:
        call = ast.parse(f"f({match['args']})", mode="eval").body
        if call.args or any(kw.arg is None for kw in call.keywords):
            raise ValueError("only name=value arguments are read")
        return {kw.arg: ast.literal_eval(kw.value) for kw in call.keywords}
    except (SyntaxError, ValueError, TypeError) as exc:
        raise CheckpointError(f"{path}: unreadable filter config in data['ekf'] {text!r} ({exc})") from exc


def filter_config_of(payload: dict, path: str | Path) -> EKFConfig:
    """The :class:`oipp_est.ekf.EKFConfig` a checkpoint's training states were filtered with.

    Version 2: the stored ``filter_config`` (None: the default ``EKFConfig()``), checked by the
    config loader, so that an unknown field or a bad value is a :class:`CheckpointError` naming
    the file and the field. Version 1: read back from ``data["ekf"]`` (see the module docstring).
    """
    from oipp_est.config import ConfigError, config_from_dict
    from oipp_est.ekf import EKFConfig

    if payload.get("format_version") == 1:
        stored = _legacy_filter_fields(payload, path)
    else:
        stored = payload.get(FILTER_KEY)
    if stored is None:
        return EKFConfig()
    try:
        return config_from_dict(EKFConfig, stored, str(path), FILTER_KEY)
    except ConfigError as exc:
        raise CheckpointError(f"stored filter config: {exc}") from exc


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
