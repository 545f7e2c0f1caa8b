"""Calibration scenes: a hand-held ChArUco board before the ceiling camera, and the floor board.

Poses ``T_cam_from_board`` of the ChArUco board are in OpenCV's ChArUco frame (x right, y down
from the board's top-left corner, z = x cross y into the board, away from the printed face), the
frame of ``spec.cv_board().getChessboardCorners()`` and of the rvecs/tvecs ``cv2.calibrateCamera``
returns. :mod:`rig.sim.render` draws planes in (u right, v up, w out of the face) axes; the
ChArUco texture has u = x, v = -y, so ``T_cam_from_plane = T_cam_from_board ∘ diag(1, -1, -1)``.
The floor board's ``T_cam_from_board`` is in the marker board's own frame (u, v, w), as in the
board YAML contract.

Images are float32 (0..255) while being composed and (H, W, 3) uint8 BGR once finished. Textures
are area-filtered to about one texel per super-sampled pixel (a small mip pyramid), so edges are
anti-aliased and placed to a small fraction of a pixel.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np

from calibration.boards import CharucoSpec, MarkerBoard
from calibration.camera import CameraIntrinsics, radial_fold
from calibration.room import RigidTransform
from rig.media.video import VideoWriter
from rig.sim.render import RayCaster, Texture, board_texture, charuco_texture, sample_texture

log = logging.getLogger(__name__)

#: Board frame of OpenCV's ChArUco (x, y down, z into the board) from the renderer's plane (u, v up, w out).
T_CHARUCO_FROM_PLANE = RigidTransform(np.diag([1.0, -1.0, -1.0]), np.zeros(3))

# ---------------------------------------------------------------------------------------------
# Poses


def charuco_poses(rng: np.random.Generator, cam: CameraIntrinsics, spec: CharucoSpec, n: int, *,
                  fill_range: tuple[float, float] = (0.15, 0.6),
                  distance_range_m: tuple[float, float] = (0.3, 1.0),
                  max_tilt_rad: float = math.radians(45.0),
                  max_view_angle_rad: float = math.radians(65.0),
                  min_inside: float = 0.7) -> list[RigidTransform]:
    """n poses T_cam_from_board (ChArUco frame, metres) of a board held up to the camera.

    Like a person calibrating: the board's centre is ``distance`` from the camera, where the
    distance is drawn from ``distance_range_m`` narrowed (or, if they do not meet, replaced) by
    the distances at which the board's longer side fills ``fill_range`` of the image width; the
    board leans up to ``max_tilt_rad`` from parallel to the image plane (normals spread evenly
    over that cone, so most poses lean well), is rolled by any angle, and faces the camera (line
    of sight within ``max_view_angle_rad`` of the board's normal). The centres sweep the image in
    passes of a 3 x 3 grid (the 4 corners in random order first, then the edge midpoints, then
    the centre, all jittered), each pulled towards the image centre just enough that at least
    ``min_inside`` of the board's area lies in the image, so from 4 poses on the board's
    projection reaches every corner of the image, where distortion is strongest. The whole board
    is always in front of the camera (depth >= 5% of the distance). Deterministic for a given
    ``rng`` state.

    Raises ValueError if the board cannot be placed (e.g. it is far too large for the camera).
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not 0.0 < fill_range[0] <= fill_range[1]:
        raise ValueError(f"fill_range must be 0 < low <= high, got {fill_range}")
    if not 0.0 < distance_range_m[0] <= distance_range_m[1]:
        raise ValueError(f"distance_range_m must be 0 < near <= far, got {distance_range_m}")
    W_m, H_m = spec.size_m()
    long_m = max(W_m, H_m)
    fx = float(cam.K[0, 0])
    d_lo, d_hi = (fx * long_m / (f * cam.width_px) for f in (fill_range[1], fill_range[0]))
    near_m, far_m = max(d_lo, distance_range_m[0]), min(d_hi, distance_range_m[1])
    if near_m > far_m:
        log.debug("board %.3f m: distances %.2f-%.2f m for %.0f-%.0f%% of the width (outside %s)",
                  long_m, d_lo, d_hi, 100 * fill_range[0], 100 * fill_range[1], distance_range_m)
        near_m, far_m = d_lo, d_hi
    r_fold = radial_fold(cam.dist)[0]
    # Board sample points (9 x 9 over its area) and its centre, ChArUco frame.
    gu, gv = np.meshgrid(np.linspace(0.0, W_m, 9), np.linspace(0.0, H_m, 9))
    grid_m = np.column_stack([gu.ravel(), gv.ravel(), np.zeros(gu.size)])
    centre_board_m = np.array([W_m / 2, H_m / 2, 0.0])
    size_px = np.array([cam.width_px, cam.height_px], float)
    centre_px = (size_px - 1.0) / 2.0

    poses: list[RigidTransform] = []
    while len(poses) < n:
        for anchor in _anchor_pass(rng):
            if len(poses) == n:
                break
            poses.append(_place_board(rng, cam, anchor, size_px, centre_px, grid_m, centre_board_m,
                                      near_m, far_m, max_tilt_rad, max_view_angle_rad, min_inside, r_fold))
    log.debug("placed %d ChArUco poses at %.2f-%.2f m", n, near_m, far_m)
    return poses


def _anchor_pass(rng: np.random.Generator) -> list[np.ndarray]:
    """-> 9 anchors, (2,) fractions of the image size: the 4 corners, 4 edge midpoints, the centre (jittered)."""
    corners = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
    edges = [(0.5, 0.0), (1.0, 0.5), (0.5, 1.0), (0.0, 0.5)]
    ordered = [corners[i] for i in rng.permutation(4)] + [edges[i] for i in rng.permutation(4)] + [(0.5, 0.5)]
    return [np.clip(np.array(a) + rng.uniform(-0.12, 0.12, 2), 0.0, 1.0) for a in ordered]


def _place_board(rng: np.random.Generator, cam: CameraIntrinsics, anchor: np.ndarray, size_px: np.ndarray,
                 centre_px: np.ndarray, grid_m: np.ndarray, centre_board_m: np.ndarray, near_m: float,
                 far_m: float, max_tilt_rad: float, max_view_angle_rad: float, min_inside: float,
                 r_fold: float) -> RigidTransform:
    """One pose whose board centre is on the ray through ``anchor`` pulled towards the image centre."""
    target_px = anchor * (size_px - 1.0)
    for _ in range(200):
        distance_m = rng.uniform(near_m, far_m)
        # Normals spread evenly over the cone of half-angle max_tilt_rad (cos(tilt) uniform).
        tilt = float(np.arccos(rng.uniform(np.cos(max_tilt_rad), 1.0)))
        azimuth = rng.uniform(0.0, 2 * np.pi)
        roll = rng.uniform(0.0, 2 * np.pi)
        axis = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
        R = _axis_angle(axis, tilt) @ _axis_angle(np.array([0.0, 0.0, 1.0]), roll)
        normal_cam = -R[:, 2]  # out of the printed face, towards the camera
        for pull in np.linspace(1.0, 0.0, 11):
            px = centre_px + pull * (target_px - centre_px)
            ray = cam.pixel_rays(px[None, :])[0]
            centre_cam_m = ray / np.linalg.norm(ray) * distance_m
            if np.arccos(np.clip(-(normal_cam @ ray) / np.linalg.norm(ray), -1.0, 1.0)) > max_view_angle_rad:
                continue
            T = RigidTransform(R, centre_cam_m - R @ centre_board_m)
            pts_cam_m = T.apply(grid_m)
            if np.any(pts_cam_m[:, 2] < 0.05 * distance_m):
                continue
            if _inside_fraction(cam, pts_cam_m, r_fold) >= min_inside:
                return T
    raise ValueError(f"cannot place the ChArUco board at {near_m:.2f}-{far_m:.2f} m with {min_inside:.0%} "
                     f"of it inside the {cam.width_px}x{cam.height_px} image")


def _axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """(3,) unit axis, angle rad -> (3, 3) rotation (Rodrigues)."""
    R, _ = cv2.Rodrigues((axis * angle_rad).reshape(3, 1))
    return np.asarray(R, dtype=np.float64)


def _inside_fraction(cam: CameraIntrinsics, pts_cam_m: np.ndarray, r_fold: float) -> float:
    """(N, 3) m -> fraction of points in front of the camera that project into the image.

    Points beyond the lens model's fold radius count as outside (the polynomial would fold them back in).
    """
    z = pts_cam_m[:, 2]
    front = z > 1e-6
    xy = pts_cam_m[:, :2] / np.where(front, z, 1.0)[:, None]
    valid = front & (np.linalg.norm(xy, axis=1) < 0.98 * r_fold)
    px = cam.project(np.where(valid[:, None], pts_cam_m, [0.0, 0.0, 1.0]))
    in_x = (px[:, 0] >= 0) & (px[:, 0] <= cam.width_px - 1)
    in_y = (px[:, 1] >= 0) & (px[:, 1] <= cam.height_px - 1)
    inside = valid & in_x & in_y
    return float(inside.mean())


# ---------------------------------------------------------------------------------------------
# Rendering


def render_charuco_frames(caster: RayCaster, spec: CharucoSpec, poses: Sequence[RigidTransform],
                          rng: np.random.Generator, *, background: float = 90.0, noise_sigma: float = 2.0,
                          blur_px: float = 0.0, background_texture: float = 0.1, paper: float = 235.0,
                          margin_m: float = 0.01) -> Iterator[np.ndarray]:
    """poses T_cam_from_board (ChArUco frame) -> one (H, W, 3) uint8 BGR frame each.

    The board (black 20, paper ``paper``, printed with ``margin_m`` of paper around the squares) is
    drawn over a room seen behind it: a fixed, smooth brightness field of mean ``background``
    varying by about ``background_texture`` of it (0 for a plain background), slightly warm. Then
    an optional Gaussian blur of ``blur_px`` (sigma, px; defocus or motion) and Gaussian sensor
    noise of ``noise_sigma`` grey levels, drawn anew per frame.
    """
    cam = caster.cam
    room = _room_background(rng, cam.height_px, cam.width_px, background, background_texture)
    pyramid = _CharucoPyramid(spec, caster, poses, paper, margin_m)
    for T_cam_from_board in poses:
        canvas = room.copy()
        T_cam_from_plane = T_cam_from_board.compose(T_CHARUCO_FROM_PLANE)
        tex = pyramid.level_for(T_cam_from_plane)
        _composite(canvas, caster, tex, T_cam_from_plane)
        yield _finish(canvas, rng, noise_sigma, blur_px)


def write_charuco_video(path: Path, caster: RayCaster, spec: CharucoSpec, poses: Sequence[RigidTransform],
                        rng: np.random.Generator, *, fps: float = 10.0, codec: str = "FFV1",
                        background: float = 90.0, noise_sigma: float = 2.0, blur_px: float = 0.0,
                        background_texture: float = 0.1, paper: float = 235.0, margin_m: float = 0.01) -> int:
    """Render one frame per pose (see :func:`render_charuco_frames`) into a video -> frames written.

    ``path`` must carry the codec's container extension (``.mkv`` for FFV1, ``.avi`` MJPG, ``.mp4`` mp4v);
    the file appears only once it is complete.
    """
    size = (caster.cam.width_px, caster.cam.height_px)
    with VideoWriter(Path(path), codec, fps, size) as writer:
        for frame in render_charuco_frames(caster, spec, poses, rng, background=background,
                                           noise_sigma=noise_sigma, blur_px=blur_px,
                                           background_texture=background_texture, paper=paper,
                                           margin_m=margin_m):
            writer.write(frame)
        written = writer.frames
    return written


def render_floor_board_image(caster: RayCaster, background: np.ndarray, board: MarkerBoard,
                             T_cam_from_board: RigidTransform, rng: np.random.Generator, *,
                             noise_sigma: float = 2.0, margin_m: float = 0.03, paper: float = 235.0
                             ) -> np.ndarray:
    """(H, W, 3) float32 0..255 floor image, board pose (board frame u, v, w) -> (H, W, 3) uint8 BGR.

    The floor reference board, printed on white paper (``margin_m`` of paper around the markers,
    brightness ``paper``) and lying on the floor, composited over ``background`` (not modified);
    Gaussian sensor noise of ``noise_sigma`` grey levels is added to the whole image.
    """
    cam = caster.cam
    bg = np.asarray(background, dtype=np.float32)
    if bg.shape != (cam.height_px, cam.width_px, 3):
        raise ValueError(f"background must have shape ({cam.height_px}, {cam.width_px}, 3), got {bg.shape}")
    canvas = bg.copy()
    extent = board.extent_m(margin_m)
    density = _texel_density(caster, T_cam_from_board, extent)
    if density is not None:
        # Print at several times the needed resolution, so marker edges land within a small fraction of
        # a pixel, then area-filter down to about one texel per super-sampled pixel.
        side_m = max(extent[1] - extent[0], extent[3] - extent[2])
        print_ppm = min(8.0 * density, 8192.0 / side_m)
        tex = board_texture(board, px_per_m=max(print_ppm, density), margin_m=margin_m, paper=paper)
        _composite(canvas, caster, _area_filtered(tex, density), T_cam_from_board)
    return _finish(canvas, rng, noise_sigma, 0.0)


class _CharucoPyramid:
    """ChArUco textures (with a paper margin) at whole texels per square, halving from a base fine enough
    for the nearest pose."""

    def __init__(self, spec: CharucoSpec, caster: RayCaster, poses: Sequence[RigidTransform], paper: float,
                 margin_m: float) -> None:
        self.spec, self.caster, self.paper, self.margin_m = spec, caster, paper, margin_m
        W_m, H_m = spec.size_m()
        self.extent = (-margin_m, W_m + margin_m, -H_m - margin_m, margin_m)
        densities = [_texel_density(caster, T.compose(T_CHARUCO_FROM_PLANE), self.extent) for T in poses]
        need = max([d for d in densities if d is not None], default=1000.0)
        # Base: a power of two texels per square, >= what the nearest pose needs, texture side <= 4096.
        cap = 2 ** int(math.log2(4096 / max(spec.squares_x, spec.squares_y)))
        self.base_sq = int(min(cap, max(16, 2 ** math.ceil(math.log2(need * spec.square_length_m)))))
        self.levels: dict[int, Texture] = {}

    def level_for(self, T_cam_from_plane: RigidTransform) -> Texture:
        """The coarsest level with at least one texel per super-sampled pixel where the board is nearest."""
        density = _texel_density(self.caster, T_cam_from_plane, self.extent) or 1.0
        sq = self.base_sq
        while sq >= 32 and sq // 2 >= density * self.spec.square_length_m:
            sq //= 2
        if sq not in self.levels:
            px_per_m = sq / self.spec.square_length_m
            tex = charuco_texture(self.spec, px_per_m=px_per_m, paper=self.paper)
            pad = round(self.margin_m * px_per_m)
            u0, u1, v0, v1 = tex.extent_m
            m = pad / px_per_m
            self.levels[sq] = Texture(
                cv2.copyMakeBorder(tex.image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(self.paper,) * 3),
                (u0 - m, u1 + m, v0 - m, v1 + m))
        return self.levels[sq]


def _texel_density(caster: RayCaster, T_cam_from_plane: RigidTransform,
                   extent_m: tuple[float, float, float, float]) -> float | None:
    """-> super-sampled px per metre of the plane where it is nearest the camera; None if it is behind it."""
    u0, u1, v0, v1 = extent_m
    uu, vv = np.meshgrid(np.linspace(u0, u1, 5), np.linspace(v0, v1, 5))
    z = T_cam_from_plane.apply(np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)]))[:, 2]
    if np.all(z <= 1e-3):
        return None
    f = float(max(caster.cam.K[0, 0], caster.cam.K[1, 1]))
    return f * caster.s / float(z[z > 1e-3].min())


def _area_filtered(tex: Texture, density_px_per_m: float) -> Texture:
    """Texture area-averaged down to about ``density_px_per_m`` texels per metre (unchanged if coarser)."""
    u0, u1, v0, v1 = tex.extent_m
    h, w = tex.image.shape[:2]
    new_w, new_h = math.ceil((u1 - u0) * density_px_per_m), math.ceil((v1 - v0) * density_px_per_m)
    if new_w >= w or new_h >= h:
        return tex
    return Texture(cv2.resize(tex.image, (new_w, new_h), interpolation=cv2.INTER_AREA), tex.extent_m)


def _composite(canvas: np.ndarray, caster: RayCaster, tex: Texture, T_cam_from_plane: RigidTransform) -> None:
    """Paint a textured plane over a full-resolution (H, W, 3) float32 canvas in place, super-sampled.

    Only the window the plane covers is super-sampled: there the canvas is repeated s x s, the plane
    blended in per sub-pixel and the result area-averaged back.
    """
    s = caster.s
    win = _window(caster, tex.extent_m, T_cam_from_plane)
    if win is None:
        return
    rows, cols = win
    full = (slice(rows.start // s, rows.stop // s), slice(cols.start // s, cols.stop // s))
    region_ss = np.repeat(np.repeat(canvas[full], s, axis=0), s, axis=1)
    uv, hit = caster.plane_uv(T_cam_from_plane, rows, cols)
    colour, alpha = sample_texture(tex, uv, hit)
    a = alpha[..., None]
    region_ss *= 1.0 - a
    region_ss += a * colour
    canvas[full] = caster.downsample(region_ss).reshape(canvas[full].shape)


def _window(caster: RayCaster, extent_m: tuple[float, float, float, float],
            T_cam_from_plane: RigidTransform) -> tuple[slice, slice] | None:
    """Super-sampled (rows, cols) the plane's rectangle may cover, whole pixels; the whole image when unsure.

    RayCaster.window projects the rectangle's outline, which is only safe when all of it is in front of
    the camera and inside the radius where the distortion polynomial is monotonic.
    """
    u0, u1, v0, v1 = extent_m
    uu, vv = np.meshgrid(np.linspace(u0, u1, 9), np.linspace(v0, v1, 9))
    pts = T_cam_from_plane.apply(np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)]))
    z = pts[:, 2]
    if np.all(z <= 1e-3):
        return None
    if np.all(z > 1e-3):
        r = np.linalg.norm(pts[:, :2] / z[:, None], axis=1)
        if np.all(r < 0.95 * radial_fold(caster.cam.dist)[0]):
            return caster.window(T_cam_from_plane, extent_m)
    h, w = caster.shape
    return slice(0, h), slice(0, w)


def _room_background(rng: np.random.Generator, height_px: int, width_px: int, level: float,
                     texture: float) -> np.ndarray:
    """-> (H, W, 3) float32 0..255: a smooth, mildly warm brightness field of mean ``level``."""
    coarse = rng.standard_normal((5, 7)).astype(np.float32)
    field = np.asarray(cv2.resize(coarse, (width_px, height_px), interpolation=cv2.INTER_CUBIC), np.float32)
    field = field / np.float32(max(float(np.abs(field).max()), 1e-6))
    grey = level * (1.0 + texture * field)
    tint = np.array([0.96, 1.0, 1.03], np.float32)  # B, G, R
    return np.clip(grey[..., None] * tint, 0.0, 255.0).astype(np.float32)


def _finish(canvas: np.ndarray, rng: np.random.Generator, noise_sigma: float, blur_px: float) -> np.ndarray:
    """(H, W, 3) float32 0..255 -> (H, W, 3) uint8 after optional blur (sigma px) and Gaussian noise (grey levels)."""
    img = canvas
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=blur_px)
    if noise_sigma > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise_sigma)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


__all__ = ["T_CHARUCO_FROM_PLANE", "charuco_poses", "render_charuco_frames", "render_floor_board_image",
           "write_charuco_video"]
