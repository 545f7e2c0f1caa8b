"""Whether the ceiling camera can measure the head board everywhere people walk.

The walking area (a rectangle of the room, ``[x0, y0, x1, y1]`` m) is lifted to the head board's height
and projected through the ceiling camera's model (intrinsics with distortion, the pose of room.yaml, by
:func:`calibration.room_pose.project_room_points`, the one room-to-pixel projection). Two questions:

- **in view**: at which head positions the whole board (a disc of the board's radius round its origin, any
  yaw) lies inside the image, clear of the border the detector ignores;
- **marker size**: how many px a marker's side spans there (the side of a square of the marker's image
  area, from the floor-plane-to-image Jacobian, so the same at any yaw), against the smallest marker the
  detector finds (:func:`calibration.detect.min_marker_side_px`). Towards the image's edges the lens and
  the oblique view shrink the markers radially; the detector's reach follows their area rather than their
  narrowest width (measured: a 10 x 20 px marker is found about as often as a 14 x 14 px one).

Head positions are sampled on a grid of :data:`GRID_STEP_M` that includes the rectangle's edges.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.boards import MarkerBoard
from calibration.camera import CameraIntrinsics
from calibration.detect import DetectorConfig, MarkerSizeLimit, min_marker_side_px
from calibration.room import RigidTransform, RoomCalibration
from calibration.room_pose import project_room_points

GRID_STEP_M = 0.1
"""Spacing of the head positions sampled over the walking area, m."""

_DIRECTIONS = 12  # points on a circle round a head position: the board at any yaw
_JACOBIAN_STEP_M = 0.005

#: The rectangle's sides in ``walking_area_m`` order, with the coordinate each lies on.
SIDES = ("x0", "y0", "x1", "y1")


@dataclass(frozen=True)
class Coverage:
    """What the ceiling camera makes of the walking area at one head height.

    Attributes:
        area_m: ``(x0, y0, x1, y1)`` room m, the walking area.
        head_height_m: the head board's height above the floor.
        image_size_px: ``(width, height)`` of the ceiling image.
        fraction_in_view: share of the head positions (grid samples) whose whole board is in the image.
        sides_out: ``{side: share of that edge out of view}`` for each side (``x0``, ``y0``, ``x1``, ``y1``)
            partly out of view; empty when the edges are all in view.
        in_view_area_m: a rectangle inside the area whose head positions are all in view (the area itself
            when it is), None when no part is in view.
        marker_side_px: smallest marker side over the head positions in view, px (None: none in view).
        worst_point_m: ``(x, y)`` m where that smallest marker is (None: none in view).
        fraction_measurable: share of the head positions in view with every marker at least ``limit``.
        limit: the smallest marker side the detector finds in this image, and what sets it.
        marker_length_m: the head board's marker side.
    """

    area_m: tuple[float, float, float, float]
    head_height_m: float
    image_size_px: tuple[int, int]
    fraction_in_view: float
    sides_out: dict[str, float]
    in_view_area_m: tuple[float, float, float, float] | None
    marker_side_px: float | None
    worst_point_m: tuple[float, float] | None
    fraction_measurable: float
    limit: MarkerSizeLimit
    marker_length_m: float

    @property
    def fully_in_view(self) -> bool:
        return self.fraction_in_view >= 1.0

    @property
    def markers_large_enough(self) -> bool:
        """Whether every marker in view is at least the detector's minimum (vacuously false when none is in view)."""
        return self.marker_side_px is not None and self.marker_side_px >= self.limit.side_px

    def problems(self) -> list[str]:
        """-> one line per finding (area out of view, markers too small), with what to do; empty when fine."""
        out = []
        area = _rect_text(self.area_m)
        if not self.fully_in_view:
            sides = ", ".join(f"the {s} side ({s[0]} = {self.area_m[SIDES.index(s)]:g} m) {_share(share)} out"
                              for s, share in self.sides_out.items())
            where = f": {sides}" if sides else ""
            fix = ("raise the camera, use a wider lens, or make walking_area_m smaller"
                   + (f" (e.g. {_rect_text(self.in_view_area_m)}, all in view)" if self.in_view_area_m else ""))
            out.append(f"{_share(1.0 - self.fraction_in_view)} of the walking area {area} m at head height "
                       f"{self.head_height_m:g} m is outside the ceiling camera's view (the whole head board must "
                       f"be in the image){where}; {fix}")
        if self.marker_side_px is not None and not self.markers_large_enough:
            assert self.worst_point_m is not None
            x, y = self.worst_point_m
            size = f"{self.image_size_px[0]}x{self.image_size_px[1]}"
            out.append(f"the head board's markers ({self.marker_length_m * 1000:g} mm) are "
                       f"{self.marker_side_px:.1f} px at x {x:.2f}, y {y:.2f} m (head height {self.head_height_m:g} "
                       f"m), smaller than the {self.limit.describe()} the detector finds in this {size} image: the "
                       f"board is measurable over {_share(self.fraction_measurable)} of the walking area in view; "
                       f"use larger markers, a higher ceiling camera resolution, or a longer lens or lower camera "
                       f"(if the walking area stays in view)")
        return out


def _share(fraction: float) -> str:
    """0.004 -> ``under 1%`` (never ``0%`` for something that is there), 0.31 -> ``31%``."""
    return "under 1%" if 0.0 < fraction < 0.005 else f"{fraction:.0%}"


def _rect_text(rect: tuple[float, float, float, float] | None) -> str:
    return "none" if rect is None else "[" + ", ".join(f"{v:.2f}" for v in rect) + "]"


def board_radius_m(board: MarkerBoard) -> float:
    """Farthest marker corner from the board's origin (the tracked point), m: the board's reach at any yaw."""
    c = board.corners_board_m()[..., :2].reshape(-1, 2)
    return float(np.max(np.hypot(c[:, 0], c[:, 1])))


def in_image(points_px: np.ndarray, image_size_px: tuple[int, int], border_px: float = 0.0) -> np.ndarray:
    """(N, 2) px (NaN: not visible) -> (N,) bool: inside the image, at least ``border_px`` from its edges."""
    w, h = image_size_px
    x, y = points_px[:, 0], points_px[:, 1]
    with np.errstate(invalid="ignore"):
        return (np.isfinite(x) & np.isfinite(y) & (x >= border_px - 0.5) & (x <= w - 0.5 - border_px)
                & (y >= border_px - 0.5) & (y <= h - 0.5 - border_px))


def board_in_view(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, heads_room_m: np.ndarray,
                  radius_m: float, border_px: float = 0.0) -> np.ndarray:
    """(N, 3) m head-board origins in the room -> (N,) bool: a horizontal disc of ``radius_m`` round each
    (the board at any yaw) projects inside the image, ``border_px`` clear of its edges."""
    heads = np.asarray(heads_room_m, dtype=np.float64).reshape(-1, 3)
    ring = _ring(heads, radius_m)  # (N, K, 3)
    pts = np.concatenate([heads[:, None, :], ring], axis=1)
    ok = in_image(project_room_points(cam, T_room_from_cam, pts.reshape(-1, 3)), cam.size, border_px)
    return np.asarray(ok.reshape(len(heads), -1).all(axis=1))


def marker_side_px(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, points_room_m: np.ndarray,
                   marker_length_m: float) -> np.ndarray:
    """(N, 3) m marker centres on a horizontal board -> (N,) px: the side of a square of the marker's image
    area there (the same at any yaw); NaN where the camera does not see the point."""
    pts = np.asarray(points_room_m, dtype=np.float64).reshape(-1, 3)
    d = _JACOBIAN_STEP_M
    stack = np.concatenate([pts, pts + np.array([d, 0.0, 0.0]), pts + np.array([0.0, d, 0.0])])
    px = project_room_points(cam, T_room_from_cam, stack).reshape(3, len(pts), 2)
    J = np.stack([(px[1] - px[0]) / d, (px[2] - px[0]) / d], axis=2)  # (N, 2, 2) px per m
    out = np.full(len(pts), np.nan)
    good = np.all(np.isfinite(J), axis=(1, 2))
    if np.any(good):
        out[good] = np.sqrt(np.abs(np.linalg.det(J[good]))) * marker_length_m
    return out


def walking_area_coverage(cam: CameraIntrinsics, room: RoomCalibration | RigidTransform,
                          area_m: tuple[float, float, float, float], head_height_m: float, board: MarkerBoard,
                          detector: DetectorConfig | None = None, step_m: float = GRID_STEP_M) -> Coverage:
    """Ceiling camera model, room.yaml (or its ``T_room_from_cam``), walking area ``(x0, y0, x1, y1)`` m,
    head height m, head board, detector settings -> whether the board is in view and large enough over the
    area (see the module docstring)."""
    T_room_from_cam = room.T_room_from_cam if isinstance(room, RoomCalibration) else room
    x0, y0, x1, y1 = (float(v) for v in area_m)
    if not (all(math.isfinite(v) for v in (x0, y0, x1, y1, head_height_m)) and x0 < x1 and y0 < y1):
        raise ValueError(f"area_m must be a finite [x0, y0, x1, y1] with x0 < x1, y0 < y1, got {list(area_m)}")
    if not step_m > 0:
        raise ValueError(f"step_m must be > 0, got {step_m}")
    config = detector or DetectorConfig()
    limit = min_marker_side_px(config, cam.size, board.dictionary)
    border_px = float(config.parameters().minDistanceToBorder)
    xs = np.linspace(x0, x1, max(2, math.ceil((x1 - x0) / step_m) + 1))
    ys = np.linspace(y0, y1, max(2, math.ceil((y1 - y0) / step_m) + 1))
    gx, gy = np.meshgrid(xs, ys)  # (ny, nx)
    heads = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(head_height_m))])
    visible = board_in_view(cam, T_room_from_cam, heads, board_radius_m(board), border_px).reshape(gx.shape)

    # Smallest marker of a board at each head position: its markers lie on circles round the origin.
    radii = np.unique(np.round(np.hypot(board.centers_m[:, 0], board.centers_m[:, 1]), 6))
    rings = np.concatenate([_ring(heads, float(r)) for r in radii], axis=1)
    sides = marker_side_px(cam, T_room_from_cam, rings.reshape(-1, 3), board.marker_length_m)
    sides = np.where(np.isfinite(sides), sides, 0.0).reshape(len(heads), -1).min(axis=1).reshape(gx.shape)

    sides_out = {}
    for name, edge in zip(SIDES, (visible[:, 0], visible[0, :], visible[:, -1], visible[-1, :]), strict=True):
        share = 1.0 - float(edge.mean())
        if share > 0:
            sides_out[name] = share
    marker_px: float | None = None
    worst: tuple[float, float] | None = None
    measurable = 0.0
    if visible.any():
        k = int(np.argmin(np.where(visible, sides, np.inf)))
        marker_px = float(sides.flat[k])
        worst = (float(gx.flat[k]), float(gy.flat[k]))
        measurable = float(np.mean(sides[visible] >= limit.side_px))
    return Coverage(
        area_m=(x0, y0, x1, y1), head_height_m=float(head_height_m), image_size_px=cam.size,
        fraction_in_view=float(visible.mean()), sides_out=sides_out,
        in_view_area_m=_in_view_rectangle(visible, xs, ys), marker_side_px=marker_px, worst_point_m=worst,
        fraction_measurable=measurable, limit=limit, marker_length_m=board.marker_length_m)


def _ring(centres_m: np.ndarray, radius_m: float) -> np.ndarray:
    """(N, 3) m -> (N, K, 3) m: K points on the horizontal circle of ``radius_m`` round each."""
    a = np.linspace(0.0, 2.0 * np.pi, _DIRECTIONS, endpoint=False)
    offsets = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)]) * radius_m
    return centres_m[:, None, :] + offsets[None, :, :]


def _in_view_rectangle(visible: np.ndarray, xs: np.ndarray, ys: np.ndarray
                       ) -> tuple[float, float, float, float] | None:
    """(ny, nx) bool -> a sub-rectangle of the grid that is all True, by moving in the side with the largest
    share of False samples until none is left (not the largest such rectangle, but a fair suggestion)."""
    i0, i1, j0, j1 = 0, visible.shape[0] - 1, 0, visible.shape[1] - 1  # rows (y), columns (x), inclusive
    while i0 <= i1 and j0 <= j1:
        sub = visible[i0:i1 + 1, j0:j1 + 1]
        if sub.all():
            return (float(xs[j0]), float(ys[i0]), float(xs[j1]), float(ys[i1]))
        bad = {"x0": (~sub[:, 0]).mean(), "y0": (~sub[0, :]).mean(), "x1": (~sub[:, -1]).mean(),
               "y1": (~sub[-1, :]).mean()}
        side = max(bad, key=lambda s: bad[s])
        if side == "x0":
            j0 += 1
        elif side == "x1":
            j1 -= 1
        elif side == "y0":
            i0 += 1
        else:
            i1 -= 1
    return None


__all__ = ["GRID_STEP_M", "SIDES", "Coverage", "board_in_view", "board_radius_m", "in_image", "marker_side_px",
           "walking_area_coverage"]
