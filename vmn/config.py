"""Typed configuration sections: TOML tables -> dataclasses, with clear errors.

Each package keeps its hyperparameters in a dataclass of its own (its defaults are
the CPU preset); a TOML table fills it through ``from_dict``, which refuses keys
the dataclass does not have instead of silently ignoring a typo.
"""
from __future__ import annotations

import dataclasses
import typing
from typing import Any, TypeVar

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration that names an unknown key or gives a value of the wrong type."""


def from_dict(cls: type[T], data: dict[str, Any] | None, section: str) -> T:
    """Build the dataclass ``cls`` from ``data``; ``section`` names the table in errors."""
    data = dict(data or {})
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"[{section}] unknown key {unknown[0]!r}; known keys: {', '.join(sorted(fields))}")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        expected = hints[name]
        if dataclasses.is_dataclass(expected):
            values[name] = from_dict(expected, value, f"{section}.{name}")
        else:
            values[name] = _coerce(value, expected, f"{section}.{name}")
    return cls(**values)


def to_dict(instance) -> dict[str, Any]:
    return dataclasses.asdict(instance)


def _coerce(value, expected, where: str):
    origin = typing.get_origin(expected)
    if expected is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if expected in (int, str, bool):
        if type(value) is not expected:
            raise ConfigError(f"{where}: expected {expected.__name__}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(expected)
        if origin is tuple and args and args[-1] is not Ellipsis and len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        item_types = [args[0]] * len(value) if (origin is list or args[-1:] == (Ellipsis,)) else args
        items = [_coerce(v, t, f"{where}[{i}]") for i, (v, t) in enumerate(zip(value, item_types))]
        return origin(items)
    return value
