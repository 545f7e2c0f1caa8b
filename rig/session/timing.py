"""Did a recorded take run at its asked rate, and do its two streams cover the same time?

Shared by the recorder (the take summary and take.json, from what the grab threads saw) and
``rig check`` (from the timestamps CSVs): a stream whose frames arrived below ``RATE_FLOOR`` x the
asked rate on the host clock, or whose frames cover a time that differs from the other stream's by more
than ``DURATION_TOLERANCE_S``, is an error. Either means the video, played at its nominal rate, is
not the time it was recorded over: a source that could not keep up (a slow decoder, a camera that
lowered its rate in the dark, a USB link that is too slow) looks complete and dropped nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

RATE_FLOOR = 0.98
"""A stream measured below this fraction of its asked frame rate is an error."""

DURATION_TOLERANCE_S = 0.5
"""Largest difference, seconds, between the times the two streams of a take cover."""

MIN_RATE_SPAN_S = 1.0
"""Streams shorter than this (host clock) are not rate-checked: too few frames to measure."""


@dataclass(frozen=True)
class StreamTiming:
    """One stream's timing: asked rate, measured rate (None: not measurable) and the time its frames cover.

    ``covered_s`` is ``(last - first sensor frame + 1) / asked fps``: how long the video lasts played at
    its nominal rate, drops included (they are reported as drops, not as a short stream).
    """

    name: str
    asked_fps: float
    measured_fps: float | None
    covered_s: float | None
    span_s: float = 0.0


class RateFit:
    """Running least-squares fit of host time against sensor frame number: -> the frame rate.

    One frame that comes late (a busy machine) moves the fit by little, unlike first-to-last; a source that
    falls behind for good moves it all the way. O(1) memory: the recorder feeds it frame by frame.
    """

    def __init__(self) -> None:
        self.n = 0
        self._x0: int | None = None
        self._t0: int = 0
        self._mean_x = self._mean_t = self._sxx = self._sxt = 0.0
        self.first_sensor: int | None = None
        self.last_sensor: int | None = None
        self.first_t_ns: int | None = None
        self.last_t_ns: int | None = None

    def add(self, sensor_frame: int, t_ns: int) -> None:
        """Add one frame: its sensor frame number and host time (ns)."""
        if self._x0 is None:
            self._x0, self._t0 = sensor_frame, t_ns
            self.first_sensor, self.first_t_ns = sensor_frame, t_ns
        self.last_sensor, self.last_t_ns = sensor_frame, t_ns
        x = float(sensor_frame - self._x0)
        t = (t_ns - self._t0) / 1e9
        self.n += 1
        dx = x - self._mean_x  # Welford's update: no cancellation over hours of frames
        self._mean_x += dx / self.n
        self._mean_t += (t - self._mean_t) / self.n
        self._sxx += dx * (x - self._mean_x)
        self._sxt += dx * (t - self._mean_t)

    @property
    def span_s(self) -> float:
        """Host seconds from the first frame to the last."""
        if self.first_t_ns is None or self.last_t_ns is None:
            return 0.0
        return (self.last_t_ns - self.first_t_ns) / 1e9

    def fps(self) -> float | None:
        """-> sensor frames per host second (the fitted slope), None with fewer than 3 frames."""
        if self.n < 3 or self._sxx <= 0 or self._sxt <= 0:
            return None
        return self._sxx / self._sxt

    def covered_s(self, asked_fps: float) -> float | None:
        """-> ``(last - first sensor frame + 1) / asked_fps``, None before the first frame."""
        if self.first_sensor is None or self.last_sensor is None or not asked_fps > 0:
            return None
        return (self.last_sensor - self.first_sensor + 1) / asked_fps


def fit_timestamps(sensor_frame: np.ndarray, t_host_ns: np.ndarray) -> RateFit:
    """(N,) sensor frames and (N,) host times ns -> their :class:`RateFit` (as the recorder measures)."""
    fit = RateFit()
    if len(sensor_frame) < 3:
        for s, t in zip(sensor_frame, t_host_ns, strict=True):
            fit.add(int(s), int(t))
        return fit
    # Vectorised equivalent of feeding add() row by row.
    x = (sensor_frame - sensor_frame[0]).astype(np.float64)
    t = (t_host_ns - t_host_ns[0]).astype(np.float64) / 1e9
    fit.n = len(x)
    fit._x0, fit._t0 = int(sensor_frame[0]), int(t_host_ns[0])
    fit._mean_x, fit._mean_t = float(x.mean()), float(t.mean())
    fit._sxx = float(np.sum((x - fit._mean_x) ** 2))
    fit._sxt = float(np.sum((x - fit._mean_x) * (t - fit._mean_t)))
    fit.first_sensor, fit.last_sensor = int(sensor_frame[0]), int(sensor_frame[-1])
    fit.first_t_ns, fit.last_t_ns = int(t_host_ns[0]), int(t_host_ns[-1])
    return fit


def rate_error(s: StreamTiming) -> str | None:
    """-> why ``s`` ran too slowly, or None (also None where it is too short to measure)."""
    if s.measured_fps is None or s.span_s < MIN_RATE_SPAN_S or not math.isfinite(s.measured_fps):
        return None
    if s.measured_fps >= RATE_FLOOR * s.asked_fps:
        return None
    covered = f": its {s.covered_s:.2f} s of video took {s.span_s:.2f} s to record" if s.covered_s else ""
    return (f"camera {s.name} delivered {s.measured_fps:.2f} fps, below {RATE_FLOOR:g} x the asked "
            f"{s.asked_fps:g} fps{covered} (the source could not keep up)")


def duration_error(a: StreamTiming, b: StreamTiming, tolerance_s: float = DURATION_TOLERANCE_S) -> str | None:
    """-> why streams ``a`` and ``b`` do not cover the same time, or None."""
    if a.covered_s is None or b.covered_s is None or abs(a.covered_s - b.covered_s) <= tolerance_s:
        return None
    return (f"camera {a.name}'s frames cover {a.covered_s:.2f} s at {a.asked_fps:g} fps but camera {b.name}'s "
            f"{b.covered_s:.2f} s at {b.asked_fps:g} fps: more than {tolerance_s:.2g} s apart")


def timing_errors(streams: list[StreamTiming], tolerance_s: float = DURATION_TOLERANCE_S) -> list[str]:
    """-> every rate error of ``streams``, then the duration error of the first two (a take has two)."""
    errors = [e for e in (rate_error(s) for s in streams) if e]
    if len(streams) >= 2:
        d = duration_error(streams[0], streams[1], tolerance_s)
        if d:
            errors.append(d)
    return errors


__all__ = ["DURATION_TOLERANCE_S", "MIN_RATE_SPAN_S", "RATE_FLOOR", "RateFit", "StreamTiming", "duration_error",
           "fit_timestamps", "rate_error", "timing_errors"]
