"""Typed configuration from TOML tables: one checker for every subsystem's options.

Options are dataclasses (ARCHITECTURE.md); a table is checked key by key against the
dataclass's annotations, and anything wrong raises ValueError naming the key:
``site.toml: places.topk: unknown key (known: …)``,
``hub.consolidation_period_s: expected a number, got 'soon'``.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping


def coerce(value, tp, where: str):
    """``value`` checked against annotation ``tp`` (bool, int, float, str, list[X],
    tuple[X, ...], X | None, Any, a nested options dataclass); returns it converted."""
    origin = typing.get_origin(tp)
    if tp is typing.Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, where)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(errors[0] if errors else f"{where}: unexpected value {value!r}")
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected a boolean, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ValueError(f"{where}: expected a string, got {value!r}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        inner = args[0] if args else typing.Any
        items = [coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return items if origin is list else tuple(items)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        return from_mapping(tp, value, where)
    raise TypeError(f"{where}: unsupported option annotation {tp!r}")  # a programming error


def check_known_keys(data, cls, where: str, skip: tuple[str, ...] = ()) -> dict:
    """The annotations of dataclass ``cls`` for the keys in ``data``; unknown keys raise."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{where}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls) if f.init and f.name not in skip]
    for key in data:
        if key not in known:
            raise ValueError(f"{where}.{key}: unknown key (known: {', '.join(known)})")
    return {key: hints[key] for key in data}


def from_mapping(cls, data, where: str, skip: tuple[str, ...] = ()):
    """An instance of dataclass ``cls`` from a TOML table, every key type-checked.

    Range checks stay in the dataclass's ``__post_init__``; a ValueError from there is
    re-raised with ``where`` in front so that the file and table are named.
    """
    hints = check_known_keys(data, cls, where, skip)
    kwargs = {key: coerce(value, hints[key], f"{where}.{key}") for key, value in data.items()}
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
