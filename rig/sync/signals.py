"""Brightness signals for pulse detection, read from a video in one decoding pass.

With a region of interest (where the pulse light is seen; ``pulse_roi_px`` in session.yaml) the
signal is the mean grey level of each horizontal band of that region, per frame. Without one, every
frame is reduced to a coarse grid of cell means and the cells where brief bright steps stand out most
above their own noise are taken as the region: the light finds itself.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import median_filter
from tqdm import tqdm

from nlos_core.atomic import atomic_path
from nlos_core.errors import ConfigError, MediaError
from rig.media.timestamps import load_timestamps
from rig.media.video import VideoInfo, decoded_frames, probe_video
from rig.sync.pulses import StreamSignal, detect_pulses

log = logging.getLogger(__name__)

GRID = (32, 24)  # cells across, down, for finding the light without a region of interest


@dataclass(frozen=True)
class SignalSource:
    """How to read one stream's signal.

    Attributes:
        video: the video file.
        roi_px: ``(x, y, w, h)`` region where the pulse light is seen, or None to find it.
        bands: horizontal bands the region is split into (rows of a rolling shutter differ in time).
        shutter: exposure time over frame period, in (0, 1].
        readout: rolling-shutter readout time over frame period (0 for a global shutter).
        timestamps: per-frame timestamps CSV (its ``sensor_frame`` column numbers the frames), or None.
        surround: subtract the mean of the region's outer ring from every band. The light is small and
            bright in the middle of its region; a person passing, a shadow or a change of gain shifts the
            ring as much as the middle, and cancels.
    """

    video: Path
    roi_px: tuple[int, int, int, int] | None = None
    bands: int = 8
    shutter: float = 1.0
    readout: float = 0.0
    timestamps: Path | None = None
    surround: bool = True


@dataclass(frozen=True)
class StreamData:
    """A stream's signal and where it came from."""

    signal: StreamSignal
    roi_px: tuple[int, int, int, int]
    frames: int  # video frames decoded
    size_px: tuple[int, int]
    roi_found: bool  # the region was found automatically


def _band_rows(y0: int, h: int, bands: int) -> list[tuple[int, int]]:
    edges = np.linspace(0, h, min(bands, h) + 1).round().astype(int)
    return [(y0 + int(a), y0 + int(b)) for a, b in itertools.pairwise(edges) if b > a]


def check_roi(src: SignalSource, width: int, height: int) -> None:
    """The region, where one is given, lies inside a ``width`` x ``height`` frame."""
    if src.roi_px is not None:
        x, y, w, h = src.roi_px
        if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > width or y + h > height:
            raise ConfigError(src.video, "pulse_roi_px",
                              f"region {list(src.roi_px)} is not inside the {width}x{height} frame")


class SignalReducer:
    """Collects one stream's per-frame reductions while its video is decoded for something else too.

    ``add(frame)`` per decoded BGR frame; ``rows()`` -> ``(N, h, w) uint8`` region crops, or ``(N, cells)``
    float32 grid means when no region is given. :func:`stream_data` turns them into the signal.
    """

    def __init__(self, src: SignalSource) -> None:
        self.src = src
        self._rows: list[np.ndarray] = []

    def add(self, frame: np.ndarray) -> None:
        self._rows.append(_reduce(frame, self.src))

    def rows(self) -> np.ndarray:
        if not self._rows:
            raise MediaError(f"{self.src.video}: no frame could be decoded")
        return np.stack(self._rows)


def stream_data(src: SignalSource, data: np.ndarray, fps: float, size_px: tuple[int, int],
                pulse_s: float | None = None) -> StreamData:
    """Per-frame reductions ``(N, ...)`` of a whole video -> its pulse-region signal, numbered by sensor frame.

    ``pulse_s`` (the pulse length, when known) helps find the light when no region is given.
    """
    width, height = size_px
    n = len(data)
    sensor = _sensor_frames(src, n)
    if src.roi_px is None:
        frames = None if pulse_s is None else pulse_s * fps
        values, roi, centres = _find_light(data, fps, width, height, sensor, src.shutter, frames)
        found = True
    else:
        (values, centres), roi = region_signal(data, src, fps), src.roi_px
        found = False
    offset = src.readout * (centres + 0.5) / height
    return StreamData(StreamSignal(values, sensor, offset, fps, src.shutter), roi, n, (width, height), found)


def reduce_video(src: SignalSource, *, info: VideoInfo | None = None, progress: bool = False, desc: str = "",
                 also: Callable[[np.ndarray], None] | None = None) -> tuple[np.ndarray, VideoInfo]:
    """Decode ``src.video`` once -> its per-frame reductions ``(N, ...)`` and its header's info.

    ``also(frame)`` sees every decoded frame, so other work on the same video shares this decode. A video
    that ends before the frame count its header gives is refused as truncated.
    """
    info = info or probe_video(src.video)
    check_roi(src, info.width, info.height)
    reducer = SignalReducer(src)
    with tqdm(total=info.frames, unit="frame", desc=desc or src.video.name, disable=not progress,
              leave=False) as bar:
        for frame in decoded_frames(src.video, buffer=16):
            reducer.add(frame)
            if also is not None:
                also(frame)
            bar.update(1)
    rows = reducer.rows()
    if len(rows) < info.frames:
        raise MediaError(f"{src.video}: truncated or damaged: its header says {info.frames} frames but only "
                         f"{len(rows)} could be decoded")
    return rows, info


def read_signal(src: SignalSource, *, progress: bool = False, desc: str = "", pulse_s: float | None = None
                ) -> StreamData:
    """Decode ``src.video`` once -> its pulse-region signal, numbered by sensor frame."""
    rows, info = reduce_video(src, progress=progress, desc=desc)
    return stream_data(src, rows, info.fps, (info.width, info.height), pulse_s)


def _reduce(frame: np.ndarray, src: SignalSource) -> np.ndarray:
    """One BGR frame -> its (h, w) uint8 grey region, or (gy * gx,) grid cell means without a region."""
    if src.roi_px is None:
        small = cv2.resize(frame, GRID, interpolation=cv2.INTER_AREA)
        return cv2.cvtColor(small, cv2.COLOR_BGR2GRAY).astype(np.float32).reshape(-1)
    x, y, w, h = src.roi_px
    return cv2.cvtColor(frame[y:y + h, x:x + w], cv2.COLOR_BGR2GRAY)


#: A pixel that reaches this level in any frame is clipped while the light is on: left out, since a
#: clipped pixel is no longer proportional to the time the light was on.
SATURATED = 250


def region_signal(crops: np.ndarray, src: SignalSource, fps: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """(N, h, w) uint8 region per frame -> (N, B) float band means over the light's pixels, (B,) band rows.

    Pixels that clip in any frame are left out. With ``src.surround`` the mean of the region's outer ring
    is subtracted. The light is often small in its region (a bright spot in a box drawn round it): the
    pixels it lights are found from the data (those that brighten most in the frames where the region's
    middle brightens most, at least twice, a second apart) and only they are averaged.
    """
    assert src.roi_px is not None
    _, y, _, h = src.roi_px
    good = crops.max(axis=0) < SATURATED
    if good.sum() < max(4, good.size // 20):  # almost everything clips: use what there is
        good = np.ones_like(good)
    data = crops.astype(np.float32)
    ring = max(1, min(crops.shape[1:]) // 8)
    outer = np.ones(good.shape, dtype=bool)
    if min(crops.shape[1:]) >= 4 * ring + 2:
        outer[ring:-ring, ring:-ring] = False
    else:
        outer[:] = False
    outer &= good
    background = data[:, outer].mean(axis=1) if src.surround and outer.any() else np.zeros(len(data), np.float32)
    use = _light_pixels(data, good & ~outer, background, fps)
    bands, centres = [], []
    for a, b in _band_rows(y, h, src.bands):
        m = use[a - y:b - y]
        if m.any():
            bands.append(data[:, a - y:b - y][:, m].mean(axis=1) - background)
            centres.append((a + b - 1) / 2.0)
    return np.stack(bands, axis=1), np.array(centres)


def _light_pixels(data: np.ndarray, inner: np.ndarray, background: np.ndarray, fps: float) -> np.ndarray:
    """(N, h, w) frames, (h, w) candidate pixels -> (h, w) bool: the pixels the light brightens.

    Falls back to every candidate pixel when no two flashes stand out.
    """
    if not inner.any():
        return inner
    s = data[:, inner].mean(axis=1) - background
    n = len(s)
    window = min(max(5, round(2.0 * fps) | 1), n - (1 - n % 2))
    resid = s - median_filter(s, size=window, mode="nearest")
    order = np.argsort(-resid)
    first = int(order[0])
    far = [int(k) for k in order[1:] if abs(int(k) - first) > max(fps, 3)]
    if not far or resid[far[0]] <= 0:
        return inner
    level = 0.5 * min(resid[first], resid[far[0]])
    lit = resid > level
    dark = np.abs(resid) < 0.25 * level
    if lit.sum() < 2 or dark.sum() < 2:
        return inner
    gain = data[lit].mean(axis=0) - data[dark].mean(axis=0)
    gain[~inner] = 0.0
    use = inner & (gain >= 0.3 * gain.max())
    return use if use.sum() >= 3 else inner


def _sensor_frames(src: SignalSource, n: int) -> np.ndarray:
    if src.timestamps is None:
        return np.arange(n, dtype=np.int64)
    ts = load_timestamps(src.timestamps)
    if len(ts) != n:
        raise ConfigError(src.timestamps, "", f"has {len(ts)} frames but {src.video} holds {n}: "
                                              "not the timestamps of this video")
    return ts.sensor_frame - ts.sensor_frame[0]


def _find_light(grid: np.ndarray, fps: float, width: int, height: int, sensor: np.ndarray, shutter: float,
                pulse_frames: float | None) -> tuple[np.ndarray, tuple[int, int, int, int], np.ndarray]:
    """(N, gy*gx) cell means -> (N, R) signal of the chosen cells per grid row, region (px), (R,) row centres (px)."""
    gx, gy = GRID
    n = len(grid)
    window = min(max(5, round(2.0 * fps) | 1), n - (1 - n % 2))
    resid = grid - median_filter(grid, size=(window, 1), mode="nearest")
    # A floor on the noise: area means of a still, compressed scene can be constant to the grey level.
    sigma = 1.4826 * np.median(np.abs(resid - np.median(resid, axis=0)), axis=0) + 0.5
    # Candidates: the cells with the highest flashes over their noise; then the pulse fit decides which
    # of them saw the light: at least two flat pulses (start and stop), where a person passing does not fit.
    t = np.arange(n)[:, None]
    first = np.argmax(resid, axis=0)
    second = np.where(np.abs(t - first[None, :]) > max(fps, 3), resid, -np.inf).max(axis=0)
    top, low = np.maximum(resid.max(axis=0), 1e-6), np.maximum(np.minimum(resid.max(axis=0), second), 0.0)
    # Equal heights matter more than height: the light flashes the same every time.
    rank = low / sigma * (low / top) ** 4
    candidates = [c for c in np.argsort(-rank) if low[c] >= 8.0 * sigma[c]][:400]
    score = np.zeros(grid.shape[1])
    for c in candidates:
        cell = StreamSignal(grid[:, c:c + 1], sensor, np.zeros(1), fps, shutter)
        det = detect_pulses(cell, pulse_frames=pulse_frames)
        if len(det.pulses) >= 2:
            score[c] = min(p.amplitude for p in det.pulses) / sigma[c]
    if score.max() <= 0:
        raise MediaError("no region with light pulses found: give the pulse light's region "
                         "(pulse_roi_px in session.yaml, or --wall-roi / --ceiling-roi)")
    chosen = score >= 0.5 * score.max()
    cells = np.flatnonzero(chosen)
    cy, cx = cells // gx, cells % gx
    rows = sorted(set(cy.tolist()))
    values = np.stack([grid[:, cells[cy == r]].mean(axis=1) for r in rows], axis=1)
    cw, ch = width / gx, height / gy
    x0, y0 = int(cx.min() * cw), int(cy.min() * ch)
    roi = (x0, y0, int(np.ceil((cx.max() + 1) * cw)) - x0, int(np.ceil((cy.max() + 1) * ch)) - y0)
    return values, roi, (np.array(rows, dtype=np.float64) + 0.5) * ch - 0.5


def save_signal(path: Path, rows: np.ndarray, fps: float, size_px: tuple[int, int]) -> None:
    """Write a pass's per-frame reductions ``(N, ...)`` with the video's rate and size (read by :func:`load_signal`)."""
    with atomic_path(path) as tmp, tmp.open("wb") as fh:
        np.save(fh, rows)
        np.save(fh, np.array([fps, size_px[0], size_px[1]], dtype=np.float64))


def load_signal(path: Path) -> tuple[np.ndarray, float, tuple[int, int]]:
    """A saved pass's pulse-light reductions -> (rows (N, ...), fps, (width, height))."""
    try:
        with Path(path).open("rb") as fh:
            rows = np.load(fh)
            fps, w, h = np.load(fh)
    except (OSError, ValueError) as exc:
        raise MediaError(f"{path}: not a readable signal file ({exc})") from exc
    return rows, float(fps), (int(w), int(h))
