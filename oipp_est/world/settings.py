"""World configuration from TOML (``configs/world.toml``) into the frozen config dataclasses.

Sections ``[throw]``, ``[integrator]`` and ``[sensor]`` map onto
:class:`~oipp_est.world.sampler.ThrowConfig`, :class:`~oipp_est.world.integrate.IntegratorConfig`
and :class:`~oipp_est.world.sensor.SensorConfig`; the top-level ``batch_size`` onto
:class:`~oipp_est.world.simulation.WorldConfig`. Missing keys keep their defaults; unknown
keys raise :class:`WorldConfigError` naming the file, section and key.
"""

from __future__ import annotations

import tomllib
from dataclasses import fields
from pathlib import Path

from oipp_est.world.integrate import IntegratorConfig
from oipp_est.world.sampler import ThrowConfig
from oipp_est.world.sensor import SensorConfig
from oipp_est.world.simulation import WorldConfig

SECTIONS = {"throw": ThrowConfig, "integrator": IntegratorConfig, "sensor": SensorConfig}
"""TOML section -> config dataclass."""


class WorldConfigError(ValueError):
    """A world TOML file with an unknown section or key, or a value of the wrong kind."""


def _build(cls: type, values: dict, where: str):
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise WorldConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise WorldConfigError(f"{where}: {exc}") from exc


def config_from_dict(data: dict, where: str = "world config") -> WorldConfig:
    """A :class:`WorldConfig` from a nested dict shaped like ``configs/world.toml``."""
    unknown = sorted(set(data) - set(SECTIONS) - {"batch_size"})
    if unknown:
        raise WorldConfigError(f"{where}: unknown section(s) {unknown}")
    parts = {name: _build(cls, data.get(name, {}), f"{where} [{name}]") for name, cls in SECTIONS.items()}
    if "batch_size" in data:
        parts["batch_size"] = int(data["batch_size"])
    return WorldConfig(**parts)


def load_world_config(path: str | Path) -> WorldConfig:
    """Read a world TOML file; raises :class:`WorldConfigError` on bad content."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise WorldConfigError(f"{path}: {exc}") from exc
    return config_from_dict(data, str(path))
