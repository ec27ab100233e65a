"""Typed config values at the door: ``--set`` / ``--option`` values checked against a config
dataclass's field types before anything is built or written.

`check_fields(cls, values)` returns the values converted where that is lossless (an int for a
float field, a list for a tuple field, a string for a path) and raises `ConfigValueError` (a
``ValueError``: the CLI prints it as one ``error:`` line and exits 2) for an unknown key or a
value of the wrong type, naming the key, the expected type and the valid keys.

A hand-written checker over ``dataclasses.fields`` + ``typing.get_type_hints`` rather than
pydantic or tyro: the configs are plain dataclasses used by torch modules and the registry, the
types that occur are few (bool, int, float, str, paths, None, Literal, tuples, lists, dicts),
and the one thing needed is a strict check with a precise message, not a second model layer.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any


class ConfigValueError(ValueError):
    """An unknown config key or a value of the wrong type (the message says which)."""


def _type_name(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if hint is type(None):
        return "null"
    if origin is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(hint))
    if origin in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(hint))
    if origin in (tuple, list):
        args = typing.get_args(hint)
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type_name(args[0])}"
        if origin is tuple and args:
            return "list [" + ", ".join(_type_name(a) for a in args) + "]"
        return f"list of {_type_name(args[0])}" if args else "list"
    if origin is dict or hint is dict:
        return "object"
    if hint is Any:
        return "any value"
    if hint is Path:
        return "path"
    return getattr(hint, "__name__", str(hint))


_NO = object()


def _convert(value: Any, hint: Any) -> Any:
    """`value` as `hint` (lossless), or `_NO` when it is not one."""
    if hint is Any:
        return value
    if hint is type(None):
        return None if value is None else _NO
    origin = typing.get_origin(hint)
    if origin is typing.Literal:
        return value if any(value == a and type(value) is type(a)
                            for a in typing.get_args(hint)) else _NO
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            converted = _convert(value, arg)
            if converted is not _NO:
                return converted
        return _NO
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            return _NO
        args = typing.get_args(hint)
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(args) != len(value):
                return _NO
            items = [_convert(v, a) for v, a in zip(value, args, strict=True)]
        else:
            item = args[0] if args else Any
            items = [_convert(v, item) for v in value]
        if any(i is _NO for i in items):
            return _NO
        return tuple(items) if origin is tuple else list(items)
    if origin is dict or hint is dict:
        return value if isinstance(value, dict) else _NO
    if hint is bool:
        return value if isinstance(value, bool) else _NO
    if hint is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _NO
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        return _NO
    if hint is str:
        return value if isinstance(value, str) else _NO
    if hint is Path:
        return Path(value) if isinstance(value, (str, Path)) else _NO
    if isinstance(hint, type):
        return value if isinstance(value, hint) else _NO
    return value  # an annotation this checker does not know: leave it to the class


def field_types(cls: type) -> dict[str, Any]:
    """``{field name: resolved type}`` of the init fields of dataclass `cls`."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls) if f.init}


def check_fields(cls: type, values: Mapping[str, Any], flag: str = "--set",
                 owner: str | None = None) -> dict[str, Any]:
    """`values` checked against dataclass `cls` (module docstring); returns converted values.

    `flag` and `owner` (e.g. ``"predictor dgfnet"``) only shape the message."""
    if not dataclasses.is_dataclass(cls):
        return dict(values)
    types_ = field_types(cls)
    where = f"{owner} ({cls.__name__})" if owner else cls.__name__
    valid = f"valid keys: {', '.join(types_)}" if types_ else "it takes none"
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key not in types_:
            raise ConfigValueError(f"{where}: {flag} {key}: unknown key; {valid}")
        converted = _convert(value, types_[key])
        if converted is _NO:
            raise ConfigValueError(
                f"{where}: {flag} {key}={value!r}: expected {_type_name(types_[key])}, got "
                f"{type(value).__name__}; {valid}")
        out[key] = converted
    return out


def check_count(flag: str, value: int | None, minimum: int = 1) -> int | None:
    """`value` when it is None or an integer >= `minimum`, else a ValueError naming `flag`
    (``--limit -1`` would otherwise drop the last scenario, Python slicing)."""
    if value is not None and (isinstance(value, bool) or not isinstance(value, int)
                              or value < minimum):
        raise ValueError(f"{flag} {value!r}: must be an integer >= {minimum}")
    return value


def first_line(exc: BaseException, fallback: str = "") -> str:
    """The first line of `exc`'s message (`fallback` when it has none): what a one-line
    report of a failure shows."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else fallback
