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

from nlos_core.config import check, non_negative
from nlos_core.errors import ConfigError
from rig.groundtruth.clean import CleanConfig, CleanTrack, clean_track
from rig.groundtruth.io import load_track_csv
from rig.package.clips import WallRoute, clip_ranges, on_sensor_axis, route_at_wall_frames, walk_window
from rig.package.dataset import Clip, write_clip
from rig.package.frames import quantize_frames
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
        clean: trajectory cleaning (rig.groundtruth.clean.CleanConfig: max_fill, max_speed_m_s, max_height_dev_m).
        val_fraction, test_fraction: share of takes assigned to the val and test splits (by take, never
            splitting one take's clips).
    """

    clip_frames: int = field(default=250, metadata=check(lambda v: v >= 1, "an integer >= 1"))
    stride: int = field(default=0, metadata=check(lambda v: v >= 0, "an integer >= 1, or 0 for the clip length"))
    size_px: int = field(default=128, metadata=check(lambda v: v >= 8, "an integer >= 8"))
    high_precision: bool = False
    guard_frames: int = field(default=1, metadata=non_negative())
    clean: CleanConfig = field(default_factory=CleanConfig)
    val_fraction: float = field(default=0.1, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))
    test_fraction: float = field(default=0.1, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))

    def __post_init__(self) -> None:
        if self.stride == 0:  # the default follows the clip length: clips of a run do not overlap
            object.__setattr__(self, "stride", self.clip_frames)



_FLAT_CLEAN_KEYS = ("max_fill", "max_speed_m_s", "max_height_dev_m")


def normalize_config(plain: Any) -> Any:
    """A dataset manifest's ``config`` in today's form: the flat cleaning keys of datasets written before
    ``clean`` was nested are moved into ``clean`` (the same settings, so such a dataset is not refused)."""
    if not isinstance(plain, dict) or "clean" in plain or not any(k in plain for k in _FLAT_CLEAN_KEYS):
        return plain
    out = {k: v for k, v in plain.items() if k not in _FLAT_CLEAN_KEYS}
    out["clean"] = {k: plain[k] for k in _FLAT_CLEAN_KEYS if k in plain}
    return out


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


def package_take(sess: Session, take_name: str, track_csv: Path, sync_json: Path, frames: np.ndarray,
                 staging: Path, config: PackageConfig) -> TakeResult:
    """A take's wall frames ``(N, S, S, 3) float32`` RGB as clips store them (before rounding), its track and
    sync -> its clips written into ``staging/<k>/`` (k = 0, 1, ...) and their manifest entries."""
    track = load_track_csv(track_csv)
    sync = load_sync(sync_json)
    sync_data = json.loads(Path(sync_json).read_text(encoding="utf-8"))
    n_wall = len(frames)
    if len(sync.wall.sensor_of_video) != n_wall:
        raise ConfigError(sync_json, "wall.frames", f"says {len(sync.wall.sensor_of_video)} frames but the wall "
                                                    f"video holds {n_wall}: a sync of another video?")
    if frames.shape[1:] != (config.size_px, config.size_px, 3):
        raise ValueError(f"frames must be (N, {config.size_px}, {config.size_px}, 3), got {frames.shape}")
    xyz_s, valid_s = on_sensor_axis(track.position_room_m, track.valid, sync.ceiling.sensor_of_video)
    cleaned = clean_track(xyz_s, valid_s, sess.cameras.ceiling.fps, config.clean)
    route = route_at_wall_frames(cleaned, sync, n_wall)
    window = walk_window(np.array(sync_data["wall"]["pulse_onsets"]), np.array(sync_data["wall"]["pulse_ends"]),
                         sess.pulse_light.pulses, n_wall, config.guard_frames)
    ranges = clip_ranges(route.usable, window, config.clip_frames, config.stride)
    fps = float(sync_data["wall"]["fps"])
    entries = [_write(staging / str(i), np.asarray(frames[a:b]), route, (a, b), sess, take_name, sync_data, fps,
                      sess.room_size_m, config) for i, (a, b) in enumerate(ranges)]
    usable = route.usable[window[0]:window[1]]
    summary = {"wall_frames": n_wall, "walk_window": list(window), "window_frames": window[1] - window[0],
               "usable_in_window": int(usable.sum()), "longest_usable_run": _longest_run(usable),
               "clips": len(entries), "frames_in_clips": len(entries) * config.clip_frames,
               "clean": cleaned.summary()}
    return TakeResult(take_name, entries, cleaned, route, window, n_wall, summary)


def _longest_run(mask: np.ndarray) -> int:
    best = run = 0
    for v in mask.tolist():
        run = run + 1 if v else 0
        best = max(best, run)
    return best


def _write(folder: Path, frames: np.ndarray, route: WallRoute, rng: tuple[int, int], sess: Session, take: str,
           sync_data: dict[str, Any], fps: float, map_size: tuple[float, float], config: PackageConfig
           ) -> dict[str, Any]:
    a, b = rng
    video_f = np.transpose(frames, (3, 0, 1, 2))  # (T, S, S, 3) -> (3, T, S, S)
    video = quantize_frames(video_f)
    c = route.ceiling_sensor[a:b]
    source = {"session": sess.label, "take": take, "wall_frames": [a, b],
              "ceiling_frames": [float(c[0]), float(c[-1])]}
    clip = Clip(video, video_f.astype(np.float16) if config.high_precision else None, route.xyz_m[a:b, :2],
                route.xyz_m[a:b, 2], route.interpolated[a:b], (np.arange(b - a)) / fps, map_size, source)
    sums = write_clip(folder, clip)
    return {**source, "frames": b - a, "interpolated_frames": int(route.interpolated[a:b].sum()),
            "sync_residuals_frames": sync_data["ceiling_frame_of_wall_frame"].get("residuals_frames"),
            "sha256": sums}
