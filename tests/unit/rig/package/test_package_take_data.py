"""Packaging on synthetic arrays: data in, clips out, no file touched until write_take_clips."""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from rig.groundtruth.io import TrackTable
from rig.package.take import PackageConfig, TakeInfo, package_take, write_take_clips
from rig.sync.io import FrameIndex, SyncMap


def _take(n_wall: int, rng: np.random.Generator, gap: tuple[int, int] | None = None
          ) -> tuple[np.ndarray, TrackTable, SyncMap, dict[str, object]]:
    """Wall and ceiling at the same rate and clock (scale 1, offset 0); a straight walk at 1 m/s along x."""
    n = n_wall
    t = np.arange(n) / 25.0
    xyz = np.column_stack([0.5 + t, np.full(n, 1.0), np.full(n, 1.7)])
    valid = np.ones(n, bool)
    if gap is not None:
        valid[gap[0]:gap[1]] = False
    xyz[~valid] = np.nan
    track = TrackTable(np.arange(n), xyz, valid, np.where(valid, 4, 0), np.where(valid, 0.2, np.nan),
                       np.where(valid, "all", ""))
    sync = SyncMap(1.0, 0.0, FrameIndex(np.arange(n)), FrameIndex(np.arange(n)))
    data = {"wall": {"fps": 25.0, "pulse_onsets": [2.0, n - 6.0], "pulse_ends": [4.0, n - 4.0]},
            "ceiling_frame_of_wall_frame": {"residuals_frames": [0.0, 0.0]}}
    frames = rng.uniform(0, 255, size=(n, 8, 8, 3)).astype(np.float32)
    return frames, track, sync, data


def test_clips_hold_the_frames_and_route_between_the_marks(rng: np.random.Generator, tmp_path: Path) -> None:
    frames, track, sync, data = _take(120, rng)
    info = TakeInfo("lab", "walk01", (4.0, 3.0), 25.0, 1)
    config = PackageConfig(clip_frames=40, size_px=8)
    result = package_take(frames, track, sync, data, info, config)
    a0, a1 = result.window
    assert 4 <= a0 < a1 <= 114  # strictly between the marks, guard frame included
    assert len(result.ranges) == (a1 - a0) // 40 and result.summary["clips"] == len(result.ranges)
    clip = result.clip(0)
    a, b = result.ranges[0]
    assert clip.video.shape == (3, 40, 8, 8) and clip.video.dtype == np.uint8
    first = np.clip(np.rint(frames[a]), 0, 255).astype(np.uint8).transpose(2, 0, 1)
    np.testing.assert_array_equal(clip.video[:, 0], first)
    # Wall frame k's mid-exposure is ceiling coordinate k + 0.5, the mid-exposure of ceiling frame k, whose row
    # holds the position measured then: x = 0.5 + k / 25 exactly.
    np.testing.assert_allclose(clip.route_m[:, 0], 0.5 + np.arange(a, b) / 25.0, atol=1e-9)
    assert not (tmp_path / "stage").exists()  # nothing written yet
    entries = write_take_clips(result, tmp_path / "stage")
    mat = scipy.io.loadmat(tmp_path / "stage" / "0" / "route.mat")
    np.testing.assert_allclose(mat["route"][:, 0], clip.route_m[:, 0] / 4.0)
    assert set(entries[0]["sha256"]) == {"video_128.npy", "route.mat"}
    assert entries[0]["session"] == "lab" and entries[0]["wall_frames"] == [a, b]
    # The video file is np.save's bytes (written from the array's memory, not a copy), its checksum theirs.
    saved = io.BytesIO()
    np.save(saved, clip.video)
    written = (tmp_path / "stage" / "0" / "video_128.npy").read_bytes()
    assert written == saved.getvalue()
    assert entries[0]["sha256"]["video_128.npy"] == hashlib.sha256(written).hexdigest()


def test_a_long_gap_splits_the_take_and_a_sync_of_another_video_is_refused(rng: np.random.Generator) -> None:
    frames, track, sync, data = _take(200, rng, gap=(90, 110))
    info = TakeInfo("lab", "walk01", (4.0, 3.0), 25.0, 1)
    result = package_take(frames, track, sync, data, info, PackageConfig(clip_frames=40, size_px=8))
    assert all(not (a < 100 < b) for a, b in result.ranges)
    assert result.summary["longest_usable_run"] < result.summary["usable_in_window"]
    with pytest.raises(Exception, match="a sync of another video"):
        package_take(frames[:-1], track, sync, data, info, PackageConfig(clip_frames=40, size_px=8))
