"""How a room pose's covariance becomes room-position error: the propagation of the joint room calibration.

First order, numeric Jacobians: (6, 6) covariance of camera_to_room (rotation vector rad, translation m; room.yaml
``camera_to_room_covariance``) -> (N, 2, 2) covariance of the x-y where a tracker puts each of N room points, for
a tracker that knows the point's height (``along_ray``) or one that measures it in the camera frame (rig's
head-board tracker); and the error a calibration against the truth adds there.
"""

from __future__ import annotations

import numpy as np

from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform
from calibration.room_joint_geometry import _project, _reintersect, _rvec, pose_from_vector, pose_vector, project_points


def predict_room_position_std_mm(covariance: np.ndarray, cam: CameraIntrinsics, T_room_from_cam: RigidTransform,
                                 points_room_m: np.ndarray) -> np.ndarray:
    """(6, 6) pose covariance, (N, 3) room points -> (N,) mm: expected horizontal position error of each point.

    A point is seen at a pixel; a tracker that knows the point's height (the head board's) finds it where that
    pixel's ray meets the plane z = that height. The pose's uncertainty moves that intersection; this is its
    standard deviation, ``sqrt(trace)`` of the (2, 2) x, y covariance, mm (first-order, numeric Jacobian;
    :func:`room_position_covariance_xy` with ``along_ray``). ``covariance``: over (rotation vector of
    ``T_room_from_cam.rotation`` rad, translation m), the layout of room.yaml ``camera_to_room_covariance``.
    Points the camera cannot see give NaN.
    """
    cov_xy = room_position_covariance_xy(covariance, cam, T_room_from_cam, points_room_m, along_ray=True)
    return 1000.0 * np.sqrt(np.maximum(cov_xy[:, 0, 0] + cov_xy[:, 1, 1], 0.0))


def room_position_covariance_xy(covariance: np.ndarray, cam: CameraIntrinsics | None, T_room_from_cam: RigidTransform,
                                points_room_m: np.ndarray, *, along_ray: bool) -> np.ndarray:
    """(6, 6) covariance of camera_to_room (rotation vector rad, translation m), (N, 3) room points -> (N, 2, 2)
    covariance (m^2) of the x-y where a tracker puts each point: ``J C J^T``, J from :func:`room_position_jacobian`
    (``along_ray`` picks the tracker's model there)."""
    C = np.asarray(covariance, dtype=np.float64)
    if C.shape != (6, 6):
        raise ValueError(f"covariance must have shape (6, 6), got {C.shape}")
    J = room_position_jacobian(cam, T_room_from_cam, points_room_m, along_ray=along_ray)
    return np.asarray(np.einsum("nij,jk,nlk->nil", J, C, J))


def room_position_jacobian(cam: CameraIntrinsics | None, T_room_from_cam: RigidTransform, points_room_m: np.ndarray,
                           *, along_ray: bool = True) -> np.ndarray:
    """(N, 3) room points -> (N, 2, 6): d(x, y where the tracker puts the point, m) / d(rotation vector rad, t m).

    Two trackers: ``along_ray`` (one that knows the point's height: the point's pixel held, its ray re-intersected
    with z = its height; needs ``cam``; NaN rows where unseen), else one that measures the point in the camera
    frame (the head board's full pose, as rig's tracker does: the camera-frame point held, mapped by the
    perturbed pose). Central differences in the rotation vector chart of room.yaml's covariance.
    """
    pts = np.asarray(points_room_m, dtype=np.float64).reshape(-1, 3)
    v0 = pose_vector(T_room_from_cam)
    if along_ray:
        if cam is None:
            raise ValueError("along_ray needs the camera intrinsics")
        px = _project(cam.K, cam.dist, v0[:3], v0[3:], pts)

        def xy(v: np.ndarray) -> np.ndarray:
            return _reintersect(cam, v[:3], v[3:], px, pts[:, 2])[:, :2]
    else:
        p_cam = T_room_from_cam.inverse().apply(pts)

        def xy(v: np.ndarray) -> np.ndarray:
            return pose_from_vector(v).apply(p_cam)[:, :2]
    J = np.zeros((len(pts), 2, 6))
    h = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        J[:, :, k] = (xy(v0 + e) - xy(v0 - e)) / (2 * h)
    return J

def head_height_error_mm(cam_true: CameraIntrinsics, T_true: RigidTransform, cam_est: CameraIntrinsics,
                         T_est: RigidTransform, points_room_m: np.ndarray) -> np.ndarray:
    """(N, 3) room points -> (N,) mm: how far a tracker with the estimated intrinsics and pose puts each point.

    The point is seen where the true camera sees it and re-intersected, through the estimate, with the plane of
    its true height: the error the calibration alone adds to a tracked head (horizontal, mm).
    """
    pts = np.asarray(points_room_m, dtype=np.float64).reshape(-1, 3)
    px = project_points(cam_true, T_true, pts)
    est = _reintersect(cam_est, _rvec(T_est.rotation), T_est.translation_m, px, pts[:, 2])
    return 1000.0 * np.linalg.norm(est[:, :2] - pts[:, :2], axis=1)
