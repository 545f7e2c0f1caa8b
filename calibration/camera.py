"""Pinhole camera intrinsics with plumb_bob distortion, and the ROS camera_info YAML format.

Array axis order everywhere: points are rows, ``(N, 2)`` pixels or ``(N, 3)`` metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.yamlio import number_array, require
from nlos_core.config import describe, read_yaml_mapping, write_yaml
from nlos_core.errors import FormatError


@dataclass(frozen=True)
class CameraIntrinsics:
    """A calibrated camera: image size, 3x3 camera matrix and 5 plumb_bob coefficients.

    Attributes:
        width_px, height_px: image size the calibration belongs to.
        K: (3, 3) float camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.
        dist: (5,) float OpenCV ``k1 k2 p1 p2 k3``.
        name: camera name (``camera_name`` in camera_info).
        extra: further keys found in or to be written to the file (e.g. ``reprojection_error_px``).
    """

    width_px: int
    height_px: int
    K: np.ndarray
    dist: np.ndarray
    name: str = "camera"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got shape {K.shape}")
        if dist.shape != (5,):
            raise ValueError(f"dist must hold 5 plumb_bob coefficients, got {dist.shape[0]}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels, OpenCV's order."""
        return (self.width_px, self.height_px)

    def project(self, points_cam_m: np.ndarray) -> np.ndarray:
        """(N, 3) m in the camera frame -> (N, 2) float px, with distortion."""
        pts = _check_points(points_cam_m, 3, "points_cam_m")
        px, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(-1, 2)

    def pixel_rays(self, pixels_px: np.ndarray) -> np.ndarray:
        """(N, 2) float px -> (N, 3) undistorted viewing rays ``(x, y, 1)`` in the camera frame."""
        px = _check_points(pixels_px, 2, "pixels_px")
        # The iterative form with a tight criterion: the default 5 iterations leave
        # sub-pixel errors near the corners of a wide-angle lens.
        norm = cv2.undistortPoints(
            px.reshape(-1, 1, 2), self.K, self.dist, None, np.eye(3), np.eye(3),
            (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12),
        ).reshape(-1, 2)
        return np.column_stack([norm, np.ones(len(norm))])


def radial_fold(dist: np.ndarray) -> tuple[float, float]:
    """(5,) plumb_bob -> (undistorted, distorted) normalized radius where the radial map stops increasing.

    Beyond it the polynomial folds back and a pixel has two rays; a real calibration never
    covers that region. ``(inf, inf)`` when it never folds (up to radius 10).
    """
    k1, k2, k3 = float(dist[0]), float(dist[1]), float(dist[4])
    r = np.linspace(0.0, 10.0, 20001)
    r2 = r * r
    slope = 1 + 3 * k1 * r2 + 5 * k2 * r2**2 + 7 * k3 * r2**3
    bad = np.flatnonzero(slope <= 0.0)
    if len(bad) == 0:
        return float("inf"), float("inf")
    r_fold = float(r[bad[0]])
    return r_fold, r_fold * (1 + k1 * r_fold**2 + k2 * r_fold**4 + k3 * r_fold**6)


def _check_points(points: np.ndarray, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {arr.shape}")
    return arr


def load_camera_info(path: Path) -> CameraIntrinsics:
    """Read ROS camera_info YAML (plumb_bob) into :class:`CameraIntrinsics`."""
    path = Path(path)
    data = read_yaml_mapping(path)
    width = require(data, "image_width", path)
    height = require(data, "image_height", path)
    for key, value in (("image_width", width), ("image_height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
            raise FormatError(path, key, f"expected a whole number of pixels > 0, got {describe(value)}")
    model = data.get("distortion_model", "plumb_bob")
    if model != "plumb_bob":
        raise FormatError(path, "distortion_model", f"expected 'plumb_bob', got {describe(model)}")
    K = number_array(_matrix_data(data, "camera_matrix", 3, 3, path), (9,), path, "camera_matrix.data")
    K = K.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise FormatError(path, "camera_matrix.data",
                          f"expected [fx, 0, cx, 0, fy, cy, 0, 0, 1] with fx, fy > 0, got {K.ravel().tolist()}")
    dist = number_array(_matrix_data(data, "distortion_coefficients", 1, 5, path), (5,), path,
                        "distortion_coefficients.data")
    name = data.get("camera_name", "camera")
    known = {"image_width", "image_height", "camera_name", "camera_matrix", "distortion_model",
             "distortion_coefficients"}
    extra = {k: v for k, v in data.items() if k not in known}
    return CameraIntrinsics(width, height, K, dist, str(name), extra)


def _matrix_data(data: dict[str, Any], key: str, rows: int, cols: int, path: Path) -> Any:
    block = require(data, key, path)
    if not isinstance(block, dict):
        raise FormatError(path, key, f"expected a mapping with rows, cols and data, got {describe(block)}")
    if block.get("rows", rows) != rows or block.get("cols", cols) != cols:
        raise FormatError(path, key, f"expected rows: {rows}, cols: {cols}, "
                          f"got rows: {block.get('rows')}, cols: {block.get('cols')}")
    return require(block, "data", path, f"{key}.")


def save_camera_info(path: Path, cam: CameraIntrinsics) -> None:
    """Write :class:`CameraIntrinsics` as ROS camera_info YAML (atomically)."""
    data: dict[str, Any] = {
        "image_width": int(cam.width_px),
        "image_height": int(cam.height_px),
        "camera_name": cam.name,
        "camera_matrix": {"rows": 3, "cols": 3, "data": [float(v) for v in cam.K.ravel()]},
        "distortion_model": "plumb_bob",
        "distortion_coefficients": {"rows": 1, "cols": 5, "data": [float(v) for v in cam.dist]},
    }
    data.update(cam.extra)
    write_yaml(Path(path), data)


__all__ = ["CameraIntrinsics", "load_camera_info", "radial_fold", "save_camera_info"]
