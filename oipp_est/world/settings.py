"""World configuration from TOML (the packaged ``oipp_est/configs/world.toml``) into the frozen config dataclasses.

Sections ``[throw]``, ``[integrator]`` and ``[sensor]`` map onto
:class:`~oipp_est.world.sampler.ThrowConfig`, :class:`~oipp_est.world.integrate.IntegratorConfig`
and :class:`~oipp_est.world.sensor.SensorConfig`; the top-level ``batch_size`` onto
:class:`~oipp_est.world.simulation.WorldConfig`. Read by the project's one config loader
(:mod:`oipp_est.config`): missing keys keep their defaults; an unknown section or key, or a
value of the wrong type, raises :class:`WorldConfigError` (the loader's
:class:`~oipp_est.config.ConfigError`) naming the file, section and key.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from oipp_est.config import ConfigError, load_config
from oipp_est.config import config_from_dict as _from_dict
from oipp_est.world.integrate import IntegratorConfig
from oipp_est.world.sampler import ThrowConfig
from oipp_est.world.sensor import SensorConfig
from oipp_est.world.simulation import WorldConfig

SECTIONS = {"throw": ThrowConfig, "integrator": IntegratorConfig, "sensor": SensorConfig}
"""TOML section -> config dataclass (the dataclass-typed fields of :class:`WorldConfig`)."""

CONFIG_FILE = "world.toml"
"""Packaged TOML (``oipp_est/configs/``) holding the defaults, as a template for ``--config``."""

WorldConfigError = ConfigError
"""A world TOML file with an unknown section or key, or a value of the wrong kind (the loader's error)."""


def default_config_path() -> Path:
    """Path of the packaged ``world.toml`` (the defaults of :class:`WorldConfig`)."""
    return Path(str(resources.files("oipp_est").joinpath("configs", CONFIG_FILE)))


def config_from_dict(data: dict, where: str = "world config") -> WorldConfig:
    """A :class:`WorldConfig` from a nested dict shaped like ``world.toml`` (``where`` names it in errors)."""
    return _from_dict(WorldConfig, data, where)


def load_world_config(path: str | Path | None = None) -> WorldConfig:
    """Read a world TOML file (default: the packaged one); raises :class:`WorldConfigError` on bad
    content or a file that cannot be read."""
    path = default_config_path() if path is None else Path(path)
    try:
        return load_config(WorldConfig, path)
    except OSError as exc:
        raise WorldConfigError(f"{path}: {exc}", file=str(path)) from exc
