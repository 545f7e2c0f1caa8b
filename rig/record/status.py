"""What the recorder shows: the live status lines (stderr) and the take summary (summary.txt and stdout)."""

from __future__ import annotations

import contextlib
import logging
import shutil
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from rig.record.stream import CameraStream

_PLAIN_INTERVAL_S = 5.0
"""Without a terminal (a log file, a test) the status lines are printed this often instead of redrawn."""


def status_line(stream: CameraStream, disk_free: int, elapsed_s: float) -> str:
    """-> e.g. ``wall     1234 frames  25.00 fps  dropped 0  queue  0/48  writer 18%  disk 52.1 GB``."""
    st = stream.stats
    fps = stream.measured_fps()
    busy = min(st.writer_busy_s / elapsed_s, 1.0) if elapsed_s >= 0.5 else 0.0
    dropped = st.dropped_queue + st.dropped_sensor
    flag = "  DROPPING" if dropped else ""
    state = "  ENDED" if stream.ended.is_set() else ""
    return (f"{stream.name:<8} {st.written:>6} frames  {fps or 0:6.2f} fps  dropped {dropped:<4} "
            f"queue {stream.queue.qsize():>3}/{stream.queue.maxsize}  writer {busy:4.0%}  "
            f"disk {disk_free / 1e9:6.1f} GB free{flag}{state}")


class StatusDisplay:
    """Status lines on ``out``: redrawn in place on a terminal, printed every few seconds otherwise.

    On a terminal, :meth:`logging_above` makes log messages (drop warnings) clear the status lines
    first, so a warning stays readable above them instead of being drawn over.
    """

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out if out is not None else sys.stderr
        self.tty = bool(getattr(self.out, "isatty", lambda: False)())
        self._drawn = 0
        self._last_plain = 0.0
        self._lock = threading.Lock()

    def update(self, lines: list[str], *, force: bool = False) -> None:
        with self._lock:
            if self.tty:
                up = f"\x1b[{self._drawn}F" if self._drawn else ""
                self.out.write(up + "".join(f"\x1b[2K{line}\n" for line in lines))
                self.out.flush()
                self._drawn = len(lines)
                return
            now = time.monotonic()
            if force or now - self._last_plain >= _PLAIN_INTERVAL_S:
                self.out.write("".join(f"{line}\n" for line in lines))
                self.out.flush()
                self._last_plain = now

    def clear(self) -> None:
        """Remove the drawn status lines (terminal only); the next update draws them afresh."""
        with self._lock:
            if self.tty and self._drawn:
                self.out.write(f"\x1b[{self._drawn}F\x1b[J")
                self._drawn = 0

    @contextlib.contextmanager
    def logging_above(self) -> Iterator[None]:
        """While active, log handlers writing to ``out`` clear the status lines before each message."""
        if not self.tty:
            yield
            return
        swapped = []
        for handler in logging.getLogger().handlers:
            if isinstance(handler, logging.StreamHandler) and handler.stream is self.out:
                swapped.append(handler)
                handler.setStream(_ClearingStream(self, self.out))
        try:
            yield
        finally:
            for handler in swapped:
                handler.setStream(self.out)


class _ClearingStream:
    """A stream that clears the status display before each write."""

    def __init__(self, display: StatusDisplay, stream: TextIO) -> None:
        self.display, self.stream = display, stream

    def write(self, text: str) -> int:
        self.display.clear()
        return self.stream.write(text)

    def flush(self) -> None:
        self.stream.flush()


def disk_free(folder: Path) -> int:
    return shutil.disk_usage(folder).free


def _queue_text(stream: dict[str, Any]) -> str:
    """-> e.g. `` of 412 (absorbs a 16.5 s writer stall, 2.6 GB)``, or "" for a take.json without the numbers."""
    if stream.get("queue_frames") is None or stream.get("queue_s") is None:
        return ""
    return (f" of {stream['queue_frames']} (absorbs a {stream['queue_s']:.1f} s writer stall, "
            f"{(stream.get('queue_bytes') or 0) / 1e9:.2g} GB)")


def format_summary(manifest: dict[str, Any]) -> str:
    """take.json -> the human summary: state, duration, per stream frames/rate/drops/size, pulses."""
    lines = [f"Take {manifest['take']!r}: {manifest['state']}"
             + (f" ({manifest['stop_reason']})" if manifest.get("stop_reason") else "")]
    if manifest.get("error"):
        lines.append(f"  error: {manifest['error']}")
    for warning in manifest.get("warnings") or []:
        lines.append(f"  warning: {warning}")
    if manifest.get("recorded_s") is not None:
        lines.append(f"  recorded {manifest['recorded_s']:.2f} s, started {manifest['started_utc']}")
    for cam, s in manifest.get("streams", {}).items():
        dropped = int(s.get("dropped_queue", 0)) + int(s.get("dropped_camera", 0))
        fps = s.get("measured_fps")
        lines.append(f"  {cam:<8} {s.get('frames', 0)} frames of {s.get('resolution', ['?', '?'])[0]}x"
                     f"{s.get('resolution', ['?', '?'])[1]} {s.get('codec')} -> {s.get('video')}, "
                     f"{(s.get('bytes') or 0) / 1e6:.1f} MB, measured {fps if fps is not None else '?'} fps "
                     f"(asked {s.get('fps')}), dropped {dropped} "
                     f"({s.get('dropped_queue', 0)} by the recorder, {s.get('dropped_camera', 0)} by the camera)")
        for d in (s.get("drops") or [])[:10]:
            lines.append(f"           dropped {d['count']} at {d['t_s']:.2f} s (sensor frame {d['sensor_frame']}, "
                         f"{'queue full' if d['where'] == 'queue' else 'camera gap'})")
        if len(s.get("drops") or []) > 10:
            lines.append(f"           ... and {len(s['drops']) - 10} more drop events (take.json)")
        if s.get("writer_busy_s") is not None and manifest.get("recorded_s"):
            lines.append(f"           writer busy {s['writer_busy_s'] / manifest['recorded_s']:.0%} of the time, "
                         f"largest queue {s.get('max_queue', 0)}{_queue_text(s)}")
    pulses = manifest.get("pulses") or []
    if pulses:
        t0 = manifest.get("t0_ns")
        for mark in ("start", "stop"):
            ps = [p for p in pulses if p["mark"] == mark]
            if ps:
                times = ", ".join(f"{(p['t_host_before_ns'] - t0) / 1e9:.2f} s" if t0 else str(p["t_host_before_ns"])
                                  for p in ps)
                lines.append(f"  {mark} mark: {len(ps)} pulse(s) at {times}")
    elif manifest.get("pulses_enabled") is False:
        lines.append("  no pulses fired (--no-pulses): mark the take by hand")
    if manifest.get("registered"):
        lines.append("  registered in session.yaml")
    return "\n".join(lines)


__all__ = ["StatusDisplay", "disk_free", "format_summary", "status_line"]
