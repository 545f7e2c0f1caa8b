"""Clocks of the two recordings, dropped frames, timestamps and the pulse light's exposure.

True time ``t`` is in seconds from the start of the take. A stream's frame ``k`` is exposed over
``[start_s + k P, start_s + (k + 1) P)`` with ``P = 1 / (fps * (1 + drift_ppm 1e-6))``: the
camera believes it runs at ``fps`` but its crystal is off by ``drift_ppm``. The continuous frame
coordinate of ``t`` is ``(t - start_s) / P`` (contracts: frame k is exposed over [k, k+1)).
With a rolling shutter, row r of H starts ``readout * P * (r + 0.5) / H`` later than row 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StreamClock:
    """When each sensor frame of one stream was exposed."""

    fps: float
    start_s: float
    drift_ppm: float
    n_frames: int
    readout: float = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / (self.fps * (1.0 + self.drift_ppm * 1e-6))

    def frame_start_s(self, k: np.ndarray | float) -> np.ndarray:
        """(N,) frame coordinates -> (N,) s: true time of the start of exposure (row 0)."""
        return self.start_s + np.asarray(k, float) * self.period_s

    def frame_coord(self, t_s: np.ndarray | float) -> np.ndarray:
        """(N,) s -> (N,) continuous frame coordinates."""
        return (np.asarray(t_s, float) - self.start_s) / self.period_s

    def mid_exposure_s(self, k: np.ndarray) -> np.ndarray:
        """(N,) sensor frames -> (N,) s: mid-exposure of the frame's centre row."""
        return self.frame_start_s(np.asarray(k, float) + 0.5 + 0.5 * self.readout)


def frame_map(src: StreamClock, dst: StreamClock) -> tuple[float, float]:
    """``(scale, offset)`` with ``dst_frame = scale * src_frame + offset`` (the same instant)."""
    scale = src.period_s / dst.period_s
    offset = (src.start_s - dst.start_s) / dst.period_s
    return scale, offset


def exposure_window_s(clock: StreamClock, k: int, shutter: float = 1.0) -> tuple[float, float]:
    """True times when row 0's shutter opens and closes for sensor frame ``k``.

    The shutter is open for ``shutter`` of the period, centred on mid-frame, so that ``k + 0.5``
    stays the frame's mid-exposure (contracts) whatever the exposure time.
    """
    t_open = float(clock.frame_start_s(k + 0.5 - shutter / 2))
    return t_open, t_open + shutter * clock.period_s


def exposure_fraction(clock: StreamClock, k: int, pulses_s: np.ndarray, rows: np.ndarray,
                      height: int, shutter: float = 1.0) -> np.ndarray:
    """Fraction of each row's exposure of sensor frame ``k`` during which the light was on.

    ``pulses_s`` (P, 2) on/off times; ``rows`` (R,) row indices of an image ``height`` rows tall.
    -> (R,) float in [0, 1].
    """
    P = clock.period_s
    t_open, _ = exposure_window_s(clock, k, shutter)
    start = t_open + clock.readout * P * (np.asarray(rows, float) + 0.5) / height
    end = start + shutter * P
    total = np.zeros(len(start))
    for on, off in np.asarray(pulses_s, float).reshape(-1, 2):
        total += np.clip(np.minimum(end, off) - np.maximum(start, on), 0.0, None)
    return total / (shutter * P)


def choose_drops(rng: np.random.Generator, n_frames: int, prob: float, forced: tuple[int, ...] = ()) -> np.ndarray:
    """-> (n_frames,) bool: which sensor frames the recorder lost (never the first or last)."""
    dropped = rng.random(n_frames) < prob
    for k in forced:
        if 0 <= k < n_frames:
            dropped[k] = True
    dropped[0] = dropped[-1] = False
    return dropped


def host_timestamps_ns(rng: np.random.Generator, clock: StreamClock, sensor_frames: np.ndarray,
                       host_offset_s: float, latency_s: float = 0.012, jitter_s: float = 0.002
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Host monotonic times just before and after each grab of the recorded ``sensor_frames``.

    A grab returns after the frame's readout plus a USB/driver latency with exponential jitter;
    it was entered when the previous grab returned (plus a little processing time).
    -> (before (N,) int64 ns, after (N,) int64 ns).
    """
    end_s = clock.frame_start_s(np.asarray(sensor_frames, float) + 1.0 + clock.readout)
    after = end_s + latency_s + rng.exponential(jitter_s, len(end_s))
    after = np.maximum.accumulate(after)
    before = np.empty_like(after)
    before[0] = after[0] - clock.period_s
    before[1:] = after[:-1] + rng.uniform(0.0002, 0.0008, len(after) - 1)
    before = np.minimum(before, after - 1e-5)
    to_ns = 1e9
    return (np.round((before + host_offset_s) * to_ns).astype(np.int64),
            np.round((after + host_offset_s) * to_ns).astype(np.int64))


def device_timestamps_ns(clock: StreamClock, sensor_frames: np.ndarray, device_offset_s: float) -> np.ndarray:
    """The camera's own start-of-exposure stamps: its clock counts nominal frame periods."""
    return np.round((device_offset_s + np.asarray(sensor_frames, float) / clock.fps) * 1e9).astype(np.int64)
