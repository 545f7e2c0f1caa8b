"""The sync JSON reader: frame counts and dropped frames are checked for plausibility before anything is sized by
them (``frames: 1e15`` asked for 7 PiB), each refusal a ConfigError naming the file and the key."""

from __future__ import annotations

import json
import time
import tracemalloc
from pathlib import Path
from typing import Any

import pytest

from nlos_core.errors import ConfigError
from rig.sync.io import load_sync


def sync_data(**wall: Any) -> dict[str, Any]:
    return {"wall": {"fps": 25.0, "frames": 420, "pulse_onsets": [50.3, 347.1], **wall},
            "ceiling": {"fps": 30.0, "frames": 541, "pulse_onsets": [101.5, 457.7], "dropped_frames": [7]},
            "ceiling_frame_of_wall_frame": {"scale": 1.2, "offset": 41.1}}


def test_a_good_sync_json_reads(tmp_path: Path) -> None:
    path = tmp_path / "sync.json"
    path.write_text(json.dumps(sync_data(frames=420.0)))  # 420.0 from another writer is 420
    sync = load_sync(path)
    assert len(sync.wall.sensor_of_video) == 420 and sync.ceiling.dropped.tolist() == [7]


@pytest.mark.parametrize(("wall", "message"), [
    ({"frames": 1e15},
     r"sync\.json: wall\.frames: expected a whole number of frames from 1 to 10000000, got 1000000000000000\.0"),
    ({"frames": 10**15}, r"wall\.frames: expected a whole number of frames from 1 to 10000000"),
    ({"frames": 0}, r"wall\.frames: expected a whole number"),
    ({"frames": 12.5}, r"wall\.frames: expected a whole number"),
    ({"frames": "420"}, r"wall\.frames: expected a whole number"),
    ({"dropped_frames": [10**12]}, r"wall\.dropped_frames: expected distinct sensor frames between 0 and 420"),
    ({"dropped_frames": [3, 3]}, r"wall\.dropped_frames: expected distinct sensor frames"),
    ({"dropped_frames": [True]}, r"wall\.dropped_frames: expected a list of frame numbers"),
])
def test_implausible_counts_are_refused_before_allocating(tmp_path: Path, wall: dict[str, Any], message: str) -> None:
    path = tmp_path / "sync.json"
    path.write_text(json.dumps(sync_data(**wall)))
    tracemalloc.start()
    start = time.perf_counter()
    with pytest.raises(ConfigError, match=message):
        load_sync(path)
    elapsed = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert elapsed < 1.0 and peak < 10 * 2**20


def test_binary_sync_json(tmp_path: Path) -> None:
    path = tmp_path / "sync.json"
    path.write_bytes(b"\xff\xfe\x00binary")
    with pytest.raises(ConfigError, match=r"sync\.json: is not a sync JSON: not UTF-8 text"):
        load_sync(path)
