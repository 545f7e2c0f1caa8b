"""A video file as a camera: replayed at its own frame rate ("realtime") or as fast as it decodes ("fast").

Any file :func:`rig.media.video.open_video` reads works, the raw ``.rawv`` container included. Frames are
decoded on a background thread a few frames ahead, so realtime pacing is set by the monotonic clock,
not by the decoder. With a timestamps CSV (:mod:`rig.media.timestamps`) the replay carries its
``sensor_frame`` numbers and spaces frames by them, so the drops of the original recording show.
With ``buffer_frames`` a realtime replay behaves like a device with that many buffers: frames that
arrive while all buffers are full (a reader that fell behind) are dropped and show as sensor gaps.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Generator
from pathlib import Path
from typing import Literal

import numpy as np

from rig.capture.camera import Camera, CameraError, CameraStalled, Frame, SettingsReport
from rig.capture.opencv_camera import mode_results, not_applicable
from rig.media.timestamps import load_timestamps
from rig.media.video import decoded_frames, probe_video
from rig.session.manifest import CameraSpec

log = logging.getLogger(__name__)


class FileCamera(Camera):
    """Replay ``path`` as camera ``name`` (see the module docstring); ``fps``/``resolution`` become the file's."""

    def __init__(self, path: Path, *, name: str, fps: float, resolution: tuple[int, int],
                 replay: Literal["realtime", "fast"] = "realtime", timestamps: Path | None = None,
                 buffer_frames: int | None = None) -> None:
        if replay not in ("realtime", "fast"):
            raise CameraError(f"camera {name}: replay must be 'realtime' or 'fast', got {replay!r}")
        if buffer_frames is not None and buffer_frames < 1:
            raise CameraError(f"camera {name}: buffer_frames must be >= 1 or None, got {buffer_frames}")
        self.name = name
        self.path = Path(path)
        self.fps = float(fps)
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.replay = replay
        self.timestamps = timestamps
        self.buffer_frames = buffer_frames
        self.fourcc = ""
        self.frames = 0
        self.dropped = 0
        self._gen: Generator[np.ndarray, None, None] | None = None
        self._sensor: np.ndarray | None = None
        self._device: np.ndarray | None = None
        self._first: np.ndarray | None = None

    @property
    def is_open(self) -> bool:
        return self._gen is not None

    def open(self) -> None:
        if self._gen is not None:
            return
        info = probe_video(self.path)
        self.fps, self.resolution, self.fourcc = info.fps, (info.width, info.height), info.fourcc
        if not self.fps > 0:
            raise CameraError(f"camera {self.name}: {self.path} does not say its frame rate; it cannot be replayed")
        limit = info.frames
        if self.timestamps is not None:
            ts = load_timestamps(self.timestamps)
            if len(ts) != info.frames:
                log.warning("camera %s: %s holds %d rows but %s %d frames: replaying the first %d",
                            self.name, self.timestamps, len(ts), self.path.name, info.frames,
                            min(len(ts), info.frames))
            limit = min(len(ts), info.frames)
            self._sensor = ts.sensor_frame[:limit]
            self._device = None if ts.t_device_ns is None else ts.t_device_ns[:limit]
        self.frames = limit
        self._period_ns = 1e9 / self.fps
        self._t0_ns: int | None = None
        self._next_arrival = 0  # next file frame that has not "arrived" yet (realtime)
        self._held: deque[int] = deque()  # arrived, not yet read (a device's filled buffers)
        self._decoded = 0  # next file frame the decoder yields
        self._index = 0
        self._ended = False
        gen = decoded_frames(self.path)
        self._first = next(gen, None)  # starts the decoder thread, so the first read does not wait for it
        self._gen = gen

    def _pop(self) -> np.ndarray | None:
        assert self._gen is not None
        if self._first is not None:
            image, self._first = self._first, None
            return image
        return next(self._gen, None)

    def _sensor_frame(self, k: int) -> int:
        return int(self._sensor[k]) if self._sensor is not None else k

    def _due_ns(self, k: int) -> int:
        assert self._t0_ns is not None
        return self._t0_ns + round((self._sensor_frame(k) - self._sensor_frame(0)) * self._period_ns)

    def _next_index(self, timeout_s: float | None) -> int | None:
        """-> the file frame to deliver now (waiting for it in realtime), None at the end."""
        if self.replay == "fast":
            k = self._next_arrival
            self._next_arrival += 1
            return k if k < self.frames else None
        now = time.monotonic_ns()
        if self._t0_ns is None:
            self._t0_ns = now
        while self._next_arrival < self.frames and self._due_ns(self._next_arrival) <= now:
            if self.buffer_frames is None or len(self._held) < self.buffer_frames:
                self._held.append(self._next_arrival)
            else:
                self.dropped += 1
                log.debug("camera %s: frame %d dropped, the reader is %d frames behind", self.name,
                          self._next_arrival, len(self._held))
            self._next_arrival += 1
        if not self._held:
            if self._next_arrival >= self.frames:
                return None
            wait_s = (self._due_ns(self._next_arrival) - now) / 1e9
            if timeout_s is not None and wait_s > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                raise CameraStalled(f"camera {self.name}: no frame within {timeout_s:g} s (the next frame of "
                                    f"{self.path.name} is due in {wait_s:.2f} s)")
            time.sleep(max(wait_s, 0.0))
            self._held.append(self._next_arrival)
            self._next_arrival += 1
        return self._held.popleft()

    def read(self, timeout_s: float | None = None) -> Frame | None:
        if self._gen is None:
            raise CameraError(f"camera {self.name}: read before open()")
        if self._ended:
            return None
        k = self._next_index(timeout_s)
        before = time.monotonic_ns()
        image = None
        if k is not None:
            while self._decoded <= k:  # frames dropped in between are decoded and discarded
                image = self._pop()
                self._decoded += 1
                if image is None:
                    break
        after = time.monotonic_ns()
        if image is None or k is None:
            self._ended = True
            return None
        sensor = self._sensor_frame(k)
        if self._device is not None and self._device[k] != np.iinfo(np.int64).min:
            t_device: int | None = int(self._device[k])
        else:
            t_device = round(sensor * self._period_ns)  # the frame's media time in the file
        frame = Frame(image, self._index, sensor, before, after, t_device)
        self._index += 1
        return frame

    def apply(self, spec: CameraSpec) -> SettingsReport:
        if self._gen is None:
            raise CameraError(f"camera {self.name}: apply before open()")
        results = mode_results(spec, self.resolution, self.fps, "video file")
        return SettingsReport(self.name, tuple(results + not_applicable(spec, "video file")))

    def properties(self) -> dict[str, float | str]:
        return {"backend": "file", "source": str(self.path), "kind": "file", "replay": self.replay,
                "fourcc": self.fourcc, "width": float(self.resolution[0]), "height": float(self.resolution[1]),
                "fps": self.fps, "frames": float(self.frames), "dropped_late": float(self.dropped),
                "timestamps": str(self.timestamps) if self.timestamps is not None else ""}

    def close(self) -> None:
        gen, self._gen = self._gen, None
        self._first = None
        if gen is not None:
            gen.close()
