"""Fixtures for the rig unit tests: tiny real videos, timestamps CSVs and complete session folders.

(``edit_manifest``, which the e2e tests use too, is in tests/conftest.py.)
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from calibration.camera import CameraIntrinsics, save_camera_info
from calibration.room import RigidTransform, RoomCalibration, save_room
from rig.media.timestamps import FrameTimestamps, save_timestamps
from rig.media.video import VideoWriter
from rig.session.init import init_session
from tests.conftest import read_manifest, write_manifest

WALL_SIZE = (64, 48)
CEILING_SIZE = (64, 48)
WALL_FPS = 25.0
CEILING_FPS = 30.0
WALL_FRAMES = 10
CEILING_FRAMES = 12
ROOM_SIZE = (4.0, 3.0)

VideoFactory = Callable[..., Path]
TimestampsFactory = Callable[..., Path]


@pytest.fixture
def make_video(rng: np.random.Generator) -> VideoFactory:
    """-> factory ``(path, codec="FFV1", fps=25.0, size=(64, 48), frames=10) -> path`` writing a real video."""

    def make(path: Path, codec: str = "FFV1", fps: float = WALL_FPS, size: tuple[int, int] = WALL_SIZE,
             frames: int = WALL_FRAMES) -> Path:
        with VideoWriter(path, codec, fps, size) as writer:
            for _ in range(frames):
                writer.write(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
        return path

    return make


@pytest.fixture
def make_timestamps() -> TimestampsFactory:
    """-> factory ``(path, frames, fps, drops={video frame: sensor frames lost after it}) -> path``."""

    def make(path: Path, frames: int, fps: float, drops: dict[int, int] | None = None,
             device: bool = True) -> Path:
        lost = np.zeros(frames, dtype=np.int64)
        for after, count in (drops or {}).items():
            lost[after + 1:] += count
        sensor = 1000 + np.arange(frames, dtype=np.int64) + lost
        period_ns = round(1e9 / fps)
        t_device = 5_000_000_000 + sensor * period_ns
        before = t_device + 1_000_000
        ts = FrameTimestamps(np.arange(frames, dtype=np.int64), sensor, before, before + 200_000,
                             t_device if device else None)
        save_timestamps(path, ts)
        return path

    return make


def intrinsics(size: tuple[int, int]) -> CameraIntrinsics:
    """A plausible pinhole camera of ``size`` (width, height) pixels."""
    w, h = size
    K = np.array([[0.8 * w, 0.0, w / 2], [0.0, 0.8 * w, h / 2], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(w, h, K, np.zeros(5), "ceiling", {"reprojection_error_px": 0.25})


@pytest.fixture
def tiny_session(tmp_path: Path, make_video: VideoFactory, make_timestamps: TimestampsFactory) -> Path:
    """A complete, valid session folder: boards, 64x48 intrinsics, room.yaml (4 x 3 m) and one take ``walk01``.

    The take holds a 64x48 FFV1 wall video (25 fps, 10 frames) and a 64x48 MJPG ceiling video
    (30 fps, 12 frames), each with a timestamps CSV (the wall's with device times, the ceiling's without).
    """
    folder = tmp_path / "tiny"
    init_session(folder)
    save_camera_info(folder / "calibration/ceiling_camera_info.yaml", intrinsics(CEILING_SIZE))
    save_room(folder / "calibration/room.yaml",
              RoomCalibration(ROOM_SIZE, RigidTransform(np.diag([1.0, -1.0, -1.0]), np.array([2.0, 1.5, 2.8]))))
    take = folder / "raw/walk01"
    make_video(take / "wall.mkv", "FFV1", WALL_FPS, WALL_SIZE, WALL_FRAMES)
    make_video(take / "ceiling.avi", "MJPG", CEILING_FPS, CEILING_SIZE, CEILING_FRAMES)
    make_timestamps(take / "wall_timestamps.csv", WALL_FRAMES, WALL_FPS)
    make_timestamps(take / "ceiling_timestamps.csv", CEILING_FRAMES, CEILING_FPS, device=False)

    data = read_manifest(folder)
    data["room_size_m"] = list(ROOM_SIZE)
    streams = (("wall", WALL_SIZE, WALL_FPS, "FFV1"), ("ceiling", CEILING_SIZE, CEILING_FPS, "MJPG"))
    for cam, size, fps, codec in streams:
        data["cameras"][cam].update(resolution=list(size), fps=fps, codec=codec)
        data["cameras"][cam]["settings"]["exposure_ms"] = 10.0
    data["calibration"] = {"ceiling_intrinsics": "calibration/ceiling_camera_info.yaml",
                           "room": "calibration/room.yaml"}
    data["takes"] = [{"name": "walk01", "wall": "raw/walk01/wall.mkv", "ceiling": "raw/walk01/ceiling.avi",
                      "wall_timestamps": "raw/walk01/wall_timestamps.csv",
                      "ceiling_timestamps": "raw/walk01/ceiling_timestamps.csv", "subject": "alice"}]
    write_manifest(folder, data)
    return folder
