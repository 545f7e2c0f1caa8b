"""Brightness signals for pulse detection, read from a video in one decoding pass.

With a region of interest (where the pulse light is seen; ``pulse_roi_px`` in session.yaml) the
signal is the mean grey level of each horizontal band of that region, per frame. Without one, every
frame is reduced to a coarse grid of cell means and the cells where brief bright steps stand out most
above their own noise are taken as the region: the light finds itself.
"""

from __future__ import annotations

import hashlib
import io
import itertools
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.ndimage import median_filter
from scipy.stats import trim_mean
from tqdm import tqdm

from nlos_core.atomic import atomic_path
from nlos_core.digest import remember_digest
from nlos_core.errors import ConfigError, MediaError
from rig.media.timestamps import camera_frame_numbers
from rig.media.video import VideoInfo, decoded_frames, probe_video
from rig.sync.pulses import StreamSignal, detect_pulses, light_pulses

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
        surround: subtract the mean of a ring *outside* the region (clipped to the image) from every band.
            The region is what the user drew round the light, so nothing inside it is background: a
            person passing, a shadow, a change of gain or the light's own glow over the scene shifts the
            ring as much as the region, and cancels. With a rolling shutter each band subtracts the ring's
            pixels in its own rows (read out at the same time), where the ring has any.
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
    search_note: str = ""  # without a region and no light found: what the search saw
    alternatives: tuple[StreamData, ...] = ()  # without a region: other candidate lights, next best first
    light_onsets: np.ndarray | None = None  # without a region: the candidate's pulse onsets (sensor frames)
    light_score: float = 1.0  # without a region: how clearly the candidate flashes, over the best one's


def _band_rows(y0: int, h: int, bands: int) -> list[tuple[int, int]]:
    edges = np.linspace(0, h, min(bands, h) + 1).round().astype(int)
    return [(y0 + int(a), y0 + int(b)) for a, b in itertools.pairwise(edges) if b > a]


def ring_px(roi_px: tuple[int, int, int, int]) -> int:
    """Width of the background ring round a region: a quarter of its smaller side, at least 2 px."""
    return max(2, min(roi_px[2], roi_px[3]) // 4)


def crop_box(roi_px: tuple[int, int, int, int], width: int, height: int) -> tuple[int, int, int, int]:
    """The region and its background ring, clipped to a ``width`` x ``height`` frame -> ``(x0, y0, x1, y1)`` px."""
    x, y, w, h = roi_px
    r = ring_px(roi_px)
    return max(0, x - r), max(0, y - r), min(width, x + w + r), min(height, y + h + r)


def check_roi(src: SignalSource, width: int, height: int) -> None:
    """The region, where one is given, lies inside a ``width`` x ``height`` frame."""
    if src.roi_px is not None:
        x, y, w, h = src.roi_px
        if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > width or y + h > height:
            raise ConfigError(src.video, "pulse_roi_px",
                              f"region {list(src.roi_px)} is not inside the {width}x{height} frame")


class SignalReducer:
    """Collects one stream's per-frame reductions while its video is decoded for something else too.

    ``add(frame)`` per decoded BGR frame; ``rows()`` -> ``(N, h', w') uint8`` crops of the region and its
    background ring (:func:`crop_box`), or ``(N, 2 * cells)`` float32 grid cell means, then each cell's
    brightest pixel, when no region is given. :func:`stream_data` turns them into the signal.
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

    ``pulse_s`` (the pulse length given by the user) is not used to find the light: the length is measured
    (a wrong given length must not hide the light); it stays in the signature for callers.
    """
    del pulse_s
    width, height = size_px
    n = len(data)
    sensor = _sensor_frames(src, n)
    if src.roi_px is None:
        cells = GRID[0] * GRID[1]
        if data.ndim != 2 or data.shape[1] != 2 * cells:
            raise MediaError(f"{src.video}: the saved pulse-light reductions have shape {data.shape}, not (N, "
                             f"{2 * cells}) grid cells: reduce the video again")
        clipped = data[:, cells:].max(axis=0) >= SATURATED
        lights = _find_light(data[:, :cells], fps, width, height, sensor, src.shutter, clipped)
        found = [StreamData(StreamSignal(values, sensor, src.readout * (centres + 0.5) / height, fps, src.shutter),
                            roi, n, (width, height), True, note, light_onsets=onsets, light_score=score)
                 for values, roi, centres, note, onsets, score in lights]
        return replace(found[0], alternatives=tuple(found[1:]))
    values, centres = region_signal(data, src, fps, size_px)
    offset = src.readout * (centres + 0.5) / height
    return StreamData(StreamSignal(values, sensor, offset, fps, src.shutter), src.roi_px, n, (width, height), False)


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
    """One BGR frame -> its (h', w') uint8 grey region with its ring, or (gy * gx,) grid cell means without one."""
    if src.roi_px is None:
        grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        gx, gy = GRID
        h, w = grey.shape
        means = cv2.resize(grey, GRID, interpolation=cv2.INTER_AREA).astype(np.float32).reshape(-1)
        if h < gy or w < gx:
            return np.concatenate([means, np.full(gx * gy, 255.0 if grey.max() >= SATURATED else 0.0, np.float32)])
        # Each cell's brightest pixel (the cells' whole part): a cell where the light clips is not proportional.
        peak = grey[:gy * (h // gy), :gx * (w // gx)].reshape(gy, h // gy, gx, w // gx).max(axis=(1, 3))
        return np.concatenate([means, peak.astype(np.float32).reshape(-1)])
    x0, y0, x1, y1 = crop_box(src.roi_px, frame.shape[1], frame.shape[0])
    return cv2.cvtColor(frame[y0:y1, x0:x1], cv2.COLOR_BGR2GRAY)


#: A pixel that reaches this level in any frame is clipped while the light is on: left out, since a
#: clipped pixel is no longer proportional to the time the light was on.
SATURATED = 250


def region_signal(crops: np.ndarray, src: SignalSource, fps: float, size_px: tuple[int, int]
                  ) -> tuple[np.ndarray, np.ndarray]:
    """(N, h', w') uint8 region and ring per frame -> (N, B) float band means over the light's pixels, (B,) band rows.

    ``crops`` are :func:`crop_box` of the region in a ``size_px`` frame. Pixels that clip in any frame are
    left out. With ``src.surround`` the ring outside the region is subtracted (per band's rows with a rolling
    shutter). The light is often small in its region (a bright spot in a box drawn round it): the pixels it
    lights are found from the data (those that brighten most in the frames where the region brightens most,
    at least twice, a second apart) and only they are averaged; a box drawn tight round the light is all light.
    """
    assert src.roi_px is not None
    x, y, w, h = src.roi_px
    x0, y0, x1, y1 = crop_box(src.roi_px, *size_px)
    if crops.shape[1:] != (y1 - y0, x1 - x0):
        raise MediaError(f"{src.video}: the saved pulse-light crops are {crops.shape[2]}x{crops.shape[1]} px, not the "
                         f"{x1 - x0}x{y1 - y0} px of region {list(src.roi_px)} and its ring: reduce the video again")
    good = crops.max(axis=0) < SATURATED
    inner = np.zeros(good.shape, dtype=bool)
    inner[y - y0:y - y0 + h, x - x0:x - x0 + w] = True
    if (good & inner).sum() < max(3, inner.sum() // 20):  # almost all of the light clips: use what there is
        good = good | inner
    data = crops.astype(np.float32)
    ring = ~inner & good
    use_ring = src.surround and bool(ring.any())
    # The ring's mean over its middle half of levels: a person or a shadow entering part of it moves it less
    # than the plain mean, and unlike the median it still averages away the grey levels' rounding.
    background = trim_mean(data[:, ring], 0.25, axis=1) if use_ring else np.zeros(len(data), np.float32)
    use = _light_pixels(data, good & inner, background, fps)
    bands, centres = [], []
    for a, b in _band_rows(y, h, src.bands):
        m = use[a - y0:b - y0]
        if not m.any():
            continue
        bg = background
        if use_ring and src.readout > 0:
            rows_ring = ring[a - y0:b - y0]
            if rows_ring.sum() >= 2:  # the ring's pixels read out with this band
                bg = trim_mean(data[:, a - y0:b - y0][:, rows_ring], 0.25, axis=1)
        bands.append(data[:, a - y0:b - y0][:, m].mean(axis=1) - bg)
        centres.append((a + b - 1) / 2.0)
    return np.stack(bands, axis=1), np.array(centres)


def _light_pixels(data: np.ndarray, inner: np.ndarray, background: np.ndarray, fps: float) -> np.ndarray:
    """(N, h, w) frames, (h, w) candidate pixels -> (h, w) bool: the pixels the light brightens.

    The light's flashes are the two (a second apart or more) of most nearly equal height, the higher the
    better: a person passing through the region makes one bump, often higher, and not twice the same.
    Falls back to every candidate pixel when no two flashes stand out.
    """
    if not inner.any():
        return inner
    s = data[:, inner].mean(axis=1) - background
    n = len(s)
    window = min(max(5, round(2.5 * LONGEST_PULSE_S * fps) | 1), n - (1 - n % 2))
    resid = s - median_filter(s, size=window, mode="nearest")
    peaks: list[int] = []
    for k in np.argsort(-resid)[:n]:
        if resid[k] <= 0 or len(peaks) >= 8:
            break
        if all(abs(int(k) - p) > max(fps, 3) for p in peaks):
            peaks.append(int(k))
    if len(peaks) < 2:
        return inner
    pairs = [(min(resid[a], resid[b]), max(resid[a], resid[b])) for i, a in enumerate(peaks) for b in peaks[i + 1:]]
    low, high = max(pairs, key=lambda p: p[0] * (p[0] / p[1]) ** 4)
    level = 0.5 * low
    lit = (resid > level) & (resid < 1.5 * high)  # not the frames of a much higher bump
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
    sensor = camera_frame_numbers(src.timestamps, src.video, n)
    return sensor - sensor[0]


#: A candidate light: signal, region, row centres, note, its flashes' onsets, how clearly it flashes.
Light = tuple[np.ndarray, tuple[int, int, int, int], np.ndarray, str, np.ndarray, float]

#: Longest pulse the light is searched for without a region (seconds); the running median that finds the
#: flashes spans 2.5 times it, so a pulse of that length stays under half of its window.
LONGEST_PULSE_S = 2.0


def _find_light(grid: np.ndarray, fps: float, width: int, height: int, sensor: np.ndarray, shutter: float,
                clipped: np.ndarray | None = None, most: int = 64) -> list[Light]:
    """(N, gy*gx) cell means -> candidate lights, best first: (N, R) signal of a group of cells per grid row,
    region (px), (R,) row centres (px), a note ("" when cells with light pulses were found; else what
    the search saw, and the one candidate is the cell that flashed most, so that the refusal and the plot
    show it), (P,) the onsets (sensor frames) of its flashes in the cell that leads the group, and how clearly
    it flashes (its lead cell's score over the best's, 1 for the best).

    The pulse length is not assumed: each candidate cell's pulses are fitted with their own length, from
    1.5 frames to :data:`LONGEST_PULSE_S`. Cells whose pulses come at the same frames are one candidate
    (the light and its glow over the scene); a person passing lights different cells at different times.
    Cells where a pixel clips (``clipped``, (cells,) bool) are left out of a candidate's signal where the same
    flashes are seen in cells that do not clip (a clipped pixel is not proportional to the time lit).
    Which candidate is the light is decided with the other stream (:func:`rig.sync.fit.sync_signals`: its
    pulses must pair up with the other camera's).
    """
    gx, gy = GRID
    n = len(grid)
    window = min(max(5, round(2.5 * LONGEST_PULSE_S * fps) | 1), n - (1 - n % 2))
    resid = grid - median_filter(grid, size=(window, 1), mode="nearest")
    # A floor on the noise: area means of a still, compressed scene can be constant to the grey level.
    sigma = 1.4826 * np.median(np.abs(resid - np.median(resid, axis=0)), axis=0) + 0.5
    # Candidates: the cells with the highest flashes over their noise; then the pulse fit decides which
    # of them saw a light: at least two flat pulses (start and stop) of one length.
    t = np.arange(n)[:, None]
    first = np.argmax(resid, axis=0)
    second = np.where(np.abs(t - first[None, :]) > max(fps, 3), resid, -np.inf).max(axis=0)
    top, low = np.maximum(resid.max(axis=0), 1e-6), np.maximum(np.minimum(resid.max(axis=0), second), 0.0)
    # Equal heights matter more than height: the light flashes the same every time.
    rank = low / sigma * (low / top) ** 4
    candidates = [c for c in np.argsort(-rank) if low[c] >= 8.0 * sigma[c]][:400]
    score = np.zeros(grid.shape[1])
    onsets: dict[int, np.ndarray] = {}
    for c in candidates:
        cell = StreamSignal(grid[:, c:c + 1], sensor, np.zeros(1), fps, shutter)
        det = detect_pulses(cell, quick=True)
        if not det.pulses:
            continue
        amps = np.array([p.amplitude for p in det.pulses])
        light = light_pulses((det.ends - det.onsets) / fps, np.full(len(amps), fps), amps)  # one light, one length
        # Two pulses of one length (start and stop) look like the light; one may be half hidden by a person,
        # so a cell with one counts for less. The other stream decides (all its flashes' times count).
        score[c] = amps[light].min() / sigma[c] * (1.0 if light.sum() >= 2 else 0.25)
        onsets[int(c)] = det.onsets
    if score.max() <= 0:
        best = int(np.argmax(resid.max(axis=0) / sigma))
        note = (f"no part of the frame flashed at least twice with flat pulses of one length (searched "
                f"{len(candidates)} of {gx * gy} grid cells with flashes over 8 noise sigmas, lengths "
                f"1.5 frames to {LONGEST_PULSE_S:g} s); shown: the cell that flashed most")
        return [(*_cells_signal(grid, np.array([best]), width, height), note, np.zeros(0), 1.0)]
    out: list[Light] = []
    left = {c for c in onsets}
    while left and len(out) < most:
        lead = max(left, key=lambda c: score[c])
        same = [c for c in left if score[c] >= 0.5 * score[lead] and _same_times(onsets[c], onsets[lead])]
        if clipped is not None and all(clipped[c] for c in same):
            unclipped = [c for c in left if not clipped[c] and score[c] >= 0.2 * score[lead]
                         and _same_times(onsets[c], onsets[lead])]
            same = unclipped or same
        left -= set(same) | {c for c in left if _within(onsets[c], onsets[lead])}
        out.append((*_cells_signal(grid, np.array(sorted(same)), width, height), "", onsets[lead],
                    float(score[lead] / score.max())))
    return out


def _same_times(a: np.ndarray, b: np.ndarray, tol_frames: float = 1.0) -> bool:
    """Two cells' pulse onsets (frames) come at the same frames: the same flashes."""
    return len(a) == len(b) and bool(np.all(np.abs(a - b) <= tol_frames))


def _within(a: np.ndarray, b: np.ndarray, tol_frames: float = 1.0) -> bool:
    """Every pulse onset ``a`` (frames) comes at one of ``b``'s: a weaker view of the same flashes."""
    return bool(np.all(np.abs(a[:, None] - b[None, :]).min(axis=1) <= tol_frames))


def _cells_signal(grid: np.ndarray, cells: np.ndarray, width: int, height: int
                  ) -> tuple[np.ndarray, tuple[int, int, int, int], np.ndarray]:
    """Grid cells -> (N, R) their mean per grid row, their bounding region (px), (R,) row centres (px)."""
    gx, gy = GRID
    cy, cx = cells // gx, cells % gx
    rows = sorted(set(cy.tolist()))
    values = np.stack([grid[:, cells[cy == r]].mean(axis=1) for r in rows], axis=1)
    cw, ch = width / gx, height / gy
    x0, y0 = int(cx.min() * cw), int(cy.min() * ch)
    roi = (x0, y0, int(np.ceil((cx.max() + 1) * cw)) - x0, int(np.ceil((cy.max() + 1) * ch)) - y0)
    return values, roi, (np.array(rows, dtype=np.float64) + 0.5) * ch - 0.5


def save_signal(path: Path, rows: np.ndarray, fps: float, size_px: tuple[int, int]) -> None:
    """Write a pass's per-frame reductions ``(N, ...)`` with the video's rate and size (read by :func:`load_signal`)."""
    buf = io.BytesIO()
    np.save(buf, rows)
    np.save(buf, np.array([fps, size_px[0], size_px[1]], dtype=np.float64))
    data = buf.getbuffer()
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    # Hashed as written, so that the stage's record and the sync's check need not read it back (1-4 MB a take).
    remember_digest(path, hashlib.sha256(data).hexdigest())


def load_signal(path: Path) -> tuple[np.ndarray, float, tuple[int, int]]:
    """A saved pass's pulse-light reductions -> (rows (N, ...), fps, (width, height))."""
    try:
        with Path(path).open("rb") as fh:
            rows = np.load(fh)
            fps, w, h = np.load(fh)
    except (OSError, ValueError) as exc:
        raise MediaError(f"{path}: not a readable signal file ({exc})") from exc
    return rows, float(fps), (int(w), int(h))
