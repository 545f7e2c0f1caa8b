"""Packaging one synced, tracked take into clips of the dataset.

Per take: clean the track (rig.groundtruth.clean), sample it at every wall frame (rig.package.clips), keep the
wall frames strictly between the start and stop marks and cut clips of ``clip_frames`` usable frames, from the
wall frames as the wall pass reduced them (rig.package.frames). :func:`package_take` takes data and gives
data; :func:`write_take_clips` is the file edge.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.config import check, non_negative
from nlos_core.errors import ConfigError
from rig.groundtruth.clean import CleanConfig, CleanTrack, clean_track
from rig.groundtruth.io import TrackTable
from rig.package.clips import SAMPLINGS, WallRoute, clip_ranges, on_sensor_axis, route_at_wall_frames, walk_window
from rig.package.dataset import Clip, write_clip
from rig.package.frames import quantize_frames
from rig.session.manifest import Session
from rig.sync.io import SyncMap

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PackageConfig:
    """How takes become clips (saved in the manifest; a dataset holds clips of one configuration).

    Attributes:
        clip_frames: wall frames per clip (T).
        stride: wall frames between the starts of consecutive clips of a run (0, the default: T, no overlap).
        size_px: clip frames are size_px square.
        high_precision: also write video_128_f16.npy: the area average before rounding to 8 bits. The
            wall signal of a person is a few tenths of a grey level; averaging hundreds of camera pixels
            into one keeps that, and uint8 throws it away. Use it when training on real-shot data whose
            camera pixels were noisy enough to dither (most), or for any analysis of the faint signal.
        guard_frames: frames left out next to each mark, beyond those the pulses lit.
        clean: trajectory cleaning (rig.groundtruth.clean.CleanConfig: max_fill, max_speed_m_s, max_height_dev_m).
        sampling: the route between measured ceiling frames: ``akima`` (default: a spline through the measured
            run) or ``linear`` (rig.package.clips); gap-filled frames are linear either way.
        val_fraction, test_fraction: share of takes assigned to the val and test splits (by take, never
            splitting one take's clips).
    """

    clip_frames: int = field(default=250, metadata=check(lambda v: v >= 1, "an integer >= 1"))
    stride: int = field(default=0, metadata=check(lambda v: v >= 0, "an integer >= 1, or 0 for the clip length"))
    size_px: int = field(default=128, metadata=check(lambda v: v >= 8, "an integer >= 8"))
    high_precision: bool = False
    guard_frames: int = field(default=1, metadata=non_negative())
    clean: CleanConfig = field(default_factory=CleanConfig)
    sampling: str = field(default="akima", metadata=check(lambda v: v in SAMPLINGS, "akima or linear"))
    val_fraction: float = field(default=0.1, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))
    test_fraction: float = field(default=0.1, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))

    def __post_init__(self) -> None:
        if self.stride == 0:  # the default follows the clip length: clips of a run do not overlap
            object.__setattr__(self, "stride", self.clip_frames)



def split_of(session: str, take: str, config: PackageConfig) -> str:
    """A take's split, the same on every run and machine (a hash of its name, not a random draw)."""
    import hashlib

    u = int(hashlib.sha256(f"{session}/{take}".encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    if u < config.test_fraction:
        return "test"
    if u < config.test_fraction + config.val_fraction:
        return "val"
    return "train"


_SOURCE_KEYS = ("session", "take", "wall_frames", "ceiling_frames")
"""The clip entry's keys that route.mat's ``source`` holds."""


@dataclass(frozen=True)
class TakeInfo:
    """What packaging needs to know of a take's session, besides its track, sync and frames."""

    session: str
    take: str
    room_size_m: tuple[float, float]
    ceiling_fps: float
    pulses_per_mark: int

    @staticmethod
    def of(sess: Session, take: str) -> TakeInfo:
        return TakeInfo(sess.label, take, sess.room_size_m, sess.cameras.ceiling.fps, sess.pulse_light.pulses)


@dataclass(frozen=True)
class TakeResult:
    """What packaging one take produced: its clips (data, not yet written) and how they were cut.

    ``clip(i)`` makes the ``i``-th :class:`~rig.package.dataset.Clip` on demand; ``entries``
    are their manifest entries, without the dataset-wide id and the checksums.
    """

    take: str
    ranges: list[tuple[int, int]]
    clean: CleanTrack
    route: WallRoute
    window: tuple[int, int]
    wall_frames: int
    summary: dict[str, Any]
    entries: list[dict[str, Any]]
    frames: np.ndarray = field(repr=False)
    fps: float
    info: TakeInfo
    high_precision: bool = False
    frames_f16: np.ndarray | None = field(default=None, repr=False)

    def clip(self, i: int) -> Clip:
        """The ``i``-th clip's content (its frames rounded as video_128.npy stores them)."""
        a, b = self.ranges[i]

        def channels_first(x: np.ndarray) -> np.ndarray:  # (T, S, S, 3) -> (3, T, S, S), as the clip files hold them
            return np.ascontiguousarray(np.transpose(x, (3, 0, 1, 2)))

        if self.frames.dtype == np.uint8:  # rounded already (the wall pass's frames file), by quantize_frames
            rounded = np.asarray(self.frames[a:b])
            unrounded = None
            if self.high_precision:
                if self.frames_f16 is None:
                    raise ValueError("high_precision clips of uint8 frames need those before rounding (frames_f16)")
                unrounded = np.asarray(self.frames_f16[a:b], np.float16)
        else:
            frames_f = np.asarray(self.frames[a:b], np.float32)  # (T, S, S, 3)
            # Rounded in the frames' own layout (contiguous, faster), then transposed: the same values and bytes.
            rounded, unrounded = quantize_frames(frames_f), frames_f.astype(np.float16) if self.high_precision else None
        r = self.route
        return Clip(channels_first(rounded), channels_first(unrounded) if unrounded is not None else None,
                    r.xyz_m[a:b, :2], r.xyz_m[a:b, 2], r.interpolated[a:b], np.arange(b - a) / self.fps,
                    self.info.room_size_m, {k: self.entries[i][k] for k in _SOURCE_KEYS})


def package_take(frames: np.ndarray, track: TrackTable, sync: SyncMap, sync_data: dict[str, Any], info: TakeInfo,
                 config: PackageConfig, *, frames_f16: np.ndarray | None = None) -> TakeResult:
    """``(N, S, S, 3)`` RGB wall frames as clips store them (float before rounding, or uint8 rounded by
    :func:`~rig.package.frames.quantize_frames` with, for ``high_precision``, ``frames_f16`` the float16 values
    before rounding), the track, the sync (and the sync JSON's content) -> the take's clips, cut where the track is
    usable between the start and stop marks."""
    n_wall = len(frames)
    if len(sync.wall.sensor_of_video) != n_wall:
        raise ConfigError("sync.json", "wall.frames", f"says {len(sync.wall.sensor_of_video)} frames but the wall "
                                                      f"video holds {n_wall}: a sync of another video?")
    if frames.shape[1:] != (config.size_px, config.size_px, 3):
        raise ValueError(f"frames must be (N, {config.size_px}, {config.size_px}, 3), got {frames.shape}")
    xyz_s, valid_s = on_sensor_axis(track.position_room_m, track.valid, sync.ceiling.sensor_of_video)
    cleaned = clean_track(xyz_s, valid_s, info.ceiling_fps, config.clean)
    route = route_at_wall_frames(cleaned, sync, n_wall, config.sampling)
    window = walk_window(np.array(sync_data["wall"]["pulse_onsets"]), np.array(sync_data["wall"]["pulse_ends"]),
                         info.pulses_per_mark, n_wall, config.guard_frames)
    ranges = clip_ranges(route.usable, window, config.clip_frames, config.stride)
    residuals = sync_data["ceiling_frame_of_wall_frame"].get("residuals_frames")
    entries = [_entry(route, rng, info, residuals) for rng in ranges]
    usable = route.usable[window[0]:window[1]]
    summary = {"wall_frames": n_wall, "walk_window": list(window), "window_frames": window[1] - window[0],
               "usable_in_window": int(usable.sum()), "longest_usable_run": _longest_run(usable),
               "clips": len(entries), "frames_in_clips": len(entries) * config.clip_frames,
               "clean": cleaned.summary()}
    return TakeResult(info.take, list(ranges), cleaned, route, window, n_wall, summary, entries, frames,
                      float(sync_data["wall"]["fps"]), info, config.high_precision, frames_f16)


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for v in mask.tolist():
        run = run + 1 if v else 0
        best = max(best, run)
    return best


def _entry(route: WallRoute, rng: tuple[int, int], info: TakeInfo, residuals: Any) -> dict[str, Any]:
    a, b = rng
    c = route.ceiling_sensor[a:b]
    source = {"session": info.session, "take": info.take, "wall_frames": [a, b],
              "ceiling_frames": [float(c[0]), float(c[-1])]}
    return {**source, "frames": b - a, "interpolated_frames": int(route.interpolated[a:b].sum()),
            "sync_residuals_frames": residuals}


def write_take_clips(result: TakeResult, staging: Path) -> list[dict[str, Any]]:
    """Write each clip of ``result`` into ``staging/<k>/`` -> their manifest entries, checksums included."""
    out = []
    for i, entry in enumerate(result.entries):
        sums = write_clip(staging / str(i), result.clip(i))
        sizes = {name: (staging / str(i) / name).stat().st_size for name in sums}  # a rerun's cheap check
        out.append({**entry, "sha256": sums, "bytes": sizes})
    return out
