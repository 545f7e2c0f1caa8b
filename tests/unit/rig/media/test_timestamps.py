"""The timestamps CSV reader: its exact columns, host times that never go back, plausible sensor counters, binary
files; each a ConfigError naming the file and the line, fast and without allocating by a counter's value."""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from nlos_core.errors import FormatError
from rig.media.timestamps import COLUMNS, FrameTimestamps, format_row, header_line, load_timestamps, save_timestamps


def good_rows(n: int, first: int = 0) -> list[str]:
    """``n`` rows 40 ms apart, grabs of 10 ms, sensor frames from ``first``."""
    return [format_row(i, first + i, 10**9 + 40_000_000 * i, 10**9 + 40_000_000 * i + 10_000_000, None)
            for i in range(n)]


def write(path: Path, text: str | bytes) -> Path:
    if isinstance(text, str):
        path.write_text(text, encoding="utf-8")
    else:
        path.write_bytes(text)
    return path


def test_a_written_file_reads_back_and_a_cut_last_line_is_dropped(tmp_path: Path) -> None:
    ts = FrameTimestamps(np.arange(4), np.array([0, 1, 3, 4]), np.array([0, 40, 80, 120]),
                         np.array([5, 45, 85, 125]), np.array([7, 47, 87, 127]))
    save_timestamps(tmp_path / "t.csv", ts)
    back = load_timestamps(tmp_path / "t.csv")
    assert back.t_device_ns is not None and back.dropped_sensor_frames().tolist() == [2]
    # Killed mid-write: the last line has no newline and is cut inside a number (the after time shrank).
    path = write(tmp_path / "cut.csv", header_line() + "".join(good_rows(5)) + "5,5,1200000000,12")
    assert len(load_timestamps(path)) == 5
    path = write(tmp_path / "cut2.csv", header_line() + "".join(good_rows(5)) + "5,5,12")
    assert len(load_timestamps(path)) == 5


@pytest.mark.parametrize(("name", "text", "message"), [
    ("extra_header", ",".join((*COLUMNS, "exposure_us")) + "\n" + "".join(good_rows(3)),
     r"extra_header\.csv: line 1: has the header 'frame,sensor_frame,t_host_before_ns,t_host_after_ns,t_device_ns,"
     r"exposure_us', expected exactly frame,sensor_frame,t_host_before_ns,t_host_after_ns,t_device_ns"),
    ("short_header", "frame,sensor_frame\n0,0\n", r"short_header\.csv: line 1: has the header 'frame,sensor_frame'"),
    ("extra_values", header_line() + "".join(good_rows(3)) + "3,3,1120000000,1130000000,,17\n" + good_rows(5)[4],
     r"extra_values\.csv: line 5: expected 5 values \(frame,sensor_frame,.*\), got 6"),
    ("before_back", header_line() + "".join(good_rows(3)) + "3,3,1000000000,1130000000,\n",
     r"before_back\.csv: line 5: t_host_before_ns goes back in time \(1000000000 after 1080000000\)"),
    ("after_back", header_line() + "".join(good_rows(3)) + "3,3,1120000000,1000000000,\n" + good_rows(5)[4],
     r"after_back\.csv: line 5: t_host_after_ns goes back in time"),
    ("inverted", header_line() + "0,0,500,400,\n",
     r"inverted\.csv: line 2: t_host_after_ns \(400\) is before t_host_before_ns \(500\)"),
    ("sensor_back", header_line() + "".join(good_rows(3)) + "3,1,1120000000,1130000000,\n",
     r"sensor_back\.csv: line 5: sensor_frame must increase from row to row, got 1 after 2"),
    ("negative", header_line() + "0,-3,1,2,\n", r"negative\.csv: line 2: expected whole numbers >= 0"),
    ("too_big", header_line() + "0,0,1,99999999999999999999999,\n" + "1,1,2,3,\n",
     r"too_big\.csv: line 2: expected 5 whole numbers"),
    ("nul", header_line() + "0,0,1,2,\0\n", r"nul\.csv: line 2: is not a timestamps CSV: it holds NUL bytes"),
])
def test_refusals_name_the_file_and_line(tmp_path: Path, name: str, text: str, message: str) -> None:
    path = write(tmp_path / f"{name}.csv", text)
    with pytest.raises(FormatError, match=message):
        load_timestamps(path)


def test_binary_files_and_counter_jumps_are_refused_fast_and_small(tmp_path: Path) -> None:
    png = write(tmp_path / "wall_timestamps.csv", b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe" * 100)
    jump = write(tmp_path / "jump.csv", header_line() + "".join(good_rows(3))
                 + format_row(3, 10**12, 1_200_000_000, 1_210_000_000, None))
    tracemalloc.start()
    start = time.perf_counter()
    with pytest.raises(FormatError, match=r"wall_timestamps\.csv: is not a timestamps CSV: not UTF-8 text \(byte 0"):
        load_timestamps(png)
    with pytest.raises(FormatError, match=r"jump\.csv: line 5: sensor_frame jumps from 2 to 1000000000000: "
                                          r"999999999997 frames missing in 4 rows"):
        load_timestamps(jump)
    elapsed = time.perf_counter() - start
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert elapsed < 1.0 and peak < 10 * 2**20  # was a MemoryError asking for 7.28 TiB
    # Gaps a real camera leaves (a frozen second, every other frame lost) are still read, and listed.
    gappy = write(tmp_path / "gappy.csv", header_line() + "".join(
        format_row(i, 2 * i + (30 if i > 5 else 0), 10**9 + 80_000_000 * i, 10**9 + 80_000_000 * i + 5, None)
        for i in range(10)))
    assert len(load_timestamps(gappy).dropped_sensor_frames()) == 9 + 30
