"""Strict loading of frozen dataclasses from YAML mappings.

One loader for every configuration and manifest: unknown keys are rejected, missing required
keys and wrong types are reported with the file and the dotted key, and YAML is read with the
safe loader. Field constraints live in the dataclass as ``metadata={"check": (predicate, text)}``.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

from calibration.yamlio import describe, read_yaml, read_yaml_mapping
from calibration.yamlio import write_yaml as _write_yaml
from rig.errors import ConfigError

T = TypeVar("T")

Check = tuple[Callable[[Any], bool], str]


def positive(what: str = "a number > 0") -> dict[str, Check]:
    """Field metadata: value must be > 0."""
    return {"check": (lambda v: v > 0, what)}


def non_negative(what: str = "a number >= 0") -> dict[str, Check]:
    """Field metadata: value must be >= 0."""
    return {"check": (lambda v: v >= 0, what)}


def check(predicate: Callable[[Any], bool], what: str) -> dict[str, Check]:
    """Field metadata: value must satisfy ``predicate``; ``what`` says what was expected."""
    return {"check": (predicate, what)}


def load_dataclass(cls: type[T], data: Any, source: str | Path, key: str = "") -> T:
    """Build the frozen dataclass ``cls`` from a mapping, strictly.

    Unknown keys, missing required keys, wrong types and failed field checks raise
    :class:`ConfigError` naming ``source`` and the dotted key.
    """
    return typing.cast(T, _convert(cls, data, source, key))


def _join(key: str, sub: str | int) -> str:
    if isinstance(sub, int):
        return f"{key}[{sub}]"
    return f"{key}.{sub}" if key else sub


def _convert(tp: Any, value: Any, source: str | Path, key: str) -> Any:
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _convert_dataclass(tp, value, source, key)
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        errors = []
        for a in inner:
            try:
                return _convert(a, value, source, key)
            except ConfigError as exc:
                errors.append(exc.problem)
        raise ConfigError(source, key, " or ".join(errors))
    if origin is typing.Literal:
        if value in args:
            return value
        allowed = ", ".join(repr(a) for a in args)
        raise ConfigError(source, key, f"expected one of {allowed}, got {describe(value)}")
    if origin is tuple:
        return _convert_tuple(args, value, source, key)
    if origin in (dict, Mapping):
        if not isinstance(value, dict):
            raise ConfigError(source, key, f"expected a mapping, got {describe(value)}")
        ktype, vtype = args
        return {
            _convert(ktype, k, source, key): _convert(vtype, v, source, _join(key, str(k)))
            for k, v in value.items()
        }
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(source, key, f"expected true or false, got {describe(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(source, key, f"expected a whole number, got {describe(value)}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(source, key, f"expected a number, got {describe(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(source, key, f"expected a string, got {describe(value)}")
    if tp is Path:
        if isinstance(value, str) and value:
            return Path(value)
        raise ConfigError(source, key, f"expected a file path, got {describe(value)}")
    raise TypeError(f"configio cannot load type {tp!r} (field {key})")


def _convert_tuple(args: tuple[Any, ...], value: Any, source: str | Path, key: str) -> tuple[Any, ...]:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(source, key, f"expected a list, got {describe(value)}")
    if len(args) == 2 and args[1] is Ellipsis:
        return tuple(_convert(args[0], v, source, _join(key, i)) for i, v in enumerate(value))
    if len(value) != len(args):
        raise ConfigError(source, key, f"expected a list of {len(args)} items, got {len(value)}")
    return tuple(_convert(a, v, source, _join(key, i)) for i, (a, v) in enumerate(zip(args, value, strict=True)))


def _convert_dataclass(cls: type, value: Any, source: str | Path, key: str) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(source, key, f"expected a mapping, got {describe(value)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(map(str, value)) - set(fields))
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(source, _join(key, unknown[0]), f"unknown key (known keys here: {known})")
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        sub = _join(key, name)
        if name not in value:
            if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
                raise ConfigError(source, sub, "required key is missing")
            continue
        converted = _convert(hints[name], value[name], source, sub)
        rule = field.metadata.get("check")
        if rule is not None and converted is not None:
            predicate, what = rule
            if not predicate(converted):
                raise ConfigError(source, sub, f"expected {what}, got {describe(value[name])}")
        kwargs[name] = converted
    try:
        return cls(**kwargs)
    except ValueError as exc:  # __post_init__ cross-field checks
        raise ConfigError(source, key, str(exc)) from exc


def to_plain(obj: Any) -> Any:
    """A dataclass (nested) as plain YAML/JSON-ready values: tuples become lists, paths strings.

    Only fields set at construction are kept, so the result loads back with :func:`load_dataclass`.
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_yaml(path: Path, data: Any, header: str = "") -> None:
    """Write a dataclass (or plain data) as YAML atomically, with an optional # header."""
    _write_yaml(path, to_plain(data), header)


__all__ = ["check", "load_dataclass", "non_negative", "positive", "read_yaml", "read_yaml_mapping",
           "to_plain", "write_yaml"]
