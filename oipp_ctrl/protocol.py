"""Catching protocols and controllers by name: the library's half of ``oipp catch``.

A protocol is a packaged TOML file (``oipp_ctrl/configs/catch_<name>.toml``: ``paper`` or
``quadruped``) or a path to one, with the sections ``[catch]`` (the trial protocol),
``[robot]`` (the base's limits) and one per controller (``[pid]``, ``[p]``, ``[mpc]``,
``[mpc-hedge]``: the hedging MPC starts from ``[mpc]`` and its own section overrides it).
:func:`load_protocol` reads it, :func:`robot_config` and :func:`catch_config` turn it into
the library's frozen configs exactly as the command line does, and :func:`controller_config`
gives a controller's config with the protocol's gains and weights (the controllers themselves are
built by name in :mod:`oipp_ctrl.registry`).

Files are read by the project's config loader (:mod:`oipp_est.config`): :func:`load_protocol`
checks the whole file (every section against its config class, :data:`SECTIONS`, and every
config built once), so an unknown section or key, a value of the wrong type or a value a config
rejects raises :class:`oipp_est.config.ConfigError` naming the file, section and key. The
functions that read a protocol dict check their sections the same way (the file named
``protocol``: such a dict may have been changed in memory).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from oipp_ctrl.catching import CatchConfig
from oipp_ctrl.hedge import HedgeConfig
from oipp_ctrl.mpc import MPCConfig
from oipp_ctrl.pid import PIDConfig, p_controller, paper_pid
from oipp_ctrl.robot import RobotConfig
from oipp_est.config import ConfigError, build, check_sections, check_values, read_toml

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""Folder of the packaged protocol TOML files."""

PROTOCOL_CONTROLLERS = ("pid", "pid-paper", "p", "mpc", "mpc-hedge")
"""Controller names: the PID with the protocol's tuned gains (TOML ``[pid]``), the PID with the
authors' public gains, a plain P (tuned gain from the TOML ``[p]``), the OSQP MPC, and the MPC
that plans over scenarios of the predicted impact (:mod:`oipp_ctrl.hedge`)."""

IN_MEMORY = "protocol"
"""How errors name a protocol dict handed to the functions below (not read from a file here)."""


@dataclass(frozen=True)
class PGainConfig:
    """The ``[p]`` section: the plain P controller (:func:`oipp_ctrl.pid.p_controller`)."""

    gain: float = 20.0
    """Gain on both axes, 1/s."""


SECTIONS = {"catch": CatchConfig, "robot": RobotConfig, "pid": PIDConfig, "p": PGainConfig, "mpc": MPCConfig,
            "mpc-hedge": HedgeConfig}
"""Protocol section -> the config class whose fields are its keys (``[mpc-hedge]`` may also
override ``[mpc]``'s, since :class:`HedgeConfig` extends :class:`MPCConfig`)."""

EXTRA_KEYS = {"catch": {"objects_per_group": int}}
"""Keys of a section beyond its class's fields (name -> type): objects drawn per group (0: all)."""


def load_protocol(name_or_path: str) -> dict:
    """The protocol TOML as a dict (``paper``, ``quadruped`` or a path to a TOML file), checked
    by :func:`check_protocol` (:class:`oipp_est.config.ConfigError` naming the file on bad content)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"catch_{name_or_path}.toml"
    if not path.is_file():
        known = sorted(p.stem.removeprefix("catch_") for p in CONFIG_DIR.glob("catch_*.toml"))
        raise FileNotFoundError(f"protocol config {path} not found (packaged protocols: {', '.join(known)})")
    protocol = read_toml(path)
    check_protocol(protocol, str(path))
    return protocol


def check_protocol(protocol: dict, file: str = IN_MEMORY) -> None:
    """Check a whole protocol: no unknown section or key, every value of its field's type, and
    the robot, the trial protocol and every controller's config built once (their own checks)."""
    check_sections(protocol, SECTIONS, file, EXTRA_KEYS)
    _robot(protocol, file, {})
    _catch(protocol, CatchConfig().plane_height, 0, file, {})
    for name in PROTOCOL_CONTROLLERS:
        controller_config(name, protocol, file)


def _section(protocol: dict, name: str, file: str) -> dict:
    """The checked keyword arguments of one section (empty when the protocol has none)."""
    return check_values(SECTIONS[name], protocol.get(name, {}), file, name, EXTRA_KEYS.get(name))


def _robot(protocol: dict, file: str, overrides: dict) -> RobotConfig:
    rob = _section(protocol, "robot", file)
    rob.update({k: v for k, v in overrides.items() if v is not None})
    rob["accel_limit"] = rob.get("accel_limit") or None
    return build(RobotConfig, rob, file, "robot")


def _catch(protocol: dict, plane_height: float, seed: int, file: str, overrides: dict) -> tuple[CatchConfig, int]:
    cat = _section(protocol, "catch", file)
    cat.update({k: v for k, v in overrides.items() if v is not None})
    per_group = int(cat.pop("objects_per_group", 0))
    if per_group < 0:
        raise ConfigError(f"{file} [catch]: objects_per_group must be >= 0, got {per_group}", file=file,
                          section="catch", key="objects_per_group")
    cat["plane_height"], cat["seed"] = plane_height, seed
    return build(CatchConfig, cat, file, "catch"), per_group


def robot_config(protocol: dict, **overrides) -> RobotConfig:
    """The protocol's ``[robot]`` as a :class:`RobotConfig` (``accel_limit = 0`` means none).

    ``overrides`` (e.g. ``latency=0.05``) replace entries; a None override is ignored.
    """
    return _robot(protocol, IN_MEMORY, overrides)


def catch_config(protocol: dict, plane_height: float, seed: int = 0, **overrides) -> tuple[CatchConfig, int]:
    """The protocol's ``[catch]`` as a :class:`CatchConfig` and its ``objects_per_group`` (0: all)."""
    return _catch(protocol, plane_height, seed, IN_MEMORY, overrides)


def controller_config(name: str, protocol: dict, file: str = IN_MEMORY) -> PIDConfig | MPCConfig:
    """The config of controller ``name`` (:data:`PROTOCOL_CONTROLLERS`) with the protocol's gains and weights."""
    if name == "pid":
        return build(PIDConfig, _section(protocol, "pid", file), file, "pid")
    if name == "pid-paper":
        return paper_pid()
    if name == "p":
        gain = build(PGainConfig, _section(protocol, "p", file), file, "p").gain
        try:
            return p_controller(gain)
        except ValueError as exc:
            raise ConfigError(f"{file} [p]: {exc}", file=file, section="p", key="gain") from exc
    if name == "mpc":
        return build(MPCConfig, _section(protocol, "mpc", file), file, "mpc")
    if name == "mpc-hedge":
        settings = {**_section(protocol, "mpc", file), **_section(protocol, "mpc-hedge", file)}
        return build(HedgeConfig, settings, file, "mpc-hedge")
    raise ValueError(f"no protocol section for controller {name!r}; known: {', '.join(PROTOCOL_CONTROLLERS)}")
