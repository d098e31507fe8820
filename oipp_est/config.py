"""One loader for the project's TOML configs: a file (or a dict) into a frozen dataclass.

A config class is a dataclass whose fields are the keys of its file. A field whose type is
itself a dataclass is a *section*: a TOML table ``[name]`` read the same way, so a nested config
such as :class:`oipp_est.world.simulation.WorldConfig` maps onto a file of top-level keys and
tables. Missing keys keep their defaults. Every value is checked against its field's type before
the dataclass is built:

- ``float`` takes a number (a TOML integer is stored as a float), ``int`` an integer, ``bool`` a
  boolean, ``str`` a string; a boolean is never a number;
- ``tuple[X, ...]`` takes an array of ``X`` and ``tuple[X, Y]`` one of exactly two, stored as tuples;
- ``X | None`` takes what ``X`` takes (TOML has no null; a dict may hold None);
- any other annotation is passed through unchecked.

Every problem raises :class:`ConfigError`, a :class:`oipp_est.types.DataError` (so the ``oipp``
command line reports it as a one-line user error), whose message names the file, the section
and the key: an unknown section or key (the known ones listed), a value of the wrong type, a value
the dataclass itself rejects (its ``__post_init__``), a missing table, a file that is not valid TOML.
A file that cannot be opened raises the ``OSError`` of :func:`open` (``FileNotFoundError`` ...).

Users: :meth:`oipp_est.ekf.EKFConfig.from_toml`, :func:`oipp_est.world.settings.load_world_config`,
:meth:`oipp_learn.train.TrainConfig.from_toml` and :func:`oipp_ctrl.protocol.load_protocol`
(a file of several independent sections: :func:`check_sections`).
"""

from __future__ import annotations

import dataclasses
import numbers
import tomllib
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from oipp_est.types import DataError

T = TypeVar("T")

TOP = "top level"
"""How messages name the keys outside any table."""


class ConfigError(DataError):
    """A config file (or dict) with an unknown section or key, a value of the wrong type or a
    value its dataclass rejects; the message names the file, the section and the key.

    Attributes ``file``, ``section`` (None: the top level) and ``key`` (None: not one key) say
    the same for code.
    """

    def __init__(self, message: str, *, file: str | None = None, section: str | None = None,
                 key: str | None = None) -> None:
        super().__init__(message)
        self.file, self.section, self.key = file, section, key


def _where(file: str, section: str | None) -> str:
    return f"{file} [{section}]" if section else f"{file} ({TOP})"


def read_toml(path: str | Path) -> dict:
    """The parsed TOML file; invalid TOML raises :class:`ConfigError` naming the file."""
    path = Path(path)
    with path.open("rb") as fh:
        try:
            return tomllib.load(fh)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})", file=str(path)) from exc


# -- value types ---------------------------------------------------------------------------------
class _Mismatch(Exception):
    """A value that does not fit a type; ``args[0]`` says what was expected."""


def _describe(hint: Any) -> str:
    if hint is float:
        return "a number"
    if hint is int:
        return "an integer"
    if hint is bool:
        return "a boolean (true / false)"
    if hint is str:
        return "a string"
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in args if a is not type(None))
    if origin in (tuple, list):
        if origin is list or (len(args) == 2 and args[1] is Ellipsis) or not args:
            inner = _describe(args[0]) if args else "values"
            return f"an array of {inner.removeprefix('a ').removeprefix('an ')}s"
        if len(set(args)) == 1:
            return f"an array of {len(args)} {_describe(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"an array of {len(args)} values ({', '.join(_describe(a) for a in args)})"
    return getattr(hint, "__name__", str(hint))


def _coerce(value: Any, hint: Any) -> Any:
    """``value`` as a value of type ``hint`` (see the module docstring); raises :class:`_Mismatch`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arm in args:
            if arm is type(None):
                continue
            try:
                return _coerce(value, arm)
            except _Mismatch:
                pass
        raise _Mismatch(_describe(hint))
    if hint is float:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch(_describe(hint))
    if hint is int:
        if isinstance(value, numbers.Integral) and not isinstance(value, bool):
            return int(value)
        raise _Mismatch(_describe(hint))
    if hint is bool or hint is str:
        if isinstance(value, hint):
            return value
        raise _Mismatch(_describe(hint))
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            raise _Mismatch(_describe(hint))
        if origin is list or not args or (len(args) == 2 and args[1] is Ellipsis):
            elements = [args[0] if args else Any] * len(value)
        elif len(value) != len(args):
            raise _Mismatch(_describe(hint))
        else:
            elements = list(args)
        items = []
        for i, (item, arm) in enumerate(zip(value, elements, strict=True)):
            try:
                items.append(item if arm is Any else _coerce(item, arm))
            except _Mismatch as exc:
                raise _Mismatch(f"{_describe(hint)} (element {i}: {exc.args[0]}, got {item!r})") from None
        return origin(items)
    return value


def _is_section(hint: Any) -> bool:
    return isinstance(hint, type) and dataclasses.is_dataclass(hint)


def _hints(cls: type) -> dict[str, Any]:
    """Field name -> resolved type of the init fields of dataclass ``cls``."""
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"{cls!r} is not a dataclass")
    resolved = typing.get_type_hints(cls)
    return {f.name: resolved.get(f.name, Any) for f in dataclasses.fields(cls) if f.init}


# -- one table -----------------------------------------------------------------------------------
def check_values(cls: type, values: Mapping, file: str = "config", section: str | None = None,
                 extra: Mapping[str, Any] | None = None) -> dict:
    """The keyword arguments of ``cls`` given by ``values``, checked and converted.

    Parameters
    ----------
    cls : dataclass type
        The config class; its dataclass-typed fields are sections (built here, recursively).
    values : mapping
        One table of a TOML file (or an equivalent dict).
    file : str
        How messages name the source (a path, or e.g. ``"protocol"`` for a dict).
    section : str or None
        The table's name in messages (None: the file's top level).
    extra : mapping, optional
        Further keys the table may hold (name -> type), checked the same way and returned too.

    Raises
    ------
    ConfigError
        An unknown key or section (all of them named, the known ones listed) or a wrong type.
    """
    if not isinstance(values, Mapping):
        raise ConfigError(f"{_where(file, section)}: expected a table of keys, got {type(values).__name__}",
                          file=file, section=section)
    hints = {**_hints(cls), **(extra or {})}
    unknown = sorted((k for k in values if k not in hints), key=str)
    if unknown:
        tables = [k for k in unknown if isinstance(values[k], Mapping)]
        keys = [k for k in unknown if k not in tables]
        sections = sorted(k for k, h in hints.items() if _is_section(h))
        plain = sorted(k for k, h in hints.items() if not _is_section(h))
        if tables:
            prefix = f"{section}." if section else ""
            known = f"known sections: {[prefix + s for s in sections]}" if sections else "known sections: none"
            names = [f"{prefix}{t}" for t in tables]
            raise ConfigError(f"{file}: unknown section(s) {names}; {known} "
                              f"(known keys {f'of [{section}]' if section else 'at the top level'}: {plain})",
                              file=file, section=f"{prefix}{tables[0]}", key=None)
        raise ConfigError(f"{_where(file, section)}: unknown key(s) {keys}; known: {plain}"
                          + (f" (sections: {sections})" if sections else ""), file=file, section=section, key=keys[0])
    out = {}
    for key, value in values.items():
        hint = hints[key]
        if _is_section(hint):
            out[key] = config_from_dict(hint, value, file, f"{section}.{key}" if section else key)
            continue
        try:
            out[key] = _coerce(value, hint)
        except _Mismatch as exc:
            raise ConfigError(f"{_where(file, section)} {key}: expected {exc.args[0]}, got "
                              f"{type(value).__name__} {value!r}", file=file, section=section, key=key) from None
    return out


def config_from_dict(cls: type[T], values: Mapping, file: str = "config", section: str | None = None) -> T:
    """``cls`` built from one table ``values`` (:func:`check_values`); a value the dataclass rejects
    raises :class:`ConfigError` with the dataclass's own message."""
    kwargs = check_values(cls, values, file, section)
    return build(cls, kwargs, file, section)


def build(cls: type[T], kwargs: Mapping, file: str = "config", section: str | None = None) -> T:
    """``cls(**kwargs)`` with the ``ValueError`` / ``TypeError`` of its checks as :class:`ConfigError`."""
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{_where(file, section)}: {exc}", file=file, section=section) from exc


def load_config(cls: type[T], path: str | Path, section: str | None = None, what: str = "table") -> T:
    """Read a TOML file into ``cls``: its top level, or only its table ``[section]`` when given.

    ``what`` names such a table in the message when it is missing (e.g. ``"preset table"``).
    """
    data = read_toml(path)
    file = str(path)
    if section is not None:
        table = data.get(section)
        if not isinstance(table, Mapping):
            tables = sorted(k for k, v in data.items() if isinstance(v, Mapping))
            raise ConfigError(f"{file}: no {what} [{section}]; tables: {tables}", file=file, section=section)
        data = table
    return config_from_dict(cls, data, file, section)


# -- several independent sections ----------------------------------------------------------------
def check_sections(data: Mapping, sections: Mapping[str, type], file: str = "config",
                   extra: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, dict]:
    """Check a file made of independent tables, each read by its own class (no top-level keys).

    Parameters
    ----------
    data : mapping
        The parsed file.
    sections : mapping
        Table name -> config class (every table is optional).
    file : str
        How messages name the source.
    extra : mapping, optional
        Table name -> further keys that table may hold (name -> type).

    Returns
    -------
    dict
        Table name -> its checked keyword arguments (:func:`check_values`), for the tables present.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{file}: expected a table of sections, got {type(data).__name__}", file=file)
    unknown = sorted((k for k in data if k not in sections), key=str)
    if unknown:
        kind = "section(s)" if any(isinstance(data[k], Mapping) for k in unknown) else "top-level key(s)"
        raise ConfigError(f"{file}: unknown {kind} {unknown}; known sections: {sorted(sections)}",
                          file=file, section=unknown[0] if kind == "section(s)" else None,
                          key=None if kind == "section(s)" else unknown[0])
    return {name: check_values(sections[name], data[name], file, name, (extra or {}).get(name))
            for name in data}
