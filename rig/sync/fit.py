"""Aligning the wall and ceiling videos from the light pulses both cameras saw.

Each stream's pulses are located to a fraction of a frame (rig.sync.pulses), in sensor frame numbers: a
stream with per-frame timestamps numbers its frames by the camera's own counter, so frames the
recorder lost leave gaps instead of shifting everything after them. The pulses pair up in order
when both streams saw the same number and their spacings agree; then
``ceiling_frame = scale * wall_frame + offset`` is fitted to the paired onsets, which absorbs the
different frame rates and the clocks' drift. Anything that does not pair up stops with a message
naming the stream and the pulse: the sync is never guessed.

Frame coordinates: the mapping is in sensor frames (equal to video frames when no frame was
dropped); ``pulse_onsets`` in the sync JSON are in video frames, as the contract says, and the JSON
lists each stream's dropped frames so that any reader can convert (:class:`FrameIndex`).
"""

from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

import numpy as np

from nlos_core.config import to_plain
from nlos_core.errors import UserError
from rig.sync.io import FrameIndex
from rig.sync.pulses import PulseConfig, PulseDetection, detect_pulses
from rig.sync.signals import SignalSource, StreamData, read_signal

log = logging.getLogger(__name__)

STREAMS = ("wall", "ceiling")


class SyncError(UserError):
    """The pulses do not give a trustworthy alignment; the message says which stream and pulse, and why."""


@dataclass(frozen=True)
class StreamSync:
    """One stream's part of a sync: its pulses and how they were found."""

    data: StreamData
    detection: PulseDetection
    index: FrameIndex
    source: SignalSource

    @property
    def onsets_sensor(self) -> np.ndarray:
        return self.detection.onsets

    @property
    def fps(self) -> float:
        return self.data.signal.fps


@dataclass(frozen=True)
class SyncResult:
    """The alignment of one take's two streams.

    Attributes:
        scale, offset: ``ceiling_sensor_frame = scale * wall_sensor_frame + offset``.
        residuals: (P,) ceiling frames: fitted minus measured ceiling onset per pulse.
        relative_drift_ppm: how much faster the ceiling clock runs than its nominal rate says,
            relative to the wall clock.
    """

    wall: StreamSync
    ceiling: StreamSync
    scale: float
    offset: float
    residuals: np.ndarray
    relative_drift_ppm: float
    pulse_s: float | None
    config: PulseConfig
    max_drift_ppm: float

    def ceiling_of_wall(self, f_wall_sensor: np.ndarray) -> np.ndarray:
        """(N,) wall sensor frame coordinates -> (N,) ceiling sensor frame coordinates (the same instant)."""
        return self.scale * np.asarray(f_wall_sensor, dtype=np.float64) + self.offset

    def ceiling_of_wall_video(self, f_wall_video: np.ndarray) -> np.ndarray:
        """(N,) wall video frame coordinates -> (N,) ceiling sensor frame coordinates."""
        return self.ceiling_of_wall(self.wall.index.to_sensor(f_wall_video))

    def wall_mid_exposure_in_ceiling(self) -> np.ndarray:
        """-> (N_wall,) ceiling sensor frame coordinate of every wall video frame's mid-exposure (k + 0.5)."""
        return self.ceiling_of_wall_video(np.arange(self.wall.data.frames) + 0.5)


def _nominal_scale(wall_fps: float, ceiling_fps: float) -> float:
    return ceiling_fps / wall_fps


def pair_and_fit(wall: StreamSync, ceiling: StreamSync, *, max_drift_ppm: float = 1000.0,
                 tolerance_frames: float = 0.5) -> tuple[float, float, np.ndarray, float]:
    """Paired onsets -> (scale, offset, residuals in ceiling frames, relative drift ppm); SyncError otherwise."""
    names = {"wall": wall, "ceiling": ceiling}
    for name, s in names.items():
        if not s.detection.pulses:
            raise SyncError(_no_pulse_message(name, s))
    u, v = wall.onsets_sensor, ceiling.onsets_sensor
    if len(u) != len(v):
        raise SyncError(_count_message(wall, ceiling))
    if len(u) < 2:
        raise SyncError(f"only one light pulse in each stream (wall frame {u[0]:.2f}, ceiling frame {v[0]:.2f}): "
                        "the start and stop pulses are both needed to measure the clocks' rates")
    nominal = _nominal_scale(wall.fps, ceiling.fps)
    unc_u = np.array([p.onset_uncertainty for p in wall.detection.pulses])
    unc_v = np.array([p.onset_uncertainty for p in ceiling.detection.pulses])
    # Spacing check pulse by pulse, against the first: the clocks may differ only by the allowed drift,
    # plus what the onsets' own uncertainty leaves open, plus a tenth of a frame.
    for i in range(1, len(u)):
        du_s, dv_s = (u[i] - u[0]) / wall.fps, (v[i] - v[0]) / ceiling.fps
        slack_s = (max_drift_ppm * 1e-6 * abs(du_s) + (unc_u[i] + unc_u[0]) / wall.fps
                   + (unc_v[i] + unc_v[0]) / ceiling.fps + 0.1 / min(wall.fps, ceiling.fps))
        if abs(dv_s - du_s) > slack_s:
            raise SyncError(_spacing_message(wall, ceiling, i, du_s, dv_s, max_drift_ppm, slack_s))
    w = 1.0 / (unc_u ** 2 * nominal ** 2 + unc_v ** 2 + 1e-4)
    A = np.stack([u, np.ones_like(u)], axis=1) * np.sqrt(w)[:, None]
    scale, offset = np.linalg.lstsq(A, v * np.sqrt(w), rcond=None)[0]
    if len(u) > 2:
        scale, offset = _interval_centre(u, v, unc_u * nominal + unc_v + 0.002, (float(scale), float(offset)))
    residuals = scale * u + offset - v
    drift_ppm = (scale / nominal - 1.0) * 1e6
    worst = int(np.argmax(np.abs(residuals)))
    if abs(residuals[worst]) > tolerance_frames:
        raise SyncError(f"pulse {worst + 1} does not fit the clock model of the others: it is "
                        f"{residuals[worst]:+.2f} ceiling frames off ({residuals[worst] / ceiling.fps:+.3f} s); "
                        "an extra flash, or frames dropped between pulses?")
    return float(scale), float(offset), residuals, float(drift_ppm)


def _interval_centre(u: np.ndarray, v: np.ndarray, half: np.ndarray, fallback: tuple[float, float]
                     ) -> tuple[float, float]:
    """The mapping deepest inside every pulse's interval ``|scale u_i + offset - v_i| <= half_i``.

    An onset whose edges fell between exposures is only known to lie in an interval; with more than two
    pulses the intervals cut each other down. The mapping is parametrized by its values at the first and
    last pulse (both in ceiling frames, so "deepest" is a distance in frames) and the Chebyshev centre of
    the feasible set is found by a linear program. Intervals that do not intersect (noise) -> ``fallback``.
    """
    from scipy.optimize import linprog

    lam = (u - u[0]) / (u[-1] - u[0])
    coef = np.stack([1.0 - lam, lam], axis=1)  # mapping at pulse i = coef_i . (c0, c1)
    norm = np.linalg.norm(coef, axis=1)
    A = np.concatenate([np.column_stack([coef, norm]), np.column_stack([-coef, norm])])
    b = np.concatenate([v + half, -(v - half)])
    res = linprog(c=[0.0, 0.0, -1.0], A_ub=A, b_ub=b, bounds=[(None, None), (None, None), (0.0, None)],
                  method="highs")
    if not res.success:
        return fallback
    c0, c1, _ = res.x
    scale = (c1 - c0) / (u[-1] - u[0])
    return float(scale), float(c0 - scale * u[0])


def _where(name: str, s: StreamSync) -> str:
    return f"{name} ({s.source.video})"


def _no_pulse_message(name: str, s: StreamSync) -> str:
    d = s.detection
    roi = list(s.data.roi_px)
    found = "found automatically" if s.data.roi_found else "pulse_roi_px"
    msg = (f"{_where(name, s)}: no light pulse found in region {roi} ({found}): the brightest frame is "
           f"{d.largest_excursion:.1f} grey levels above the running baseline, noise {d.noise:.2f}, "
           f"threshold {d.threshold:.1f}")
    if d.rejected:
        msg += "; bright bumps seen but not pulse-shaped: " + "; ".join(
            f"frames {a}-{b}: {why}" for a, b, why in d.rejected[:3])
    return msg + ". Is the pulse light in view of this camera, and was it fired during the take?"


def _fmt_pulses(s: StreamSync) -> str:
    return ", ".join(f"{o:.2f}" for o in s.index.to_video(s.onsets_sensor))


def _count_message(wall: StreamSync, ceiling: StreamSync) -> str:
    nw, nc = len(wall.onsets_sensor), len(ceiling.onsets_sensor)
    more, fewer, more_name, fewer_name = (wall, ceiling, "wall", "ceiling") if nw > nc else \
        (ceiling, wall, "ceiling", "wall")
    extra = _unmatched(more, fewer)
    detail = ""
    if extra:
        i = extra[0]
        t = (more.onsets_sensor[i] - more.onsets_sensor[0]) / more.fps
        detail = (f"; {more_name} pulse {i + 1} (frame {more.index.to_video(more.onsets_sensor[i:i + 1])[0]:.2f}, "
                  f"{t:.2f} s after its first) has no counterpart in {fewer_name}: an extra flash in {more_name}, "
                  f"or a pulse {fewer_name} missed")
    return (f"the streams saw different numbers of light pulses: wall {nw} (frames {_fmt_pulses(wall)}), "
            f"ceiling {nc} (frames {_fmt_pulses(ceiling)}){detail}")


def _unmatched(more: StreamSync, fewer: StreamSync, tol_s: float = 0.1) -> list[int]:
    """Indices of ``more``'s pulses left over by the anchor alignment that pairs the most pulses."""
    a, b = more.onsets_sensor / more.fps, fewer.onsets_sensor / fewer.fps
    best: list[int] = list(range(len(a)))
    for i in range(len(a)):
        for j in range(len(b)):
            shift = a[i] - b[j]
            matched = {int(np.argmin(np.abs(a - (t + shift)))) for t in b
                       if np.min(np.abs(a - (t + shift))) < tol_s}
            left = [k for k in range(len(a)) if k not in matched]
            if len(left) < len(best):
                best = left
    return best


def _spacing_message(wall: StreamSync, ceiling: StreamSync, i: int, du_s: float, dv_s: float,
                     max_drift_ppm: float, slack_s: float) -> str:
    diff_s = dv_s - du_s
    frames = diff_s * ceiling.fps
    stamped = [n for n, s in (("wall", wall), ("ceiling", ceiling)) if s.source.timestamps is not None]
    suspects = [n for n in STREAMS if n not in stamped] or list(STREAMS)
    hint = (f"frames dropped in {' or '.join(suspects)} between the pulses? "
            + ("a stream without timestamps is taken as constant-rate" if len(stamped) < 2 else
               "both streams have timestamps: an extra or missed pulse?"))
    return (f"pulse {i + 1} is {diff_s:+.3f} s ({frames:+.2f} ceiling frames) {'later' if diff_s > 0 else 'earlier'} "
            f"after pulse 1 in the ceiling stream than in the wall stream ({dv_s:.3f} s vs {du_s:.3f} s); with "
            f"clocks within {max_drift_ppm:.0f} ppm and the onsets' uncertainty, at most {slack_s * 1000:.1f} ms "
            f"is expected: {hint}")


def sync_streams(wall_src: SignalSource, ceiling_src: SignalSource, *, pulse_s: float | None = None,
                 config: PulseConfig | None = None, max_drift_ppm: float = 1000.0, progress: bool = False
                 ) -> SyncResult:
    """Read both videos (decoded in parallel), find their pulses, pair them and fit the clock model."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(read_signal, src, progress=progress, desc=name, pulse_s=pulse_s)
                   for name, src in (("wall", wall_src), ("ceiling", ceiling_src))]
        wall_data, ceil_data = (f.result() for f in futures)
    return sync_signals(wall_src, wall_data, ceiling_src, ceil_data, pulse_s=pulse_s, config=config,
                        max_drift_ppm=max_drift_ppm)


def sync_signals(wall_src: SignalSource, wall_data: StreamData, ceiling_src: SignalSource, ceil_data: StreamData,
                 *, pulse_s: float | None = None, config: PulseConfig | None = None, max_drift_ppm: float = 1000.0
                 ) -> SyncResult:
    """Both streams' signals -> their pulses, paired, and the clock model fitted to them (no decoding)."""
    cfg = config or PulseConfig()
    streams = []
    for src, data in ((wall_src, wall_data), (ceiling_src, ceil_data)):
        frames = None if pulse_s is None else pulse_s * data.signal.fps
        det = detect_pulses(data.signal, pulse_frames=frames, config=cfg)
        streams.append(StreamSync(data, det, FrameIndex(data.signal.sensor_frame), src))
    wall, ceiling = streams
    if pulse_s is None:
        wall, ceiling = _refit_with_measured_length(wall, ceiling, cfg)
    scale, offset, residuals, drift = pair_and_fit(wall, ceiling, max_drift_ppm=max_drift_ppm)
    log.info("sync: scale %.6f offset %.3f, relative drift %.0f ppm", scale, offset, drift)
    return SyncResult(wall, ceiling, scale, offset, residuals, drift, pulse_s, cfg, max_drift_ppm)


def _refit_with_measured_length(wall: StreamSync, ceiling: StreamSync, cfg: PulseConfig
                                ) -> tuple[StreamSync, StreamSync]:
    """Without a given pulse length, measure it where exposures leave no gaps and refit short-shutter streams."""
    full = [s for s in (wall, ceiling) if s.data.signal.shutter >= 0.999 and s.detection.pulses]
    if not full:
        return wall, ceiling
    length_s = float(np.median(np.concatenate([(s.detection.ends - s.detection.onsets) / s.fps for s in full])))
    out = []
    for s in (wall, ceiling):
        if s.data.signal.shutter < 0.999:
            det = detect_pulses(s.data.signal, pulse_frames=length_s * s.fps, config=cfg)
            s = StreamSync(s.data, det, s.index, s.source)
        out.append(s)
    return out[0], out[1]


def sync_summary(result: SyncResult) -> dict[str, Any]:
    """The sync JSON's content (contract keys first, then what a person checking it wants)."""
    out: dict[str, Any] = {}
    for name, s in (("wall", result.wall), ("ceiling", result.ceiling)):
        det, pulses = s.detection, s.detection.pulses
        out[name] = {
            "fps": s.fps, "frames": s.data.frames,
            "pulse_onsets": [round(float(f), 4) for f in s.index.to_video(det.onsets)],
            "pulse_ends": [round(float(f), 4) for f in s.index.to_video(det.ends)],
            "pulse_onsets_sensor": [round(float(f), 4) for f in det.onsets],
            "onset_uncertainty": [round(p.onset_uncertainty, 4) for p in pulses],
            "amplitude": [round(p.amplitude, 2) for p in pulses],
            "fit_residual": [round(p.residual, 3) for p in pulses],
            "video": str(s.source.video), "timestamps": str(s.source.timestamps) if s.source.timestamps else None,
            "dropped_frames": s.index.dropped.tolist(),
            "roi_px": list(s.data.roi_px), "roi_found": s.data.roi_found, "bands": int(s.data.signal.values.shape[1]),
            "shutter": s.data.signal.shutter, "rolling_shutter_readout": s.source.readout,
            "noise": round(det.noise, 4), "threshold": round(det.threshold, 3),
            "rejected_bumps": [{"frames": [a, b], "why": why} for a, b, why in det.rejected],
        }
    out["ceiling_frame_of_wall_frame"] = {
        "scale": result.scale, "offset": result.offset,
        "coordinates": "sensor frames of each stream (the same as video frames where none were dropped)",
        "residuals_frames": [round(float(r), 5) for r in result.residuals],
        "relative_drift_ppm": round(result.relative_drift_ppm, 2),
    }
    out["settings"] = {"pulse_s": result.pulse_s, "max_drift_ppm": result.max_drift_ppm,
                       **to_plain(result.config)}
    out["created_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return out
