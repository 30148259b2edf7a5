"""Typed configs from TOML: dataclasses in, dataclasses out, every key and type checked.

A config file may set any subset of a dataclass's fields (nested dataclasses are TOML
tables); what it leaves out keeps the dataclass default. An unknown key, or a value of the
wrong type, is a :class:`~asternav.optics.ConfigError` naming the dotted key and the file,
so a typo never silently trains with a default. :func:`to_toml` writes a config back
(every field, resolved), which is what a run folder keeps.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from asternav.optics import ConfigError

__all__ = ["from_dict", "load_toml", "parse_override", "set_dotted", "to_dict", "to_toml"]

T = TypeVar("T")


def _type_name(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is None:
        return getattr(hint, "__name__", str(hint))
    args = ", ".join(_type_name(a) for a in typing.get_args(hint))
    return f"{origin.__name__}[{args}]"


def _coerce(value: Any, hint: Any, key: str) -> Any:
    """``value`` checked against the type ``hint`` (floats also accept integers)."""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {type(value).__name__}")
        return from_dict(hint, value, prefix=f"{key}.")
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for option in typing.get_args(hint):
            try:
                return _coerce(value, option, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: expected {_type_name(hint)}, got {value!r}")
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        (item,) = typing.get_args(hint) or (Any,)
        return [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a table, got {value!r}")
        return dict(value)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: unsupported config type {_type_name(hint)}")


def from_dict(cls: type[T], values: dict[str, Any], *, prefix: str = "") -> T:
    """An instance of the dataclass ``cls`` from ``values``; unknown keys are errors."""
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(prefix + k for k in unknown)}; "
            f"known keys{' in ' + prefix.rstrip('.') if prefix else ''}: {', '.join(names)}"
        )
    # Fields the file leaves out keep the dataclass defaults.
    kwargs = {name: _coerce(values[name], hints[name], prefix + name) for name in values}
    return cls(**kwargs)


def to_dict(config: Any) -> dict[str, Any]:
    """A dataclass as plain dicts and lists (JSON- and TOML-ready)."""
    result: dict[str, Any] = dataclasses.asdict(config)
    return result


def load_toml(cls: type[T], path: str | Path) -> T:
    """Reads the TOML file ``path`` into the dataclass ``cls``."""
    file = Path(path)
    try:
        values = tomllib.loads(file.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{file}: no such config file") from None
    except (OSError, tomllib.TOMLDecodeError) as err:
        raise ConfigError(f"{file}: unreadable TOML: {err}") from err
    try:
        return from_dict(cls, values)
    except ConfigError as err:
        raise ConfigError(f"{file}: {err}") from None


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` with a dotted key and a TOML value (bare words are strings)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"bad override {text!r}: expected KEY=VALUE, e.g. optim.lr=5e-4")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key, value


def set_dotted(values: dict[str, Any], key: str, value: Any) -> None:
    """Sets ``values[a][b][c] = value`` for ``key = "a.b.c"``, creating tables."""
    *tables, last = key.split(".")
    target = values
    for table in tables:
        nested = target.setdefault(table, {})
        if not isinstance(nested, dict):
            raise ConfigError(f"bad override {key}: {table} is not a table")
        target = nested
    target[last] = value


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a valid TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        inner = ", ".join(f"{json.dumps(k)} = {_toml_value(v)}" for k, v in value.items())
        return "{ " + inner + " }" if inner else "{}"
    raise ConfigError(f"cannot write {value!r} to TOML")


def to_toml(values: dict[str, Any], *, header: str = "") -> str:
    """``values`` (nested dicts) as TOML: scalars first, then one table per nested dict.

    Dicts whose values are not all scalars or lists become inline tables only when they
    are empty; ``[data.synth]``-style free-form tables are written as tables.
    """
    lines = [f"# {line}" if line else "#" for line in header.splitlines()]

    def emit(table: dict[str, Any], path: list[str]) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) or not v}
        tables = {k: v for k, v in table.items() if isinstance(v, dict) and v}
        if path and (scalars or not tables):
            lines.append("")
            lines.append("[" + ".".join(path) + "]")
        for key, value in scalars.items():
            lines.append(f"{key} = {_toml_value(value)}")
        for key, value in tables.items():
            emit(value, [*path, key])

    emit(values, [])
    return "\n".join(lines).lstrip("\n") + "\n"
