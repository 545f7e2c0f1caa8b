"""What the preview shows on top of the frames: pure functions of one image and the session's calibration.

Every position is in full-resolution pixels of the camera's image (the page scales them to the picture it
shows), so a box drawn on the page maps back to the pixels ``rig sync`` reads.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from calibration.boards import CharucoSpec, MarkerBoard, aruco_dictionary
from calibration.camera import CameraIntrinsics
from calibration.detect import MarkerDetector, to_gray
from calibration.headpose import estimate_board_pose
from calibration.intrinsics import CharucoViewDetector, grid_cells_of, grid_shape
from calibration.room import RigidTransform, RoomCalibration
from calibration.room_pose import project_room_points

log = logging.getLogger(__name__)

#: Grey level counted as clipped (the sensor's ceiling, or its floor at 0).
CLIP_HIGH, CLIP_LOW = 254, 1
#: Coverage grid of the ChArUco corners: cells along the longer side, as ``rig calibrate intrinsics`` counts them.
COVERAGE_CELLS = 10


def downscale(image: np.ndarray, max_width_px: int) -> np.ndarray:
    """(H, W, 3) uint8 -> at most ``max_width_px`` wide (area-averaged), the same image when already small."""
    h, w = image.shape[:2]
    if w <= max_width_px:
        return image
    scale = max_width_px / w
    return cv2.resize(image, (max_width_px, max(1, round(h * scale))), interpolation=cv2.INTER_AREA)


def encode_jpeg(image: np.ndarray, quality: int = 75) -> bytes:
    """(H, W, 3) or (H, W) uint8 -> JPEG bytes."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def histogram(image: np.ndarray, bins: int = 64) -> dict[str, Any]:
    """(H, W, 3) uint8 -> grey-level histogram ({"counts": [bins] shares of pixels}) and the clipped shares."""
    gray = to_gray(image)
    counts = cv2.calcHist([gray], [0], None, [bins], [0, 256]).reshape(-1)
    total = max(float(gray.size), 1.0)
    return {"counts": [round(float(c) / total, 5) for c in counts],
            "clipped_high": float(np.count_nonzero(gray >= CLIP_HIGH)) / total,
            "clipped_low": float(np.count_nonzero(gray <= CLIP_LOW)) / total,
            "mean": float(gray.mean())}


class SignalView:
    """The wall's difference from a running background, amplified: a person's shadow shows, static things vanish.

    The background follows the frames with time constant ``tau_frames`` (in frames given to :meth:`update`);
    the view is ``128 + gain * (frame - background)`` in grey levels, clipped to 0..255.
    """

    def __init__(self, gain: float = 20.0, tau_frames: float = 50.0) -> None:
        self.gain = gain
        self.alpha = 1.0 / max(tau_frames, 1.0)
        self._bg: np.ndarray | None = None

    def update(self, image: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 -> (H, W) uint8 amplified difference (mid grey where nothing changed)."""
        gray = to_gray(image).astype(np.float32)
        if self._bg is None or self._bg.shape != gray.shape:
            self._bg = gray.copy()
        diff = gray - self._bg
        cv2.accumulateWeighted(gray, self._bg, self.alpha)
        return np.clip(128.0 + self.gain * diff, 0, 255).astype(np.uint8)


@dataclass
class CeilingOverlay:
    """What the ceiling view draws; positions in full-resolution px."""

    markers: list[dict[str, Any]] = field(default_factory=list)  # {id, corners: [[x, y] x4]}
    sharpness: float | None = None  # variance of the Laplacian over the board's markers
    module_px: float | None = None  # the smallest marker's side in px / its modules (bits + border)
    board_room_m: list[float] | None = None  # [x, y, z] m of the head board's origin in the room
    charuco_corners: list[list[float]] = field(default_factory=list)
    coverage: dict[str, Any] | None = None  # {cols, rows, seen: [cell indices]}

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def polygon_at_height(area_m: tuple[float, float, float, float], z_m: float, steps: int = 8) -> np.ndarray:
    """Walking area (x0, y0, x1, y1) m at height ``z_m`` -> (4 * steps + 1, 3) m closed outline (edges sampled,
    so a distorting lens bends them as it should)."""
    x0, y0, x1, y1 = area_m
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], float)
    pts = [corners[i] + (corners[i + 1] - corners[i]) * t for i in range(4) for t in np.linspace(0, 1, steps,
                                                                                                  endpoint=False)]
    pts.append(corners[0])
    xy = np.array(pts)
    return np.column_stack([xy, np.full(len(xy), z_m)])


def floor_grid_lines(room_size_m: tuple[float, float], z_m: float, step_m: float = 0.5,
                     samples: int = 8) -> list[np.ndarray]:
    """-> lines ((samples, 3) m each) of a grid over the room at height ``z_m`` every ``step_m``."""
    W, D = room_size_m
    lines = []
    for x in np.arange(0.0, W + 1e-9, step_m):
        lines.append(np.column_stack([np.full(samples, x), np.linspace(0, D, samples), np.full(samples, z_m)]))
    for y in np.arange(0.0, D + 1e-9, step_m):
        lines.append(np.column_stack([np.linspace(0, W, samples), np.full(samples, y), np.full(samples, z_m)]))
    return lines


def _pixels(cam: CameraIntrinsics, room: RoomCalibration, pts_m: np.ndarray) -> list[list[float] | None]:
    px = project_room_points(cam, room.T_room_from_cam, pts_m)
    return [None if not np.all(np.isfinite(p)) else [round(float(p[0]), 1), round(float(p[1]), 1)] for p in px]


def room_overlay(cam: CameraIntrinsics, room: RoomCalibration, area_m: tuple[float, float, float, float],
                 head_heights_m: list[float]) -> dict[str, Any]:
    """The room's outline and grid on the floor and the walking area at the floor and at each head height,
    reprojected with :func:`calibration.room_pose.project_room_points` (what ``rig check`` measures with) -> px
    polylines (None where the camera cannot see a point)."""
    W, D = room.room_size_m
    return {
        "room": _pixels(cam, room, polygon_at_height((0.0, 0.0, W, D), 0.0)),
        "grid": [_pixels(cam, room, line) for line in floor_grid_lines((W, D), 0.0)],
        "area_floor": _pixels(cam, room, polygon_at_height(area_m, 0.0)),
        "area_head": [{"height_m": h, "line": _pixels(cam, room, polygon_at_height(area_m, h))}
                      for h in head_heights_m],
    }


class CeilingAnalyser:
    """Markers, sharpness, module size and room position of the head board; ChArUco corners and their coverage.

    ``cam`` and ``room`` are optional: before calibration the markers, sharpness and ChArUco coverage still show.
    """

    def __init__(self, board: MarkerBoard | None, charuco: CharucoSpec | None, cam: CameraIntrinsics | None,
                 room: RoomCalibration | None, image_size: tuple[int, int]) -> None:
        self.board = board
        self.cam = cam if cam is not None and cam.size == tuple(image_size) else None
        self.room = room
        self.image_size = image_size
        self._detector = None if board is None else MarkerDetector(
            board, K=None if self.cam is None else self.cam.K, dist=None if self.cam is None else self.cam.dist)
        self._bits = None if board is None else int(aruco_dictionary(board.dictionary).markerSize)
        self._charuco = None if charuco is None else CharucoViewDetector(charuco)
        self.coverage_seen: set[int] = set()
        self._prior: RigidTransform | None = None

    def analyse(self, image: np.ndarray) -> CeilingOverlay:
        out = CeilingOverlay()
        gray = to_gray(image)
        if self._detector is not None and self.board is not None:
            det = self._detector.detect(gray)
            out.markers = [{"id": int(i), "corners": np.round(c, 1).tolist()}
                           for i, c in zip(det.ids, det.corners_px, strict=True)]
            if len(det):
                pts = det.corners_px.reshape(-1, 2)
                x0, y0 = np.maximum(np.floor(pts.min(axis=0)).astype(int), 0)
                x1, y1 = np.ceil(pts.max(axis=0)).astype(int)
                patch = gray[y0:y1 + 1, x0:x1 + 1]
                if patch.shape[0] >= 3 and patch.shape[1] >= 3:
                    out.sharpness = float(cv2.Laplacian(patch, cv2.CV_64F).var())
                sides = np.linalg.norm(np.roll(det.corners_px, -1, axis=1) - det.corners_px, axis=2).mean(axis=1)
                assert self._bits is not None
                out.module_px = float(sides.min()) / (self._bits + 2)
                if self.cam is not None and self.room is not None:
                    pose = estimate_board_pose(det, self.board, self.cam, self._prior)
                    if pose is not None:
                        self._prior = pose.T_cam_from_board
                        T = self.room.T_room_from_cam.compose(pose.T_cam_from_board)
                        out.board_room_m = [round(float(v), 3) for v in T.translation_m]
        if self._charuco is not None:
            view = self._charuco.detect(gray)
            if len(view):
                out.charuco_corners = np.round(view.corners_px, 1).tolist()
                self.coverage_seen |= grid_cells_of(view.corners_px, self.image_size, COVERAGE_CELLS)
            cols, rows = grid_shape(self.image_size, COVERAGE_CELLS)
            out.coverage = {"cols": cols, "rows": rows, "seen": sorted(self.coverage_seen)}
        return out
