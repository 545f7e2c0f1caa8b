"""Per-frame capture timestamps, one CSV beside each live-recorded video.

Columns: ``frame`` (index in the video file), ``sensor_frame`` (the camera's own frame counter;
a gap means dropped frames), ``t_host_before_ns`` and ``t_host_after_ns`` (host monotonic clock
just before and after the grab), ``t_device_ns`` (the device's timestamp, empty where none).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlos_core.atomic import atomic_write
from nlos_core.errors import ConfigError

COLUMNS = ("frame", "sensor_frame", "t_host_before_ns", "t_host_after_ns", "t_device_ns")
_MISSING = np.iinfo(np.int64).min


@dataclass(frozen=True)
class FrameTimestamps:
    """Timestamps of N video frames; every array (N,) int64, ``t_device_ns`` with ``has_device``."""

    frame: np.ndarray
    sensor_frame: np.ndarray
    t_host_before_ns: np.ndarray
    t_host_after_ns: np.ndarray
    t_device_ns: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.frame)

    def dropped_sensor_frames(self) -> np.ndarray:
        """-> (K,) int: sensor frame numbers missing between the first and last recorded frame."""
        expected = np.arange(self.sensor_frame[0], self.sensor_frame[-1] + 1)
        return np.setdiff1d(expected, self.sensor_frame)


def header_line() -> str:
    return ",".join(COLUMNS) + "\n"


def format_row(frame: int, sensor_frame: int, before_ns: int, after_ns: int, device_ns: int | None) -> str:
    """One CSV line (with newline), for writers that append frame by frame."""
    dev = "" if device_ns is None else str(int(device_ns))
    return f"{int(frame)},{int(sensor_frame)},{int(before_ns)},{int(after_ns)},{dev}\n"


def save_timestamps(path: Path, ts: FrameTimestamps) -> None:
    """Write a whole timestamps CSV atomically."""
    dev = ts.t_device_ns
    lines = [header_line()]
    for i in range(len(ts)):
        lines.append(format_row(ts.frame[i], ts.sensor_frame[i], ts.t_host_before_ns[i], ts.t_host_after_ns[i],
                                None if dev is None else dev[i]))
    atomic_write(Path(path), "".join(lines))


def load_timestamps(path: Path) -> FrameTimestamps:
    """Read a timestamps CSV; a bad header, row or order is a ConfigError naming the line.

    A last line cut short (a recording killed mid-write) is dropped with the frames before it kept.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise ConfigError(path, "", "timestamps file does not exist") from None
    if not rows or tuple(rows[0][: len(COLUMNS)]) != COLUMNS:
        raise ConfigError(path, "line 1", f"expected the header {','.join(COLUMNS)}")
    values = np.empty((len(rows) - 1, len(COLUMNS)), dtype=np.int64)
    n = 0
    for lineno, row in enumerate(rows[1:], start=2):
        try:
            values[n] = [int(v) if v != "" else _MISSING for v in row[: len(COLUMNS)]]
        except ValueError:
            if lineno == len(rows):  # truncated last line of a killed recording
                break
            raise ConfigError(path, f"line {lineno}", f"expected {len(COLUMNS)} whole numbers, got {row}") from None
        if len(row) < len(COLUMNS) - 1 or values[n, :4].min() == _MISSING:
            if lineno == len(rows):
                break
            raise ConfigError(path, f"line {lineno}", f"expected values for {', '.join(COLUMNS[:4])}, got {row}")
        n += 1
    values = values[:n]
    if n == 0:
        raise ConfigError(path, "", "holds no frames")
    if np.any(values[:, 0] != np.arange(n)):
        bad = int(np.argmax(values[:, 0] != np.arange(n)))
        raise ConfigError(path, f"line {bad + 2}", f"expected frame {bad}, got {values[bad, 0]}")
    if np.any(np.diff(values[:, 1]) <= 0):
        bad = int(np.argmax(np.diff(values[:, 1]) <= 0)) + 1
        raise ConfigError(path, f"line {bad + 2}", "sensor_frame must increase from row to row")
    dev_col = values[:, 4]
    device = None if np.all(dev_col == _MISSING) else dev_col
    return FrameTimestamps(values[:, 0], values[:, 1], values[:, 2], values[:, 3], device)
