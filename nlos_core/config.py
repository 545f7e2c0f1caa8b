"""Strict loading of frozen dataclasses from YAML mappings, and the one ``KEY=VALUE`` override syntax.

One loader for every configuration and manifest of the project: unknown keys are rejected, missing
required keys and wrong types are reported with the file and the dotted key, and YAML is read with
:class:`StrictLoader` (the safe loader without anchors, aliases or duplicate keys, at most 1 MiB).
Field constraints live in the dataclass as ``metadata={"check": (predicate, text)}``.
Overrides are dotted keys with YAML-typed values (``--set tracking.min_markers=3``), merged into the
mapping before it is loaded, so an override is checked exactly like the file.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from nlos_core.atomic import atomic_write
from nlos_core.errors import ConfigError, FormatError
from nlos_core.memo import Memo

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


@functools.cache
def _type_hints(cls: type) -> dict[str, Any]:
    """A dataclass's field types, once per class: typing.get_type_hints evaluates the (string) annotations anew at
    each call, two thirds of loading a session.yaml."""
    return typing.get_type_hints(cls)


def _convert_dataclass(cls: type, value: Any, source: str | Path, key: str) -> Any:
    if not isinstance(value, dict):
        raise ConfigError(source, key, f"expected a mapping, got {describe(value)}")
    hints = _type_hints(cls)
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


class _NoAliasDumper(yaml.SafeDumper):
    """The safe dumper writing a value used twice out twice: :class:`StrictLoader` refuses anchors and aliases."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def yaml_text(data: Any, header: str = "") -> str:
    """A dataclass (or plain data) as block YAML (short lists inline), with an optional # header."""
    text = yaml.dump(to_plain(data), Dumper=_NoAliasDumper, sort_keys=False, default_flow_style=None, width=100)
    if header:
        text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + text
    return text


def write_yaml(path: Path, data: Any, header: str = "") -> None:
    """Write a dataclass (or plain data) as YAML atomically and durably, with an optional # header."""
    atomic_write(path, yaml_text(data, header))


MAX_YAML_BYTES = 1 << 20  # 1 MiB: the largest YAML of a session (a camera_info, session.yaml) is a few kB


class _Refused(yaml.MarkedYAMLError):
    """Valid YAML this project does not read (an alias, a duplicate key); carries the line in ``problem_mark``."""


class StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader that also refuses anchors and aliases and duplicate mapping keys.

    Aliases are refused rather than expanded: nine levels of ``&a [*b, *b, ...]`` in 700 bytes ("billion
    laughs") grow into a value of billions of items for every later step that walks it (51 s and 3 GB in
    ``rig check`` before this loader). No file of this project needs them. A duplicate key would otherwise
    silently keep the last value (``fps: 25`` ... ``fps: 12.5``).
    """

    def compose_node(self, parent: Any, index: Any) -> Any:
        event = self.peek_event()
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            what = f"an alias (*{anchor})" if isinstance(event, yaml.AliasEvent) else f"an anchor (&{anchor})"
            raise _Refused(problem=f"{what} is not accepted: write the values out in full (YAML anchors and "
                                   "aliases are refused)", problem_mark=typing.cast(Any, event.start_mark))
        return super().compose_node(parent, index)

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                line = first_line.get(key)
            except TypeError:  # an unhashable key: the safe constructor says so below
                continue
            if line is not None:
                raise _Refused(problem=f"duplicate key {key!r} (first given at line {line}): each key may "
                                       "appear only once in a mapping", problem_mark=key_node.start_mark)
            first_line[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


#: Documents parsed in this process, by their text (at most :data:`PARSED_KEEP` of up to :data:`PARSED_MAX_CHARS`
#: characters each, the least recently used dropped first). PyYAML parses ~1 ms per 300 bytes in Python, and a
#: take's packaging reads each of its session's files two or three times (session.yaml, camera_info, room.yaml,
#: the boards: 13 ms of a 12 s take's 1.1 s, benchmarks/README.md, issue 18); a worker packaging a session's
#: takes reads the same files for every take. The text is the key, so a parse is reused only for the same text.
PARSED_KEEP = 64
PARSED_MAX_CHARS = 64 * 1024
PARSED: Memo[str, Any] = Memo(PARSED_KEEP)


def _copied(value: Any) -> Any:
    """A parsed document's containers copied (its scalars, all immutable, shared): callers may change theirs."""
    if isinstance(value, dict):
        return {k: _copied(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_copied(v) for v in value]
    if isinstance(value, set):  # !!set
        return set(value)
    return value


def parse_yaml(text: str, source: str | Path) -> Any:
    """One YAML document (text) with :class:`StrictLoader` -> plain data; errors name ``source`` and the line.

    THE one YAML parser of the project (a unit test keeps other ``yaml.*load`` calls out): documents over
    :data:`MAX_YAML_BYTES`, anchors and aliases, and duplicate keys are refused with a :class:`FormatError`.
    A text parsed before in this process is not parsed again (:data:`PARSED_KEEP`): each call gets its own copy.
    """
    known = PARSED.get(text)
    if known is not None:
        return _copied(known)
    value = _parse(text, source)
    if value is not None and len(text) <= PARSED_MAX_CHARS:  # an empty document (None) is cheap to parse again
        PARSED.put(text, _copied(value))
    return value


def _parse(text: str, source: str | Path) -> Any:
    size = len(text.encode("utf-8", "surrogateescape"))
    if size > MAX_YAML_BYTES:
        raise FormatError(source, "", f"is {size} bytes of YAML, more than the {MAX_YAML_BYTES} bytes (1 MiB) "
                                      "a YAML file of this project may hold")
    try:
        return yaml.load(text, Loader=StrictLoader)  # StrictLoader is a SafeLoader
    except _Refused as exc:
        mark = exc.problem_mark
        at = f"line {mark.line + 1}: " if mark is not None else ""
        raise FormatError(source, "", f"{at}{exc.problem}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise FormatError(source, "", f"is not valid YAML{at}: {problem}") from None
    except RecursionError:  # [[[[... nested thousands deep
        raise FormatError(source, "", "is nested too deeply to be a YAML file of this project") from None


def read_yaml(path: Path) -> Any:
    """Read one YAML document with :func:`parse_yaml`; errors name the file and the line."""
    try:
        with Path(path).open("rb") as fh:
            raw = fh.read(MAX_YAML_BYTES + 1)  # never more: a 10 GB file given as a YAML is not read whole
    except FileNotFoundError:
        raise FormatError(path, "", "file does not exist") from None
    except OSError as exc:
        raise FormatError(path, "", f"cannot be read ({exc})") from exc
    if len(raw) > MAX_YAML_BYTES:
        raise FormatError(path, "", f"is larger than the {MAX_YAML_BYTES} bytes (1 MiB) a YAML file of this "
                                    "project may hold")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(path, "", f"cannot be read as UTF-8 text (byte {exc.start}: {exc.reason})") from None
    return parse_yaml(text, path)


def read_yaml_mapping(path: Path) -> dict[str, Any]:
    """Read a YAML file whose top level must be a mapping."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(path, "", f"expected a mapping of keys at the top level, got {describe(data)}")
    return data


def describe(value: Any) -> str:
    """A short description of a YAML value for error messages."""
    if value is None:
        return "nothing (null)"
    if isinstance(value, bool):
        return f"a boolean ({value})"
    if isinstance(value, (int, float)):
        return f"a number ({value})"
    if isinstance(value, str):
        return f"a string ({value!r})"
    if isinstance(value, list):
        return f"a list of {len(value)} items"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


_EXPONENT_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")  # 1e-3, 2.5E+4: see parse_assignments


def parse_assignments(items: Iterable[str], source: str = "--set") -> dict[str, Any]:
    """``["wall.codec=MJPG", "timing.walk_s=5"]`` -> ``{"wall.codec": "MJPG", "timing.walk_s": 5}``.

    Values are parsed as YAML scalars or flow collections (``3``, ``true``, ``null``, ``[1, 2]``); ``1e-3``
    is the number (PyYAML alone would read it as a string).
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key or any(not part for part in key.split(".")):
            raise ConfigError(source, item, "expected KEY=VALUE with a dotted key, e.g. tracking.min_markers=3")
        try:
            value = parse_yaml(raw, source)
        except FormatError as exc:
            raise ConfigError(source, key, f"the value {raw!r} {exc.problem}") from None
        # YAML 1.1 (PyYAML) reads ``1e-3`` as a string: it wants a dot (``1.0e-3``). On a command line
        # nobody means that string (a quoted "1e-3" still is one), so it is taken as the number.
        out[key] = float(raw) if _EXPONENT_FLOAT.fullmatch(raw.strip()) else value
    return out


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any], source: str = "--set"
                    ) -> dict[str, Any]:
    """A nested mapping with dotted-key ``overrides`` set into it (a new mapping; ``data`` is not changed).

    Keys that do not exist yet are created, so the strict loader that follows names an unknown one.
    """
    out = _deep_copy(data)
    for dotted, value in overrides.items():
        parts = dotted.split(".")
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(source, ".".join(parts[:i + 1]),
                                  f"is {describe(child)}, not a section: cannot set {dotted}")
            node = child
        node[parts[-1]] = value
    return out


def merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``update`` merged into ``base`` section by section (a new mapping)."""
    out = _deep_copy(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = _deep_copy(value) if isinstance(value, Mapping) else value
    return out


def _deep_copy(data: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in data.items()}


_UNSET = "(unset)"


def differing_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Two configurations (dataclasses or plain mappings) -> the sorted dotted keys whose values differ.

    Mappings are compared key by key: ``{}`` against ``{warmup: 8}`` is ``options.warmup``, not also ``options``.
    """
    fa, fb = _flat(to_plain(a), prefix), _flat(to_plain(b), prefix)
    keys = [k for k in sorted(set(fa) | set(fb)) if fa.get(k, _UNSET) != fb.get(k, _UNSET)]
    return [k for k in keys if not any(other.startswith(f"{k}.") for other in keys)]


def differences(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Two configurations (dataclasses or plain mappings) -> ``["tracking.min_markers: 0 -> 3", ...]``."""
    fa, fb = _flat(to_plain(a), prefix), _flat(to_plain(b), prefix)
    return [f"{k}: {fa.get(k, _UNSET)} -> {fb.get(k, _UNSET)}" for k in differing_keys(a, b, prefix)]


def _flat(data: Any, prefix: str) -> dict[str, Any]:
    if not isinstance(data, Mapping):
        return {prefix.rstrip("."): data}
    out: dict[str, Any] = {}
    for k, v in data.items():
        if isinstance(v, Mapping) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


__all__ = ["MAX_YAML_BYTES", "StrictLoader", "apply_overrides", "check", "describe", "differences", "differing_keys",
           "load_dataclass", "merge", "non_negative", "parse_assignments", "parse_yaml", "positive", "read_yaml",
           "read_yaml_mapping", "to_plain", "write_yaml", "yaml_text"]
