"""Catching protocols and controllers by name: the library's half of ``oipp catch``.

A protocol is a packaged TOML file (``oipp_ctrl/configs/catch_<name>.toml``: ``paper`` or
``quadruped``) or a path to one, with the sections ``[catch]`` (the trial protocol),
``[robot]`` (the base's limits) and one per controller (``[pid]``, ``[p]``, ``[mpc]``,
``[mpc-hedge]``: the hedging MPC starts from ``[mpc]`` and its own section overrides it).
:func:`load_protocol` reads it, :func:`robot_config` and :func:`catch_config` turn it into
the library's frozen configs exactly as the command line does, and :func:`make_controller`
builds a controller by name with the protocol's gains and weights.
"""

from __future__ import annotations

import tomllib
from dataclasses import fields
from pathlib import Path

from oipp_ctrl.catching import CatchConfig
from oipp_ctrl.hedge import HedgeConfig, HedgeController
from oipp_ctrl.interface import Controller
from oipp_ctrl.mpc import MPCConfig, MPCController
from oipp_ctrl.pid import PIDConfig, PIDController, p_controller, paper_pid
from oipp_ctrl.robot import RobotConfig

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""Folder of the packaged protocol TOML files."""

CONTROLLERS = ("pid", "pid-paper", "p", "mpc", "mpc-hedge")
"""Controller names: the PID with the protocol's tuned gains (TOML ``[pid]``), the PID with the
authors' public gains, a plain P (tuned gain from the TOML ``[p]``), the OSQP MPC, and the MPC
that plans over scenarios of the predicted impact (:mod:`oipp_ctrl.hedge`)."""


def load_protocol(name_or_path: str) -> dict:
    """The protocol TOML as a dict (``paper``, ``quadruped`` or a path to a TOML file)."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"catch_{name_or_path}.toml"
    if not path.is_file():
        known = sorted(p.stem.removeprefix("catch_") for p in CONFIG_DIR.glob("catch_*.toml"))
        raise FileNotFoundError(f"protocol config {path} not found (packaged protocols: {', '.join(known)})")
    with path.open("rb") as fh:
        return tomllib.load(fh)


def _known(section: dict, cls, where: str, extra: tuple[str, ...] = ()) -> dict:
    names = {f.name for f in fields(cls)} | set(extra)
    unknown = sorted(set(section) - names)
    if unknown:
        raise ValueError(f"protocol [{where}]: unknown key(s) {unknown}; known: {sorted(names)}")
    return dict(section)


def robot_config(protocol: dict, **overrides) -> RobotConfig:
    """The protocol's ``[robot]`` as a :class:`RobotConfig` (``accel_limit = 0`` means none).

    ``overrides`` (e.g. ``latency=0.05``) replace entries; a None override is ignored.
    """
    rob = _known(protocol.get("robot", {}), RobotConfig, "robot")
    rob.update({k: v for k, v in overrides.items() if v is not None})
    rob["accel_limit"] = rob.get("accel_limit") or None
    return RobotConfig(**rob)


def catch_config(protocol: dict, plane_height: float, seed: int = 0, **overrides) -> tuple[CatchConfig, int]:
    """The protocol's ``[catch]`` as a :class:`CatchConfig` and its ``objects_per_group`` (0: all)."""
    cat = _known(protocol.get("catch", {}), CatchConfig, "catch", ("objects_per_group",))
    cat.update({k: v for k, v in overrides.items() if v is not None})
    per_group = int(cat.pop("objects_per_group", 0))
    if per_group < 0:
        raise ValueError(f"protocol [catch]: objects_per_group must be >= 0, got {per_group}")
    cat["plane_height"], cat["seed"] = plane_height, seed
    return CatchConfig(**cat), per_group


def make_controller(name: str, robot: RobotConfig, protocol: dict) -> Controller:
    """A fresh controller by name (module level so worker processes can build it)."""
    if name == "pid":
        pid = _known(protocol.get("pid", {}), PIDConfig, "pid")
        return PIDController(PIDConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in pid.items()}),
                             robot, "pid")
    if name == "pid-paper":
        return PIDController(paper_pid(), robot, "pid-paper")
    if name == "p":
        return PIDController(p_controller(protocol.get("p", {}).get("gain", 20.0)), robot, "p")
    if name == "mpc":
        return MPCController(MPCConfig(**_known(protocol.get("mpc", {}), MPCConfig, "mpc")), robot, "mpc")
    if name == "mpc-hedge":
        settings = {**_known(protocol.get("mpc", {}), MPCConfig, "mpc"),
                    **_known(protocol.get("mpc-hedge", {}), HedgeConfig, "mpc-hedge")}
        return HedgeController(HedgeConfig(**settings), robot, "mpc-hedge")
    raise ValueError(f"unknown controller {name!r}; choose from {', '.join(CONTROLLERS)}")
