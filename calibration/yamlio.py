"""Field checks shared by the calibration file formats (reading and writing YAML is in :mod:`nlos_core.config`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.config import describe
from nlos_core.errors import FormatError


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
