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
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from typing import Any

import numpy as np

from nlos_core.config import to_plain
from nlos_core.errors import UserError
from nlos_core.waiting import result_of
from rig.sync.io import FrameIndex
from rig.sync.pulses import CLEAR_MISFIT, PulseConfig, PulseDetection, PulseLength, detect_pulses, measure_length
from rig.sync.signals import SignalSource, StreamData, read_signal

log = logging.getLogger(__name__)

STREAMS = ("wall", "ceiling")


class SyncError(UserError):
    """The pulses do not give a trustworthy alignment; the message says which stream and pulse, what was seen
    and the likely cause. ``streams`` (wall, ceiling), where known, let the caller plot the signals anyway."""

    def __init__(self, message: str, streams: tuple[StreamSync, StreamSync] | None = None) -> None:
        super().__init__(message)
        self.streams = streams


#: The likely causes a refusal names (the README lists them with what to do).
CAUSE_LENGTH = "likely cause: wrong pulse length"
CAUSE_VIEW = "likely cause: the light not in view of this camera (or not fired)"
CAUSE_PERSON = "likely cause: a person in front of the light"
CAUSE_DROPPED = "likely cause: frames dropped"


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
    pulse_s_measured: float | None = None  # the length measured from the data, seconds
    pulse_s_uncertainty: float | None = None
    warnings: tuple[str, ...] = ()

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
        raise SyncError(f"only one light pulse in each stream (wall pulse 1 at frame {u[0]:.2f}, ceiling pulse 1 at "
                        f"frame {v[0]:.2f}): the start and stop pulses are both needed to measure the clocks' "
                        f"rates; {CAUSE_VIEW} at the other mark, or the take was stopped before the stop pulse")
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
                        f"{residuals[worst]:+.2f} ceiling frames off ({residuals[worst] / ceiling.fps:+.3f} s; wall "
                        f"onsets {_fmt_pulses(wall)}, ceiling {_fmt_pulses(ceiling)}); an extra flash, or "
                        f"{CAUSE_DROPPED} between pulses")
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
    found = "found automatically" if s.data.roi_found else "the region given (pulse_roi_px / --*-roi)"
    msg = f"{_where(name, s)}: no light pulse found in region {roi} ({found})"
    if s.data.search_note:
        msg += f": {s.data.search_note}"
    msg += (f"; the brightest frame is {d.largest_excursion:.1f} grey levels above the running baseline, noise "
            f"{d.noise:.2f}, threshold {d.threshold:.1f}")
    if d.rejected:
        msg += "; bright bumps seen but not pulse-shaped: " + "; ".join(
            f"frames {a}-{b}: {why}" for a, b, why in d.rejected[:3])
        if s.data.roi_found:  # nothing in the whole frame flashed like a light: it was not seen
            return msg + f"; {CAUSE_VIEW}. Is the pulse light in view of this camera, and was it fired?"
        return msg + (f"; {CAUSE_PERSON} (or something else moving in the region), since the region given is "
                      "where the light is. Was it in view of this camera throughout?")
    return msg + f"; {CAUSE_VIEW}. Is the pulse light in view of this camera, and was it fired during the take?"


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
    bumps = fewer.detection.rejected
    if bumps:
        a, b, why = bumps[0]
        cause = (f"{fewer_name} saw a bright bump at frames {a}-{b} that is not pulse-shaped ({why}): "
                 f"{CAUSE_PERSON} during that pulse")
    else:
        cause = (f"{CAUSE_VIEW} ({fewer_name}) during a pulse, or a person in front of the light; or an extra "
                 f"flash in {more_name}")
    return (f"the streams saw different numbers of light pulses: wall {nw} (frames {_fmt_pulses(wall)}), "
            f"ceiling {nc} (frames {_fmt_pulses(ceiling)}){detail}; {cause}")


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


def _dropped_frames_explain(wall: StreamSync, ceiling: StreamSync, diff_s: float, slack_s: float
                            ) -> tuple[str, int] | None:
    """The stream whose lost frames would explain a spacing mismatch of ``diff_s`` (ceiling minus wall), and how
    many -> (stream, frames), or None. Only a stream without timestamps can hide its losses (it is taken as
    constant-rate), each loss shortens that stream's spacing by one of its frame periods (the ceiling's loss makes
    ``diff_s`` negative, the wall's positive), and the mismatch must be that whole number of frames within the
    onsets' uncertainty: a fraction of a frame is a pulse's onset measured off, not a lost frame."""
    stream = ceiling if diff_s < 0 else wall
    if stream.source.timestamps is not None:
        return None
    frames = round(abs(diff_s) * stream.fps)
    if frames < 1 or abs(abs(diff_s) - frames / stream.fps) > slack_s:
        return None
    return ("ceiling" if stream is ceiling else "wall"), frames


def _spacing_message(wall: StreamSync, ceiling: StreamSync, i: int, du_s: float, dv_s: float,
                     max_drift_ppm: float, slack_s: float) -> str:
    diff_s = dv_s - du_s
    frames = diff_s * ceiling.fps
    lost = _dropped_frames_explain(wall, ceiling, diff_s, slack_s)
    if lost is not None:
        name, n = lost
        hint = (f"{n} frame(s) dropped in {name} between the pulses? (it has no timestamps, so it is taken as "
                f"constant-rate; {CAUSE_DROPPED})")
    else:
        hint = ("not a whole number of frames lost by a stream without timestamps: a pulse's onset measured off (the "
                f"light partly hidden while it was on), or an extra or missed pulse ({CAUSE_PERSON})")
    return (f"pulse {i + 1} is {diff_s:+.3f} s ({frames:+.2f} ceiling frames) {'later' if diff_s > 0 else 'earlier'} "
            f"after pulse 1 in the ceiling stream than in the wall stream ({dv_s:.3f} s vs {du_s:.3f} s); with "
            f"clocks within {max_drift_ppm:.0f} ppm and the onsets' uncertainty, at most {slack_s * 1000:.1f} ms "
            f"is expected (wall pulses at frames {_fmt_pulses(wall)}, ceiling at {_fmt_pulses(ceiling)}): {hint}")


def sync_streams(wall_src: SignalSource, ceiling_src: SignalSource, *, pulse_s: float | None = None,
                 config: PulseConfig | None = None, max_drift_ppm: float = 1000.0, progress: bool = False,
                 pulse_s_source: str = "--pulse-s") -> SyncResult:
    """Read both videos (decoded in parallel), find their pulses, pair them and fit the clock model."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(read_signal, src, progress=progress, desc=name)
                   for name, src in (("wall", wall_src), ("ceiling", ceiling_src))]
        wall_data, ceil_data = (result_of(f) for f in futures)
    return sync_signals(wall_src, wall_data, ceiling_src, ceil_data, pulse_s=pulse_s, config=config,
                        max_drift_ppm=max_drift_ppm, pulse_s_source=pulse_s_source)


def sync_signals(wall_src: SignalSource, wall_data: StreamData, ceiling_src: SignalSource, ceil_data: StreamData,
                 *, pulse_s: float | None = None, config: PulseConfig | None = None, max_drift_ppm: float = 1000.0,
                 pulse_s_source: str = "pulse_light.pulse_s") -> SyncResult:
    """Both streams' signals -> their pulses, paired, and the clock model fitted to them (no decoding).

    The pulse length is measured from the data, jointly over every pulse of both streams (one light, one
    length). ``pulse_s`` (named ``pulse_s_source`` in messages), where given, is checked against it: when
    they differ by more than 10 % or half a frame the measurement wins, with a warning naming both, if the
    pulses agree among themselves; if they do not, the take is refused.
    """
    cfg = config or PulseConfig()
    wall_data, ceil_data = _pick_lights([wall_data, *wall_data.alternatives], [ceil_data, *ceil_data.alternatives])
    streams = [StreamSync(d, detect_pulses(d.signal, pulse_frames=None, config=cfg), FrameIndex(d.signal.sensor_frame),
                          src) for d, src in ((wall_data, wall_src), (ceil_data, ceiling_src))]
    wall, ceiling = streams
    warnings: list[str] = []
    measured = measure_length([(name, s.data.signal, s.detection) for name, s in zip(STREAMS, streams, strict=True)],
                              prefer_s=pulse_s)
    length_s = None
    if measured is not None:
        length_s = _choose_length(measured, pulse_s, pulse_s_source, (wall, ceiling), warnings)
        wall, ceiling = (_refit(s, length_s, cfg, [st for st in measured.strays if st[0] == name])
                         for name, s in zip(STREAMS, (wall, ceiling), strict=True))
    try:
        scale, offset, residuals, drift = pair_and_fit(wall, ceiling, max_drift_ppm=max_drift_ppm)
    except SyncError as exc:
        exc.streams = (wall, ceiling)
        if warnings:
            exc.args = (f"{exc.args[0]} (also: {'; '.join(warnings)})",)
        raise
    log.info("sync: scale %.6f offset %.3f, relative drift %.0f ppm", scale, offset, drift)
    return SyncResult(wall, ceiling, scale, offset, residuals, drift, pulse_s, cfg, max_drift_ppm,
                      measured.pulse_s if measured is not None else None,
                      measured.uncertainty_s if measured is not None else None, tuple(warnings))


def _pick_lights(walls: list[StreamData], ceilings: list[StreamData]) -> tuple[StreamData, StreamData]:
    """Candidate lights of each stream (found without a region; best first) -> the pair whose pulses pair up.

    The light is the one thing both cameras see flash at the same moments: the pair with the most pulses
    that line up (one shift, within 0.75 frames plus 0.2 % of the time between them), plus how clearly each
    flashes (up to one each), is taken; a bump left over is refused later, with its stream and frames. A
    stream with a region given has one candidate.
    """
    if len(walls) == 1 and len(ceilings) == 1:
        return walls[0], ceilings[0]
    cfg = PulseConfig()

    def onsets_s(d: StreamData) -> np.ndarray:
        on = d.light_onsets if d.light_onsets is not None else detect_pulses(d.signal, config=cfg).onsets
        return np.asarray(on, dtype=np.float64) / d.signal.fps

    wall_on, ceil_on = [onsets_s(d) for d in walls], [onsets_s(d) for d in ceilings]
    best: tuple[tuple[float, int], int, int] | None = None
    for i, a in enumerate(wall_on):
        for j, b in enumerate(ceil_on):
            tol = 0.75 / min(walls[i].signal.fps, ceilings[j].signal.fps)
            matched = 0
            for x in a:
                for y in b:
                    ok = np.abs(a[:, None] - (b + (x - y))[None, :]) <= tol + 0.002 * np.abs(a[:, None] - x)
                    matched = max(matched, int(min(ok.any(axis=0).sum(), ok.any(axis=1).sum())))
            # Each stream's most clearly flashing candidate is a priori the light (worth up to a pulse lined up):
            # weak views of the glow can line up by chance, the light's own pulses do every time.
            key = (matched + walls[i].light_score + ceilings[j].light_score, -(i + j))
            if best is None or key > best[0]:
                best = (key, i, j)
    assert best is not None
    return walls[best[1]], ceilings[best[2]]


def _choose_length(measured: PulseLength, pulse_s: float | None, source: str, streams: tuple[StreamSync, StreamSync],
                   warnings: list[str]) -> float:
    """The pulse length to fit the onsets with, seconds; warnings appended; SyncError when the data cannot say."""
    slow_fps = min(s.fps for s in streams)
    here = f"pulses here last {measured.pulse_s:.3f} s"
    # The given length is wrong when it is off by more than 10 % or half a frame and the data can tell: it
    # fits clearly worse (a pulse under two frames, lighting no frame fully, fits a range of lengths; a lossy
    # codec's errors are not independent, so "clearly" is 100 noise units, not 9).
    differs = (pulse_s is not None and abs(measured.pulse_s - pulse_s) > max(
        2.0 * measured.uncertainty_s, min(0.1 * pulse_s, 0.5 / slow_fps))
        and (measured.misfit_at_prefer is None or measured.misfit_at_prefer > CLEAR_MISFIT))
    if measured.outliers:
        odd = "; ".join(measured.describe(i) for i in measured.outliers[:3])
        seen = ", ".join(f"{name} {k}: {length:.3f} s" for name, k, length, _ in measured.per_pulse)
        frames = {name: s for name, s in zip(STREAMS, streams, strict=True)}
        first = measured.per_pulse[measured.outliers[0]]
        stream = frames[first[0]]
        p = stream.detection.pulses[first[1] - 1]
        where = (f"{first[0]} pulse {first[1]} lit frames {p.first_frame}-{p.last_frame} (sensor), height "
                 f"{p.amplitude:.1f} grey levels")
        if differs:
            assert pulse_s is not None
            msg = (f"the pulses do not share one length ({odd}; all: {seen}), and {here}, {source} says {pulse_s:g} "
                   f"s: {where}; {CAUSE_LENGTH} ({source}) or {CAUSE_PERSON.removeprefix('likely cause: ')}")
        else:
            msg = (f"the pulses do not share one length: {odd}, the others {measured.pulse_s:.3f} s (all: {seen}); "
                   f"{where}; {CAUSE_PERSON} during that pulse, or {CAUSE_DROPPED.removeprefix('likely cause: ')} "
                   "inside it")
        raise SyncError(msg, streams)
    if differs:
        assert pulse_s is not None
        text = f"{here}, {source} says {pulse_s:g} s: using the measured length"
        log.warning("%s", text)
        warnings.append(text)
        return measured.pulse_s
    if pulse_s is not None:
        # The data agree with the light's setting: a microcontroller times its pulses to microseconds, better
        # than frames measure them (a clipped or compressed edge biases the measurement by a few hundredths).
        return pulse_s
    return measured.pulse_s


def _refit(s: StreamSync, length_s: float, cfg: PulseConfig, strays: list[tuple[str, int, int, float]]
           ) -> StreamSync:
    """The stream's pulses fitted again with the common length; bumps of another length (``strays``) stay out."""
    det = detect_pulses(s.data.signal, pulse_frames=length_s * s.fps, config=cfg)
    keep, windows, rejected = [], [], list(det.rejected)
    for p, win in zip(det.pulses, det.windows, strict=True):
        stray = next((st for st in strays if st[1] <= p.last_frame and p.first_frame <= st[2]), None)
        if stray is None:
            keep.append(p)
            windows.append(win)
        else:
            rejected.append((p.first_frame, p.last_frame, f"lasts {stray[3]:.3f} s, the light's pulses {length_s:.3f} "
                                                          "s: part of a pulse hidden, or not the light"))
    det = replace(det, pulses=tuple(keep), windows=tuple(windows), rejected=tuple(sorted(rejected)))
    return StreamSync(s.data, det, s.index, s.source)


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
    out["pulse_s_measured"] = None if result.pulse_s_measured is None else round(result.pulse_s_measured, 5)
    out["pulse_s_measured_uncertainty"] = (None if result.pulse_s_uncertainty is None
                                           else round(result.pulse_s_uncertainty, 5))
    out["warnings"] = list(result.warnings)
    out["settings"] = {"pulse_s": result.pulse_s, "max_drift_ppm": result.max_drift_ppm,
                       **to_plain(result.config)}
    out["created_at"] = datetime.now(timezone.utc).isoformat(timespec="seconds")
    return out
