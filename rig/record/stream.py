"""One camera's recording pipeline: a grab thread, a bounded queue and a writer thread.

The grab thread reads frames as the camera delivers them and puts them on the queue without ever
waiting (a full queue drops the frame, counted and warned about; the queue is sized by a memory
budget, rig.record.memory.queue_sizes, to ride out seconds of writer stall); both threads raise their
own priority where permitted (rig.record.priority). The writer thread appends each
frame to the video and its row to the timestamps CSV, and forces both to disk every
``fsync_every_s``. The video is written under its final name so that a killed recorder leaves a
file that reads back up to about the last sync: ``.rawv`` (rig.media.rawvideo), MJPG in AVI and FFV1 in
Matroska all stay readable when cut short (an MP4 does not, so it is not offered).
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from nlos_core.errors import MediaError
from rig.media.rawvideo import RawVideoWriter
from rig.media.timestamps import format_row, header_line
from rig.media.video import CODECS
from rig.record.priority import Priority, raise_thread
from rig.session.timing import RateFit

log = logging.getLogger(__name__)

_DROP_WARN_INTERVAL_S = 1.0


class FrameSink(Protocol):
    frames: int

    def write(self, frame: np.ndarray) -> None: ...
    def flush(self) -> None: ...
    def close(self) -> None: ...
    @property
    def bytes_written(self) -> int: ...


def video_name(camera: str, codec: str) -> str:
    """-> the take's video file name for ``camera``, e.g. ``wall.rawv``, ``ceiling.avi``."""
    return f"{camera}{CODECS[codec][1]}"


class RawSink:
    """RAW frames into a ``.rawv`` file (rig.media.rawvideo.RawVideoWriter)."""

    def __init__(self, path: Path, fps: float, size_wh: tuple[int, int], fsync_every_s: float) -> None:
        self._writer = RawVideoWriter(path, fps, size_wh, fsync_every_s=fsync_every_s)
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        self._writer.write(frame)
        self.frames = self._writer.frames

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()

    @property
    def bytes_written(self) -> int:
        return self._writer.bytes_written


class EncodedSink:
    """FFV1 (.mkv) or MJPG (.avi) through OpenCV, under the final name, synced to disk every ``fsync_every_s``.

    OpenCV's writer has no flush; a second, read-only descriptor of the same file lets os.fsync push
    the kernel's copy to the disk. A killed writer loses the frames still in FFmpeg's buffer (a few).
    """

    def __init__(self, path: Path, codec: str, fps: float, size_wh: tuple[int, int], fsync_every_s: float) -> None:
        fourcc = CODECS[codec][0]
        self.path = Path(path)
        self.size = (int(size_wh[0]), int(size_wh[1]))
        self._shape = (self.size[1], self.size[0], 3)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._writer = cv2.VideoWriter(str(self.path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*fourcc),
                                       float(fps), self.size)
        if not self._writer.isOpened():
            raise MediaError(f"{self.path}: OpenCV cannot write {codec} video at {self.size[0]}x{self.size[1]}")
        self._fd = os.open(self.path, os.O_RDONLY)
        self.fsync_every_s = fsync_every_s
        self._last_sync = time.monotonic()
        self.frames = 0
        self._closed = False

    def write(self, frame: np.ndarray) -> None:
        if frame.shape != self._shape or frame.dtype != np.uint8:
            raise ValueError(f"frame must be {self._shape} uint8, got {frame.shape} {frame.dtype}")
        try:
            self._writer.write(frame)
        except cv2.error as exc:
            raise MediaError(f"{self.path}: cannot write frame {self.frames} ({exc})") from exc
        self.frames += 1
        if time.monotonic() - self._last_sync >= self.fsync_every_s:
            self.flush()

    def flush(self) -> None:
        if self._closed:
            return
        try:
            os.fsync(self._fd)
        except OSError as exc:
            raise MediaError(f"{self.path}: cannot sync to disk ({exc.strerror or exc})") from exc
        self._last_sync = time.monotonic()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.release()
        try:
            os.fsync(self._fd)
        finally:
            os.close(self._fd)

    @property
    def bytes_written(self) -> int:
        try:
            return self.path.stat().st_size
        except OSError:
            return 0


def open_sink(path: Path, codec: str, fps: float, size_wh: tuple[int, int], fsync_every_s: float) -> FrameSink:
    """-> a crash-tolerant writer of ``codec`` (RAW, FFV1 or MJPG) at ``path``."""
    if codec == "RAW":
        return RawSink(path, fps, size_wh, fsync_every_s)
    return EncodedSink(path, codec, fps, size_wh, fsync_every_s)


class TimestampLog:
    """The per-frame timestamps CSV, appended row by row and flushed to the OS after every row."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fh = open(self.path, "w", encoding="utf-8", newline="")  # noqa: SIM115 - closed in close()
        self._fh.write(header_line())
        self._fh.flush()
        self.rows = 0

    def append(self, sensor_frame: int, before_ns: int, after_ns: int, device_ns: int | None) -> None:
        self._fh.write(format_row(self.rows, sensor_frame, before_ns, after_ns, device_ns))
        self._fh.flush()
        self.rows += 1

    def sync(self) -> None:
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()


@dataclass
class StreamStats:
    """What one stream has done so far (read by the status line and the summary; written by its threads)."""

    grabbed: int = 0
    written: int = 0
    dropped_queue: int = 0
    dropped_sensor: int = 0
    drop_events: list[dict[str, Any]] = field(default_factory=list)
    writer_busy_s: float = 0.0
    first_t_ns: int | None = None
    last_t_ns: int | None = None
    max_queue: int = 0
    fit: RateFit = field(default_factory=RateFit)  # host time against sensor frame: the delivered rate


WriteHook = Callable[[str, int], None]
FrameTapHook = Callable[[str, Any], None]
"""``(camera name, frame)``, called by the grab thread for each frame it grabs; it must return at once (the live
preview's tap, :class:`rig.preview.feed.FrameTap`, drops its copy of the frame rather than wait)."""
"""``(camera name, frame number)``, called by the writer before it writes each frame (benchmarks and tests
inject a writer stall with it: a real sleep in the real writer thread)."""


class CameraStream:
    """Grab thread + bounded queue + writer thread for one camera (``camera`` is an open rig.capture Camera).

    ``wait_when_full``: the grab waits for room instead of dropping (for file sources replayed fast).
    ``priority``: what :func:`rig.record.priority.raise_thread` makes of the grab and writer threads (and of
    the camera's own grab worker, where it has one).
    """

    def __init__(self, name: str, camera: Any, sink: FrameSink, timestamps: TimestampLog, *, queue_frames: int,
                 stall_timeout_s: float, fsync_every_s: float, wait_when_full: bool = False,
                 priority: Priority = "normal", before_write: WriteHook | None = None,
                 frame_tap: FrameTapHook | None = None) -> None:
        self.name = name
        self.frame_tap = frame_tap
        self.camera = camera
        self.sink = sink
        self.timestamps = timestamps
        self.stall_timeout_s = stall_timeout_s
        self.fsync_every_s = fsync_every_s
        self.wait_when_full = wait_when_full
        self.priority: Priority = priority
        self.before_write = before_write
        self.priorities: dict[str, str] = {}
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=queue_frames)
        self.stats = StreamStats()
        self.error: Exception | None = None
        self.error_kind: str | None = None  # "stall", "camera", "write"
        self.ended = threading.Event()  # the source has no more frames (a file) or the grab stopped
        self.done = threading.Event()  # the writer has written everything and closed its files
        self._stop = threading.Event()
        self._last_sensor: int | None = None
        self._last_drop_warn = 0.0
        self._unwarned_drops = 0
        self._grab_thread = threading.Thread(target=self._grab_loop, name=f"grab {name}", daemon=True)
        self._write_thread = threading.Thread(target=self._write_loop, name=f"write {name}", daemon=True)
        self.started_ns = time.monotonic_ns()

    def start(self) -> None:
        self._write_thread.start()
        self._grab_thread.start()

    def stop(self) -> None:
        """Ask the grab thread to stop; the writer then drains the queue and closes the files."""
        self._stop.set()

    def join(self, timeout_s: float | None = None) -> bool:
        """Wait for the writer to finish; -> True when it did within ``timeout_s``."""
        return self.done.wait(timeout_s)

    @property
    def failed(self) -> bool:
        return self.error is not None

    # --- grab ------------------------------------------------------------------------------------

    def _grab_loop(self) -> None:
        from rig.capture import CameraError, CameraStalled

        self.priorities["grab"] = raise_thread("grab", self.priority)
        for tid in getattr(self.camera, "worker_thread_ids", lambda: ())():
            self.priorities["camera worker"] = raise_thread("grab", self.priority, tid)
        try:
            while not self._stop.is_set():
                try:
                    frame = self.camera.read(timeout_s=self.stall_timeout_s)
                except CameraStalled as exc:
                    self._fail("stall", exc)
                    break
                except CameraError as exc:
                    self._fail("camera", exc)
                    break
                if frame is None:
                    log.info("%s: source has no more frames", self.name)
                    break
                self._on_frame(frame)
        except Exception as exc:  # a bug or an unexpected device error: stop this stream, keep the rest
            log.exception("%s: grab thread failed", self.name)
            self._fail("camera", exc)
        finally:
            self.ended.set()
            self.queue.put(None)  # blocking: the writer drains it, so this returns

    def _fail(self, kind: str, exc: Exception) -> None:
        if self.error is None:
            self.error, self.error_kind = exc, kind

    def _on_frame(self, frame: Any) -> None:
        st = self.stats
        st.grabbed += 1
        t_ns = int(frame.t_host_after_ns)
        if st.first_t_ns is None:
            st.first_t_ns = t_ns
        st.last_t_ns = t_ns
        sensor = int(frame.sensor_frame)
        st.fit.add(sensor, t_ns)
        if self._last_sensor is not None and sensor - self._last_sensor > 1:
            lost = sensor - self._last_sensor - 1
            st.dropped_sensor += lost
            self._record_drop("camera", lost, sensor, t_ns)
        self._last_sensor = sensor
        if self.wait_when_full:
            while not self._stop.is_set():
                try:
                    self.queue.put(frame, timeout=0.1)
                    break
                except queue.Full:
                    continue
        else:
            try:
                self.queue.put_nowait(frame)
            except queue.Full:
                st.dropped_queue += 1
                self._record_drop("queue", 1, sensor, t_ns)
        st.max_queue = max(st.max_queue, self.queue.qsize())
        if self.frame_tap is not None:
            try:
                self.frame_tap(self.name, frame)
            except Exception:  # the preview must never end a recording: it is switched off instead
                log.exception("camera %s: the live preview's tap failed; the preview stops showing it", self.name)
                self.frame_tap = None

    def _record_drop(self, where: str, count: int, sensor: int, t_ns: int) -> None:
        t_s = (t_ns - self.started_ns) / 1e9
        events = self.stats.drop_events
        if events and events[-1]["where"] == where and events[-1]["last_sensor_frame"] + count >= sensor - 1 \
                and where == "queue":
            events[-1]["count"] += count
            events[-1]["last_sensor_frame"] = sensor
        else:
            events.append({"where": where, "count": count, "t_s": round(t_s, 3), "sensor_frame": sensor,
                           "last_sensor_frame": sensor})
        now = time.monotonic()
        self._unwarned_drops += count
        if now - self._last_drop_warn >= _DROP_WARN_INTERVAL_S:
            what = ("the writer fell behind: queue full, frame dropped" if where == "queue"
                    else "the camera skipped sensor frames")
            log.warning("%s: DROPPED %d frame%s at %.2f s (%s; %d dropped in all)", self.name, self._unwarned_drops,
                        "s" * (self._unwarned_drops != 1), t_s, what,
                        self.stats.dropped_queue + self.stats.dropped_sensor)
            self._last_drop_warn = now
            self._unwarned_drops = 0

    # --- write -----------------------------------------------------------------------------------

    def _write_loop(self) -> None:
        failed = False
        self.priorities["write"] = raise_thread("write", self.priority)
        last_sync = time.monotonic()
        try:
            while True:
                frame = self.queue.get()
                if frame is None:
                    break
                if failed:
                    continue  # keep draining so the grab thread never blocks on a full queue
                if self.before_write is not None:
                    self.before_write(self.name, self.stats.written)
                t0 = time.perf_counter()
                try:
                    self.sink.write(frame.image)
                    dev = frame.t_device_ns
                    self.timestamps.append(int(frame.sensor_frame), int(frame.t_host_before_ns),
                                           int(frame.t_host_after_ns), None if dev is None else int(dev))
                    if time.monotonic() - last_sync >= self.fsync_every_s:
                        self.timestamps.sync()
                        last_sync = time.monotonic()
                except (MediaError, OSError, ValueError) as exc:
                    self._fail("write", exc)
                    self._stop.set()
                    failed = True
                    continue
                self.stats.writer_busy_s += time.perf_counter() - t0
                self.stats.written += 1
        finally:
            self.close_files()
            self.done.set()

    def close_files(self) -> None:
        for close in (self.sink.close, self.timestamps.close):
            try:
                close()
            except (MediaError, OSError) as exc:
                self._fail("write", exc)

    # --- status ----------------------------------------------------------------------------------

    def measured_fps(self) -> float | None:
        """-> sensor frames per host second (a least-squares fit; first to last with under 3 frames)."""
        st = self.stats
        fitted = st.fit.fps()
        if fitted is not None:
            return fitted
        if st.first_t_ns is None or st.last_t_ns is None or st.grabbed < 2 or st.last_t_ns <= st.first_t_ns:
            return None
        return (st.grabbed + st.dropped_sensor - 1) * 1e9 / (st.last_t_ns - st.first_t_ns)

    def status(self) -> dict[str, Any]:
        """-> the stream's numbers for take.json and the summary."""
        st = self.stats
        fps = self.measured_fps()
        return {"frames": st.written, "grabbed": st.grabbed, "dropped_queue": st.dropped_queue,
                "dropped_camera": st.dropped_sensor, "drops": list(st.drop_events),
                "measured_fps": None if fps is None else round(fps, 3), "max_queue": st.max_queue,
                "writer_busy_s": round(st.writer_busy_s, 3), "bytes": self.sink.bytes_written,
                "span_s": round(st.fit.span_s, 3), "first_sensor_frame": st.fit.first_sensor,
                "last_sensor_frame": st.fit.last_sensor, "priority": dict(self.priorities),
                "error": None if self.error is None else str(self.error), "error_kind": self.error_kind}


__all__ = ["CameraStream", "EncodedSink", "FrameSink", "FrameTapHook", "RawSink", "StreamStats", "TimestampLog",
           "WriteHook",
           "open_sink", "video_name"]
