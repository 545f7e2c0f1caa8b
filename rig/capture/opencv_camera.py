"""Live cameras through OpenCV: V4L2/UVC devices (index or /dev/videoN) and stream URLs (FFmpeg).

A grab on a live source can block for ever (a camera unplugged mid-take, a stream that stalls), so
:class:`ThreadedCamera` grabs on a worker thread and :meth:`~ThreadedCamera.read` waits for it with a
timeout, raising :class:`~rig.capture.camera.CameraStalled` when none came. A timed-out grab stays
pending: the next ``read`` waits for that same grab instead of starting another.
"""

from __future__ import annotations

import abc
import logging
import math
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nlos_core.errors import UserError
from rig.capture.camera import (
    DEFAULT_TIMEOUT_S,
    FPS_TOLERANCE,
    Camera,
    CameraError,
    CameraStalled,
    Frame,
    SensorCounter,
    SettingResult,
    SettingsReport,
)
from rig.session.manifest import CameraSpec

log = logging.getLogger(__name__)

STREAM_TIMEOUT_MS = 10_000
"""FFmpeg's own open and read timeouts for stream URLs, so a stalled stream's worker thread ends too."""

_CLOSE_WAIT_S = 2.0


@dataclass(frozen=True)
class _Grab:
    got: tuple[np.ndarray, int | None] | None
    before_ns: int
    after_ns: int
    error: BaseException | None = None


class ThreadedCamera(Camera):
    """A camera whose blocking grab runs on a worker thread; subclasses implement ``_open``, ``_grab``, ``_release``."""

    def __init__(self, name: str, fps: float, resolution: tuple[int, int]) -> None:
        self.name = name
        self.fps = float(fps)
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self._requests: queue.Queue[bool] = queue.Queue()
        self._results: queue.Queue[_Grab] = queue.Queue()
        self._pending = False
        self._thread: threading.Thread | None = None
        self._index = 0
        self._counter: SensorCounter | None = None
        self._clock = ""
        self._last_device_ns: int | None = None
        self._ended = False

    # --- what a backend provides -----------------------------------------------------------------

    @abc.abstractmethod
    def _open(self) -> None:
        """Open the source (called once, on the caller's thread)."""

    @abc.abstractmethod
    def _grab(self) -> tuple[np.ndarray, int | None] | None:
        """Block until the next frame -> ``(image, device timestamp ns or None)``, None at the end of the source."""

    @abc.abstractmethod
    def _release(self) -> None:
        """Release the source (never while a ``_grab`` runs)."""

    def describe(self) -> str:
        """How the source is named in messages."""
        return f"camera {self.name}"

    def worker_thread_ids(self) -> tuple[int, ...]:
        """-> the OS thread id of the worker that blocks in the device's grab (the recorder raises its priority)."""
        tid = None if self._thread is None else self._thread.native_id
        return () if tid is None else (tid,)

    # --- the Camera interface --------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self._thread is not None

    def open(self) -> None:
        if self._thread is not None:
            return
        self._open()
        # Fresh queues: a worker left blocked by an earlier close() must not take this one's requests.
        self._requests = queue.Queue()
        self._results = queue.Queue()
        self._pending = False
        self._ended = False
        self._thread = threading.Thread(target=self._work, name=f"grab {self.name}", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        requests, results = self._requests, self._results
        while requests.get():
            before = time.monotonic_ns()
            try:
                got = self._grab()
                error = None
            except Exception as exc:  # reported by read() on the caller's thread
                got, error = None, exc
            results.put(_Grab(got, before, time.monotonic_ns(), error))

    def read(self, timeout_s: float | None = None) -> Frame | None:
        if self._thread is None:
            raise CameraError(f"{self.describe()}: read before open()")
        if self._ended:
            return None
        timeout = DEFAULT_TIMEOUT_S if timeout_s is None else float(timeout_s)
        if not self._pending:
            self._requests.put(True)
            self._pending = True
        try:
            res = self._results.get(timeout=timeout)
        except queue.Empty:
            raise CameraStalled(f"{self.describe()}: no frame within {timeout:g} s: the source stopped delivering "
                                "(unplugged, taken by another program, or a stalled stream)") from None
        self._pending = False
        if res.error is not None:
            if isinstance(res.error, UserError):
                raise res.error
            raise CameraError(f"{self.describe()}: grabbing a frame failed ({res.error})") from res.error
        if res.got is None:
            self._ended = True
            return None
        image, t_device = res.got
        frame = Frame(image, self._index, self._sensor_frame(t_device, res.after_ns), res.before_ns, res.after_ns,
                      t_device)
        self._index += 1
        return frame

    def _sensor_frame(self, t_device_ns: int | None, t_host_ns: int) -> int:
        """Count frame periods on the device clock while it increases, else on the host clock."""
        usable = t_device_ns is not None and (self._last_device_ns is None or t_device_ns > self._last_device_ns)
        if t_device_ns is not None:
            self._last_device_ns = t_device_ns
        clock = "device" if usable else "host"
        if self._counter is None or clock != self._clock:
            start = 0 if self._counter is None else self._counter.next
            self._counter = SensorCounter(self.fps, start)
            self._clock = clock
        return self._counter.count(t_device_ns if usable and t_device_ns is not None else t_host_ns)

    def close(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._requests.put(False)
        thread.join(_CLOSE_WAIT_S)
        if thread.is_alive():
            # Releasing the capture under a blocked grab could crash OpenCV: leave it to the process exit.
            log.warning("%s: a grab is still blocked after %.0f s; the source is left to close at exit",
                        self.describe(), _CLOSE_WAIT_S)
            return
        self._release()


@dataclass(frozen=True)
class _Conventions:
    """How a backend encodes exposure: auto-exposure values and the exposure unit."""

    backend: str
    manual: float
    auto: float
    exposure_unit: str

    def exposure_to_device(self, exposure_ms: float) -> float:
        if self.exposure_unit == "log2 s":
            return float(round(math.log2(exposure_ms / 1000.0)))
        return exposure_ms * 10.0  # V4L2 exposure_time_absolute: units of 100 µs

    def exposure_from_device(self, value: float) -> float:
        if self.exposure_unit == "log2 s":
            return 1000.0 * 2.0 ** value
        return value / 10.0


# V4L2: V4L2_CID_EXPOSURE_AUTO 1 = manual, 3 = aperture priority; exposure_time_absolute in 100 µs.
V4L2 = _Conventions("V4L2", manual=1.0, auto=3.0, exposure_unit="100 us")
# DirectShow (and OpenCV's MSMF emulation): 0.25 manual, 0.75 auto; exposure as log2 of seconds.
DSHOW = _Conventions("DSHOW", manual=0.25, auto=0.75, exposure_unit="log2 s")


def conventions_for(backend: str) -> _Conventions:
    return DSHOW if backend.upper() in ("DSHOW", "MSMF") else V4L2


def fourcc_text(code: float) -> str:
    """A cv2 FOURCC property value -> its four characters (``""`` when none)."""
    c = int(code)
    if c <= 0:
        return ""
    return "".join(chr((c >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00 ")


def mode_results(spec: CameraSpec, got_wh: tuple[int, int], got_fps: float, what: str) -> list[SettingResult]:
    """-> the resolution and fps results of a source whose mode is fixed (a file, a stream)."""
    res_ok = tuple(got_wh) == tuple(spec.resolution)
    fps_ok = abs(got_fps - spec.fps) <= FPS_TOLERANCE * spec.fps
    return [
        SettingResult("resolution", tuple(spec.resolution), tuple(got_wh), res_ok,
                      "" if res_ok else f"the {what} is {got_wh[0]}x{got_wh[1]}; its size cannot be set"),
        SettingResult("fps", spec.fps, got_fps, fps_ok, "" if fps_ok else f"the {what} plays at {got_fps:g} fps"),
    ]


def not_applicable(spec: CameraSpec, what: str) -> list[SettingResult]:
    """-> ok results for the settings a file or stream has no control for, noting so."""
    s = spec.settings
    note = f"not applicable to a {what}"
    return [SettingResult(name, asked, None, True, note) for name, asked in (
        ("pixel_format", spec.pixel_format), ("auto_exposure", s.auto_exposure), ("exposure_ms", s.exposure_ms),
        ("gain", s.gain), ("white_balance_k", s.white_balance_k), ("autofocus", s.autofocus), ("focus", s.focus))]


class OpenCVCamera(ThreadedCamera):
    """A V4L2/UVC device (index or /dev/videoN; CAP_V4L2 on Linux, CAP_ANY elsewhere) or a stream URL (CAP_FFMPEG)."""

    def __init__(self, source: int | str, *, name: str, fps: float, resolution: tuple[int, int],
                 stream: bool = False) -> None:
        super().__init__(name, fps, resolution)
        self.source = source
        self.stream = stream
        self._cap: cv2.VideoCapture | None = None
        self.backend = ""

    def describe(self) -> str:
        kind = "stream" if self.stream else "device"
        return f"camera {self.name} ({kind} {self.source})"

    def _open(self) -> None:
        if self.stream:
            params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, STREAM_TIMEOUT_MS, cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                      STREAM_TIMEOUT_MS]
            cap = cv2.VideoCapture(str(self.source), cv2.CAP_FFMPEG, params)
        else:
            if isinstance(self.source, str):
                dev = Path(self.source)
                if not dev.exists():
                    raise CameraError(f"{self.describe()}: {dev} does not exist (`rig cameras` lists the video "
                                      "devices of this machine)")
                if not os.access(dev, os.R_OK | os.W_OK):
                    raise CameraError(f"{self.describe()}: no permission to open {dev} (add your user to the "
                                      "'video' group and log in again)")
            api = cv2.CAP_V4L2 if sys.platform.startswith("linux") else cv2.CAP_ANY
            cap = cv2.VideoCapture(self.source, api)
        if not cap.isOpened():
            cap.release()
            hint = ("check the URL and that the stream is running" if self.stream else
                    "is it plugged in and not used by another program? `rig cameras` lists what can be opened")
            raise CameraError(f"{self.describe()}: cannot be opened ({hint})")
        self._cap = cap
        self.backend = cap.getBackendName()
        self._read_mode()

    def _read_mode(self) -> None:
        assert self._cap is not None
        w, h = int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w > 0 and h > 0:
            self.resolution = (w, h)
        fps = float(self._cap.get(cv2.CAP_PROP_FPS))
        if fps > 0:
            self.fps = fps

    def _grab(self) -> tuple[np.ndarray, int | None] | None:
        assert self._cap is not None
        if not self._cap.grab():
            if self.stream:
                return None
            raise CameraError(f"{self.describe()}: the device stopped delivering frames (unplugged?)")
        ok, image = self._cap.retrieve()
        if not ok or image is None:
            raise CameraError(f"{self.describe()}: a grabbed frame could not be decoded")
        msec = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
        # Streams count media time from 0; a device reporting 0 gives no timestamp.
        t_device = round(msec * 1e6) if msec > 0 or (self.stream and msec == 0) else None
        if image.ndim == 2:
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
        return np.ascontiguousarray(image), t_device

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _require_idle(self) -> cv2.VideoCapture:
        if self._cap is None:
            raise CameraError(f"{self.describe()}: not open")
        if self._pending:
            raise CameraError(f"{self.describe()}: settings cannot change while a grab is pending")
        return self._cap

    def apply(self, spec: CameraSpec) -> SettingsReport:
        cap = self._require_idle()
        if self.stream:
            self._read_mode()
            fixed = mode_results(spec, self.resolution, self.fps, "stream") + not_applicable(spec, "stream")
            return SettingsReport(self.name, tuple(fixed))
        conv = conventions_for(self.backend)
        results: list[SettingResult] = []

        # Format, size and rate interact (V4L2 negotiates them together): set all three, then read back.
        fourcc_ok = True
        if spec.pixel_format:
            code = cv2.VideoWriter.fourcc(*spec.pixel_format.ljust(4)[:4])
            fourcc_ok = cap.set(cv2.CAP_PROP_FOURCC, code)
        size_ok = cap.set(cv2.CAP_PROP_FRAME_WIDTH, spec.resolution[0])
        size_ok = cap.set(cv2.CAP_PROP_FRAME_HEIGHT, spec.resolution[1]) and size_ok
        fps_ok = cap.set(cv2.CAP_PROP_FPS, spec.fps)
        self._read_mode()
        got_fourcc = fourcc_text(cap.get(cv2.CAP_PROP_FOURCC))
        if spec.pixel_format:
            ok = got_fourcc.upper() == spec.pixel_format.upper()
            why = "" if ok else _refused(fourcc_ok, "the device does not offer it at this size")
            results.append(SettingResult("pixel_format", spec.pixel_format, got_fourcc, ok, why))
        else:
            results.append(SettingResult("pixel_format", None, got_fourcc, True, "not set: the device's default"))
        ok = self.resolution == tuple(spec.resolution)
        results.append(SettingResult("resolution", tuple(spec.resolution), self.resolution, ok,
                                     "" if ok else _refused(size_ok, "the device picked its nearest mode")))
        ok = abs(self.fps - spec.fps) <= FPS_TOLERANCE * spec.fps
        results.append(SettingResult("fps", spec.fps, self.fps, ok,
                                     "" if ok else _refused(fps_ok, "not offered in this format and size")))

        s = spec.settings
        # Manual exposure first: V4L2 devices ignore an exposure time while auto exposure is on.
        want = conv.auto if s.auto_exposure else conv.manual
        set_ok = cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, want)
        raw = float(cap.get(cv2.CAP_PROP_AUTO_EXPOSURE))
        got_auto: object = (True if _close(raw, conv.auto) else False if _close(raw, conv.manual)
                            else f"unknown ({raw:g})")
        ok = got_auto == s.auto_exposure
        results.append(SettingResult("auto_exposure", s.auto_exposure, got_auto, ok,
                                     f"{conv.backend} value {raw:g}" + ("" if ok else "; " + _refused(set_ok))))
        if s.exposure_ms is not None and not s.auto_exposure:
            set_ok = cap.set(cv2.CAP_PROP_EXPOSURE, conv.exposure_to_device(s.exposure_ms))
            got = conv.exposure_from_device(float(cap.get(cv2.CAP_PROP_EXPOSURE)))
            ok = abs(got - s.exposure_ms) <= max(0.05 * s.exposure_ms, 0.1)
            results.append(SettingResult("exposure_ms", s.exposure_ms, round(got, 3), ok,
                                         f"{conv.backend} units of {conv.exposure_unit}"
                                         + ("" if ok else "; " + _refused(set_ok))))
        else:
            results.append(_kept("exposure_ms", s.exposure_ms, conv.exposure_from_device(
                float(cap.get(cv2.CAP_PROP_EXPOSURE))), "auto exposure" if s.auto_exposure else ""))
        results.append(self._set_number(cap, "gain", cv2.CAP_PROP_GAIN, s.gain, abs_tol=0.5, rel_tol=0.02))
        if s.white_balance_k is not None:
            results.append(self._set_switch(cap, "auto_white_balance", cv2.CAP_PROP_AUTO_WB, False))
        results.append(self._set_number(cap, "white_balance_k", cv2.CAP_PROP_WB_TEMPERATURE, s.white_balance_k,
                                        abs_tol=50.0, rel_tol=0.01))
        results.append(self._set_switch(cap, "autofocus", cv2.CAP_PROP_AUTOFOCUS, s.autofocus))
        focus = None if s.autofocus else s.focus
        results.append(self._set_number(cap, "focus", cv2.CAP_PROP_FOCUS, focus, abs_tol=1.0, rel_tol=0.02))
        report = SettingsReport(self.name, tuple(results))
        log.info("%s", report.format())
        return report

    @staticmethod
    def _set_number(cap: cv2.VideoCapture, name: str, prop: int, asked: float | None, *, abs_tol: float,
                    rel_tol: float) -> SettingResult:
        if asked is None:
            return _kept(name, None, float(cap.get(prop)))
        set_ok = cap.set(prop, asked)
        got = float(cap.get(prop))
        ok = abs(got - asked) <= max(abs_tol, rel_tol * abs(asked))
        return SettingResult(name, asked, got, ok, "" if ok else _refused(set_ok))

    @staticmethod
    def _set_switch(cap: cv2.VideoCapture, name: str, prop: int, asked: bool) -> SettingResult:
        set_ok = cap.set(prop, 1.0 if asked else 0.0)
        raw = float(cap.get(prop))
        got: object = bool(raw) if raw in (0.0, 1.0) else f"unknown ({raw:g})"
        ok = got == asked
        return SettingResult(name, asked, got, ok, "" if ok else _refused(set_ok))

    def properties(self) -> dict[str, float | str]:
        props: dict[str, float | str] = {"backend": self.backend or "not open", "source": str(self.source),
                                         "kind": "stream" if self.stream else "device"}
        if self._cap is None:
            return props
        props["fourcc"] = fourcc_text(self._cap.get(cv2.CAP_PROP_FOURCC))
        for key, prop in (("width", cv2.CAP_PROP_FRAME_WIDTH), ("height", cv2.CAP_PROP_FRAME_HEIGHT),
                          ("fps", cv2.CAP_PROP_FPS), ("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE),
                          ("exposure", cv2.CAP_PROP_EXPOSURE), ("gain", cv2.CAP_PROP_GAIN),
                          ("auto_wb", cv2.CAP_PROP_AUTO_WB), ("wb_temperature", cv2.CAP_PROP_WB_TEMPERATURE),
                          ("autofocus", cv2.CAP_PROP_AUTOFOCUS), ("focus", cv2.CAP_PROP_FOCUS),
                          ("brightness", cv2.CAP_PROP_BRIGHTNESS), ("contrast", cv2.CAP_PROP_CONTRAST),
                          ("buffersize", cv2.CAP_PROP_BUFFERSIZE)):
            if not self._pending:  # a property read must not race a grab on the worker thread
                props[key] = float(self._cap.get(prop))
        return props


def _close(a: float, b: float) -> bool:
    return abs(a - b) < 1e-6


def _refused(set_ok: bool, otherwise: str = "the device kept another value") -> str:
    return "the device refused the setting or lacks the control" if not set_ok else otherwise


def _kept(name: str, asked: float | None, got: float, why: str = "") -> SettingResult:
    note = f"not set ({why}): the device's value kept" if why else "not set: the device's value kept"
    return SettingResult(name, asked, got, True, note)
