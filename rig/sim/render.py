"""Rendering textured planes through a calibrated, distorted pinhole camera by ray casting.

Each output pixel's viewing ray is computed once (undistorting the pixel grid); a plane with a
known pose is intersected with those rays and its texture sampled with ``cv2.remap``. Rendering
at ``supersample`` x the resolution and area-averaging down anti-aliases edges, as a real sensor
integrates light over each pixel.

Images are float32 in display units (0..255), ``(H, W)`` or ``(H, W, 3)`` BGR.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.interpolate import RectBivariateSpline

from calibration.boards import CharucoSpec, MarkerBoard
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform


@dataclass(frozen=True)
class Texture:
    """A planar texture: ``image`` (h, w[, 3]) float32 covering ``extent_m`` = (u0, u1, v0, v1).

    Row 0 of the image is at v = v1 (v points up in the board plane), column 0 at u = u0.
    """

    image: np.ndarray
    extent_m: tuple[float, float, float, float]


def board_texture(board: MarkerBoard, px_per_m: float = 2000.0, margin_m: float = 0.02,
                  paper: float = 235.0) -> Texture:
    """The printed marker board: white paper with each marker's black square at its centre."""
    white, extent = board.white_mask(px_per_m, margin_m)
    img = np.where(white, np.float32(paper), np.float32(20.0))
    return Texture(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), extent)


def charuco_texture(spec: CharucoSpec, px_per_m: float = 3000.0, paper: float = 235.0) -> Texture:
    """The printed ChArUco board, with its origin (OpenCV's corner 0 frame) at the top-left.

    OpenCV's ChArUco object points have x right and y down from the top-left corner; in this
    module's plane axes (u right, v up) that is u = x, v = -y, so the extent is (0, W, -H, 0).
    """
    W, H = spec.size_m()
    size = (round(W * px_per_m), round(H * px_per_m))
    img = spec.cv_board().generateImage(size, marginSize=0, borderBits=1).astype(np.float32)
    img = np.where(img > 127, paper, 20.0).astype(np.float32)
    return Texture(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), (0.0, W, -H, 0.0))


def normalized_to_plane(xy: np.ndarray, T_cam_from_plane: RigidTransform) -> np.ndarray:
    """(..., 2) normalized image points -> (..., 2) m: where their rays meet the plane w = 0.

    A plane point (u, v) maps to the normalized image point by the homography [r1 r2 t].
    """
    R, t = T_cam_from_plane.rotation, T_cam_from_plane.translation_m
    H = np.column_stack([R[:, 0], R[:, 1], t])
    return cv2.perspectiveTransform(xy.reshape(-1, 1, 2), np.linalg.inv(H)).reshape(xy.shape)


class RayCaster:
    """Viewing rays of every (super-sampled) pixel of a camera, computed once.

    ``norm_xy`` is (H*s, W*s, 2) float32 undistorted normalized coordinates ``(x, y)``: the ray of
    a pixel is ``(x, y, 1)`` in the camera frame. They are computed exactly on a grid every
    ``grid_step`` sub-pixels and interpolated bicubically in between (the map is smooth).
    """

    def __init__(self, cam: CameraIntrinsics, supersample: int = 2, grid_step: int = 4) -> None:
        if supersample < 1:
            raise ValueError(f"supersample must be >= 1, got {supersample}")
        self.cam = cam
        self.s = supersample
        w, h = cam.width_px * supersample, cam.height_px * supersample
        gw, gh = -(-w // grid_step) + 1, -(-h // grid_step) + 1
        # Sub-pixel centres: sub-pixel j of pixel i is at i - 0.5 + (j + 0.5) / s.
        gx = (np.arange(gw) * grid_step + 0.5) / supersample - 0.5
        gy = (np.arange(gh) * grid_step + 0.5) / supersample - 0.5
        grid = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
        coarse = cam.pixel_rays(grid)[:, :2].reshape(gh, gw, 2)
        # Tensor-product splines in sub-pixel index units (cv2.remap would quantize to 1/32 cell).
        fine_x, fine_y = np.arange(w, dtype=float), np.arange(h, dtype=float)
        knots_x, knots_y = np.arange(gw) * float(grid_step), np.arange(gh) * float(grid_step)
        self.norm_xy = np.stack(
            [RectBivariateSpline(knots_y, knots_x, coarse[..., c], kx=3, ky=3)(fine_y, fine_x) for c in range(2)],
            axis=-1).astype(np.float32)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols) of the super-sampled image."""
        return (self.norm_xy.shape[0], self.norm_xy.shape[1])

    def plane_uv(self, T_cam_from_plane: RigidTransform, rows: slice = slice(None), cols: slice = slice(None)
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Where each ray in the window meets the plane w = 0 of ``T_cam_from_plane``.

        -> (uv (h, w, 2) float32 m in plane coordinates, hit (h, w) bool: plane in front of the camera).
        """
        xy = self.norm_xy[rows, cols]
        uv = normalized_to_plane(xy, T_cam_from_plane)
        R, t = T_cam_from_plane.rotation, T_cam_from_plane.translation_m
        n = R[:, 2].astype(np.float32)
        facing = xy[..., 0] * n[0] + xy[..., 1] * n[1] + n[2]
        hit = (facing * np.float32(n @ t)) > 0  # positive depth along the ray
        return uv, hit

    def window(self, T_cam_from_plane: RigidTransform, extent_m: tuple[float, float, float, float],
               pad_px: int = 4) -> tuple[slice, slice] | None:
        """Super-sampled (rows, cols) slices covering the plane's rectangle ``extent_m`` in the image."""
        u0, u1, v0, v1 = extent_m
        uu, vv = np.meshgrid(np.linspace(u0, u1, 9), np.linspace(v0, v1, 9))
        pts = np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)])
        cam_pts = T_cam_from_plane.apply(pts)
        if np.any(cam_pts[:, 2] <= 1e-3):
            return None
        px = self.cam.project(cam_pts)
        s = self.s
        h, w = self.shape
        c0 = int(np.floor((px[:, 0].min() + 0.5) * s)) - pad_px * s
        c1 = int(np.ceil((px[:, 0].max() + 0.5) * s)) + pad_px * s
        r0 = int(np.floor((px[:, 1].min() + 0.5) * s)) - pad_px * s
        r1 = int(np.ceil((px[:, 1].max() + 0.5) * s)) + pad_px * s
        # Align to whole pixels so the window downsamples onto the pixel grid.
        c0, r0 = max(0, c0 - c0 % s), max(0, r0 - r0 % s)
        c1, r1 = min(w, c1 + (-c1) % s), min(h, r1 + (-r1) % s)
        if c1 <= c0 or r1 <= r0:
            return None
        return slice(r0, r1), slice(c0, c1)

    def downsample(self, image: np.ndarray) -> np.ndarray:
        """Area-average a super-sampled image (h*s, w*s[, c]) to (h, w[, c])."""
        if self.s == 1:
            return image
        h, w = image.shape[0] // self.s, image.shape[1] // self.s
        return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)


def sample_texture(tex: Texture, uv: np.ndarray, hit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Look up ``tex`` at plane coordinates ``uv`` (h, w, 2).

    -> (colour (h, w, 3) float32, coverage (h, w) float32 in [0, 1], 0 off the texture or off ``hit``).
    """
    u0, u1, v0, v1 = tex.extent_m
    th, tw = tex.image.shape[:2]
    map_x = ((uv[..., 0] - u0) / (u1 - u0) * tw - 0.5).astype(np.float32)
    map_y = ((v1 - uv[..., 1]) / (v1 - v0) * th - 0.5).astype(np.float32)
    colour = cv2.remap(tex.image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    inside = (map_x >= -0.5) & (map_x <= tw - 0.5) & (map_y >= -0.5) & (map_y <= th - 0.5) & hit
    if colour.ndim == 2:
        colour = colour[..., None].repeat(3, axis=2)
    return colour, inside.astype(np.float32)


def look_at(camera_pos_m: np.ndarray, target_m: np.ndarray, up_hint: np.ndarray) -> RigidTransform:
    """T_world_from_cam of an OpenCV camera at ``camera_pos_m`` whose optical axis points at ``target_m``.

    The image's "up" (-y) leans towards ``up_hint``.
    """
    z = np.asarray(target_m, float) - np.asarray(camera_pos_m, float)
    z /= np.linalg.norm(z)
    y = -np.asarray(up_hint, float)
    y = y - z * (y @ z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("up_hint is parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return RigidTransform(np.column_stack([x, y, z]), np.asarray(camera_pos_m, float))
