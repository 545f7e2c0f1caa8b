"""How the calibration's uncertainty and the tracker's pixel noise become room-position error at head height.

Pure functions of the calibration (numpy and OpenCV only): each source's uncertainty is propagated, to first
order, to the x-y position the tracker reports for a head board lying level at head height, on a grid over the
walking area. Each propagation gives ``(G, 2, 2)`` covariances (m^2) of the room x-y at the ``G`` grid points.

Sources:
- ``intrinsics``: the covariance of ``fx fy cx cy k1 k2 p1 p2 k3`` of the intrinsics the session tracks with
  (camera_info ``intrinsics_covariance``: the ChArUco solve's, or the joint room solve's posterior when it
  refined them). The room pose was solved with the same intrinsics, so an intrinsics error moves the room pose
  too: by room.yaml's ``camera_to_room_intrinsics_sensitivity`` (the room solve's d pose / d intrinsics) where
  it is written, else (one floor-board image) by re-solving the room pose from the floor board's (nominal)
  pixels for each perturbed intrinsics; then the head board is re-tracked (to first order: its pose solve's
  response to the intrinsics from the solve's Jacobians).
- ``room_pose``: the covariance of ``camera_to_room`` (rotation vector [3] rad, translation [3] m) given the
  intrinsics (their own error is the term above, so neither is counted twice), from
  room.yaml ``camera_to_room_covariance`` or estimated for one floor-board image by :func:`single_image_pose_
  covariance` (pixel noise only: a board pose measured with a tape adds its own error, which only the joint
  room calibration states).
- ``tracker``: per-frame noise of the head board's corners (``sigma_px``, from the track's reprojection
  residuals) through the board pose's least-squares solve.

Axis order: points are rows; parameters in the order given above.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.boards import MarkerBoard
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform

# The parameter vectors and the room pose's propagation are the joint room calibration's (one rule each).
from calibration.room_joint import INTRINSICS_NAMES as INTRINSIC_NAMES
from calibration.room_joint import intrinsics_vector as intrinsic_vector
from calibration.room_joint import pose_from_vector, pose_vector, room_position_covariance_xy, with_intrinsics
from nlos_core.errors import FormatError

#: Finite-difference steps of the intrinsics (relative for fx, fy; px for cx, cy; absolute for k, p).
_STEPS = np.array([1e-4, 1e-4, 0.05, 0.05, 1e-4, 1e-4, 1e-5, 1e-5, 1e-4])


def intrinsics_covariance_of(extra: dict[str, Any], path: Path | str, missing_variance: float = 0.0
                             ) -> np.ndarray | None:
    """A camera_info's ``intrinsics_covariance`` ({names, matrix}) -> (9, 9) over :data:`INTRINSIC_NAMES`, or None
    if absent; a name the file lacks (a parameter held fixed) gets ``missing_variance``. Raises FormatError."""
    entry = extra.get("intrinsics_covariance")
    if entry is None:
        return None
    names = entry.get("names") if isinstance(entry, dict) else None
    matrix = entry.get("matrix") if isinstance(entry, dict) else None
    try:
        m = np.asarray(matrix, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if not isinstance(names, list) or m.ndim != 2 or m.shape != (len(names), len(names)) or len(names) < 4 \
            or not np.all(np.isfinite(m)):
        raise FormatError(path, "intrinsics_covariance", "expected {names: [fx, fy, cx, cy, ...], matrix: an N x N "
                                                         "list of lists of numbers, N the number of names}")
    cov = np.diag(np.full(9, float(missing_variance)))
    idx = {str(n): i for i, n in enumerate(names)}
    keep = [(o, idx[n]) for o, n in enumerate(INTRINSIC_NAMES) if n in idx]
    for a, i in keep:
        for b, j in keep:
            cov[a, b] = m[i, j]
    return cov


def head_grid_m(walking_area_m: tuple[float, float, float, float], head_height_m: float, n: int = 9
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> (xs (nx,), ys (ny,), points (ny * nx, 3) m): a grid over the walking area at head height, rows by y."""
    x0, y0, x1, y1 = walking_area_m
    nx = max(3, n)
    ny = max(3, round(n * (y1 - y0) / max(x1 - x0, 1e-9)))
    xs, ys = np.linspace(x0, x1, nx), np.linspace(y0, y1, ny)
    gx, gy = np.meshgrid(xs, ys)
    return xs, ys, np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, head_height_m)])


def _board_points(board: MarkerBoard) -> np.ndarray:
    return board.corners_board_m().reshape(-1, 3)


def _cam_from_level_board(T_room_from_cam: RigidTransform, point_room_m: np.ndarray) -> RigidTransform:
    """A head board lying level at ``point_room_m`` (u along x, w up) -> its pose in the camera frame."""
    return T_room_from_cam.inverse().compose(RigidTransform(np.eye(3), np.asarray(point_room_m, float)))


def _project(cam: CameraIntrinsics, T_cam_from_obj: RigidTransform, obj_m: np.ndarray) -> np.ndarray:
    # Points moved into the camera frame first: a rotation vector from cv2.Rodrigues loses precision near a half
    # turn, which is where a camera looking down at the floor is.
    return cam.project(T_cam_from_obj.apply(np.asarray(obj_m, float).reshape(-1, 3)))


def _solve(cam: CameraIntrinsics, obj_m: np.ndarray, px: np.ndarray, guess: RigidTransform) -> RigidTransform:
    """Least-squares pose of ``obj_m`` seen at ``px``, started at ``guess`` (Levenberg-Marquardt)."""
    rvec, _ = cv2.Rodrigues(guess.rotation)
    tvec = guess.translation_m.reshape(3, 1).copy()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    r, t = cv2.solvePnPRefineLM(obj_m.reshape(-1, 1, 3).astype(np.float64), px.reshape(-1, 1, 2).astype(np.float64),
                                cam.K, cam.dist, rvec.copy(), tvec, criteria)
    R, _ = cv2.Rodrigues(r)
    return RigidTransform(R, t.reshape(3))


def _tracked_xy(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, board_m: np.ndarray,
                px_per_point: list[np.ndarray], guesses: list[RigidTransform]) -> np.ndarray:
    """The tracker's x-y (G, 2) m of head boards seen at ``px_per_point`` with this calibration."""
    out = np.empty((len(px_per_point), 2))
    for g, (px, guess) in enumerate(zip(px_per_point, guesses, strict=True)):
        T = _solve(cam, board_m, px, guess)
        out[g] = T_room_from_cam.apply(T.translation_m[None, :])[0, :2]
    return out


@dataclass(frozen=True)
class FloorObservation:
    """What the room solve saw: floor points (N, 3) room m (e.g. the floor board's marker corners at its
    measured pose) and where they appeared, (N, 2) px."""

    points_room_m: np.ndarray
    pixels_px: np.ndarray


def floor_observation(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, floor_board: MarkerBoard,
                      T_room_from_floor_board: RigidTransform) -> FloorObservation:
    """The floor board's corners at their measured pose, and their pixels as this calibration projects them."""
    pts = T_room_from_floor_board.apply(_board_points(floor_board))
    return FloorObservation(pts, _project(cam, T_room_from_cam.inverse(), pts))


def intrinsics_covariance_xy(cam: CameraIntrinsics, cov_intrinsics: np.ndarray, T_room_from_cam: RigidTransform,
                             head_board: MarkerBoard, points_room_m: np.ndarray,
                             floor: FloorObservation | None = None, sensitivity: np.ndarray | None = None
                             ) -> np.ndarray:
    """(9, 9) covariance of the intrinsics -> (G, 2, 2) covariance of the tracked x-y at ``points_room_m`` (G, 3).

    The room pose was solved with these intrinsics, so it moves with them: by ``sensitivity`` (6, 9), the room
    solve's d pose / d intrinsics (room.yaml ``camera_to_room_intrinsics_sensitivity``), when given; else, with
    ``floor``, re-solved from the floor's pixels for each perturbed intrinsics (one image's solve); else held.
    """
    board_m = _board_points(head_board)
    theta0 = intrinsic_vector(cam)
    steps = _STEPS * np.where(np.arange(9) < 2, theta0, 1.0)
    T_cam_from_room = T_room_from_cam.inverse()
    v0 = pose_vector(T_room_from_cam)
    # The head board's pose re-solved with perturbed intrinsics from the pixels it gave, to first order: the solve
    # starts at zero residual, so d pose / d intrinsics = -(Jp' Jp)^-1 Jp' Jk, both from cv2.projectPoints (the
    # ~1,000 re-solves this replaces took ~150 ms a session; the same derivative, tested against them).
    t_cam_m, jac = _level_board_jacobians(with_intrinsics(cam, theta0), T_room_from_cam, board_m, points_room_m)
    Jp, Jk = jac[..., :6], jac[..., 6:15]  # d px / d (rvec, tvec); d px / d (fx fy cx cy k1 k2 p1 p2 k3)
    JpT = np.transpose(Jp, (0, 2, 1))
    dt_dk = -np.linalg.solve(JpT @ Jp, JpT @ Jk)[:, 3:6]  # (G, 3, 9)
    R2 = T_room_from_cam.rotation[:2]
    J = np.einsum("ab,gbi->gai", R2, dt_dk)
    if sensitivity is not None or floor is not None:  # the room pose moves with the intrinsics too
        for i in range(9):
            xy = []
            for sign in (1.0, -1.0):
                if sensitivity is not None:
                    T_room = pose_from_vector(v0 + np.asarray(sensitivity, float)[:, i] * sign * steps[i])
                else:
                    assert floor is not None
                    theta = theta0.copy()
                    theta[i] += sign * steps[i]
                    T_room = _solve(with_intrinsics(cam, theta), floor.points_room_m, floor.pixels_px,
                                    T_cam_from_room).inverse()
                xy.append(T_room.apply(t_cam_m)[:, :2])
            J[:, :, i] += (xy[0] - xy[1]) / (2.0 * steps[i])
    return np.einsum("gai,ij,gbj->gab", J, np.asarray(cov_intrinsics, float), J)


def room_pose_covariance_xy(cov_pose: np.ndarray, T_room_from_cam: RigidTransform, points_room_m: np.ndarray
                            ) -> np.ndarray:
    """(6, 6) covariance of camera_to_room (rotation vector, translation) -> (G, 2, 2) covariance of the x-y
    the tracker reports at ``points_room_m`` (G, 3): the head board's full pose is measured in the camera frame,
    so the board is held there and mapped by the perturbed pose
    (:func:`calibration.room_joint.room_position_covariance_xy`, ``along_ray=False``)."""
    return room_position_covariance_xy(cov_pose, None, T_room_from_cam, points_room_m, along_ray=False)


def single_image_pose_covariance(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, floor: FloorObservation,
                                 sigma_px: float) -> np.ndarray:
    """-> (6, 6) covariance of camera_to_room (rotation vector, translation) solved from one image of ``floor``
    with independent pixel noise ``sigma_px`` per coordinate: ``sigma^2 (J^T J)^-1``, J the Jacobian of the
    floor points' pixels with respect to the pose parameters (intrinsics and floor points held exact)."""
    v0 = pose_vector(T_room_from_cam)
    J = np.zeros((floor.points_room_m.size // 3 * 2, 6))
    for i in range(6):
        vp, vm = v0.copy(), v0.copy()
        vp[i] += 1e-6
        vm[i] -= 1e-6
        J[:, i] = (_project(cam, pose_from_vector(vp).inverse(), floor.points_room_m).ravel()
                   - _project(cam, pose_from_vector(vm).inverse(), floor.points_room_m).ravel()) / 2e-6
    return float(sigma_px) ** 2 * np.linalg.inv(J.T @ J)


def tracker_covariance_xy(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, head_board: MarkerBoard,
                          points_room_m: np.ndarray, sigma_px: float) -> np.ndarray:
    """Per-frame corner noise ``sigma_px`` -> (G, 2, 2) covariance of one frame's x-y at ``points_room_m`` (G, 3):
    the board pose's least-squares covariance ``sigma^2 (J^T J)^-1`` (J from cv2.projectPoints), its origin's part
    rotated into the room."""
    _, jac = _level_board_jacobians(cam, T_room_from_cam, _board_points(head_board), points_room_m)
    Jp = jac[..., :6]
    cov = float(sigma_px) ** 2 * np.linalg.inv(np.transpose(Jp, (0, 2, 1)) @ Jp)
    R2 = T_room_from_cam.rotation[:2]
    return R2 @ cov[:, 3:6, 3:6] @ R2.T


def _level_board_jacobians(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, board_m: np.ndarray,
                           points_room_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) board points, (G, 3) room points -> the board's origin in the camera (G, 3) m when it lies level at
    each point (:func:`_cam_from_level_board`), and there the (G, 2N, 10 + len(dist)) Jacobian of its pixels
    (cv2.projectPoints: d px / d (rvec, tvec, fx, fy, cx, cy, dist...))."""
    # Every level board has the room's orientation in the camera: one rotation vector, a translation per point.
    T_cam_from_room = T_room_from_cam.inverse()
    rvec, _ = cv2.Rodrigues(T_cam_from_room.rotation)
    t_cam_m = T_cam_from_room.apply(points_room_m)
    obj = np.asarray(board_m, float).reshape(-1, 1, 3)
    return t_cam_m, np.stack([cv2.projectPoints(obj, rvec, t, cam.K, cam.dist)[1] for t in t_cam_m])


def radial_std_m(cov_xy: np.ndarray) -> np.ndarray:
    """(..., 2, 2) covariances -> (...) RMS of the x-y error's length, m (sqrt of the trace)."""
    return np.sqrt(np.maximum(np.trace(cov_xy, axis1=-2, axis2=-1), 0.0))
