"""Typed configuration of the Hydra app: schemas derived from the studies' ``Config`` dataclasses.

Every study module (:mod:`torchvertex.studies`) declares a frozen dataclass ``Config``.
The app validates what Hydra composes against a *schema* made from it:
:func:`schema_of` copies the dataclass into a mutable one with OmegaConf-compatible
field types (tuples become lists, nested frozen dataclasses become nested schemas, types
OmegaConf cannot check become ``Any``), and :func:`register_configs` stores each schema in
Hydra's ConfigStore as ``experiment/<name>_schema``, which ``conf/experiment/<name>.yaml``
lists first in its defaults. A misspelt key or a value of the wrong type is then a Hydra
error that names the key (``Key 'Tt' not in 'BuddingSchema'``,
``Value 'abc' could not be converted to Float ... full_key: experiment.f``).

The config groups ``tissue``, ``dynamics``, ``topology`` and ``device`` are overlays
packaged inside the experiment node (``experiment.tissue``, ``experiment.dynamics``, ...):
an option sets only what it changes, the study's own defaults fill the rest, and a study
whose ``Config`` has no such field rejects the group by name.

:func:`build_config` turns the composed node back into the study's frozen ``Config``
(lists into tuples, nested nodes into nested dataclasses), so the study's own
``__post_init__`` checks run too.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import MISSING, dataclass, field
from typing import Any, Optional, Union

from .errors import ConfigError
from .settings import PinchConfig, SheetConfig, TopologyConfig, torch_dtype

#: Field types OmegaConf validates itself.
_PRIMITIVES = (int, float, bool, str)

_SCHEMAS: dict[type, type] = {}


def _schema_type(tp: Any) -> Any:
    """The OmegaConf-compatible annotation standing for the Python annotation ``tp``."""
    if tp in _PRIMITIVES or tp is Any:
        return tp
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return schema_of(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1 and len(args) == 2:
            inner = _schema_type(rest[0])
            return Any if inner is Any else Optional[inner]  # noqa: UP045 (OmegaConf reads typing.Optional)
        return Any
    if origin in (tuple, list, Sequence, typing.Sequence):
        items = [a for a in args if a is not Ellipsis]
        item = _schema_type(items[0]) if len(set(items)) == 1 else Any
        return list[item] if item in _PRIMITIVES else list[Any] if item is Any else typing.List[item]  # noqa: UP006
    if origin in (dict, Mapping, typing.Mapping) and args and args[0] is str:
        return dict[str, _schema_type(args[1])]
    return Any


def _schema_default(value: Any) -> Any:
    """A schema field default for a study default ``value`` (dataclass defaults become factories)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return field(default_factory=lambda: _schema_instance(value))
    if isinstance(value, (tuple, list)):
        items = [_plain(v) for v in value]
        return field(default_factory=lambda: list(items))
    if isinstance(value, dict):
        items = {k: _plain(v) for k, v in value.items()}
        return field(default_factory=lambda: dict(items))
    return value


def _schema_instance(value: Any) -> Any:
    """The schema instance holding the values of the dataclass instance ``value``."""
    data = {}
    for f in dataclasses.fields(value):
        if f.init:
            v = getattr(value, f.name)
            data[f.name] = _schema_instance(v) if dataclasses.is_dataclass(v) else _plain(v)
    return schema_of(type(value))(**data)


def _plain(value: Any) -> Any:
    """``value`` with dataclasses made dicts and tuples made lists (an OmegaConf-friendly copy)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def schema_of(cls: type, name: str | None = None, extra: Sequence[tuple[str, Any, Any]] = ()) -> type:
    """A mutable dataclass with the fields of the dataclass ``cls``, for Hydra's ConfigStore.

    Args:
        cls: a (typically frozen) dataclass; its defaults become the schema's defaults.
        name: the schema's class name (default ``<cls.__name__>Schema``); Hydra quotes it
            in errors about unknown keys.
        extra: ``(name, type, default)`` fields to put first (e.g. the experiment ``name``).
    """
    if not (dataclasses.is_dataclass(cls) and isinstance(cls, type)):
        raise ConfigError(f"{cls!r} is not a dataclass")
    if cls in _SCHEMAS and name is None and not extra:
        return _SCHEMAS[cls]
    hints = typing.get_type_hints(cls)
    fields_: list[tuple[str, Any, Any]] = [(n, t, field(default=d)) for n, t, d in extra]
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        if f.default is not MISSING:
            default = _schema_default(f.default)
        elif f.default_factory is not MISSING:
            default = _schema_default(f.default_factory())
        else:
            default = field(default=MISSING)
        if not isinstance(default, dataclasses.Field):
            default = field(default=default)
        fields_.append((f.name, _schema_type(hints[f.name]), default))
    schema = dataclasses.make_dataclass(name or f"{cls.__name__}Schema", fields_)
    schema.__doc__ = f"Hydra schema of {cls.__module__}.{cls.__qualname__}."
    if name is None and not extra:
        _SCHEMAS[cls] = schema
    return schema


def build_config(cls: type, data: Mapping[str, Any], where: str = "experiment") -> Any:
    """Instantiate the dataclass ``cls`` from a plain mapping (nested mappings into nested dataclasses).

    Raises:
        ConfigError: ``data`` has a key that ``cls`` lacks (the message names ``where.key``).
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"unknown key {where}.{unknown[0]} for {cls.__qualname__}; known keys: {sorted(names)}")
    return cls(**{k: _convert(hints[k], v, f"{where}.{k}") for k, v in data.items()})


def _convert(tp: Any, value: Any, where: str) -> Any:
    if value is None:
        return None
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where} must be a mapping of {tp.__qualname__} fields, got {value!r}")
        return build_config(tp, value, where)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        return _convert(rest[0], value, where) if len(rest) == 1 else value
    if origin in (tuple, Sequence, typing.Sequence) and isinstance(value, (list, tuple)):
        if origin is tuple and args and Ellipsis not in args and len(args) == len(value):
            return tuple(_convert(a, v, where) for a, v in zip(args, value, strict=True))
        item = args[0] if args else Any
        return tuple(_convert(item, v, where) for v in value)
    if origin is list and isinstance(value, (list, tuple)):
        return [_convert(args[0] if args else Any, v, where) for v in value]
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


@dataclass
class AppConfig:
    """The app's top-level schema (``conf/config.yaml``).

    Attributes:
        experiment: the study's node; its schema is the study's ``Config`` plus ``name``.
        threads: torch threads per job; 0 takes them from the launcher (submitit's
            ``cpus_per_task``, the cores divided by joblib's ``n_jobs``) or all cores.
        progress: show a progress bar; ``None`` shows it only on a terminal outside CI.
        aggregate: what a sweep's aggregation computes (``conf/aggregate/<experiment>.yaml``,
            :class:`torchvertex.sweep.Aggregation`); None: the gathered table and job status only.
    """

    experiment: Any = MISSING
    threads: int = 0
    progress: Optional[bool] = None  # noqa: UP045 (OmegaConf reads typing.Optional)
    aggregate: Any = None


def _run_dir(default: str, *, _root_: Any) -> str:
    """The app's run directory: ``experiment.run_dir`` when the study has one and it is set,
    else ``default`` (``outputs/<experiment>/<date>_<time>``); the ``tv_run_dir`` resolver."""
    from omegaconf import OmegaConf

    value = OmegaConf.select(_root_, "experiment.run_dir", default=None)
    return str(value) if value else default


def register_configs() -> None:
    """Store the app schema and one ``experiment/<name>_schema`` per study in Hydra's ConfigStore.

    Studies whose module cannot be imported (not written yet, or a missing optional
    dependency) are skipped; composing their experiment then fails naming the schema.
    """
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    from .studies import STUDIES, load_study

    OmegaConf.register_new_resolver("tv_run_dir", _run_dir, replace=True)
    cs = ConfigStore.instance()
    cs.store(name="app_schema", node=AppConfig)
    for name in STUDIES:
        try:
            study = load_study(name)
        except (ImportError, ConfigError):
            continue
        camel = "".join(p.capitalize() for p in name.split("_"))
        schema = schema_of(study.Config, name=f"{camel}Schema", extra=[("name", str, name)])
        cs.store(group="experiment", name=f"{name}_schema", node=schema)


__all__ = ["AppConfig", "PinchConfig", "SheetConfig", "TopologyConfig", "build_config", "register_configs", "schema_of",
           "torch_dtype"]
