"""The preview's frames: one reader thread per camera (``rig preview``), or a tap on the recorder's grab path.

A :class:`CameraFeed` opens a camera through :func:`rig.capture.factory.open_camera` (the drivers ``rig record``
uses: devices, streams, video files, ``.rawv``), applies the manifest's settings, and reads every frame; a file
source starts again at its end, so a short simulated take plays as a live camera would. Each frame goes to
a :class:`ViewSink`: the newest frame (for the views), the pulse region's mean brightness (the pulse trace:
every frame, so a 0.2 s pulse shows however slowly the page polls), the measured frame rate and the drops
(gaps in the sensor frame numbers).

A :class:`FrameTap` is the same sink fed by ``rig record``'s grab threads: :meth:`FrameTap.offer` never blocks
(it takes the sink's lock only if free, and drops the preview's copy of the frame when it is busy), so the
recorder never waits for the preview.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.errors import UserError
from rig.capture.camera import Camera, CameraError, Frame, SettingsReport
from rig.capture.factory import open_camera, source_kind
from rig.session.manifest import CameraSpec

log = logging.getLogger(__name__)

#: Pulse-trace samples kept per camera (about 10 s at 30 fps).
TRACE_LEN = 300
#: The frame rate is measured over this window.
FPS_WINDOW_S = 2.0


def roi_mean(image: np.ndarray, roi_px: tuple[int, int, int, int] | None) -> float:
    """(H, W, 3) uint8 image, region [x, y, w, h] (clipped to the image; None: a centre box) -> mean grey level."""
    h, w = image.shape[:2]
    if roi_px is None:
        x, y, rw, rh = w // 2 - 4, h // 2 - 4, 8, 8
    else:
        x, y, rw, rh = roi_px
    x0, y0 = max(0, min(w - 1, x)), max(0, min(h - 1, y))
    x1, y1 = max(x0 + 1, min(w, x + rw)), max(y0 + 1, min(h, y + rh))
    return float(image[y0:y1, x0:x1].mean())


@dataclass(frozen=True)
class Snapshot:
    """The newest frame of a camera and its counters, as the views read them."""

    image: np.ndarray | None
    seq: int
    frames: int
    dropped: int
    fps: float
    t_ns: int


class ViewSink:
    """Keeps the newest frame, the pulse trace, the frame rate and the drops of one camera (thread safe)."""

    def __init__(self, name: str, roi_px: tuple[int, int, int, int] | None) -> None:
        self.name = name
        self.roi_px = roi_px
        self.lock = threading.Lock()
        self._image: np.ndarray | None = None
        self._seq = 0
        self._frames = 0
        self._dropped = 0
        self._last_sensor: int | None = None
        self._times: deque[int] = deque()
        self._t_ns = 0
        self.trace: deque[tuple[int, float]] = deque(maxlen=TRACE_LEN)
        self.error: str | None = None
        # Called with every frame, on the reading thread; each must return at once (the live tracker's queue).
        self.listeners: list[Callable[[Frame], None]] = []

    def _put_locked(self, frame: Frame) -> None:
        now = frame.t_host_after_ns
        self._image = frame.image
        self._seq += 1
        self._frames += 1
        self._t_ns = now
        if self._last_sensor is not None and frame.sensor_frame > self._last_sensor + 1:
            self._dropped += frame.sensor_frame - self._last_sensor - 1
        self._last_sensor = frame.sensor_frame
        self._times.append(now)
        while self._times and self._times[0] < now - FPS_WINDOW_S * 1e9:
            self._times.popleft()
        self.trace.append((now, roi_mean(frame.image, self.roi_px)))

    def put(self, frame: Frame) -> None:
        with self.lock:
            self._put_locked(frame)
        for listener in self.listeners:
            listener(frame)

    def restart_counting(self) -> None:
        """A file source started again from its first frame: its sensor numbers start again too."""
        with self.lock:
            self._last_sensor = None

    def snapshot(self) -> Snapshot:
        with self.lock:
            fps = 0.0
            if len(self._times) >= 2:
                fps = (len(self._times) - 1) / max((self._times[-1] - self._times[0]) / 1e9, 1e-9)
            return Snapshot(self._image, self._seq, self._frames, self._dropped, fps, self._t_ns)

    def trace_since(self, t_ns: int) -> list[tuple[int, float]]:
        with self.lock:
            return [s for s in self.trace if s[0] > t_ns]


class FrameTap(ViewSink):
    """A sink the recorder's grab thread offers frames to; never blocks it (see the module's text)."""

    def __init__(self, name: str, roi_px: tuple[int, int, int, int] | None) -> None:
        super().__init__(name, roi_px)
        self.skipped = 0

    def offer(self, frame: Frame) -> None:
        """Hand the preview a frame, or drop the preview's copy when the preview is reading (no waiting)."""
        if not self.lock.acquire(blocking=False):
            self.skipped += 1
            return
        try:
            self._put_locked(frame)
        finally:
            self.lock.release()


class CameraFeed:
    """Reads camera ``name`` on a thread into a :class:`ViewSink`; see the module's text.

    ``wrap`` may put a layer round the opened camera (the simulated pulse light's LED, for demos and tests);
    ``opener()`` -> an unopened Camera replaces :func:`rig.capture.factory.open_camera` (benchmarks).
    """

    def __init__(self, name: str, spec: CameraSpec, folder: Path, *,
                 wrap: Callable[[Camera], Camera] | None = None, opener: Callable[[], Camera] | None = None) -> None:
        self.name = name
        self.spec = spec
        self.folder = Path(folder)
        self.sink = ViewSink(name, spec.pulse_roi_px)
        self.is_file = source_kind(spec.source) == "file"
        self._wrap = wrap
        self._opener = opener
        self._camera: Camera | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"preview-{name}", daemon=True)
        self._requests: deque[tuple[CameraSpec, threading.Event, list[Any]]] = deque()
        self.report: SettingsReport | None = None
        self.properties: dict[str, float | str] = {}
        self.restarts = 0

    def _open(self) -> Camera:
        cam = self._opener() if self._opener is not None else open_camera(self.spec, name=self.name,
                                                                            folder=self.folder, replay="realtime")
        if self._wrap is not None:
            cam = self._wrap(cam)
        cam.open()
        self.report = cam.apply(self.spec)
        self.properties = cam.properties()
        return cam

    def start(self) -> CameraFeed:
        """Open the camera here (so a source that cannot be opened is reported at once) and start reading."""
        self._camera = self._open()
        self._thread.start()
        return self

    def apply(self, spec: CameraSpec, timeout_s: float = 5.0) -> SettingsReport:
        """Ask the camera for ``spec``'s settings between two frames -> what it read back."""
        done = threading.Event()
        out: list[Any] = []
        self._requests.append((spec, done, out))
        if not done.wait(timeout_s):
            raise CameraError(f"camera {self.name}: the settings were not applied within {timeout_s:g} s")
        if isinstance(out[0], BaseException):
            raise out[0]
        report: SettingsReport = out[0]
        return report

    def _serve_requests(self, cam: Camera) -> None:
        while self._requests:
            spec, done, out = self._requests.popleft()
            try:
                report = cam.apply(spec)
                self.spec = replace(self.spec, settings=spec.settings)
                self.report = report
                self.properties = cam.properties()
                out.append(report)
            except UserError as exc:
                out.append(exc)
            done.set()

    def _run(self) -> None:
        cam = self._camera
        try:
            while not self._stop.is_set() and cam is not None:
                self._serve_requests(cam)
                frame = cam.read(timeout_s=1.0)
                if frame is None:
                    if not self.is_file:
                        self.sink.error = f"camera {self.name}: the source ended"
                        return
                    cam.close()  # a file source plays again from its start, as a live camera goes on
                    self.restarts += 1
                    cam = self._camera = self._open()
                    self.sink.restart_counting()
                    continue
                self.sink.put(frame)
        except UserError as exc:
            self.sink.error = str(exc)
            log.warning("%s", exc)
        finally:
            if cam is not None:
                cam.close()

    def stop(self) -> None:
        """Stop reading and release the camera (waits for the thread; safe to call twice)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)
        if self._camera is not None:
            self._camera.close()


def now_ns() -> int:
    return time.monotonic_ns()
