"""The ceiling camera's pose in the room frame, from a floor reference board or measured floor points.

Both inputs are planar (everything lies on the floor), so the pose comes from one PnP over all
points: OpenCV's IPPE (``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE``) returns the two poses a
plane admits, each refined by Levenberg-Marquardt (``cv2.solvePnPRefineLM``) with distortion, and
the one that reprojects best wins. Non-coplanar measured points (N, 3) go through SQPnP instead.

Planar ambiguity: a plane seen under weak perspective (small in the image, far away, little
foreshortening) has a second pose, mirrored about the line of sight, that explains the pixels almost
as well. Near fronto-parallel the two poses coincide after refinement (nothing to choose); when they
stay materially different (camera centres or orientations apart) and the second reprojects less than
``ambiguity_ratio_min`` times worse than the best (with the best's error floored at the detection
noise, so noise-free data cannot fake a clear winner) the data cannot tell them apart: refused.

Frames: ``T_a_from_b`` maps points of frame b to frame a (``p_a = R p_b + t``). Room frame: x along
the relay wall, y into the room, z up; the floor is z = 0. Camera frame: OpenCV (x right, y down,
z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.boards import MarkerBoard
from calibration.camera import CameraIntrinsics, radial_fold
from calibration.detect import MarkerDetections, board_object_points
from calibration.room import RigidTransform, rotation_angle_deg

#: Fewest points a planar pose is solved from: the plane-to-image homography needs 4.
MIN_POINTS = 4


class RoomPoseError(ValueError):
    """The data do not give one trustworthy camera pose (too few or degenerate points, ambiguous pose)."""


class AmbiguousPoseError(RoomPoseError):
    """Two materially different camera poses explain the pixels about equally well."""


@dataclass(frozen=True)
class RoomPoseConfig:
    """Thresholds of the pose estimate's checks.

    Attributes:
        ambiguity_ratio_min: the second planar solution must reproject at least this many times worse
            (RMS) than the best, or the pose is refused as ambiguous (when the two differ materially).
        noise_floor_px: the best solution's RMS is taken as at least this in that ratio: corner
            detection is not better than about this, so a second solution within it is not excluded.
        material_rotation_deg, material_position_m: two solutions closer than both of these (orientation
            angle, camera centre distance) are one pose, never an ambiguity.
        footprint_margin_m: warn when the camera is further than this outside the room's footprint.
        max_tilt_deg: warn when the optical axis is further than this from straight down.
        height_range_m: warn when the camera height above the floor is outside this range.
    """

    ambiguity_ratio_min: float = 2.0
    noise_floor_px: float = 0.25
    material_rotation_deg: float = 1.0
    material_position_m: float = 0.02
    footprint_margin_m: float = 0.5
    max_tilt_deg: float = 45.0
    height_range_m: tuple[float, float] = (1.0, 8.0)

    def __post_init__(self) -> None:
        if not self.ambiguity_ratio_min >= 1.0:
            raise ValueError(f"ambiguity_ratio_min must be >= 1, got {self.ambiguity_ratio_min}")
        for name in ("noise_floor_px", "material_rotation_deg", "material_position_m", "footprint_margin_m",
                     "max_tilt_deg"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        lo, hi = self.height_range_m
        if not 0.0 <= lo < hi:
            raise ValueError(f"height_range_m must be 0 <= low < high, got {self.height_range_m}")


@dataclass(frozen=True)
class RoomPoseResult:
    """A camera pose in the room frame and how well it explains the pixels.

    Attributes:
        T_room_from_cam: camera frame -> room frame (room.yaml ``camera_to_room``).
        residual_rms_px, residual_max_px: reprojection error over all points used (RMS and largest, px).
        points_used: how many point correspondences went into the pose.
        markers_used: how many board markers (0 for measured floor points).
        ambiguity_ratio: RMS of the best materially different second solution over the best's RMS
            (floored at the noise floor); ``inf`` when there is no such second solution.
        warnings: sanity-check findings (camera outside the room, not looking down, ...), one line each.
        residuals_px: (N, 2) float reprojected minus observed pixels of each point used.
        T_room_from_cam_alternative: the second planar solution where it differs materially, else None.
    """

    T_room_from_cam: RigidTransform
    residual_rms_px: float
    residual_max_px: float
    points_used: int
    markers_used: int
    ambiguity_ratio: float
    warnings: tuple[str, ...] = ()
    residuals_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    T_room_from_cam_alternative: RigidTransform | None = None

    @property
    def camera_position_room_m(self) -> np.ndarray:
        """-> (3,) m: the camera centre in the room frame."""
        return self.T_room_from_cam.translation_m.copy()

    @property
    def height_m(self) -> float:
        """Camera centre height above the floor, m."""
        return float(self.T_room_from_cam.translation_m[2])

    @property
    def tilt_deg(self) -> float:
        """Angle between the optical axis and straight down, degrees."""
        return camera_tilt_deg(self.T_room_from_cam)


@dataclass(frozen=True)
class _Candidate:
    T_cam_from_plane: RigidTransform
    residuals_px: np.ndarray
    rms_px: float


# ---------------------------------------------------------------------------------------------
# Public entry points


def pose_from_board(cam: CameraIntrinsics, board: MarkerBoard, detections: MarkerDetections,
                    T_room_from_board: RigidTransform, *, room_size_m: tuple[float, float] | None = None,
                    config: RoomPoseConfig | None = None) -> RoomPoseResult:
    """(M,) detected markers (corners (M, 4, 2) px) of a floor board at a known room pose -> camera pose.

    All corners of all detected markers go into one PnP in the board frame (w = 0 on the board);
    ``T_room_from_cam = T_room_from_board ∘ inverse(T_cam_from_board)``. ``room_size_m = (W, D)``
    enables the footprint check. Raises RoomPoseError when no marker was detected or the pose is
    ambiguous (AmbiguousPoseError).
    """
    cfg = config or RoomPoseConfig()
    if len(detections) == 0:
        raise RoomPoseError(f"no marker of the board (ids {board.ids.tolist()}) was detected")
    obj_board_m = board_object_points(board, detections.ids).reshape(-1, 3)
    pixels_px = detections.corners_px.reshape(-1, 2)
    missing = sorted(set(board.ids.tolist()) - set(detections.ids.tolist()))
    try:
        best, alternative, ratio = _solve(cam, obj_board_m, pixels_px, cfg, planar=True)
    except AmbiguousPoseError as exc:
        if not missing:
            raise
        raise AmbiguousPoseError(f"only {len(detections)} of the board's {len(board.ids)} markers were detected "
                                 f"(ids {detections.ids.tolist()}, missing {missing}), and {exc}") from None
    T_board_from_cam = best.T_cam_from_plane.inverse()
    warnings = list(_board_pose_warnings(T_room_from_board))
    if missing:
        warnings.append(f"markers {missing} of the board were not detected; the pose rests on "
                        f"{len(detections)} of {len(board.ids)}")
    T_room_from_cam = T_room_from_board.compose(T_board_from_cam)
    alt = (None if alternative is None
           else T_room_from_board.compose(alternative.T_cam_from_plane.inverse()))
    return _result(T_room_from_cam, best, alt, ratio, len(detections), warnings, room_size_m, cfg)


def pose_from_floor_points(cam: CameraIntrinsics, points_room_m: np.ndarray, points_px: np.ndarray, *,
                           room_size_m: tuple[float, float] | None = None,
                           config: RoomPoseConfig | None = None) -> RoomPoseResult:
    """(N, 2) room x, y on the floor (or (N, 3) x, y, z) and their (N, 2) pixels -> camera pose, N >= 4.

    Coplanar points (the usual floor points) go through IPPE with the ambiguity check; points spread
    in height through SQPnP. Raises RoomPoseError for fewer than 4 points, points (nearly) on one line
    or repeated, and AmbiguousPoseError for an ambiguous pose.
    """
    cfg = config or RoomPoseConfig()
    pts = np.asarray(points_room_m, dtype=np.float64)
    px = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise ValueError(f"points_room_m must have shape (N, 2) or (N, 3), got {pts.shape}")
    if px.shape != (len(pts), 2):
        raise ValueError(f"points_px must have shape ({len(pts)}, 2) to match points_room_m, got {px.shape}")
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(px))):
        raise ValueError("points_room_m and points_px must be finite (no NaN or infinity)")
    if pts.shape[1] == 2:
        pts = np.column_stack([pts, np.zeros(len(pts))])
    if len(pts) < MIN_POINTS:
        raise RoomPoseError(
            f"{len(pts)} measured point(s) given, at least {MIN_POINTS} are needed: a pose has 6 unknowns and "
            f"the floor-to-image mapping (a homography) needs 4 points with no 3 on a line; use 6 or more, "
            f"spread over the image, to check the residual")
    _check_spread(pts, px)
    T_plane_from_room, planar = _plane_frame(pts)
    obj_plane_m = T_plane_from_room.apply(pts)
    best, alternative, ratio = _solve(cam, obj_plane_m, px, cfg, planar=planar)
    T_room_from_plane = T_plane_from_room.inverse()
    T_room_from_cam = T_room_from_plane.compose(best.T_cam_from_plane.inverse())
    alt = None if alternative is None else T_room_from_plane.compose(alternative.T_cam_from_plane.inverse())
    return _result(T_room_from_cam, best, alt, ratio, 0, [], room_size_m, cfg)


def pixels_to_floor(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, pixels_px: np.ndarray,
                    floor_z_m: float = 0.0) -> np.ndarray:
    """(N, 2) px -> (N, 3) m: where each pixel's viewing ray meets the plane z = ``floor_z_m`` (room frame).

    Rays parallel to or pointing away from the plane give NaN rows.
    """
    rays_cam = cam.pixel_rays(pixels_px)
    rays_room = rays_cam @ T_room_from_cam.rotation.T
    origin = T_room_from_cam.translation_m
    dz = rays_room[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (floor_z_m - origin[2]) / dz
    s = np.where((np.abs(dz) > 1e-12) & (s > 0), s, np.nan)
    return origin + s[:, None] * rays_room


def camera_tilt_deg(T_room_from_cam: RigidTransform) -> float:
    """Angle between the camera's optical axis (camera z) and straight down (room -z), degrees."""
    axis_room = T_room_from_cam.rotation[:, 2]
    return math.degrees(math.acos(float(np.clip(-axis_room[2], -1.0, 1.0))))


def project_room_points(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, points_room_m: np.ndarray
                        ) -> np.ndarray:
    """(N, 3) m in the room frame -> (N, 2) px, with distortion (NaN for points the camera cannot see).

    NaN rows: points behind the camera, and points beyond the radius where the lens model folds back
    (:func:`calibration.camera.radial_fold`), whose pixels would land back inside the image.
    """
    pts_cam = T_room_from_cam.inverse().apply(points_room_m)
    front = pts_cam[:, 2] > 1e-6
    r_fold = radial_fold(cam.dist)[0]
    if math.isfinite(r_fold):
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.hypot(pts_cam[:, 0], pts_cam[:, 1]) / pts_cam[:, 2]
        front &= r < r_fold
    out = np.full((len(pts_cam), 2), np.nan)
    if np.any(front):
        out[front] = cam.project(pts_cam[front])
    return out


# ---------------------------------------------------------------------------------------------
# PnP and checks


def _solve(cam: CameraIntrinsics, obj_m: np.ndarray, pixels_px: np.ndarray, cfg: RoomPoseConfig, *,
           planar: bool) -> tuple[_Candidate, _Candidate | None, float]:
    """(N, 3) object points (z = 0 when planar), (N, 2) px -> (best, materially different second or None, ratio).

    Raises AmbiguousPoseError when the second explains the pixels about as well as the best.
    """
    obj = np.ascontiguousarray(obj_m, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(pixels_px, dtype=np.float64).reshape(-1, 1, 2)
    flags = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, cam.K, cam.dist, flags=flags)
    except cv2.error as exc:
        raise RoomPoseError(f"the PnP solver failed on these points ({exc.err})") from None
    if n == 0:
        raise RoomPoseError("the PnP solver found no pose for these points")
    # LM with distortion: IPPE works on undistorted points and minimizes an algebraic error; the
    # refinement minimizes the reprojection error the residual reports.
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    candidates = []
    for rvec, tvec in zip(rvecs, tvecs, strict=True):
        r, t = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rvec.copy(), tvec.copy(), criteria)
        R, _ = cv2.Rodrigues(r)
        T = RigidTransform(_orthonormal(R), t.reshape(3))
        pts_cam = T.apply(obj.reshape(-1, 3))
        if np.any(pts_cam[:, 2] <= 0):
            continue  # a pose with points behind the camera cannot have produced the image
        res = cam.project(pts_cam) - pixels_px
        candidates.append(_Candidate(T, res, float(np.sqrt(np.mean(np.sum(res**2, axis=1))))))
    if not candidates:
        raise RoomPoseError("every pose the PnP solver found puts points behind the camera")
    candidates.sort(key=lambda c: c.rms_px)
    best = candidates[0]
    others = [c for c in candidates[1:] if _differ(best.T_cam_from_plane, c.T_cam_from_plane, cfg)]
    if not others:
        return best, None, math.inf
    second = others[0]
    ratio = second.rms_px / max(best.rms_px, cfg.noise_floor_px, 1e-12)
    if ratio < cfg.ambiguity_ratio_min:
        C_best = best.T_cam_from_plane.inverse().translation_m
        C_second = second.T_cam_from_plane.inverse().translation_m
        why = (f"both within the {cfg.noise_floor_px} px corner noise" if second.rms_px < cfg.noise_floor_px
               else f"ratio {ratio:.2f} < {cfg.ambiguity_ratio_min}")
        raise AmbiguousPoseError(
            f"the pose is ambiguous: a second pose {1000 * np.linalg.norm(C_best - C_second):.0f} mm and "
            f"{rotation_angle_deg(best.T_cam_from_plane.rotation, second.T_cam_from_plane.rotation):.1f} deg "
            f"away reprojects with {second.rms_px:.2f} px RMS against the best's {best.rms_px:.2f} px "
            f"({why}); the reference covers too little of the image "
            f"or is seen too squarely from too far: use a larger board or more markers spread over the floor, "
            f"or more measured points further apart")
    return best, second, ratio


def _differ(T_a: RigidTransform, T_b: RigidTransform, cfg: RoomPoseConfig) -> bool:
    """Whether two T_cam_from_plane poses are materially different (not one pose found twice)."""
    C_a, C_b = T_a.inverse().translation_m, T_b.inverse().translation_m
    return bool(np.linalg.norm(C_a - C_b) > cfg.material_position_m
                or rotation_angle_deg(T_a.rotation, T_b.rotation) > cfg.material_rotation_deg)


def _orthonormal(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64))
    return U @ np.diag([1.0, 1.0, float(np.linalg.det(U @ Vt))]) @ Vt


def _plane_frame(pts_m: np.ndarray) -> tuple[RigidTransform, bool]:
    """(N, 3) m -> (T_plane_from_room, planar): a frame whose z = 0 plane holds coplanar points.

    Points on the floor (z = 0) keep the room frame itself, so IPPE sees the numbers the user gave.
    """
    if np.all(np.abs(pts_m[:, 2]) < 1e-9):
        return RigidTransform(np.eye(3), np.zeros(3)), True
    centre = pts_m.mean(axis=0)
    _, s, Vt = np.linalg.svd(pts_m - centre)
    # Out of plane by less than a millimetre per metre of spread: treat as planar (IPPE).
    if s[2] > 1e-3 * s[0]:
        return RigidTransform(np.eye(3), np.zeros(3)), False
    R = Vt if np.linalg.det(Vt) > 0 else np.diag([1.0, -1.0, -1.0]) @ Vt
    return RigidTransform(R, -R @ centre), True


def _check_spread(pts_m: np.ndarray, px: np.ndarray) -> None:
    """Refuse repeated points and points on one line (in the room or in the image)."""
    for arr, what, unit, tol in ((pts_m, "room points", "m", 1e-4), (px, "pixels", "px", 0.5)):
        d = np.linalg.norm(arr[:, None, :] - arr[None, :, :], axis=-1)
        i, j = np.nonzero(np.triu(d < tol, k=1))
        if len(i):
            raise RoomPoseError(f"measured points {int(i[0])} and {int(j[0])} have the same {what} "
                                f"(closer than {tol} {unit}): each point must be a different place")
        centred = arr - arr.mean(axis=0)
        s = np.linalg.svd(centred, compute_uv=False)
        if s[1] < 0.02 * s[0]:
            raise RoomPoseError(f"the measured {what} lie (nearly) on one line: the pose cannot be solved; "
                                f"add points off that line, spread over the floor")


def _board_pose_warnings(T_room_from_board: RigidTransform) -> list[str]:
    """Sanity of the given board pose: on the floor, printed face up."""
    out = []
    up = float(T_room_from_board.rotation[2, 2])
    if up < math.cos(math.radians(5.0)):
        out.append(f"the board pose tilts the board {math.degrees(math.acos(np.clip(up, -1, 1))):.0f} deg from "
                   f"flat face-up on the floor: check the board pose's rotation")
    if abs(float(T_room_from_board.translation_m[2])) > 0.05:
        out.append(f"the board pose puts the board {T_room_from_board.translation_m[2]:.2f} m above the floor")
    return out


def _result(T_room_from_cam: RigidTransform, best: _Candidate, alt: RigidTransform | None, ratio: float,
            markers_used: int, warnings: list[str], room_size_m: tuple[float, float] | None,
            cfg: RoomPoseConfig) -> RoomPoseResult:
    norms = np.linalg.norm(best.residuals_px, axis=1)
    res_max = float(norms.max())
    if res_max > max(1.0, 4.0 * best.rms_px) and len(norms) > MIN_POINTS:
        worst = int(np.argmax(norms))
        warnings.append(f"point {worst} reprojects {res_max:.2f} px off (RMS {best.rms_px:.2f} px): "
                        f"a misdetected corner or a mis-measured point?")
    warnings.extend(_camera_warnings(T_room_from_cam, room_size_m, cfg))
    return RoomPoseResult(T_room_from_cam, best.rms_px, res_max, len(norms), markers_used, ratio,
                          tuple(warnings), best.residuals_px, alt)


def _camera_warnings(T_room_from_cam: RigidTransform, room_size_m: tuple[float, float] | None,
                     cfg: RoomPoseConfig) -> list[str]:
    """Plausibility of a ceiling camera: above the floor, looking down, over (or near) the room."""
    out = []
    x, y, z = (float(v) for v in T_room_from_cam.translation_m)
    lo, hi = cfg.height_range_m
    if z <= 0.0:
        out.append(f"the camera comes out {z:.2f} m, below the floor: are x and y swapped (a mirrored "
                   f"room) or is the board pose's rotation wrong?")
    elif not lo <= z <= hi:
        out.append(f"the camera is {z:.2f} m above the floor, outside the expected {lo}-{hi} m")
    tilt = camera_tilt_deg(T_room_from_cam)
    if tilt > 90.0:
        out.append(f"the camera looks up ({tilt:.0f} deg from straight down)")
    elif tilt > cfg.max_tilt_deg:
        out.append(f"the camera looks {tilt:.0f} deg away from straight down (more than {cfg.max_tilt_deg:.0f})")
    if room_size_m is not None:
        W, D = room_size_m
        m = cfg.footprint_margin_m
        if not (-m <= x <= W + m and -m <= y <= D + m):
            out.append(f"the camera at x {x:.2f}, y {y:.2f} m is more than {m} m outside the {W} x {D} m room")
    return out


__all__ = ["MIN_POINTS", "AmbiguousPoseError", "RoomPoseConfig", "RoomPoseError", "RoomPoseResult",
           "camera_tilt_deg", "pixels_to_floor", "pose_from_board", "pose_from_floor_points",
           "project_room_points"]
