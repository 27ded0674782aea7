"""Typed configuration sections: TOML tables -> dataclasses, with clear errors.

Each package keeps its hyperparameters in a dataclass of its own (its defaults are
the CPU preset); a TOML table fills it through ``from_dict``, which refuses keys
the dataclass does not have instead of silently ignoring a typo.
"""
from __future__ import annotations

import dataclasses
import types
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
        values[name] = _coerce(value, hints[name], f"{section}.{name}")
    return cls(**values)


def to_dict(instance) -> dict[str, Any]:
    return dataclasses.asdict(instance)


def _coerce(value, expected, where: str):
    """``value`` checked against the type hint ``expected`` (and converted where TOML and the
    hint differ: an int for a float, a list for a tuple); a ConfigError naming ``where`` and
    what it allows otherwise. Hints it does not know (``Any``) let the value through."""
    origin = typing.get_origin(expected)
    if dataclasses.is_dataclass(expected):   # a sub-table; None (from JSON) leaves its defaults
        if value is not None and not isinstance(value, dict):
            raise ConfigError(f"{where}: expected {_describe(expected)}, got {value!r}")
        return from_dict(expected, value, where)
    if expected is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ConfigError(f"{where}: expected float, got {value!r}")
        return float(value)
    if expected in (int, str, bool):
        if type(value) is not expected:
            raise ConfigError(f"{where}: expected {expected.__name__}, got {value!r}")
        return value
    if expected is type(None):
        if value is not None:
            raise ConfigError(f"{where}: expected None, got {value!r}")
        return value
    if origin is typing.Literal:
        choices = typing.get_args(expected)
        if not any(type(value) is type(choice) and value == choice for choice in choices):
            raise ConfigError(f"{where}: expected {_describe(expected)}, got {value!r}")
        return value
    if origin in (typing.Union, types.UnionType):   # Optional[X] is Union[X, None]
        arms = typing.get_args(expected)
        if value is None and type(None) in arms:
            return None
        for arm in arms:
            try:
                return _coerce(value, arm, where)
            except ConfigError:
                continue
        raise ConfigError(f"{where}: expected {_describe(expected)}, got {value!r}")
    if expected is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected {_describe(expected)}, got {value!r}")
        args = typing.get_args(expected)
        if not args:
            return value
        return {_coerce(k, args[0], f"{where} key {k!r}"): _coerce(v, args[1], f"{where}.{k}")
                for k, v in value.items()}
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


def _describe(expected) -> str:
    """What the type hint ``expected`` allows, in the words of a config error."""
    origin = typing.get_origin(expected)
    if dataclasses.is_dataclass(expected) or expected is dict or origin is dict:
        return "a table"
    if expected is type(None):
        return "None"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(choice) for choice in typing.get_args(expected))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(arm) for arm in typing.get_args(expected))
    if origin in (tuple, list):
        args = typing.get_args(expected)
        if not args:
            return "a list"
        if origin is tuple and args[-1] is not Ellipsis:
            return f"a list of {len(args)} values ({', '.join(_describe(arm) for arm in args)})"
        return f"a list of {_describe(args[0])}"
    return getattr(expected, "__name__", str(expected))
