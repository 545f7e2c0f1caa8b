"""Cleaning a measured head-board trajectory: flag implausible points, then fill short gaps.

``rig track`` gives one room position per ceiling-camera frame, NaN where the board was not
measured. The dataset needs a cleaned trajectory, made as in the NLOS-Track supplement:

1. Implausible points (an x-y jump faster than a person walks, a height far from the rest of the
   take) are flagged and treated as missing. This comes first so that an outlier is never used as
   an end point of an interpolation.
2. A run of N - 1 missing frames between measured points p_0 and p_N is filled by
   p_i = p_0 + (i / N)(p_N - p_0), i = 1 .. N-1, only where N <= ``max_fill``. Longer runs, and runs
   at the start or end of the take, stay missing and split the take into segments.

Everything here is a pure function of numpy arrays (axis order: frame, coordinate); no file I/O.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from nlos_core.config import check, positive

log = logging.getLogger(__name__)

# Neighbours (in measured points, each side) that decide which end of an implausible jump is the
# outlier. Among eight neighbours a spike or a burst of two is a clear minority of the robust fit
# (a burst of three mostly still is).
_HALF_WINDOW = 4

#: Gap filling methods (CleanConfig.fill).
FILLS = ("linear", "cubic")


def _is_whole(value: object) -> bool:
    # bool is an int subclass, but True is no frame count.
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_positive_number(value: object) -> bool:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        return False
    return bool(math.isfinite(value) and value > 0)


@dataclass(frozen=True)
class CleanConfig:
    """Thresholds of the cleaning (defaults: the paper's filling rule, a fast walk, a steady head).

    Attributes:
        max_fill: N of the interpolation formula: runs of at most ``max_fill - 1`` missing frames are
            filled (10: at most 9 in a row, as in the paper); 1 fills nothing.
        max_speed_m_s: an x-y speed between consecutive measured points above this is implausible.
        max_height_dev_m: a point whose height differs from the take's median height by more than
            this is implausible (the board rides on a walking person's head).
        fill: ``linear`` (default: the paper's formula) or ``cubic``: the cubic through the two measured
            frames on each side of the gap (where there are two), which follows a turning walker better
            (on the simulator's example sessions: 4.7 mm RMS on gap-filled frames against 11.7 mm linear).
    """

    max_fill: int = field(default=10, metadata=check(lambda v: v >= 1, "a whole number >= 1"))
    fill: str = field(default="linear", metadata=check(lambda v: v in FILLS, "linear or cubic"))
    max_speed_m_s: float = field(default=3.0, metadata=positive())
    max_height_dev_m: float = field(default=0.25, metadata=positive())

    def __post_init__(self) -> None:
        # Checked here too (not only when loaded from YAML) so that a config built in code cannot
        # silently disable a test with a zero or NaN threshold.
        if not _is_whole(self.max_fill) or self.max_fill < 1:
            raise ValueError(f"CleanConfig.max_fill must be a whole number >= 1, got {self.max_fill!r}")
        for name in ("max_speed_m_s", "max_height_dev_m"):
            value = getattr(self, name)
            if not _is_positive_number(value):
                raise ValueError(f"CleanConfig.{name} must be a finite number > 0, got {value!r}")


def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) bool -> (starts, stops) of the half-open runs of True, in order."""
    padded = np.concatenate(([False], mask, [False]))
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return edges[0::2], edges[1::2]


def _check_positions(xyz_m: np.ndarray, name: str) -> np.ndarray:
    """(N, 3) positions -> the same as a float array; ValueError naming a bad shape."""
    arr = np.asarray(xyz_m, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr


def _check_mask(mask: np.ndarray, n: int, name: str) -> np.ndarray:
    """(N,) bool mask -> the same array; ValueError naming a bad shape or dtype."""
    arr = np.asarray(mask)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},) to match the positions, got {arr.shape}")
    # Strict on dtype: an index array or a float mask passed here is a bug, not a mask.
    if arr.dtype != np.bool_:
        raise ValueError(f"{name} must be a bool array, got dtype {arr.dtype}")
    return arr


def _check_fps(fps: float) -> None:
    if not _is_positive_number(fps):
        raise ValueError(f"fps must be a finite number > 0, got {fps!r}")


def _check_finite_where(values: np.ndarray, known: np.ndarray, name: str) -> None:
    bad = np.flatnonzero(known & ~np.isfinite(values).all(axis=1))
    if bad.size:
        raise ValueError(f"{name} must be finite where known is True; not finite in frames {bad[:5].tolist()}"
                         + (f" and {bad.size - 5} more" if bad.size > 5 else ""))


def fill_gaps(values: np.ndarray, known: np.ndarray, max_fill: int, method: str = "linear"
              ) -> tuple[np.ndarray, np.ndarray]:
    """(N, D) values, (N,) bool known -> (N, D) values with short gaps filled, (N,) bool filled.

    A run of N - 1 unknown frames between known frames p_0 and p_N (N <= ``max_fill``) gets
    p_i = p_0 + (i / N)(p_N - p_0) for i = 1 .. N-1. Gaps at the start or end of the take (no known
    point on one side) are never filled. D may be 1 to 3. Unknown frames left unfilled are NaN in
    the result (whatever ``values`` held there); known frames are returned unchanged.

    Raises:
        ValueError: on a bad shape or dtype, ``max_fill`` < 1, or a non-finite known value.
    """
    vals = np.asarray(values, dtype=float)
    if vals.ndim != 2 or not 1 <= vals.shape[1] <= 3:
        raise ValueError(f"values must have shape (N, D) with D in 1..3, got {vals.shape}")
    n = vals.shape[0]
    known = _check_mask(known, n, "known")
    if not _is_whole(max_fill) or max_fill < 1:
        raise ValueError(f"max_fill must be a whole number >= 1, got {max_fill!r}")
    _check_finite_where(vals, known, "values")

    out = np.full(vals.shape, np.nan)
    out[known] = vals[known]
    # For every frame, the nearest known frame at or before it (-1: none) and at or after it
    # (n: none); for an unknown frame these are p_0 and p_N of its gap, and their distance is N.
    idx = np.arange(n)
    prev = np.maximum.accumulate(np.where(known, idx, -1))
    nxt = np.minimum.accumulate(np.where(known, idx, n)[::-1])[::-1]
    span = nxt - prev
    filled = ~known & (prev >= 0) & (nxt < n) & (span <= max_fill)
    if filled.any():
        p0 = out[prev[filled]]
        pn = out[nxt[filled]]
        frac = (idx[filled] - prev[filled]) / span[filled]  # i / N, exactly as in the formula
        out[filled] = p0 + frac[:, None] * (pn - p0)
        if method == "cubic":
            _cubic_fill(out, known, filled)
    elif method not in FILLS:
        raise ValueError(f"method must be one of {FILLS}, got {method!r}")
    return out, filled


def _cubic_fill(out: np.ndarray, known: np.ndarray, filled: np.ndarray) -> None:
    """Replace each filled run of ``out`` (N, D) in place by the cubic through the two known frames on each side of
    it (Lagrange); a run with fewer than two known frames on a side keeps its straight line."""
    kn = np.flatnonzero(known)
    starts, stops = _runs(filled)
    for a, b in zip(starts, stops, strict=True):
        left, right = kn[kn < a][-2:], kn[kn >= b][:2]
        if len(left) < 2 or len(right) < 2:
            continue
        x = np.concatenate([left, right]).astype(float)
        t = np.arange(a, b, dtype=float)
        weights = np.ones((len(t), 4))
        for i in range(4):
            for j in range(4):
                if i != j:
                    weights[:, i] *= (t - x[j]) / (x[i] - x[j])
        out[a:b] = weights @ out[x.astype(int)]


def _local_residual(xy: np.ndarray, frames: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(M, 2) kept points at (M,) frame indices, (K,) positions into them -> (K,) x-y distance of
    each from where its neighbours put it.

    The neighbours are the ``2 * _HALF_WINDOW`` kept points nearest in order (centred on the point,
    shifted inwards at the ends of the take so that there are as many; never the point itself).
    Their straight-line fit is robust (Theil-Sen: median of the pairwise slopes, then the median
    offset), so a minority of outliers among them does not move it, and a walking person's own
    motion does not make a good point look displaced. With fewer than 4 neighbours a slope is not
    trustworthy and their median position is used instead.
    """
    m = xy.shape[0]
    width = 2 * _HALF_WINDOW + 1
    # NaN rows past the end stand for "no point" in takes shorter than a window.
    xy_pad = np.full((m + width, 2), np.nan)
    xy_pad[:m] = xy
    t_pad = np.full(m + width, np.nan)
    t_pad[:m] = frames
    first = np.clip(positions - _HALF_WINDOW, 0, max(m - width, 0))
    rows = first[:, None] + np.arange(width)  # (K, width)
    rows = np.where(rows == positions[:, None], m + width - 1, rows)  # the point itself: "no point"
    t = t_pad[rows] - frames[positions][:, None]  # (K, width) time from the candidate, in frames
    x = xy_pad[rows]  # (K, width, 2)
    i, j = np.triu_indices(width, 1)
    with np.errstate(invalid="ignore"):  # pairs with a missing end are NaN, and nanmedian skips them
        slopes = (x[:, j] - x[:, i]) / (t[:, j] - t[:, i])[:, :, None]  # (K, pairs, 2)
    enough = (np.isfinite(t).sum(axis=1) >= 4)[:, None, None]
    slope = np.nanmedian(np.where(enough, slopes, 0.0), axis=1)  # (K, 2)
    predicted = np.nanmedian(x - slope[:, None, :] * t[:, :, None], axis=1)  # (K, 2): at the candidate
    return np.asarray(np.hypot(*(xy[positions] - predicted).T))


def _speed_outliers(xy: np.ndarray, kept: np.ndarray, fps: float, max_speed_m_s: float) -> np.ndarray:
    """(N, 2) positions, (M,) frame indices of the points to test -> frame indices of speed outliers.

    Repeatedly: find the jumps between consecutive kept points that are too fast, group touching
    jumps into clusters, and drop from each cluster the point farthest from where its neighbours
    put it (``_local_residual``). A spike makes two fast jumps; its neighbours agree with theirs and
    the spike does not, so only the spike goes. After a drop its neighbours are compared with each
    other over the longer time, so the allowed jump grows with the gap.
    """
    dropped: list[np.ndarray] = []
    while kept.size >= 2:
        step = np.hypot(*(xy[kept[1:]] - xy[kept[:-1]]).T)
        # Compared as distance against speed * time, so no division by the frame gap.
        fast = step > max_speed_m_s * np.diff(kept) / fps
        if not fast.any():
            break
        starts, stops = _runs(fast)
        # Jumps starts..stops-1 join kept points starts..stops.
        lengths = stops - starts + 1
        cluster = np.repeat(np.arange(starts.size), lengths)
        candidates = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(lengths.sum())
        deviation = _local_residual(xy[kept], kept, candidates)
        # The worst candidate of each cluster: order by (cluster, deviation) and take each last.
        order = np.lexsort((deviation, cluster))
        last = np.r_[cluster[order][1:] != cluster[order][:-1], True]
        drop = candidates[order][last]
        dropped.append(kept[drop])
        kept = np.delete(kept, drop)
    return np.concatenate(dropped) if dropped else np.zeros(0, dtype=int)


def flag_implausible(xyz_m: np.ndarray, known: np.ndarray, fps: float, config: CleanConfig) -> np.ndarray:
    """(N, 3) positions, (N,) bool known -> (N,) bool flagged: known points that are implausible.

    Height test: |z - median z of the known points| > ``config.max_height_dev_m``. Speed test, on
    the known points that pass it: the x-y distance between consecutive known points over their
    time apart (frame difference / ``fps``) against ``config.max_speed_m_s``; of the points round a
    too-fast jump only the one that disagrees with its neighbours is flagged (see
    ``_speed_outliers``), so a single spike flags the spike alone.

    Raises:
        ValueError: on a bad shape or dtype, a bad ``fps``, or a non-finite known position.
    """
    xyz = _check_positions(xyz_m, "xyz_m")
    n = xyz.shape[0]
    known = _check_mask(known, n, "known")
    _check_fps(fps)
    _check_finite_where(xyz, known, "xyz_m")

    flagged = np.zeros(n, dtype=bool)
    if not known.any():
        return flagged
    # Height first: the median is robust to the few outliers, and a height outlier removed here
    # cannot make its neighbours look like speed outliers.
    known_idx = np.flatnonzero(known)
    z = xyz[known_idx, 2]
    flagged[known_idx[np.abs(z - np.median(z)) > config.max_height_dev_m]] = True
    kept = np.flatnonzero(known & ~flagged)
    flagged[_speed_outliers(xyz[:, :2], kept, fps, config.max_speed_m_s)] = True
    return flagged


def _frozen(arr: np.ndarray) -> np.ndarray:
    out = np.array(arr, copy=True)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class CleanTrack:
    """Axis order (frame, coordinate). N frames of one take, cleaned.

    Attributes:
        xyz_m: (N, 3) measured or filled position; NaN where unusable.
        measured: (N,) measured and plausible.
        filled: (N,) interpolated by the formula.
        flagged: (N,) measured but implausible (then not measured, maybe filled).
        config: the thresholds used.

    The arrays are copied and made read-only on construction, so that a track cannot change under
    whoever holds it.
    """

    xyz_m: np.ndarray
    measured: np.ndarray
    filled: np.ndarray
    flagged: np.ndarray
    config: CleanConfig

    def __post_init__(self) -> None:
        xyz = _check_positions(self.xyz_m, "xyz_m")
        n = xyz.shape[0]
        masks = {name: _check_mask(getattr(self, name), n, name) for name in ("measured", "filled", "flagged")}
        if (masks["measured"] & masks["filled"]).any():
            raise ValueError("a frame cannot be both measured and filled")
        if (masks["measured"] & masks["flagged"]).any():
            raise ValueError("a frame cannot be both measured and flagged (a flagged point is not measured)")
        usable = masks["measured"] | masks["filled"]
        finite = np.isfinite(xyz).all(axis=1)
        if (usable != finite).any() or np.isfinite(xyz[~usable]).any():
            raise ValueError("xyz_m must be finite exactly where measured | filled, and NaN elsewhere")
        object.__setattr__(self, "xyz_m", _frozen(xyz))
        for name, mask in masks.items():
            object.__setattr__(self, name, _frozen(mask))

    @property
    def usable(self) -> np.ndarray:
        """(N,) bool: frames with a position (measured | filled)."""
        return np.asarray(self.measured | self.filled)

    def segments(self) -> list[tuple[int, int]]:
        """[(start, stop)) half-open runs of usable frames, in order: the pieces a clip may come from."""
        starts, stops = _runs(self.usable)
        return [(int(s), int(e)) for s, e in zip(starts, stops, strict=True)]

    def summary(self) -> dict[str, int | float]:
        """Counts and thresholds for the dataset report.

        Keys: frames; measured, filled, flagged (frame counts); unfilled (frames left unusable:
        measured + filled + unfilled == frames, edge gaps included); longest_gap (longest run of
        frames without a plausible measurement, before filling); segments; max_fill,
        max_speed_m_s, max_height_dev_m.
        """
        n = int(self.measured.shape[0])
        gap_starts, gap_stops = _runs(~self.measured)
        return {
            "frames": n,
            "measured": int(self.measured.sum()),
            "filled": int(self.filled.sum()),
            "flagged": int(self.flagged.sum()),
            "unfilled": n - int(self.usable.sum()),
            "longest_gap": int((gap_stops - gap_starts).max()) if gap_starts.size else 0,
            "segments": len(self.segments()),
            "max_fill": int(self.config.max_fill),
            "max_speed_m_s": float(self.config.max_speed_m_s),
            "max_height_dev_m": float(self.config.max_height_dev_m),
        }


def clean_track(xyz_m: np.ndarray, valid: np.ndarray, fps: float, config: CleanConfig | None = None) -> CleanTrack:
    """(N, 3) positions, (N,) bool valid -> cleaned track: flag implausible points, then fill short gaps.

    A frame marked valid whose position is not finite is treated as not measured (and logged),
    since ``rig track`` writes NaN exactly where it measured nothing.

    Raises:
        ValueError: on a bad shape or dtype, or a bad ``fps``.
    """
    cfg = CleanConfig() if config is None else config
    xyz = _check_positions(xyz_m, "xyz_m")
    valid = _check_mask(valid, xyz.shape[0], "valid")
    _check_fps(fps)

    known = valid & np.isfinite(xyz).all(axis=1)
    if (valid & ~known).any():
        log.warning("%d frames marked valid have a non-finite position; treated as not measured",
                    int((valid & ~known).sum()))
    flagged = flag_implausible(xyz, known, fps, cfg)
    measured = known & ~flagged
    filled_xyz, filled = fill_gaps(xyz, measured, cfg.max_fill, cfg.fill)
    track = CleanTrack(xyz_m=filled_xyz, measured=measured, filled=filled, flagged=flagged, config=cfg)
    log.debug("cleaned track: %s", track.summary())
    return track
