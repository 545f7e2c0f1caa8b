"""What several benchmarks share: the bare-decoding baseline and the 1080p session they time."""

from __future__ import annotations

from pathlib import Path

import cv2

from rig.sim.config import build_config
from rig.sim.session import simulate_session


def decode_all(path: Path) -> int:
    """Decode every frame of a video with cv2.VideoCapture, as fast as it goes -> how many there were."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def ensure_1080p_session(session: Path) -> Path:
    """The session the speed benchmarks time (1920x1080 FFV1 ceiling, 12 s walk, seed 0); simulated if missing."""
    if not (session / "session.yaml").is_file():
        cfg = build_config("default", overrides={"seed": 0, "charuco_frames": 0, "timing": {"walk_s": 12.0},
                                                 "ceiling": {"width_px": 1920, "height_px": 1080}})
        simulate_session(session, cfg, overwrite=True, progress=True)
    return session
