"""The sync JSON (contract): its one writer and reader, and the frame mapping a reader gets from it.

Contract keys: ``wall`` and ``ceiling`` with ``fps``, ``frames``, ``pulse_onsets`` (video frame
coordinates), and ``ceiling_frame_of_wall_frame`` with ``scale`` and ``offset``. This project adds per
stream ``dropped_frames`` (sensor frames the recorder lost) and states that the mapping is between
sensor frame coordinates, which equal video frame coordinates where nothing was dropped.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.atomic import atomic_write
from nlos_core.errors import ConfigError


@dataclass(frozen=True)
class FrameIndex:
    """Video frame <-> sensor frame numbering of one stream.

    Attributes:
        sensor_of_video: (N,) int, sensor frame (from 0) of each video frame.
    """

    sensor_of_video: np.ndarray

    @staticmethod
    def from_dropped(frames: int, dropped: list[int] | np.ndarray) -> FrameIndex:
        dropped = np.asarray(dropped, dtype=np.int64)
        all_sensor = np.arange(frames + len(dropped), dtype=np.int64)
        return FrameIndex(np.setdiff1d(all_sensor, dropped))

    @property
    def dropped(self) -> np.ndarray:
        """(K,) sensor frames between the first and last video frame that were not recorded."""
        return np.setdiff1d(np.arange(self.sensor_of_video[-1] + 1), self.sensor_of_video)

    def to_sensor(self, f_video: np.ndarray) -> np.ndarray:
        """(N,) continuous video frame coordinates -> (N,) sensor frame coordinates."""
        f = np.asarray(f_video, dtype=np.float64)
        k = np.clip(np.floor(f).astype(np.int64), 0, len(self.sensor_of_video) - 1)
        return self.sensor_of_video[k] + (f - k)

    def to_video(self, f_sensor: np.ndarray) -> np.ndarray:
        """(N,) sensor frame coordinates -> (N,) video frame coordinates (inside a dropped frame: its start)."""
        f = np.asarray(f_sensor, dtype=np.float64)
        k = np.floor(f).astype(np.int64)
        s = self.sensor_of_video
        j = np.searchsorted(s, k, side="left")
        recorded = (j < len(s)) & (s[np.minimum(j, len(s) - 1)] == k)
        return np.where(recorded, j + (f - k), j.astype(np.float64))


@dataclass(frozen=True)
class SyncMap:
    """What packaging needs from a sync JSON: where each wall frame's instant falls in the ceiling video.

    Attributes:
        scale, offset: ``ceiling_sensor = scale * wall_sensor + offset``.
        wall, ceiling: each stream's video <-> sensor frame numbering.
    """

    scale: float
    offset: float
    wall: FrameIndex
    ceiling: FrameIndex

    def ceiling_sensor_of_wall_video(self, f_wall_video: np.ndarray) -> np.ndarray:
        """(N,) continuous wall video frame coordinates -> (N,) ceiling sensor frame coordinates."""
        return self.scale * self.wall.to_sensor(f_wall_video) + self.offset


def write_sync_json(path: Path, content: dict[str, Any]) -> None:
    """Write the sync JSON atomically (a reader never sees half a file)."""
    atomic_write(Path(path), json.dumps(content, indent=2) + "\n")


def _number(data: dict[str, Any], key: str, path: Path, where: str) -> float:
    value = data.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(path, f"{where}{key}", f"expected a number, got {value!r}")
    return float(value)


# Frame counts are checked for plausibility before anything is sized by them: ``frames: 1e15`` would otherwise
# ask for an index of 7 PiB. Ten million frames is 46 h at 60 fps; a take is minutes.
MAX_FRAMES = 10_000_000


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _frame_count(stream: dict[str, Any], path: Path, name: str) -> int:
    raw = value = stream.get("frames")
    if isinstance(value, float) and value.is_integer() and abs(value) < 2**63:  # 420.0 from another writer is 420
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_FRAMES:
        raise ConfigError(path, f"{name}.frames", f"expected a whole number of frames from 1 to {MAX_FRAMES}, "
                                                  f"got {raw!r:.40}")
    return value


def load_sync(path: Path) -> SyncMap:
    """Read a sync JSON (contract keys required; ``dropped_frames`` optional) -> its frame mapping."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "", "sync file does not exist (run `rig sync`)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(path, "", f"not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"is not a sync JSON: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ConfigError(path, "", f"cannot be read ({exc.strerror or exc})") from None
    if not isinstance(data, dict):
        raise ConfigError(path, "", "expected a JSON object with wall, ceiling and ceiling_frame_of_wall_frame")
    index = {}
    for name in ("wall", "ceiling"):
        stream = data.get(name)
        if not isinstance(stream, dict):
            raise ConfigError(path, name, "missing (expected fps, frames, pulse_onsets)")
        frames = _frame_count(stream, path, name)
        dropped = stream.get("dropped_frames", [])
        if not isinstance(dropped, list) or not all(_whole(d) for d in dropped):
            raise ConfigError(path, f"{name}.dropped_frames", f"expected a list of frame numbers, got {dropped!r:.200}")
        if len(dropped) > MAX_FRAMES or any(not 0 <= d < frames + len(dropped) for d in dropped) \
                or len(set(dropped)) != len(dropped):
            raise ConfigError(path, f"{name}.dropped_frames", f"expected distinct sensor frames between 0 and "
                                                              f"{frames + len(dropped) - 1} (frames + dropped - 1)")
        index[name] = FrameIndex.from_dropped(frames, dropped)
    mapping = data.get("ceiling_frame_of_wall_frame")
    if not isinstance(mapping, dict):
        raise ConfigError(path, "ceiling_frame_of_wall_frame", "missing (expected scale and offset)")
    return SyncMap(_number(mapping, "scale", path, "ceiling_frame_of_wall_frame."),
                   _number(mapping, "offset", path, "ceiling_frame_of_wall_frame."), index["wall"], index["ceiling"])
