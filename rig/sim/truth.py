"""Ground truth the simulator knows, kept apart from the session in ``SESSION/truth/``.

Per take ``truth/<take>/``: ``truth.json`` (clocks, pulses, the true frame mapping, drops,
occlusions), ``ceiling.csv`` (the head board per recorded ceiling frame) and ``wall.csv`` (the
head board at each wall frame's mid-exposure). Frame coordinates follow the contracts; for the
ceiling stream they are *sensor* frames (``sensor_frame`` in the timestamps), which equal video
frames only where nothing was dropped before.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.atomic import atomic_write
from nlos_core.errors import ConfigError

CEILING_COLUMNS = ("frame", "sensor_frame", "t_mid_s", "x_m", "y_m", "z_m", "yaw_rad", "roll_rad", "pitch_rad",
                   "board_in_view", "hidden_markers")
WALL_COLUMNS = ("frame", "t_mid_s", "x_m", "y_m", "z_m")


@dataclass(frozen=True)
class TakeTruth:
    """One take's ground truth as arrays (axis 0: video frames of that stream)."""

    info: dict[str, Any]
    ceiling: dict[str, np.ndarray]
    wall: dict[str, np.ndarray]

    @property
    def scale_offset(self) -> tuple[float, float]:
        """True ``ceiling_sensor_frame = scale * wall_frame + offset``."""
        m = self.info["ceiling_frame_of_wall_frame"]
        return float(m["scale"]), float(m["offset"])


def _write_csv(path: Path, columns: tuple[str, ...], rows: list[tuple[Any, ...]]) -> None:
    lines = [",".join(columns)]
    for row in rows:
        lines.append(",".join(f"{v:.6f}" if isinstance(v, float) else str(v) for v in row))
    atomic_write(path, "\n".join(lines) + "\n")


def save_take_truth(folder: Path, info: dict[str, Any], ceiling_rows: list[tuple[Any, ...]],
                    wall_rows: list[tuple[Any, ...]]) -> None:
    """Write truth.json, ceiling.csv and wall.csv into ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write(folder / "truth.json", json.dumps(info, indent=2) + "\n")
    _write_csv(folder / "ceiling.csv", CEILING_COLUMNS, ceiling_rows)
    _write_csv(folder / "wall.csv", WALL_COLUMNS, wall_rows)


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise ConfigError(path, "", "ground-truth file does not exist") from None
    if not rows:
        raise ConfigError(path, "", "holds no rows")
    out: dict[str, np.ndarray] = {}
    for key in rows[0]:
        values = [r[key] for r in rows]
        if key == "hidden_markers":
            out[key] = np.array(values, dtype=object)
        else:
            out[key] = np.array([float(v) for v in values])
    return out


def load_take_truth(session: Path, take: str) -> TakeTruth:
    """Read ``session/truth/<take>/``."""
    folder = Path(session) / "truth" / take
    path = folder / "truth.json"
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "", "ground-truth file does not exist (is this a simulated session?)") from None
    return TakeTruth(info, _read_csv(folder / "ceiling.csv"), _read_csv(folder / "wall.csv"))
