"""The joint room calibration's inputs, settings and result (:mod:`calibration.room_joint` solves it).

Frames and the covariance's layout as in :mod:`calibration.room_joint`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import special

from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform
from calibration.room_joint_geometry import INTRINSICS_NAMES

__all__ = ["DEFAULT_INTRINSICS_SIGMA", "INTRINSICS_NAMES", "MIN_PLACEMENTS_TO_REJECT", "BoardView", "JointConfig",
           "JointResult", "JointRoomError", "PointsView", "SourceReport"]

#: Prior standard deviations of the intrinsics when the camera_info holds no covariance: relative for fx, fy
#: (a fraction of the value), absolute otherwise (px, unitless). The distortion is then held (floor boards
#: cover too little of the image to refine it: it would wander where the heads are seen).
DEFAULT_INTRINSICS_SIGMA = {"fx": 0.005, "fy": 0.005, "cx": 3.0, "cy": 3.0, "k1": 1e-6, "k2": 1e-6,
                            "p1": 1e-7, "p2": 1e-7, "k3": 1e-6}
#: Fewest placements (with no measured points) from which a wrong one can be told from the others.
MIN_PLACEMENTS_TO_REJECT = 3


class JointRoomError(ValueError):
    """The sources do not determine one camera pose (none given, too few points, all rejected)."""


@dataclass(frozen=True)
class BoardView:
    """One floor board at one tape-measured placement, as the ceiling camera saw it.

    Attributes:
        name: how the report names it (the image and pose file, normally).
        object_board_m: (N, 3) board corners in the board frame (w = 0 on the board), m.
        pixels_px: (N, 2) where the camera saw them, px.
        T_room_from_board: the tape-measured placement (the prior's mean).
    """

    name: str
    object_board_m: np.ndarray
    pixels_px: np.ndarray
    T_room_from_board: RigidTransform


@dataclass(frozen=True)
class PointsView:
    """Measured floor points: (N, 3) room m and their (N, 2) px, named ``name``."""

    name: str
    points_room_m: np.ndarray
    pixels_px: np.ndarray


@dataclass(frozen=True)
class JointConfig:
    """Priors and tests of the joint solve.

    Attributes:
        sigma_m, sigma_deg: a placement's tape-measure error along the floor (x and y, m) and about the vertical
            (yaw, deg).
        floor_sigma_m, floor_tilt_sigma_deg: how far a board on the floor may sit off z = 0 (m) and tilt from
            level (about room x and y, deg): the floor's flatness, not the tape's.
        points_sigma_m: a measured point's error (each axis, m).
        refine_intrinsics: also solve for fx, fy, cx, cy and the distortion (with priors).
        min_pixel_sigma_px: the pixel noise is estimated from the residuals but taken as at least this.
        reject_p: a placement whose leave-one-out chi-square (6 dof) has a p-value below this is rejected.
        robust_scale: soft-L1 scale of the first (robust) solve, in sigmas.
    """

    sigma_m: float = 0.002
    sigma_deg: float = 0.3
    floor_sigma_m: float = 0.001
    floor_tilt_sigma_deg: float = 0.1
    points_sigma_m: float = 0.002
    refine_intrinsics: bool = False
    min_pixel_sigma_px: float = 0.03
    reject_p: float = 1e-3
    robust_scale: float = 3.0

    def __post_init__(self) -> None:
        for name in ("sigma_m", "sigma_deg", "floor_sigma_m", "floor_tilt_sigma_deg", "points_sigma_m",
                     "min_pixel_sigma_px", "robust_scale"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be a positive number, got {getattr(self, name)}")
        if not 0.0 < self.reject_p < 1.0:
            raise ValueError(f"reject_p must be in (0, 1), got {self.reject_p}")

    def prior_sigma(self) -> np.ndarray:
        """-> (6,) a placement's prior standard deviations: rotation vector (rad, room x, y, z), translation (m)."""
        tilt, yaw = math.radians(self.floor_tilt_sigma_deg), math.radians(self.sigma_deg)
        return np.array([tilt, tilt, yaw, self.sigma_m, self.sigma_m, self.floor_sigma_m])

    @property
    def reject_chi2(self) -> float:
        """The leave-one-out chi-square (6 dof) above which a placement is rejected."""
        return float(special.chdtri(6, self.reject_p))


@dataclass(frozen=True)
class SourceReport:
    """How one source sits in the solution.

    Attributes:
        name: the source's name.
        kind: ``placement`` or ``points``.
        used: False for a rejected placement.
        points: correspondences it holds.
        rms_px: its reprojection RMS through the solution (a rejected placement: through its own best pose).
        deviation_mm, deviation_deg: how far the solution moved the placement from its tape-measured pose
            (points: the RMS shift of the points), None where not solved.
        chi2: the leave-one-out chi-square of a placement's tape pose against the others (None: not tested).
        reason: why it was rejected ("" when used).
    """

    name: str
    kind: str
    used: bool
    points: int
    rms_px: float
    deviation_mm: float | None = None
    deviation_deg: float | None = None
    chi2: float | None = None
    reason: str = ""


@dataclass(frozen=True)
class JointResult:
    """The joint solution.

    Attributes:
        T_room_from_cam: camera frame -> room frame.
        cam: the intrinsics used (refined with ``refine_intrinsics``, else the given ones).
        covariance: (6, 6) over (rotation vector of T_room_from_cam.rotation rad, translation m), given the
            intrinsics (with refinement: given the refined ones, whose own covariance is ``intrinsics_covariance``).
        pixel_sigma_px: the pixel noise the residuals give (weights the pixels).
        residual_rms_px, residual_max_px: over all points used.
        sources: one report per source, in the order given.
        intrinsics_covariance: (9, 9) posterior covariance of :data:`INTRINSICS_NAMES` (refined only).
        intrinsics_sensitivity: (6, 9) d(pose, the covariance's layout) / d(intrinsics): how the solved pose
            follows an intrinsics error (room.yaml ``camera_to_room_intrinsics_sensitivity``; the error budget
            propagates the intrinsics' covariance through it and the pose together, so that ``covariance``,
            given the intrinsics, and the intrinsics' own covariance add without counting either twice).
        warnings: findings, one line each.
    """

    T_room_from_cam: RigidTransform
    cam: CameraIntrinsics
    covariance: np.ndarray
    pixel_sigma_px: float
    residual_rms_px: float
    residual_max_px: float
    sources: tuple[SourceReport, ...]
    intrinsics_covariance: np.ndarray | None = None
    warnings: tuple[str, ...] = ()
    # The solved bundle (calibration.room_joint_bundle._Problem), for the next-placement suggestion and the check
    # image; typed loosely because that module builds this one (no import cycle).
    _problem: Any = field(default=None, repr=False, compare=False)
    intrinsics_sensitivity: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def rejected(self) -> tuple[str, ...]:
        """Names of the rejected placements."""
        return tuple(s.name for s in self.sources if not s.used)

    @property
    def position_std_mm(self) -> np.ndarray:
        """(3,) mm: the camera centre's standard deviation per room axis."""
        return 1000.0 * np.sqrt(np.diag(self.covariance)[3:])

    @property
    def rotation_std_deg(self) -> np.ndarray:
        """(3,) deg: the rotation vector's standard deviation per component."""
        return np.degrees(np.sqrt(np.diag(self.covariance)[:3]))
