"""Pose of a flat marker board (the head board) from one image's marker detections.

All detected corners of all markers go into one PnP with the camera's distortion. A planar target
has two poses that explain its image almost equally well when it is small or seen face-on (the
board "flips" about an axis in its plane). Both candidates come from IPPE, both are refined with
Levenberg-Marquardt, and the previous frame's pose, when given, decides between candidates whose
errors are close: the head turns little in one frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from calibration.boards import MarkerBoard
from calibration.camera import CameraIntrinsics
from calibration.detect import MarkerDetections, board_object_points
from calibration.room import RigidTransform, rotation_angle_deg

# A pose candidate needs this much more error than the best before it is no longer a plausible twin.
_AMBIGUITY_RATIO = 2.0
# Errors below this are corner noise: a ratio between two such errors says nothing about which is right.
_NOISE_FLOOR_PX = 0.1
# Two candidates closer than this (degrees) are the same solution found twice.
_SAME_POSE_DEG = 1.0


@dataclass(frozen=True)
class BoardPose:
    """One image's board pose.

    Attributes:
        T_cam_from_board: board frame (u, v, w) -> camera frame.
        reproj_px: RMS reprojection error over every corner used.
        markers: how many markers were used.
        ambiguity: second-best candidate's RMS error over the best's (large = unambiguous; inf when
            only one candidate exists).
        used_prior: whether the previous pose decided between near-equal candidates.
    """

    T_cam_from_board: RigidTransform
    reproj_px: float
    markers: int
    ambiguity: float
    used_prior: bool


def _to_transform(rvec: np.ndarray, tvec: np.ndarray) -> RigidTransform:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return RigidTransform(R, np.asarray(tvec, dtype=np.float64).reshape(3))


def _to_vecs(T: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
    rvec, _ = cv2.Rodrigues(T.rotation)
    return rvec.reshape(3, 1), T.translation_m.reshape(3, 1).copy()


def reprojection_rms_px(T_cam_from_board: RigidTransform, object_m: np.ndarray, image_px: np.ndarray,
                        cam: CameraIntrinsics) -> float:
    """(N, 3) board m, (N, 2) px -> RMS distance in px between the projected and detected points."""
    proj = cam.project(T_cam_from_board.apply(object_m))
    return float(np.sqrt(np.mean(np.sum((proj - image_px) ** 2, axis=1))))


def _candidates(object_m: np.ndarray, image_px: np.ndarray, cam: CameraIntrinsics,
                prior: RigidTransform | None) -> list[RigidTransform]:
    obj = object_m.astype(np.float64).reshape(-1, 1, 3)
    img = image_px.astype(np.float64).reshape(-1, 1, 2)
    starts: list[tuple[np.ndarray, np.ndarray]] = []
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_IPPE)
        starts += [(rvecs[i], tvecs[i]) for i in range(n)]
    except cv2.error:
        pass  # degenerate corner layout: the prior (if any) may still give a start
    if prior is not None:
        starts.append(_to_vecs(prior))
    out: list[RigidTransform] = []
    for rvec, tvec in starts:
        r, t = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rvec.copy(), tvec.copy(),
                                    criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-10))
        T = _to_transform(r, t)
        if T.translation_m[2] > 0:  # the board must be in front of the camera
            out.append(T)
    return out


def estimate_board_pose(detections: MarkerDetections, board: MarkerBoard, cam: CameraIntrinsics,
                        prior: RigidTransform | None = None) -> BoardPose | None:
    """(M, 4, 2) px marker corners -> the board's pose, or None when no pose explains them.

    ``prior`` (the previous frame's ``T_cam_from_board``) seeds one more candidate and, among
    candidates whose errors are within a factor of 2 (of the best error, or of 0.1 px when that is
    smaller: below it the difference is corner noise), the one whose rotation is closest to the prior
    wins. Without a prior the lowest error wins.
    """
    if len(detections) == 0:
        return None
    object_m = board_object_points(board, detections.ids).reshape(-1, 3)
    image_px = detections.corners_px.reshape(-1, 2)
    cands = _candidates(object_m, image_px, cam, prior)
    if not cands:
        return None
    errs = np.array([reprojection_rms_px(T, object_m, image_px, cam) for T in cands])
    order = np.argsort(errs)
    best = int(order[0])
    # Distinct runner-up: the best candidate that is a different solution, not the same one twice.
    rivals = [int(i) for i in order[1:]
              if rotation_angle_deg(cands[i].rotation, cands[best].rotation) > _SAME_POSE_DEG]
    floor = max(float(errs[best]), _NOISE_FLOOR_PX)
    ambiguity = float(errs[rivals[0]]) / floor if rivals else float("inf")
    chosen, used_prior = best, False
    if prior is not None and rivals and ambiguity < _AMBIGUITY_RATIO:
        close = [best] + [i for i in rivals if errs[i] < _AMBIGUITY_RATIO * floor]
        by_prior = min(close, key=lambda i: rotation_angle_deg(cands[i].rotation, prior.rotation))
        used_prior = by_prior != best
        chosen = by_prior
    return BoardPose(cands[chosen], float(errs[chosen]), len(detections), ambiguity, used_prior)


def board_bbox_px(T_cam_from_board: RigidTransform, board: MarkerBoard, cam: CameraIntrinsics,
                  margin_m: float) -> tuple[float, float, float, float]:
    """Board pose -> ``(x, y, w, h)`` px bounding box of the board's marker area grown by ``margin_m``."""
    u0, u1, v0, v1 = board.extent_m(margin_m)
    corners = np.array([[u0, v0, 0.0], [u1, v0, 0.0], [u1, v1, 0.0], [u0, v1, 0.0]])
    pts = cam.project(T_cam_from_board.apply(corners))
    x0, y0 = pts.min(axis=0)
    x1, y1 = pts.max(axis=0)
    return float(x0), float(y0), float(x1 - x0), float(y1 - y0)


def yaw_roll_pitch(R_room_from_board: np.ndarray) -> tuple[float, float, float]:
    """(3, 3) rotation -> (yaw, roll, pitch) radians with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = np.asarray(R_room_from_board, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"expected a (3, 3) rotation, got shape {R.shape}")
    pitch = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(R[2, 1], R[2, 2]))
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    return yaw, roll, pitch
