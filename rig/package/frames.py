"""Wall frames as clips store them: the wall region cropped and area-averaged to a small square, RGB, rounded once.

``rig process`` (packaging) and ``rig live`` both use these, so live frames equal the packaged ones.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from nlos_core.errors import ConfigError
from rig.session.manifest import CameraSpec


def quantize_frames(frames_f: np.ndarray) -> np.ndarray:
    """Any shape float frames in 0..255 -> the same shape uint8, rounded to nearest as video_128.npy stores them.

    The one rounding of packaged frames: `rig live` uses it too, so live frames equal the packaged ones.
    """
    out = np.rint(frames_f)
    np.clip(out, 0, 255, out=out)  # in place: one temporary, not two
    return out.astype(np.uint8)


def wall_transform(spec: CameraSpec, size_px: int, frame_size: tuple[int, int]) -> Any:
    """The wall camera's crop -> function ``(H, W, 3) BGR uint8 -> (S, S, 3) float32 RGB`` (area averaged)."""
    width, height = frame_size
    crop = spec.crop
    if crop is not None and crop.quad_px is not None:
        big = size_px * 4
        src = np.array(crop.quad_px, dtype=np.float32)
        dst = np.array([[0, 0], [big, 0], [big, big], [0, big]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(src, dst)

        def quad(frame: np.ndarray) -> np.ndarray:
            warped = cv2.warpPerspective(frame, H, (big, big), flags=cv2.INTER_LINEAR)
            small = cv2.resize(warped.astype(np.float32), (size_px, size_px), interpolation=cv2.INTER_AREA)
            return cv2.cvtColor(small, cv2.COLOR_BGR2RGB)

        return quad
    if crop is not None and crop.square_px is not None:
        x, y, s = crop.square_px
    else:
        s = min(width, height)
        x, y = (width - s) // 2, (height - s) // 2
    if x + s > width or y + s > height:
        raise ConfigError("session.yaml", "cameras.wall.crop.square_px",
                          f"square [{x}, {y}, {s}] is not inside the {width}x{height} wall frame")

    def square(frame: np.ndarray) -> np.ndarray:
        part = frame[y:y + s, x:x + s].astype(np.float32)
        # The channels swapped into a contiguous array (the same values), not a reversed view, whose rounding
        # gathers its elements one by one (4x the time of rounding a contiguous frame).
        return cv2.cvtColor(cv2.resize(part, (size_px, size_px), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)

    return square
