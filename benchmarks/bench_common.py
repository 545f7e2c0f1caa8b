"""What several benchmarks share: the bare-decoding baseline, the 1080p session they time, and tracking a simulated
take against its truth."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from rig.groundtruth.track import TrackConfig, TrackSummary, run_track
from rig.media.video import open_video
from rig.session.manifest import load_session
from rig.sim.config import build_config
from rig.sim.session import simulate_session


def decode_all(path: Path) -> int:
    """Decode every frame of a video as fast as it goes (cv2.VideoCapture; a ``.rawv`` file through its reader,
    as the pipeline reads it) -> how many there were."""
    cap = open_video(path)
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    if n == 0:
        raise RuntimeError(f"{path}: no frame decoded")  # a baseline of nothing would make any ratio look good
    return n


def forget_process_memory() -> None:
    """Drop what a process remembers from one take to the next, as a new process has it after its imports: parsed
    YAML texts, calibration maps, video headers, dataclass field types, the BLAS libraries found and the digest
    cache's connection (so that a run measures a session's first take in a process; the digests themselves are
    on disk, in $NLOS_RIG_CACHE)."""
    import nlos_core.config
    import nlos_core.digest
    import rig.media.video
    import rig.package.budget

    nlos_core.config.PARSED.clear()
    nlos_core.config._type_hints.cache_clear()
    rig.package.budget.MAPS.clear()
    rig.media.video.HEADERS.clear()
    rig.media.video._blas_seen = None
    with nlos_core.digest._con_lock:
        if nlos_core.digest._con is not None:
            nlos_core.digest._con[2].close()
        nlos_core.digest._con = None


def ensure_1080p_session(session: Path) -> Path:
    """The session the speed benchmarks time (1920x1080 FFV1 ceiling, 12 s walk, seed 0); simulated if missing."""
    if not (session / "session.yaml").is_file():
        cfg = build_config("default", overrides={"seed": 0, "charuco_frames": 0, "timing": {"walk_s": 12.0},
                                                 "ceiling": {"width_px": 1920, "height_px": 1080}})
        simulate_session(session, cfg, overwrite=True, progress=True)
    return session


def track_take(session: Path, take: str, config: TrackConfig, out_csv: Path) -> TrackSummary:
    """Track one take's ceiling video as `rig track SESSION` sets it up: the shutter from session.yaml where
    ``config`` leaves it unset, the camera's frame numbers from the take's timestamps (dropped frames spanned)."""
    raw = session / "raw" / take
    video = next(p for p in raw.iterdir() if p.stem == "ceiling" and p.suffix != ".csv")
    cal = session / "calibration"
    if config.exposure_ms is None:
        config = replace(config, exposure_ms=load_session(session).cameras.ceiling.settings.exposure_ms)
    stamps = raw / "ceiling_timestamps.csv"
    return run_track(video, cal / "ceiling_camera_info.yaml", cal / "room.yaml", cal / "head_board.yaml", out_csv,
                     config=config, plot=True, timestamps=stamps if stamps.exists() else None)


def take_truth(session: Path, take: str) -> tuple[list[dict[str, Any]], np.ndarray, np.ndarray]:
    """A simulated take's ceiling truth -> (its rows, (N, 2) m true board origin, (N,) bool whole board in view and
    no marker covered)."""
    with (session / "truth" / take / "ceiling.csv").open(newline="") as fh:
        truth = list(csv.DictReader(fh))
    xy_true = np.array([[float(r["x_m"]), float(r["y_m"])] for r in truth])
    clear = np.array([r["board_in_view"] == "1" and not r["hidden_markers"] for r in truth])
    return truth, xy_true, clear
