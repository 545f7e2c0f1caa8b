"""Per-frame capture timestamps, one CSV beside each live-recorded video.

Columns: ``frame`` (index in the video file), ``sensor_frame`` (the camera's own frame counter;
a gap means dropped frames), ``t_host_before_ns`` and ``t_host_after_ns`` (host monotonic clock
just before and after the grab), ``t_device_ns`` (the device's timestamp, empty where none).
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlos_core.atomic import atomic_write
from nlos_core.errors import ConfigError

COLUMNS = ("frame", "sensor_frame", "t_host_before_ns", "t_host_after_ns", "t_device_ns")
_MISSING = np.iinfo(np.int64).min
_MIN, _MAX = _MISSING + 1, np.iinfo(np.int64).max  # whole numbers an int64 holds (_MISSING marks an empty cell)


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


# A sensor counter that skips more frames than this (beyond ten per recorded row) is not a camera's counter but a
# damaged file: 1e12 would otherwise be listed frame by frame (7 TiB). 100 000 frames is over an hour at 25 fps.
MAX_MISSING_FRAMES = 100_000


def camera_frame_numbers(timestamps: Path, video: Path, frames: int) -> np.ndarray:
    """A video's timestamps file -> (frames,) int64: the camera's own number of each of the video's frames.

    A file with another count of rows is another video's (or the wrong take's): a ConfigError naming both files.
    The tracker and the sync both read frame numbers through this one check.
    """
    ts = load_timestamps(timestamps)
    if len(ts) != frames:
        raise ConfigError(timestamps, "", f"has {len(ts)} frames but {video} holds {frames}: not the timestamps "
                                          "of this video")
    return ts.sensor_frame


def load_timestamps(path: Path) -> FrameTimestamps:
    """Read a timestamps CSV; a bad header, row or order is a ConfigError naming the file and the line.

    Exactly the columns of :data:`COLUMNS`; whole numbers >= 0 (``t_device_ns`` may be empty, or any whole
    number); ``frame`` 0, 1, 2, ...; ``sensor_frame`` increasing, by gaps of plausible size; host times that
    never go back. A last line cut short (a recording killed mid-write) is dropped with the frames before it kept.
    """
    path = Path(path)
    rows, complete = _read_rows(path)
    if not rows:
        raise ConfigError(path, "", "holds no frames (expected the header " + ",".join(COLUMNS) + ")")
    if tuple(rows[0]) != COLUMNS:
        raise ConfigError(path, "line 1", f"has the header {','.join(rows[0])[:200]!r}, expected exactly "
                                          f"{','.join(COLUMNS)} (no more, no fewer columns)")
    values = np.empty((len(rows) - 1, len(COLUMNS)), dtype=np.int64)
    n = 0
    for lineno, row in enumerate(rows[1:], start=2):
        parsed = _parse_row(path, lineno, row, cut_short_allowed=lineno == len(rows))
        if parsed is None:  # the truncated last line of a killed recording
            complete = True  # (dropped already)
            break
        values[n] = parsed
        n += 1
    values = values[:n]
    if n and not complete and _order_problem(values) == n - 1:
        values, n = values[:-1], n - 1  # the last line, without its newline, cut inside a number
    if n == 0:
        raise ConfigError(path, "", "holds no frames")
    if np.any(values[:, 0] != np.arange(n)):
        bad = int(np.argmax(values[:, 0] != np.arange(n)))
        raise ConfigError(path, f"line {bad + 2}", f"expected frame {bad}, got {values[bad, 0]}")
    _check_order(path, values)
    dev_col = values[:, 4]
    device = None if np.all(dev_col == _MISSING) else dev_col
    return FrameTimestamps(values[:, 0], values[:, 1], values[:, 2], values[:, 3], device)


def _read_rows(path: Path) -> tuple[list[list[str]], bool]:
    """-> (the CSV rows, whether the file ends with a newline); binary or unreadable files are ConfigErrors."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(path, "", "timestamps file does not exist") from None
    except OSError as exc:
        raise ConfigError(path, "", f"cannot be read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"is not a timestamps CSV: not UTF-8 text (byte {exc.start}: {exc.reason}); "
                                    f"expected the header {','.join(COLUMNS)} and rows of whole numbers") from None
    if "\0" in text:
        line = text.count("\n", 0, text.index("\0")) + 1
        raise ConfigError(path, f"line {line}", "is not a timestamps CSV: it holds NUL bytes; expected rows of "
                                                "whole numbers")
    try:
        return list(csv.reader(io.StringIO(text, newline=""))), text.endswith("\n")
    except csv.Error as exc:
        raise ConfigError(path, "", f"is not a timestamps CSV ({exc})") from None


def _parse_row(path: Path, lineno: int, row: list[str], *, cut_short_allowed: bool) -> list[int] | None:
    """One data row -> its 5 values (``t_device_ns`` empty -> _MISSING); None for a cut-short last line."""
    if len(row) > len(COLUMNS):
        raise ConfigError(path, f"line {lineno}", f"expected {len(COLUMNS)} values ({','.join(COLUMNS)}), "
                                                  f"got {len(row)}")
    try:
        out = [int(v) if v != "" else _MISSING for v in row]
        if any(not _MIN <= v <= _MAX for v in out if v != _MISSING):
            raise OverflowError
    except (ValueError, OverflowError):
        if cut_short_allowed:
            return None
        raise ConfigError(path, f"line {lineno}", f"expected {len(COLUMNS)} whole numbers, got {row[:8]}") from None
    out += [_MISSING] * (len(COLUMNS) - len(out))
    if len(row) < len(COLUMNS) - 1 or _MISSING in out[:4]:
        if cut_short_allowed:
            return None
        raise ConfigError(path, f"line {lineno}", f"expected values for {', '.join(COLUMNS[:4])}, got {row[:8]}")
    if min(out[:4]) < 0:
        raise ConfigError(path, f"line {lineno}", f"expected whole numbers >= 0 in {', '.join(COLUMNS[:4])}, "
                                                  f"got {row}")
    return out


def _order_problem(values: np.ndarray) -> int | None:
    """-> the first row (0-based) whose sensor frame or host times break the order of the rows before it, or None."""
    sensor, before, after = values[:, 1], values[:, 2], values[:, 3]
    bad = np.zeros(len(values), bool)
    bad[1:] = (np.diff(sensor) <= 0) | (np.diff(before) < 0) | (np.diff(after) < 0)
    bad |= after < before
    return int(np.argmax(bad)) if bad.any() else None


def _check_order(path: Path, values: np.ndarray) -> None:
    """Sensor frames increase (by plausible gaps); host times never go back.

    Host times are refused, not warned about, when they go back: the recorder stamps every frame with
    ``time.monotonic_ns()`` before and after its grab (rig.capture.camera.Frame), rows are written in grab order
    by one process per take, and ``rig record --recover`` only cuts rows off the end. A monotonic clock cannot
    go back, so such a file is damaged or was made with another clock (wall-clock times step back under NTP):
    the rates ``rig check`` measures from it would be wrong.
    """
    bad = _order_problem(values)
    if bad is not None:
        key = f"line {bad + 2}"
        prev, row = values[bad - 1] if bad else None, values[bad]
        if prev is not None and row[1] <= prev[1]:
            raise ConfigError(path, key, f"sensor_frame must increase from row to row, got {row[1]} after {prev[1]}")
        for col, name in ((2, "t_host_before_ns"), (3, "t_host_after_ns")):
            if prev is not None and row[col] < prev[col]:
                raise ConfigError(path, key, f"{name} goes back in time ({row[col]} after {prev[col]}): host times "
                                             "are of a monotonic clock and never decrease")
        raise ConfigError(path, key, f"t_host_after_ns ({row[3]}) is before t_host_before_ns ({row[2]}): the grab "
                                     "cannot end before it started")
    missing = int(values[-1, 1] - values[0, 1]) + 1 - len(values)
    if missing > 10 * len(values) + MAX_MISSING_FRAMES:
        jump = int(np.argmax(np.diff(values[:, 1])))
        raise ConfigError(path, f"line {jump + 3}", f"sensor_frame jumps from {values[jump, 1]} to "
                                                    f"{values[jump + 1, 1]}: {missing} frames missing in {len(values)} "
                                                    "rows is not a camera's frame counter (a damaged file?)")
