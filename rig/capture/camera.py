"""The camera interface of the capture rig: frames with timestamps, settings applied and read back.

A :class:`Camera` is made by :func:`rig.capture.factory.open_camera` from a manifest's
:class:`~rig.session.manifest.CameraSpec` and is not opened yet: call :meth:`Camera.open` (or use it as a
context manager, which opens it), then :meth:`Camera.apply` the spec's settings and give the :class:`SettingsReport` to
:func:`check_settings`. :meth:`Camera.read` returns :class:`Frame` objects and never waits forever:
a source that stops delivering raises :class:`CameraStalled`.

Backends: a V4L2/UVC device or stream URL through OpenCV (:mod:`rig.capture.opencv_camera`), and a
video file replayed at its own rate or as fast as possible (:mod:`rig.capture.file_camera`).
"""

from __future__ import annotations

import abc
import logging
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from nlos_core.errors import UserError
from rig.session.manifest import CameraSpec

log = logging.getLogger(__name__)

DEFAULT_TIMEOUT_S = 5.0
"""How long :meth:`Camera.read` waits for a live source when no ``timeout_s`` is given (UVC cameras
can take a second or two to deliver the first frame after opening)."""

FPS_TOLERANCE = 0.01
"""Largest relative difference between the frame rate asked and the one a camera reports (as rig check)."""


@dataclass(frozen=True, eq=False)  # eq on image arrays would be ambiguous: frames compare by identity
class Frame:
    """One grabbed frame with its timestamps.

    Attributes:
        image: (H, W, 3) uint8 BGR.
        index: running count of frames this camera has returned, from 0.
        sensor_frame: the device's frame counter where known, else derived: file replay gives the frame's
            index in the file (or the timestamps CSV's ``sensor_frame``), live devices count frame periods
            between device timestamps (or host times) so that a gap > 1.5 periods shows as skipped numbers.
        t_host_before_ns: ``time.monotonic_ns()`` just before the grab.
        t_host_after_ns: ``time.monotonic_ns()`` just after it.
        t_device_ns: the source's own timestamp (OpenCV's ``CAP_PROP_POS_MSEC`` for devices and streams,
            the frame's media time or the CSV's ``t_device_ns`` for files), None where there is none.
    """

    image: np.ndarray
    index: int
    sensor_frame: int
    t_host_before_ns: int
    t_host_after_ns: int
    t_device_ns: int | None


@dataclass(frozen=True)
class SettingResult:
    """One setting asked of a camera and what it reports back; ``ok`` is False where the device refused."""

    name: str
    asked: object
    got: object
    ok: bool
    note: str = ""


@dataclass(frozen=True)
class SettingsReport:
    """Every setting :meth:`Camera.apply` tried on camera ``camera``, in the order it tried them."""

    camera: str
    results: tuple[SettingResult, ...]

    def failures(self) -> tuple[SettingResult, ...]:
        return tuple(r for r in self.results if not r.ok)

    def result(self, name: str) -> SettingResult | None:
        """The result of setting ``name`` (e.g. ``"resolution"``), None when it was not tried."""
        for r in self.results:
            if r.name == name:
                return r
        return None

    def format(self) -> str:
        """A table, one line per setting: name, asked, got, ok / REFUSED, note."""
        lines = [f"camera {self.camera}: settings"]
        for r in self.results:
            mark = "ok" if r.ok else "REFUSED"
            note = f"  ({r.note})" if r.note else ""
            lines.append(f"  {r.name:<16} asked {_show(r.asked):<14} got {_show(r.got):<14} {mark}{note}")
        n = len(self.failures())
        lines.append(f"  {n} setting{'s' * (n != 1)} not accepted" if n else "  all settings accepted")
        return "\n".join(lines)


def _show(value: object) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple) and len(value) == 2 and all(isinstance(v, int) for v in value):
        return f"{value[0]}x{value[1]}"
    return "-" if value is None else str(value)


class CameraError(UserError):
    """A camera that cannot be opened, refuses a required setting or stops working."""


class CameraStalled(CameraError):  # noqa: N818 - the name the recorder uses
    """No frame arrived within the timeout given to :meth:`Camera.read`."""


class Camera(abc.ABC):
    """A frame source: open, apply settings, read frames with timestamps, close.

    ``fps`` and ``resolution`` are what the source runs at: the spec's values until opened, then what
    the device or file reports.
    """

    name: str
    fps: float
    resolution: tuple[int, int]

    @abc.abstractmethod
    def open(self) -> None:
        """Open the source (a no-op when already open); CameraError / MediaError when it cannot be opened."""

    @abc.abstractmethod
    def apply(self, spec: CameraSpec) -> SettingsReport:
        """Set resolution, fps, pixel format, manual exposure, gain, white balance and autofocus off as
        ``spec`` asks; read each back and report what the source did not accept."""

    @abc.abstractmethod
    def read(self, timeout_s: float | None = None) -> Frame | None:
        """The next frame; None at the end of a file source; CameraStalled after ``timeout_s``
        (default :data:`DEFAULT_TIMEOUT_S` for live sources) without a frame."""

    @abc.abstractmethod
    def properties(self) -> dict[str, float | str]:
        """What the source reports about itself now (backend, mode, exposure, ...), for logs and summaries."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the source (safe to call twice)."""

    @property
    @abc.abstractmethod
    def is_open(self) -> bool: ...

    def __enter__(self) -> Camera:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


class SensorCounter:
    """Derive a frame counter from timestamps: +1 per frame, + the periods skipped where a gap > 1.5 periods.

    Counting gap by gap (not from the first frame) keeps a camera whose real rate differs slightly from
    the nominal one from drifting into made-up drops.
    """

    def __init__(self, fps: float, start: int = 0) -> None:
        self.period_ns = 1e9 / fps
        self.next = start
        self._last_ns: int | None = None

    def count(self, t_ns: int) -> int:
        """-> the sensor frame number of a frame stamped ``t_ns`` (device or host clock, one clock throughout)."""
        if self._last_ns is None:
            n = self.next
        else:
            gap = (t_ns - self._last_ns) / self.period_ns
            n = self.next - 1 + (max(1, round(gap)) if gap > 1.5 else 1)
        self._last_ns = t_ns
        self.next = n + 1
        return n


def check_settings(report: SettingsReport, spec: CameraSpec, *, name: str) -> list[str]:
    """-> warnings, one per setting the camera did not accept.

    Raises one CameraError naming every problem: a resolution the camera does not deliver (the take's
    video would not be the size the manifest says) and, for the wall camera, auto exposure on (asked for,
    or not turned off by the device) unless ``spec.allow_auto_exposure`` is set. For any other camera
    auto exposure is a warning.
    """
    key = f"cameras.{name}"
    warnings: list[str] = []
    errors: list[str] = []
    res = report.result("resolution")
    if res is not None and not res.ok:
        errors.append(f"camera {name}: delivers {_show(res.got)} frames, expected {key}.resolution "
                      f"{_show(res.asked)}{f' ({res.note})' if res.note else ''}")
    ae = report.result("auto_exposure")
    auto_on = spec.settings.auto_exposure or (ae is not None and not ae.ok)
    if auto_on and not spec.allow_auto_exposure:
        how = ("the manifest asks for it" if spec.settings.auto_exposure
               else f"the camera did not turn it off{f': {ae.note}' if ae is not None and ae.note else ''}")
        if name == "wall":
            errors.append(f"camera {name}: auto exposure is on ({how}); it changes the wall's brightness "
                              f"mid-take and hides the signal. Set {key}.settings.auto_exposure: false (and check "
                              f"the camera accepts manual exposure with `rig cameras`), or {key}.allow_auto_exposure:"
                              " true to record with it on purpose")
        warnings.append(f"camera {name}: auto exposure is on ({how}): the brightness the pulse detection sees "
                        "may drift")
    for r in report.failures():
        if r.name in ("resolution", "auto_exposure"):
            continue
        note = f" ({r.note})" if r.note else ""
        warnings.append(f"camera {name}: {r.name} asked {_show(r.asked)}, got {_show(r.got)}{note}")
    if errors:
        raise CameraError("; ".join(errors))
    for w in warnings:
        log.warning("%s", w)
    return warnings
