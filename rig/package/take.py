"""Packaging one synced, tracked take into clips of the dataset (the edge: videos and files).

Per take: clean the track (rig.groundtruth.clean), sample it at every wall frame (rig.package.clips), keep the
wall frames strictly between the start and stop marks, cut clips of ``clip_frames`` usable frames, and write each
clip's wall frames cropped to the wall region and area-averaged to ``size_px`` square, RGB.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.config import check, non_negative, positive
from nlos_core.errors import ConfigError
from rig.groundtruth.clean import CleanConfig, CleanTrack, clean_track
from rig.groundtruth.io import load_track_csv
from rig.media.video import decoded_frames, probe_video
from rig.package.clips import WallRoute, clip_ranges, on_sensor_axis, route_at_wall_frames, walk_window
from rig.package.dataset import Clip, write_clip
from rig.package.frames import quantize_frames, wall_transform
from rig.session.manifest import Session
from rig.sync.io import load_sync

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
        max_fill, max_speed_m_s, max_height_dev_m: trajectory cleaning (rig.groundtruth.clean.CleanConfig).
        val_fraction, test_fraction: share of takes assigned to the val and test splits (by take, never
            splitting one take's clips).
    """

    clip_frames: int = field(default=250, metadata=check(lambda v: v >= 1, "an integer >= 1"))
    stride: int = field(default=0, metadata=check(lambda v: v >= 0, "an integer >= 1, or 0 for the clip length"))
    size_px: int = field(default=128, metadata=check(lambda v: v >= 8, "an integer >= 8"))
    high_precision: bool = False
    guard_frames: int = field(default=1, metadata=non_negative())
    max_fill: int = field(default=10, metadata=check(lambda v: v >= 1, "an integer >= 1"))
    max_speed_m_s: float = field(default=3.0, metadata=positive())
    max_height_dev_m: float = field(default=0.25, metadata=positive())
    val_fraction: float = field(default=0.1, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))
    test_fraction: float = field(default=0.1, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))

    def __post_init__(self) -> None:
        if self.stride == 0:  # the default follows the clip length: clips of a run do not overlap
            object.__setattr__(self, "stride", self.clip_frames)

    def clean(self) -> CleanConfig:
        return CleanConfig(max_fill=self.max_fill, max_speed_m_s=self.max_speed_m_s,
                           max_height_dev_m=self.max_height_dev_m)


def split_of(session: str, take: str, config: PackageConfig) -> str:
    """A take's split, the same on every run and machine (a hash of its name, not a random draw)."""
    import hashlib

    u = int(hashlib.sha256(f"{session}/{take}".encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    if u < config.test_fraction:
        return "test"
    if u < config.test_fraction + config.val_fraction:
        return "val"
    return "train"


@dataclass(frozen=True)
class TakeResult:
    """What packaging one take produced."""

    take: str
    clips: list[dict[str, Any]]  # manifest entries (without the dataset-wide id)
    clean: CleanTrack
    route: WallRoute
    window: tuple[int, int]
    wall_frames: int
    summary: dict[str, Any]


def package_take(sess: Session, take_name: str, track_csv: Path, sync_json: Path, staging: Path,
                 config: PackageConfig) -> TakeResult:
    """Write a take's clips into ``staging/<k>/`` (k = 0, 1, ...) -> their manifest entries."""
    take = sess.take(take_name)
    wall_video = sess.path(take.wall)
    info = probe_video(wall_video)
    track = load_track_csv(track_csv)
    sync = load_sync(sync_json)
    sync_data = json.loads(Path(sync_json).read_text(encoding="utf-8"))
    if len(sync.wall.sensor_of_video) != info.frames:
        raise ConfigError(sync_json, "wall.frames", f"says {len(sync.wall.sensor_of_video)} frames but "
                                                    f"{wall_video} holds {info.frames}: a sync of another video?")
    xyz_s, valid_s = on_sensor_axis(track.position_room_m, track.valid, sync.ceiling.sensor_of_video)
    cleaned = clean_track(xyz_s, valid_s, sess.cameras.ceiling.fps, config.clean())
    route = route_at_wall_frames(cleaned, sync, info.frames)
    window = walk_window(np.array(sync_data["wall"]["pulse_onsets"]), np.array(sync_data["wall"]["pulse_ends"]),
                         sess.pulse_light.pulses, info.frames, config.guard_frames)
    ranges = clip_ranges(route.usable, window, config.clip_frames, config.stride)
    transform = wall_transform(sess.cameras.wall, config.size_px, (info.width, info.height))
    W, D = sess.room_size_m
    entries: list[dict[str, Any]] = []
    buffers: dict[int, np.ndarray] = {}
    wanted: dict[int, list[int]] = {}
    for i, (a, b) in enumerate(ranges):  # clips may overlap (stride < clip_frames)
        for j in range(a, b):
            wanted.setdefault(j, []).append(i)
    j = 0
    last = ranges[-1][1] if ranges else 0
    # Decoding runs ahead in a thread (far enough to keep going while a finished clip is written).
    frames = decoded_frames(wall_video, buffer=64)
    try:
        for frame in frames:
            if j >= last:
                break
            if j in wanted:
                small = transform(frame)
                for i in wanted[j]:
                    a, b = ranges[i]
                    buf = buffers.setdefault(i, np.empty((b - a, config.size_px, config.size_px, 3), np.float32))
                    buf[j - a] = small
                    if j == b - 1:
                        entries.append(_write(staging / str(i), buffers.pop(i), route, (a, b), sess, take_name,
                                              sync_data, info.fps, (W, D), config))
            j += 1
    finally:
        frames.close()
    if len(entries) < len(ranges):
        raise ConfigError(wall_video, "", f"ended at frame {j} before the clips it should hold were read")
    by_usable = int(route.usable[window[0]:window[1]].sum())
    summary = {"wall_frames": info.frames, "walk_window": list(window), "window_frames": window[1] - window[0],
               "usable_in_window": by_usable, "clips": len(entries),
               "frames_in_clips": len(entries) * config.clip_frames, "clean": cleaned.summary()}
    return TakeResult(take_name, entries, cleaned, route, window, info.frames, summary)


def _write(folder: Path, frames: np.ndarray, route: WallRoute, rng: tuple[int, int], sess: Session, take: str,
           sync_data: dict[str, Any], fps: float, map_size: tuple[float, float], config: PackageConfig
           ) -> dict[str, Any]:
    a, b = rng
    video_f = np.transpose(frames, (3, 0, 1, 2))  # (T, S, S, 3) -> (3, T, S, S)
    video = quantize_frames(video_f)
    c = route.ceiling_sensor[a:b]
    source = {"session": sess.name or sess.folder.name, "take": take, "wall_frames": [a, b],
              "ceiling_frames": [float(c[0]), float(c[-1])]}
    clip = Clip(video, video_f.astype(np.float16) if config.high_precision else None, route.xyz_m[a:b, :2],
                route.xyz_m[a:b, 2], route.interpolated[a:b], (np.arange(b - a)) / fps, map_size, source)
    sums = write_clip(folder, clip)
    return {**source, "frames": b - a, "interpolated_frames": int(route.interpolated[a:b].sum()),
            "sync_residuals_frames": sync_data["ceiling_frame_of_wall_frame"].get("residuals_frames"),
            "sha256": sums}
