"""Construction-time type checks of config dataclasses: each field against its annotation.

Hydra validates the fields it can type (OmegaConf checks ``int``, ``float``, ``bool`` and
``str``), but a config built in Python, or a field the schema leaves ``Any`` (a value or a
list, a tuple of numbers), reaches the study as it was given, and a string or a float
where an integer belongs used to fail only at the first step, as a raw ``TypeError``.
:func:`check_field_types`, called first in the studies' and settings' ``__post_init__``,
refuses it at construction with a :class:`~torchvertex.errors.ConfigError` naming the key.
"""

from __future__ import annotations

import dataclasses
import numbers
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any, Union

from .errors import ConfigError


def check_field_types(config: Any, where: str) -> None:
    """Refuse a field of the dataclass instance ``config`` whose value has the wrong type.

    Each field's value is checked against its annotation, as a construction-time
    ``__post_init__`` check: ``int`` takes integers (never a bool or a float, so a size
    ``3.5`` or ``"4"`` is refused), ``float`` takes any real number but a bool, ``bool``
    and ``str`` take only themselves, ``X | None`` also takes None, a union any of its
    arms, ``tuple[X, ...]`` (or a sequence) a list or tuple of ``X``, ``dict[str, X]`` a
    mapping, a dataclass type an instance of it (checked in turn); ``Any`` and other types
    take anything. A list stands for a tuple because Hydra hands sequences over as lists
    (the studies turn them into tuples).

    Raises:
        ConfigError: naming ``where.<field>``, the expected type and the value given.
    """
    hints = _hints(type(config))
    for f in dataclasses.fields(config):
        if f.init:
            _check_type(hints[f.name], getattr(config, f.name), f"{where}.{f.name}")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints(cls)``, once per class (they evaluate string annotations)."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _type_ok(tp: Any, value: Any) -> bool:
    """Whether ``value`` has the type the annotation ``tp`` names (rules: :func:`check_field_types`)."""
    if tp is Any:
        return True
    if tp is type(None):
        return value is None
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if tp is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    if tp is str:
        return isinstance(value, str)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return isinstance(value, tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        return any(_type_ok(a, value) for a in args)
    if origin in (tuple, list, Sequence, typing.Sequence):
        if not isinstance(value, (list, tuple)):
            return False
        if origin is tuple and args and Ellipsis not in args:
            return len(value) == len(args) and all(_type_ok(a, v) for a, v in zip(args, value))
        return not args or all(_type_ok(args[0], v) for v in value)
    if origin in (dict, Mapping, typing.Mapping):
        return isinstance(value, Mapping) and (len(args) < 2 or all(_type_ok(args[1], v) for v in value.values()))
    return not isinstance(tp, type) or isinstance(value, tp)


def _type_name(tp: Any) -> str:
    """A reader's name of the annotation ``tp`` (``an integer``, ``a number or None``, ...)."""
    names = {int: "an integer", float: "a number", bool: "true or false", str: "a string", type(None): "None"}
    if tp in names:
        return names[tp]
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        return " or ".join(_type_name(a) for a in args)
    if origin in (tuple, list, Sequence, typing.Sequence):
        return f"a list of {_type_name(args[0]).removeprefix('an ').removeprefix('a ')}s" if args else "a list"
    if origin in (dict, Mapping, typing.Mapping):
        return "a mapping"
    return f"a {getattr(tp, '__qualname__', tp)}"


def _check_type(tp: Any, value: Any, where: str) -> None:
    """Raise a ConfigError naming ``where`` unless ``value`` fits ``tp``; recurse into dataclasses."""
    if not _type_ok(tp, value):
        raise ConfigError(f"{where} must be {_type_name(tp)}, got {value!r} ({type(value).__name__})")
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        check_field_types(value, where)


__all__ = ["check_field_types"]
