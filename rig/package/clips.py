"""Cutting a synced, cleaned take into training clips: which wall frames, which route. Pure functions.

Time runs in each stream's sensor frames (rig.sync.io). The track holds one position per ceiling video
frame, measured at that frame's mid-exposure ``k + 0.5`` (sensor frame k); the route of a clip is that
trajectory sampled at the mid-exposure of every wall frame, through the sync mapping, between the two
ceiling frames around it. A wall frame gets a route point only when both of those ceiling frames are usable
(measured, or filled by the cleaning), and the point counts as interpolated when either was filled.

Between two measured ceiling frames the route follows an Akima spline through the run of measured frames
around them (``sampling="akima"``, the default), else the straight line between the two (``"linear"``, and
always next to a filled frame, so that gap-filled points keep the supplement's linear formula). A walking
head turns within a few ceiling frames: on the simulator's walks (25 Hz steps) the straight line between
mid-exposures was off by up to 12 mm at 25 fps (99th percentile 10 mm on one take), the spline by up to 4 mm;
Akima's spline does not overshoot at a sharp turn as a global cubic spline does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import Akima1DInterpolator

from rig.groundtruth.clean import CleanTrack
from rig.sync.io import SyncMap


@dataclass(frozen=True)
class WallRoute:
    """The trajectory at every wall video frame of a take.

    Attributes:
        xyz_m: (N_wall, 3) room position at the frame's mid-exposure; NaN where not usable.
        usable: (N_wall,) bool.
        interpolated: (N_wall,) bool: rests on a ceiling point the cleaning filled in.
        ceiling_sensor: (N_wall,) the ceiling sensor frame coordinate of the mid-exposure.
    """

    xyz_m: np.ndarray
    usable: np.ndarray
    interpolated: np.ndarray
    ceiling_sensor: np.ndarray


def on_sensor_axis(xyz_m: np.ndarray, valid: np.ndarray, ceiling_sensor_of_video: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(N_video, 3), (N_video,) per ceiling video frame -> (N_sensor, 3), (N_sensor,) per sensor frame.

    Frames the recorder dropped become missing points, so that the cleaning fills them like any other
    short gap (the track must be cleaned on this axis: it is the one that runs at a constant rate).
    """
    s = np.asarray(ceiling_sensor_of_video, dtype=np.int64)
    if len(s) != len(xyz_m):
        raise ValueError(f"the track has {len(xyz_m)} frames but the sync numbers {len(s)} ceiling video frames")
    n = int(s[-1]) + 1
    xyz = np.full((n, 3), np.nan)
    ok = np.zeros(n, dtype=bool)
    xyz[s] = xyz_m
    ok[s] = valid
    return xyz, ok


#: How the route is sampled between two measured ceiling frames (PackageConfig.sampling).
SAMPLINGS = ("akima", "linear")

# Runs of measured ceiling frames shorter than this are sampled linearly (Akima needs 5 points to use its
# slopes; a shorter run has no curvature worth fitting).
_MIN_SPLINE_RUN = 5


def sample_track(xyz_m: np.ndarray, measured: np.ndarray, pos: np.ndarray, sampling: str = "akima") -> np.ndarray:
    """(N, D) track at sample coordinates 0..N-1, (N,) bool measured, (M,) coordinates -> (M, D) positions.

    Linear between the samples ``floor(pos)`` and ``floor(pos) + 1`` (NaN where either is NaN); with
    ``sampling="akima"``, where both lie in one run of at least 5 measured samples, an Akima spline through
    that run instead.
    """
    if sampling not in SAMPLINGS:
        raise ValueError(f"sampling must be one of {SAMPLINGS}, got {sampling!r}")
    xyz = np.asarray(xyz_m, dtype=np.float64)
    n = len(xyz)
    pos = np.asarray(pos, dtype=np.float64)
    k0 = np.floor(pos).astype(np.int64)
    frac = pos - k0
    a, b = np.clip(k0, 0, n - 1), np.clip(k0 + 1, 0, n - 1)
    out = (1.0 - frac)[:, None] * xyz[a] + frac[:, None] * xyz[b]
    if sampling == "linear":
        return out
    padded = np.concatenate(([False], np.asarray(measured, bool), [False]))
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    for s, e in zip(edges[0::2], edges[1::2], strict=True):
        if e - s < _MIN_SPLINE_RUN:
            continue
        inside = (k0 >= s) & (k0 + 1 < e)
        if inside.any():
            spline = Akima1DInterpolator(np.arange(s, e, dtype=np.float64), xyz[s:e], axis=0)
            out[inside] = spline(pos[inside])
    return out


def route_at_wall_frames(track_by_sensor: CleanTrack, sync: SyncMap, n_wall: int, sampling: str = "akima"
                         ) -> WallRoute:
    """Cleaned ceiling track on the sensor axis -> the route at the mid-exposure of each of ``n_wall`` wall frames
    (``sampling``: see the module's docstring)."""
    c = sync.ceiling_sensor_of_wall_video(np.arange(n_wall) + 0.5)
    # Ceiling sample k is at coordinate k + 0.5: interpolate between k0 = floor(c - 0.5) and k0 + 1.
    pos = c - 0.5
    k0 = np.floor(pos).astype(np.int64)
    n = len(track_by_sensor.xyz_m)
    inside = (k0 >= 0) & (k0 + 1 < n)
    a, b = np.clip(k0, 0, n - 1), np.clip(k0 + 1, 0, n - 1)
    usable_c = track_by_sensor.usable
    usable = inside & usable_c[a] & usable_c[b]
    xyz = sample_track(track_by_sensor.xyz_m, track_by_sensor.measured, pos, sampling)
    xyz[~usable] = np.nan
    filled = track_by_sensor.filled
    interpolated = usable & (filled[a] | filled[b])
    return WallRoute(xyz, usable, interpolated, c)


def walk_window(onsets_video: np.ndarray, ends_video: np.ndarray, pulses_per_mark: int, n_wall: int,
                guard_frames: int = 1) -> tuple[int, int]:
    """Wall pulse onsets and ends (video frames) -> ``[first, stop)`` wall frames strictly between the marks.

    The first ``pulses_per_mark`` pulses are the start mark, the last ones the stop mark. A frame is in
    only if its whole exposure ``[j, j + 1)`` lies after the start mark's last pulse ended and before the
    stop mark's first pulse began, with ``guard_frames`` more frames left out at each side.
    """
    if len(onsets_video) < 2 * pulses_per_mark:
        raise ValueError(f"{len(onsets_video)} pulses cannot hold a start and a stop mark of "
                         f"{pulses_per_mark} pulse(s) each")
    start_end = float(ends_video[pulses_per_mark - 1])
    stop_on = float(onsets_video[len(onsets_video) - pulses_per_mark])
    first = int(np.ceil(start_end)) + guard_frames
    stop = int(np.floor(stop_on)) - guard_frames
    return max(first, 0), min(max(stop, first), n_wall)


def clip_ranges(usable: np.ndarray, window: tuple[int, int], clip_frames: int, stride: int) -> list[tuple[int, int]]:
    """(N,) usable wall frames, ``[first, stop)`` window -> ``[(start, stop))`` clips, every frame usable."""
    if clip_frames < 1 or stride < 1:
        raise ValueError(f"clip_frames and stride must be >= 1, got {clip_frames} and {stride}")
    first, stop = window
    ok = np.zeros(len(usable), dtype=bool)
    ok[first:stop] = usable[first:stop]
    clips: list[tuple[int, int]] = []
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return clips
    breaks = np.flatnonzero(np.diff(idx) > 1)
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]]) + 1
    for a, b in zip(starts, ends, strict=True):
        s = int(a)
        while s + clip_frames <= b:
            clips.append((s, s + clip_frames))
            s += stride
    return clips
