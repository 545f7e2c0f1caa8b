"""The joint room calibration's geometry: pose parameter vectors, projections, rotation charts.

Shared by the solve (:mod:`calibration.room_joint`), its covariance propagation
(:mod:`calibration.room_joint_covariance`) and the next-placement suggestion
(:mod:`calibration.room_joint_suggest`). A camera pose as a vector is (rotation vector of camera_to_room.rotation
rad [3], camera_to_room.translation_m m [3]): room.yaml ``camera_to_room_covariance``'s layout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import cv2
import numpy as np

from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform, rotation_angle_deg

#: Names of the intrinsics the bundle can refine, in parameter order.
INTRINSICS_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")


def pose_vector(T: RigidTransform) -> np.ndarray:
    """camera_to_room -> (6,) rotation vector (rad) and translation (m): the parameters of room.yaml's
    ``camera_to_room_covariance``."""
    return np.concatenate([_rvec(T.rotation), np.asarray(T.translation_m, dtype=np.float64)])


def pose_from_vector(v: np.ndarray) -> RigidTransform:
    """(6,) rotation vector and translation -> the transform."""
    v = np.asarray(v, dtype=np.float64)
    return RigidTransform(_rodrigues(v[:3]), v[3:6].copy())

def project_points(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, points_room_m: np.ndarray) -> np.ndarray:
    """(N, 3) room m -> (N, 2) px through the pose and ``cam`` (NaN for points behind the camera)."""
    pts = np.asarray(points_room_m, dtype=np.float64).reshape(-1, 3)
    px = _project(cam.K, cam.dist, _rvec(T_room_from_cam.rotation), T_room_from_cam.translation_m, pts)
    behind = T_room_from_cam.inverse().apply(pts)[:, 2] <= 1e-6
    px[behind] = np.nan
    return px


def intrinsics_vector(cam: CameraIntrinsics) -> np.ndarray:
    """-> (9,) fx, fy, cx, cy, k1, k2, p1, p2, k3 (:data:`INTRINSICS_NAMES`)."""
    K = cam.K
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], *cam.dist[:5]], dtype=np.float64)


def with_intrinsics(cam: CameraIntrinsics, p: np.ndarray) -> CameraIntrinsics:
    """``cam`` with (9,) fx, fy, cx, cy, k1, k2, p1, p2, k3 replaced (skew kept)."""
    K = cam.K.copy()
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = p[:4]
    return replace(cam, K=K, dist=np.asarray(p[4:9], dtype=np.float64))


def covariance_in_rvec_chart(R: np.ndarray, cov_local: np.ndarray) -> np.ndarray:
    """(3, 3) rotation, (6, 6) covariance over (d, t) with ``R' = exp(d) R`` -> (6, 6) over (rvec of R', t)."""
    M = _rvec_chart(R)
    return M @ cov_local @ M.T


def _rvec_chart(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (6, 6) d(rvec of exp(d) R, t) / d(d, t) at d = 0."""
    r0 = _rvec(R)
    A = np.zeros((3, 3))
    h = 1e-7
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        plus = _near(_rvec(_exp(e) @ R), r0)
        minus = _near(_rvec(_exp(-e) @ R), r0)
        A[:, k] = (plus - minus) / (2 * h)
    M = np.eye(6)
    M[:3, :3] = A
    return M

# ---------------------------------------------------------------------------------------------
# Small geometry helpers


def _project(K: np.ndarray, dist: np.ndarray, rvec_room_from_cam: np.ndarray, t_room_from_cam: np.ndarray,
             pts_room_m: np.ndarray) -> np.ndarray:
    """(N, 3) room m -> (N, 2) px through T_room_from_cam = (exp(rvec), t)."""
    R = _rodrigues(rvec_room_from_cam)
    rvec_cam, _ = cv2.Rodrigues(R.T)
    tvec_cam = -R.T @ t_room_from_cam
    px, _ = cv2.projectPoints(np.ascontiguousarray(pts_room_m, dtype=np.float64).reshape(-1, 1, 3), rvec_cam,
                              tvec_cam, K, dist)
    return px.reshape(-1, 2)


def _reintersect(cam: CameraIntrinsics, rvec: np.ndarray, t: np.ndarray, px: np.ndarray, z_m: np.ndarray
                 ) -> np.ndarray:
    """(N, 2) px, (N,) plane heights -> (N, 3) room m where each pixel's ray through the pose meets z = z_m."""
    R = _rodrigues(rvec)
    rays = cam.pixel_rays(np.nan_to_num(px)) @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (z_m - t[2]) / rays[:, 2]
    s = np.where(np.all(np.isfinite(px), axis=1) & (np.abs(rays[:, 2]) > 1e-12) & (s > 0), s, np.nan)
    return t + s[:, None] * rays


def _without_intrinsics(H: np.ndarray, n_intr: int) -> np.ndarray:
    """(F, F) information over (pose 6, intrinsics n_intr, rest) -> the same without the intrinsics."""
    if not n_intr:
        return H
    keep = np.r_[np.arange(6), np.arange(6 + n_intr, H.shape[0])]
    return H[np.ix_(keep, keep)]


def _inv_psd(H: np.ndarray) -> np.ndarray:
    """(F, F) information matrix -> its inverse (LU; the pseudo-inverse only where singular: LU is far faster)."""
    try:
        return np.asarray(np.linalg.inv(H))
    except np.linalg.LinAlgError:
        return np.asarray(np.linalg.pinv(H, rcond=1e-12))


def _central_jacobian(fun: Callable[[np.ndarray], np.ndarray], x: np.ndarray, step: float = 1e-7) -> np.ndarray:
    """(M,) residuals of (F,) parameters -> (M, F) central-difference Jacobian (steps in rad, m, px: 1e-7)."""
    cols = []
    for k in range(len(x)):
        e = np.zeros_like(x)
        e[k] = step
        cols.append((fun(x + e) - fun(x - e)) / (2 * step))
    return np.column_stack(cols) if cols else np.zeros((len(fun(x)), 0))


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return np.asarray(R)


def _exp(d: np.ndarray) -> np.ndarray:
    return _rodrigues(d)


def _rvec(R: np.ndarray) -> np.ndarray:
    r, _ = cv2.Rodrigues(np.asarray(R, dtype=np.float64))
    return np.asarray(r, dtype=np.float64).ravel()


def _near(r: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """The rotation vector equivalent to ``r`` (r and r - 2 pi r/|r| rotate alike) closest to ``ref``."""
    n = float(np.linalg.norm(r))
    if n < 1e-12:
        return r
    alt = r - 2 * math.pi * r / n
    return alt if np.linalg.norm(alt - ref) < np.linalg.norm(r - ref) else r


def _rz(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(np.asarray(r) ** 2, axis=1)))) if len(r) else 0.0


def pose_error(T: RigidTransform, T_true: RigidTransform) -> tuple[float, float]:
    """-> (camera centre error mm, orientation error deg) of ``T`` against ``T_true``."""
    return (1000.0 * float(np.linalg.norm(T.translation_m - T_true.translation_m)),
            rotation_angle_deg(T.rotation, T_true.rotation))
