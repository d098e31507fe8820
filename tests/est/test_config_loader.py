"""The one config loader: every kind of config file (EKF, world, training, catching protocol) is read by
it, bad content raises its typed error naming file, section and key, and every shipped TOML loads."""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from oipp_est.config import ConfigError, check_sections, config_from_dict, load_config
from oipp_est.ekf import EKFConfig
from oipp_est.types import DataError
from oipp_est.world.settings import WorldConfigError, default_config_path, load_world_config
from oipp_est.world.simulation import WorldConfig

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("oipp_est", "oipp_learn", "oipp_ctrl")


def _ekf(path):
    return EKFConfig.from_toml(path, preset="real")


def _train(path):
    from oipp_learn.train import TrainConfig

    return TrainConfig.from_toml(path)


def _protocol(path):
    from oipp_ctrl.protocol import load_protocol

    return load_protocol(str(path))


LOADERS = {"ekf": _ekf, "world": load_world_config, "train": _train, "protocol": _protocol}
"""Config kind -> the loader the library reads such a file with."""

BAD = {
    # kind: [(case, toml text, section named (None: the top level), key named (None: a section))]
    "ekf": [
        ("unknown section", "[real]\npos_std = 0.002\n[real.extra]\nx = 1\n", "real.extra", None),
        ("unknown key", "[real]\npos_sdt = 0.01\n", "real", "pos_sdt"),
        ("wrong type", "[real]\nmax_rejects = 2.5\n", "real", "max_rejects"),
    ],
    "world": [
        ("unknown section", "batch_size = 10\n[wind]\nspeed = 1.0\n", "wind", None),
        ("unknown key", "[sensor]\nnoise = 0.1\n", "sensor", "noise"),
        ("wrong type", "[throw]\nrelease_height = 1.5\n", "throw", "release_height"),
    ],
    "train": [
        ("unknown section", "batch_size = 8\n[model]\nhidden = 64\n", "model", None),
        ("unknown key", "batch_size = 8\nlearning_rate = 1.0\n", None, "learning_rate"),
        ("wrong type", 'batch_size = "64"\n', None, "batch_size"),
    ],
    "protocol": [
        ("unknown section", "[robots]\nmax_speed = 2.0\n", "robots", None),
        ("unknown key", "[mpc]\nfine_stage = 8\n", "mpc", "fine_stage"),
        ("wrong type", "[catch]\nradii = 0.1\n", "catch", "radii"),
    ],
}
CASES = [(kind, *case) for kind, cases in BAD.items() for case in cases]


@pytest.mark.parametrize(("kind", "case", "text", "section", "key"), CASES,
                         ids=[f"{c[0]}-{c[1].replace(' ', '_')}" for c in CASES])
def test_bad_content_raises_the_typed_error_naming_file_section_and_key(tmp_path, kind, case, text, section, key):
    path = tmp_path / f"bad_{kind}.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        LOADERS[kind](path)
    exc, message = info.value, str(info.value)
    assert isinstance(exc, DataError) and not isinstance(exc, TypeError)
    assert str(path) in message and exc.file == str(path)
    assert exc.section == section
    if key is None:  # an unknown section: named, with the known ones
        assert repr(section) in message and "known sections" in message
    else:
        assert key in message and exc.key == key
        assert (f"[{section}]" if section else "top level") in message
    if case == "unknown key":
        assert "known:" in message  # the known keys are listed
    if case == "wrong type":
        assert "expected" in message


def test_world_config_error_is_the_loader_error():
    assert WorldConfigError is ConfigError and issubclass(ConfigError, DataError)


def test_invalid_toml_and_rejected_values_name_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("batch_size = \n")
    with pytest.raises(ConfigError, match="broken.toml: not valid TOML"):
        _train(path)
    path.write_text("batch_size = 0\n")  # the dataclass's own check
    with pytest.raises(ConfigError, match=r"broken.toml \(top level\): TrainConfig.batch_size must be >= 1"):
        _train(path)
    path.write_text("[sensor]\nglitch_prob = 2.0\n")
    with pytest.raises(ConfigError, match=r"broken.toml \[sensor\]: SensorConfig.glitch_prob"):
        load_world_config(path)
    with pytest.raises(ConfigError, match=r"no preset table \[moon\]; tables: \['real', 'sim'\]"):
        EKFConfig.preset("moon")


# -- the loader itself -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Inner:
    gain: float = 1.0
    pair: tuple[float, float] = (0.0, 1.0)
    limit: float | None = None


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    count: int = 1
    flag: bool = False
    sizes: tuple[float, ...] = ()
    inner: Inner = field(default_factory=Inner)


def test_values_are_checked_and_converted_by_field_type():
    cfg = config_from_dict(Outer, {"count": 3, "sizes": [1, 2.5], "inner": {"gain": 2, "pair": [1, 2], "limit": 4}})
    assert cfg == Outer("x", 3, False, (1.0, 2.5), Inner(2.0, (1.0, 2.0), 4.0))
    assert type(cfg.inner.gain) is float and type(cfg.sizes) is tuple
    assert config_from_dict(Outer, {}) == Outer()
    for values, key in [({"count": True}, "count"), ({"flag": 1}, "flag"), ({"name": 3}, "name"),
                        ({"sizes": [1, "a"]}, "sizes"), ({"inner": {"pair": [1, 2, 3]}}, "pair"),
                        ({"inner": {"limit": "none"}}, "limit"), ({"count": 2.0}, "count")]:
        with pytest.raises(ConfigError, match=f"f.toml .*{key}: expected") as info:
            config_from_dict(Outer, values, "f.toml")
        assert info.value.key == key
    with pytest.raises(ConfigError, match=r"f.toml \[inner\]: expected a table"):
        config_from_dict(Outer, {"inner": 3}, "f.toml")


def test_unknown_keys_are_all_named_with_the_known_ones():
    with pytest.raises(ConfigError) as info:
        config_from_dict(Outer, {"inner": {"gian": 1.0, "pare": [0, 1]}}, "f.toml")
    assert str(info.value).startswith(
        "f.toml [inner]: unknown key(s) ['gian', 'pare']; known: ['gain', 'limit', 'pair']")
    with pytest.raises(ConfigError, match=r"unknown section\(s\) \['inner.deep'\]; known sections: none"):
        config_from_dict(Outer, {"inner": {"deep": {}}}, "f.toml")


def test_a_file_of_independent_sections(tmp_path):
    checked = check_sections({"a": {"gain": 3}, "b": {"count": 2, "extra": 1}}, {"a": Inner, "b": Outer}, "p.toml",
                             {"b": {"extra": int}})
    assert checked == {"a": {"gain": 3.0}, "b": {"count": 2, "extra": 1}}
    with pytest.raises(ConfigError, match=r"p.toml: unknown section\(s\) \['c'\]; known sections: \['a', 'b'\]"):
        check_sections({"c": {}}, {"a": Inner, "b": Outer}, "p.toml")
    with pytest.raises(ConfigError, match=r"p.toml: unknown top-level key\(s\) \['gain'\]"):
        check_sections({"gain": 1.0}, {"a": Inner}, "p.toml")
    path = tmp_path / "one.toml"
    path.write_text("[a]\ngain = 5\n[b]\ncount = 1\n")
    assert load_config(Inner, path, section="a") == Inner(gain=5.0)


# -- the catching protocol -------------------------------------------------------------------------
def test_protocol_typos_are_the_typed_error_not_a_type_error(tmp_path):
    from oipp_ctrl.protocol import load_protocol, robot_config
    from oipp_ctrl.registry import make_controller

    good = load_protocol("quadruped")
    robot = robot_config(good)
    for section, change in [("mpc", {"fine_stages": "8"}), ("mpc", {"fine_stage": 8}), ("p", {"gian": 4.0}),
                            ("pid", {"kp": [4.0]}), ("mpc-hedge", {"huber": 0.1})]:
        bad = copy.deepcopy(good)
        bad[section].update(change)
        name = {"p": "p", "pid": "pid", "mpc": "mpc", "mpc-hedge": "mpc-hedge"}[section]
        with pytest.raises(ConfigError, match=rf"protocol \[{section}\]") as info:
            make_controller(name, robot, bad)
        assert not isinstance(info.value, TypeError)
    text = (ROOT / "oipp_ctrl" / "configs" / "catch_quadruped.toml").read_text()
    path = tmp_path / "typo.toml"
    path.write_text(text.replace("coarse_ticks = 5", "coarse_tick = 5"))
    with pytest.raises(ConfigError, match=rf"{path} \[mpc\]: unknown key\(s\) \['coarse_tick'\]"):
        load_protocol(str(path))
    path.write_text(text.replace("latency = 0.03", "latency = -0.03"))  # a value the config rejects
    with pytest.raises(ConfigError, match=rf"{path} \[robot\]: RobotConfig.latency must be >= 0"):
        load_protocol(str(path))


# -- every shipped TOML ----------------------------------------------------------------------------
def shipped_tomls() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.toml"))


def _raw(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def test_every_shipped_toml_is_packaged_and_known():
    names = {p.relative_to(ROOT).as_posix() for p in shipped_tomls()}
    assert names == {"oipp_est/configs/ekf.toml", "oipp_est/configs/world.toml", "oipp_learn/configs/train_cpu.toml",
                     "oipp_learn/configs/train_paper.toml", "oipp_ctrl/configs/catch_paper.toml",
                     "oipp_ctrl/configs/catch_quadruped.toml", "oipp_ctrl/configs/sweeps/tune_ekf.toml",
                     "oipp_ctrl/configs/sweeps/tune_pid.toml", "oipp_ctrl/configs/sweeps/mpc_horizon.toml"}
    assert not list(ROOT.glob("configs/*.toml"))  # no config outside the packages
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    for path in shipped_tomls():
        pkg, rel = path.relative_to(ROOT).parts[0], path.relative_to(ROOT / path.relative_to(ROOT).parts[0])
        assert any(rel.match(pattern) for pattern in package_data.get(pkg, ())), f"{path} not in package-data"
    assert default_config_path() == ROOT / "oipp_est" / "configs" / "world.toml"


def test_shipped_ekf_and_world_tomls_load_with_their_values():
    raw = _raw(ROOT / "oipp_est" / "configs" / "ekf.toml")
    for preset in ("real", "sim"):
        cfg = EKFConfig.preset(preset)
        assert cfg == EKFConfig(**raw[preset]) and repr(cfg) == repr(EKFConfig(**raw[preset]))
    assert EKFConfig.preset("real") == EKFConfig()
    assert load_world_config() == WorldConfig() == load_world_config(ROOT / "oipp_est" / "configs" / "world.toml")


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_shipped_train_tomls_load_with_their_values(name):
    from oipp_learn.train import CONFIG_DIR, TrainConfig

    raw = _raw(CONFIG_DIR / f"train_{name}.toml")
    cfg = TrainConfig.named(name)
    assert cfg == TrainConfig(**raw)
    assert all(getattr(cfg, k) == v for k, v in raw.items())


@pytest.mark.parametrize("name", ["paper", "quadruped"])
def test_shipped_protocols_load_into_the_library_configs_as_before(name):
    from oipp_ctrl.catching import CatchConfig
    from oipp_ctrl.hedge import HedgeConfig
    from oipp_ctrl.mpc import MPCConfig
    from oipp_ctrl.pid import PIDConfig, p_controller
    from oipp_ctrl.protocol import CONFIG_DIR, catch_config, controller_config, load_protocol, robot_config
    from oipp_ctrl.robot import RobotConfig

    raw = _raw(CONFIG_DIR / f"catch_{name}.toml")
    protocol = load_protocol(name)
    assert protocol == raw  # the public return value: the file as a dict
    assert robot_config(protocol) == RobotConfig(**{**raw["robot"], "accel_limit": raw["robot"]["accel_limit"] or None})
    cat = {k: v for k, v in raw["catch"].items() if k != "objects_per_group"}
    assert catch_config(protocol, 0.63, 4) == (CatchConfig(**cat, plane_height=0.63, seed=4),
                                                raw["catch"]["objects_per_group"])
    assert controller_config("pid", protocol) == PIDConfig(**{k: tuple(v) for k, v in raw["pid"].items()})
    assert controller_config("p", protocol) == p_controller(raw["p"]["gain"])
    assert controller_config("mpc", protocol) == MPCConfig(**raw["mpc"])
    assert controller_config("mpc-hedge", protocol) == HedgeConfig(**raw["mpc"], **raw["mpc-hedge"])
