"""Safe YAML reading and atomic writing shared by every file format of the project."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from calibration.errors import FormatError


def read_yaml(path: Path) -> Any:
    """Read one YAML document with the safe loader; errors name the file and the line."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FormatError(path, "", "file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, "", f"cannot be read ({exc})") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise FormatError(path, "", f"is not valid YAML{at}: {problem}") from exc


def read_yaml_mapping(path: Path) -> dict[str, Any]:
    """Read a YAML file whose top level must be a mapping."""
    data = read_yaml(path)
    if not isinstance(data, dict):
        raise FormatError(path, "", f"expected a mapping of keys at the top level, got {describe(data)}")
    return data


def atomic_write_text(path: Path, text: str) -> None:
    """Write text through a temporary file in the same folder and an atomic rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(path)


def write_yaml(path: Path, data: Any, header: str = "") -> None:
    """Write plain data as block YAML (short lists inline), atomically, with an optional # header."""
    text = yaml.safe_dump(data, sort_keys=False, default_flow_style=None, width=100)
    if header:
        text = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines()) + text
    atomic_write_text(path, text)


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


def require(data: dict[str, Any], key: str, source: Path, prefix: str = "") -> Any:
    """``data[key]``, or a FormatError naming the missing key."""
    if key not in data:
        raise FormatError(source, f"{prefix}{key}", "required key is missing")
    return data[key]


def number_array(value: Any, shape: tuple[int, ...], source: Path, key: str) -> np.ndarray:
    """A nested list of finite numbers as a float64 array of exactly ``shape``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FormatError(source, key, f"expected numbers of shape {shape}, got {describe(value)}") from None
    if arr.shape != shape:
        raise FormatError(source, key, f"expected numbers of shape {shape}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FormatError(source, key, "expected finite numbers, got NaN or infinity")
    return arr


def number(value: Any, source: Path, key: str, *, positive: bool = False) -> float:
    """A finite number (optionally > 0) or a FormatError."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise FormatError(source, key, f"expected a number, got {describe(value)}")
    if positive and value <= 0:
        raise FormatError(source, key, f"expected a number > 0, got {value}")
    return float(value)
