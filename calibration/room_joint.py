"""The ceiling camera's room pose from several floor references at once: one bundle adjustment.

Sources, any mix (each named, for the report):

- **board views** (:class:`BoardView`): the (N, 3) corners of a floor board in its own frame, their (N, 2)
  pixels, and the board's tape-measured room pose ``T_room_from_board`` (the prior). A board moved to
  several places gives one view per placement; a larger or multi-board target gives one view per board
  (several views may come from one image).
- **measured floor points** (:class:`PointsView`): (N, 3) room points (tape-measured) and their (N, 2) pixels.

Unknowns of the bundle (``scipy.optimize.least_squares``): the camera pose (a local rotation ``exp(d) R0`` and
the camera centre ``t``), each placement's deviation from its tape-measured pose (a rotation vector and a
translation, with Gaussian priors at zero: ``sigma_m`` on x, y, ``sigma_deg`` on the yaw, the floor's flatness
on z and the tilt) and, optionally, the intrinsics (fx, fy, cx, cy, k1, k2, p1, p2, k3) with a prior at
the given values (their covariance where the camera_info gives one, else
:data:`DEFAULT_INTRINSICS_SIGMA`). A measured point is no unknown: its tape error (``points_sigma_m``)
weights its pixels instead. Pixel residuals are weighted by the pixel noise estimated from the data
(so the covariance is the Jacobian's, scaled by the residual variance).

Outliers: a first solve with a robust loss (soft L1 at 3 sigma) keeps one bad placement from dragging the
others; then each placement is tested leave-one-out: its prior is dropped, the bundle solved from the rest, and
its tape-measured pose compared with where the images put it, ``chi2 = d^T (S_prior + S_est)^-1 d`` with
6 degrees of freedom. The worst placement above the threshold (p < ``reject_p``) is rejected, and the test
repeated, as long as at least 3 placements (or 2 and measured points) remain to tell which one is wrong.

Covariance layout (room.yaml ``camera_to_room_covariance``): 6x6 over (rotation vector of
camera_to_room.rotation, rad [3]; camera_to_room.translation_m, m [3]), i.e. about ``cv2.Rodrigues(R)``
of the rotation written; :func:`predict_room_position_std_mm` turns it into the expected position error of
a point seen by the camera at a given height.

Frames and conventions as in :mod:`calibration.room_pose` (``T_a_from_b``: ``p_a = R p_b + t``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from scipy import optimize, special

from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform, rotation_angle_deg

log = logging.getLogger(__name__)

#: Names of the intrinsics the bundle can refine, in parameter order.
INTRINSICS_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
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
    _problem: _Problem | None = field(default=None, repr=False, compare=False)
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


# ---------------------------------------------------------------------------------------------
# Public entry points


def solve_room_joint(cam: CameraIntrinsics, boards: Sequence[BoardView], points: Sequence[PointsView] = (), *,
                     config: JointConfig | None = None, intrinsics_covariance: np.ndarray | None = None,
                     T_initial: RigidTransform | None = None) -> JointResult:
    """Board views and measured points -> the camera pose that explains all of them, its covariance, outliers.

    ``intrinsics_covariance``: (9, 9) prior covariance of :data:`INTRINSICS_NAMES` (refinement only; default
    :data:`DEFAULT_INTRINSICS_SIGMA`). ``T_initial``: a start for the camera pose (default: PnP on the
    largest source). Raises JointRoomError when the sources cannot give a pose.
    """
    cfg = config or JointConfig()
    boards, points = list(boards), list(points)
    for v in boards:
        _check_view(v.name, v.object_board_m, v.pixels_px)
    for p in points:
        _check_view(p.name, p.points_room_m, p.pixels_px)
    if not boards and not points:
        raise JointRoomError("no source given: at least one board placement or a set of measured points")
    if not boards and sum(len(p.pixels_px) for p in points) < 4:
        raise JointRoomError("fewer than 4 measured points and no board: the pose cannot be solved")
    T0 = T_initial or _initial_pose(cam, boards, points)
    prior_cov = _intrinsics_prior(cam, intrinsics_covariance) if cfg.refine_intrinsics else None
    sigma_px = _initial_pixel_sigma(cam, boards, points, cfg)
    problem = _Problem(cam, boards, points, cfg, prior_cov, sigma_px, T0, active=[True] * len(boards))
    x = problem.solve(problem.x0(), robust=True)
    x = problem.solve(x)
    problem, x = _reestimate_sigma(problem, x)

    chi2: dict[int, float] = {}
    rejected_chi2: dict[int, float] = {}
    reasons: dict[int, str] = {}
    warnings: list[str] = []
    while True:
        used = [i for i, a in enumerate(problem.active) if a]
        if len(used) < 2 or (len(used) < MIN_PLACEMENTS_TO_REJECT and not points):
            break
        loo = {i: problem.leave_one_out(x, i) for i in used}
        chi2 = {i: c for i, (c, _) in loo.items()}
        worst = max(used, key=lambda i: chi2[i])
        if chi2[worst] <= cfg.reject_chi2:
            break
        dev = loo[worst][1]
        rejected_chi2[worst] = chi2[worst]
        reasons[worst] = (f"its tape-measured pose disagrees with the other sources: chi2 {chi2[worst]:.1f} > "
                          f"{cfg.reject_chi2:.1f} (6 dof, p < {cfg.reject_p:g}); the images put it "
                          f"{dev[0]:.1f} mm and {dev[1]:.2f} deg from its pose file")
        log.warning("placement %s rejected: %s", boards[worst].name, reasons[worst])
        problem = problem.with_active(worst, False)
        x = problem.solve(problem.drop_into(x))
        problem, x = _reestimate_sigma(problem, x)
    used = [i for i, a in enumerate(problem.active) if a]
    if cfg.refine_intrinsics and _all_on_one_height(boards, points, used):
        warnings.append("every source lies at one height (the floor): the focal length cannot be told from the "
                        "camera's height, so the refinement only moves it within its prior and may make head-height "
                        "positions worse; add a placement on a stand of measured height (about head height is best)")
    if len(used) == 2 and not points and boards:
        c = problem.leave_one_out(x, used[0])[0]
        chi2 = {used[0]: c, used[1]: c}
        if c > cfg.reject_chi2:
            warnings.append(f"the two placements {boards[used[0]].name} and {boards[used[1]].name} disagree "
                            f"(chi2 {c:.1f} > {cfg.reject_chi2:.1f}); with two, the wrong one cannot be told: "
                            f"add a third placement")
    return problem.result(x, {**rejected_chi2, **chi2}, reasons, warnings)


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


def pose_vector(T: RigidTransform) -> np.ndarray:
    """camera_to_room -> (6,) rotation vector (rad) and translation (m): the parameters of room.yaml's
    ``camera_to_room_covariance``."""
    return np.concatenate([_rvec(T.rotation), np.asarray(T.translation_m, dtype=np.float64)])


def pose_from_vector(v: np.ndarray) -> RigidTransform:
    """(6,) rotation vector and translation -> the transform."""
    v = np.asarray(v, dtype=np.float64)
    return RigidTransform(_rodrigues(v[:3]), v[3:6].copy())


@dataclass(frozen=True)
class PlacementSuggestion:
    """Where one more board placement helps most.

    Attributes:
        x_m, y_m, yaw_deg: the candidate placement (board origin on the floor, its yaw).
        rms_mm, max_mm: the predicted head-height position error over the walking area with it added.
        rms_now_mm, max_now_mm: the same without it.
    """

    x_m: float
    y_m: float
    yaw_deg: float
    rms_mm: float
    max_mm: float
    rms_now_mm: float
    max_now_mm: float


def suggest_next_placement(result: JointResult, object_board_m: np.ndarray, candidates: np.ndarray,
                           points_room_m: np.ndarray, *, image_margin_px: float = 10.0
                           ) -> PlacementSuggestion | None:
    """(N, 3) board corners, (M, 3) candidate placements (x m, y m, yaw deg), (P, 3) room points where the
    error matters (the walking area at head height) -> the candidate whose addition lowers the predicted RMS
    error there most, or None when no candidate's board is wholly in view.

    Each candidate adds the board's corners as the camera would see them there (the solution's pixel noise)
    and its own placement unknowns with the tape prior; the pose covariance follows from the information matrix.
    """
    problem = result._problem
    if problem is None:
        raise ValueError("the result carries no problem to extend (it must come from solve_room_joint)")
    cam, T = result.cam, result.T_room_from_cam
    now = predict_room_position_std_mm(result.covariance, cam, T, points_room_m)
    best: PlacementSuggestion | None = None
    H, x = problem.information(problem.final_x)
    for cx, cy, yaw in np.asarray(candidates, dtype=np.float64).reshape(-1, 3):
        T_board = RigidTransform(_rz(math.radians(yaw)), np.array([cx, cy, 0.0]))
        px = project_points(cam, T, T_board.apply(object_board_m))
        if not (np.all(np.isfinite(px)) and np.all(px >= image_margin_px)
                and np.all(px[:, 0] <= cam.width_px - 1 - image_margin_px)
                and np.all(px[:, 1] <= cam.height_px - 1 - image_margin_px)):
            continue
        cov = problem.covariance_with_candidate(x, H, BoardView("candidate", object_board_m, px, T_board))
        std = predict_room_position_std_mm(cov, cam, T, points_room_m)
        rms, worst = float(np.sqrt(np.nanmean(std**2))), float(np.nanmax(std))
        if best is None or rms < best.rms_mm:
            best = PlacementSuggestion(float(cx), float(cy), float(yaw), rms, worst,
                                       float(np.sqrt(np.nanmean(now**2))), float(np.nanmax(now)))
    return best


def project_points(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, points_room_m: np.ndarray) -> np.ndarray:
    """(N, 3) room m -> (N, 2) px through the pose and ``cam`` (NaN for points behind the camera)."""
    pts = np.asarray(points_room_m, dtype=np.float64).reshape(-1, 3)
    px = _project(cam.K, cam.dist, _rvec(T_room_from_cam.rotation), T_room_from_cam.translation_m, pts)
    behind = T_room_from_cam.inverse().apply(pts)[:, 2] <= 1e-6
    px[behind] = np.nan
    return px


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
# The problem


class _Problem:
    """Parameters and residuals of one bundle; ``active`` marks the placements whose views and priors count.

    Parameter vector: camera d (3), t (3); intrinsics (9, refinement only); per placement d (3), t (3) (also
    for inactive ones, held at zero); per measured point its shift (3).
    """

    def __init__(self, cam: CameraIntrinsics, boards: list[BoardView], points: list[PointsView], cfg: JointConfig,
                 intr_prior_cov: np.ndarray | None, sigma_px: float, T0: RigidTransform, active: list[bool],
                 drop_prior: int | None = None) -> None:
        self.cam, self.boards, self.points, self.cfg = cam, boards, points, cfg
        self.intr_prior_cov = intr_prior_cov
        self.sigma_px, self.T0, self.active, self.drop_prior = sigma_px, T0, list(active), drop_prior
        self.p0 = intrinsics_vector(cam)
        self.n_intr = 9 if intr_prior_cov is not None else 0
        self.intr_sqrt_info = (np.linalg.cholesky(np.linalg.inv(intr_prior_cov)).T
                               if intr_prior_cov is not None else None)
        self.off_boards = 6 + self.n_intr
        self.off_points = self.off_boards + 6 * len(boards)
        # Measured points are not unknowns (each would absorb its own pixels): their tape error enters as pixel
        # noise instead, sigma_eff^2 = sigma_px^2 + (f / depth * points_sigma_m)^2, from the first pose's depths.
        self.n_point_params = 0
        self.point_px_per_m = np.concatenate(
            [float(np.mean(np.diag(cam.K)[:2])) / np.maximum(T0.inverse().apply(p.points_room_m)[:, 2], 0.1)
             for p in points]) if points else np.zeros(0)
        self.n = self.off_points + self.n_point_params
        self.R0_boards = [v.T_room_from_board.rotation for v in boards]
        self.prior_sigma = cfg.prior_sigma()
        self.final_x: np.ndarray = np.zeros(self.n)

    # -- bookkeeping
    def x0(self) -> np.ndarray:
        return np.zeros(self.n)

    def with_active(self, i: int, value: bool) -> _Problem:
        active = list(self.active)
        active[i] = value
        return _Problem(self.cam, self.boards, self.points, self.cfg, self.intr_prior_cov, self.sigma_px, self.T0,
                        active)

    def with_sigma(self, sigma_px: float) -> _Problem:
        return _Problem(self.cam, self.boards, self.points, self.cfg, self.intr_prior_cov, sigma_px, self.T0,
                        self.active, self.drop_prior)

    def drop_into(self, x: np.ndarray) -> np.ndarray:
        """Inactive placements' parameters back to zero."""
        x = x.copy()
        for i, a in enumerate(self.active):
            if not a:
                x[self.off_boards + 6 * i:self.off_boards + 6 * i + 6] = 0.0
        return x

    def camera(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
        """-> (rvec of R_room_from_cam, t, intrinsics) at ``x``."""
        R = _exp(x[:3]) @ self.T0.rotation
        t = self.T0.translation_m + x[3:6]
        cam = self.cam if not self.n_intr else with_intrinsics(self.cam, self.p0 + x[6:15])
        return _rvec(R), t, cam

    def board_pose(self, x: np.ndarray, i: int) -> RigidTransform:
        o = self.off_boards + 6 * i
        prior = self.boards[i].T_room_from_board
        return RigidTransform(_exp(x[o:o + 3]) @ self.R0_boards[i], prior.translation_m + x[o + 3:o + 6])

    def point_shifts(self, x: np.ndarray) -> list[np.ndarray]:
        """Measured points are held where measured: zero shifts (N, 3) per set."""
        return [np.zeros((len(p.pixels_px), 3)) for p in self.points]

    # -- residuals
    def image_residuals(self, x: np.ndarray) -> list[np.ndarray]:
        """Per source (boards, then points) (N, 2) reprojected minus observed px (inactive boards: empty)."""
        flat = self._pixel_residuals(x)
        out, o = [], 0
        for i, v in enumerate(self.boards):
            n = len(v.pixels_px) if self.active[i] else 0
            out.append(flat[o:o + n])
            o += n
        for p in self.points:
            out.append(flat[o:o + len(p.pixels_px)])
            o += len(p.pixels_px)
        return out

    def _pixel_residuals(self, x: np.ndarray) -> np.ndarray:
        """(N, 2) reprojected minus observed px of all points used, boards then measured points (one projection)."""
        pts, obs = [], []
        for i, v in enumerate(self.boards):
            if self.active[i]:
                o = self.off_boards + 6 * i
                R = _exp(x[o:o + 3]) @ self.R0_boards[i]
                pts.append(v.object_board_m @ R.T + (v.T_room_from_board.translation_m + x[o + 3:o + 6]))
                obs.append(v.pixels_px)
        for p, shift in zip(self.points, self.point_shifts(x), strict=True):
            pts.append(p.points_room_m + shift)
            obs.append(p.pixels_px)
        if not pts:
            return np.zeros((0, 2))
        R_cam = _exp(x[:3]) @ self.T0.rotation
        t_cam = self.T0.translation_m + x[3:6]
        if self.n_intr:
            p9 = self.p0 + x[6:15]
            K = np.array([[p9[0], self.cam.K[0, 1], p9[2]], [0.0, p9[1], p9[3]], [0.0, 0.0, 1.0]])
            dist = p9[4:9]
        else:
            K, dist = self.cam.K, self.cam.dist
        rvec_cam, _ = cv2.Rodrigues(R_cam.T)
        all_pts = np.concatenate(pts).reshape(-1, 1, 3)
        px, _ = cv2.projectPoints(all_pts, rvec_cam, -R_cam.T @ t_cam, K, dist)
        return np.asarray(px.reshape(-1, 2) - np.concatenate(obs))

    def residuals(self, x: np.ndarray) -> np.ndarray:
        r = self._pixel_residuals(x)
        n_pts = len(self.point_px_per_m)
        w = np.full(len(r), self.sigma_px)
        if n_pts:
            w[len(r) - n_pts:] = np.hypot(self.sigma_px, self.point_px_per_m * self.cfg.points_sigma_m)
        parts = [(r / w[:, None]).ravel()]
        for i, a in enumerate(self.active):
            if a and i != self.drop_prior:
                o = self.off_boards + 6 * i
                parts.append(x[o:o + 6] / self.prior_sigma)
        if self.n_point_params:
            parts.append(x[self.off_points:] / self.cfg.points_sigma_m)
        if self.intr_sqrt_info is not None:
            parts.append(self.intr_sqrt_info @ x[6:15])
        return np.concatenate(parts)

    def free_mask(self) -> np.ndarray:
        """Parameters that are solved (inactive placements' are held)."""
        mask = np.ones(self.n, bool)
        for i, a in enumerate(self.active):
            if not a:
                mask[self.off_boards + 6 * i:self.off_boards + 6 * i + 6] = False
        return mask

    def solve(self, x: np.ndarray, *, robust: bool = False) -> np.ndarray:
        mask = self.free_mask()
        full = x.copy()

        def fun(z: np.ndarray) -> np.ndarray:
            full[mask] = z
            return self.residuals(full)

        res = optimize.least_squares(fun, x[mask], method="trf", loss="soft_l1" if robust else "linear",
                                     f_scale=self.cfg.robust_scale, x_scale="jac", xtol=1e-10, ftol=1e-10,
                                     gtol=1e-10, max_nfev=100)
        out = x.copy()
        out[mask] = res.x
        self.final_x = out
        return out

    def information(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> ((F, F) J^T J over the free parameters, x) at ``x``."""
        J = self.jacobian(x)
        return J.T @ J, x

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        mask = self.free_mask()
        full = x.copy()

        def fun(z: np.ndarray) -> np.ndarray:
            full[mask] = z
            return self.residuals(full)

        return _central_jacobian(fun, x[mask])

    def covariance(self, x: np.ndarray) -> np.ndarray:
        """(F, F) covariance of the free parameters at ``x`` (pixels weighted by ``sigma_px``)."""
        H, _ = self.information(x)
        return _inv_psd(H)

    def intrinsics_sensitivity(self, x: np.ndarray) -> np.ndarray:
        """(6, 9) d(camera pose: rotation vector rad, translation m) / d(:data:`INTRINSICS_NAMES`) at ``x``: how
        this solve's pose follows an error of the intrinsics (the mean of the other unknowns given them,
        ``-H_rr^-1 H_ri``), refined or not (held intrinsics still have pixel derivatives)."""
        ext, xe = self, x
        if not self.n_intr:
            ext = _Problem(self.cam, self.boards, self.points, self.cfg, _intrinsics_prior(self.cam, None),
                           self.sigma_px, self.T0, self.active, self.drop_prior)
            xe = np.concatenate([x[:6], np.zeros(9), x[6:]])
        H, _ = ext.information(xe)
        intr = np.arange(6, 15)
        rest = np.r_[np.arange(6), np.arange(15, H.shape[0])]
        try:
            S = -np.linalg.solve(H[np.ix_(rest, rest)], H[np.ix_(rest, intr)])[:6]
        except np.linalg.LinAlgError:
            S = -(np.linalg.pinv(H[np.ix_(rest, rest)], rcond=1e-12) @ H[np.ix_(rest, intr)])[:6]
        return np.asarray(_rvec_chart(_exp(x[:3]) @ self.T0.rotation) @ S)

    def covariance_with_candidate(self, x: np.ndarray, H: np.ndarray, view: BoardView) -> np.ndarray:
        """(6, 6) pose covariance (rvec chart) with one more placement ``view`` (tape prior) added."""
        ext = _Problem(self.cam, [*self.boards, view], self.points, self.cfg, self.intr_prior_cov, self.sigma_px,
                       self.T0, [*self.active, True])
        # The candidate's rows depend on the global parameters and its own 6; everything else is unchanged.
        n_glob = self.off_boards

        def fun(z: np.ndarray) -> np.ndarray:
            rvec, t, cam = ext.camera(np.concatenate([z[:n_glob], np.zeros(ext.n - n_glob)]))
            T_b = RigidTransform(_exp(z[n_glob:n_glob + 3]) @ view.T_room_from_board.rotation,
                                 view.T_room_from_board.translation_m + z[n_glob + 3:n_glob + 6])
            r = (_project(cam.K, cam.dist, rvec, t, T_b.apply(view.object_board_m)) - view.pixels_px).ravel()
            return np.concatenate([r / self.sigma_px, z[n_glob:n_glob + 6] / self.prior_sigma])

        z0 = np.concatenate([x[:n_glob], np.zeros(6)])
        Jc = _central_jacobian(fun, z0)
        F = H.shape[0]
        Hn = np.zeros((F + 6, F + 6))
        Hn[:F, :F] = H
        glob = np.r_[np.arange(n_glob), F + np.arange(6)]
        Hn[np.ix_(glob, glob)] += Jc.T @ Jc
        cov = _inv_psd(_without_intrinsics(Hn, self.n_intr))[:6, :6]
        R = _exp(x[:3]) @ self.T0.rotation
        return covariance_in_rvec_chart(R, cov)

    def placement_deviation(self, x: np.ndarray, i: int) -> tuple[float, float]:
        """-> (mm, deg) of placement ``i`` from its tape-measured pose at ``x``."""
        o = self.off_boards + 6 * i
        return 1000.0 * float(np.linalg.norm(x[o + 3:o + 6])), math.degrees(float(np.linalg.norm(x[o:o + 3])))

    def leave_one_out(self, x: np.ndarray, i: int) -> tuple[float, tuple[float, float]]:
        """Placement ``i``'s tape-measured pose against where the other sources and its image put it.

        -> (chi-square, 6 dof; (mm, deg) from its pose file to where the others put it).
        """
        loo = _Problem(self.cam, self.boards, self.points, self.cfg, self.intr_prior_cov, self.sigma_px, self.T0,
                       self.active, drop_prior=i)
        xl = loo.solve(x)
        cov = loo.covariance(xl)
        # Position of placement i's parameters among the free ones.
        mask = loo.free_mask()
        idx = np.cumsum(mask) - 1
        o = self.off_boards + 6 * i
        sel = idx[o:o + 6]
        d = xl[o:o + 6]
        S = cov[np.ix_(sel, sel)] + np.diag(self.prior_sigma**2)
        return float(d @ np.linalg.solve(S, d)), loo.placement_deviation(xl, i)

    def result(self, x: np.ndarray, chi2: dict[int, float], reasons: dict[int, str], warnings: list[str]
               ) -> JointResult:
        self.final_x = x
        rvec, t, cam = self.camera(x)
        R = _rodrigues(rvec)
        H, _ = self.information(x)
        intr_cov = _inv_psd(H)[6:15, 6:15].copy() if self.n_intr else None
        # The pose's covariance given the intrinsics (their own uncertainty is reported apart, and an error
        # budget adds it): f and the camera height trade off along the floor, which the marginal would mix in.
        cov_local = _inv_psd(_without_intrinsics(H, self.n_intr))[:6, :6]
        cov = covariance_in_rvec_chart(R, cov_local)
        res = self.image_residuals(x)
        sources: list[SourceReport] = []
        for i, v in enumerate(self.boards):
            if self.active[i]:
                dev = self.placement_deviation(x, i)
                sources.append(SourceReport(v.name, "placement", True, len(v.pixels_px), _rms(res[i]), dev[0],
                                            dev[1], chi2.get(i)))
            else:
                own = _own_pose_rms(cam, rvec, t, v)
                sources.append(SourceReport(v.name, "placement", False, len(v.pixels_px), own, None, None,
                                            chi2.get(i), reasons.get(i, "rejected")))
        for k, (p, shift) in enumerate(zip(self.points, self.point_shifts(x), strict=True)):
            r = res[len(self.boards) + k]
            sources.append(SourceReport(p.name, "points", True, len(p.pixels_px), _rms(r),
                                        1000.0 * float(np.sqrt(np.mean(np.sum(shift**2, axis=1))))))
        used = np.concatenate([r for r in res if len(r)]) if any(len(r) for r in res) else np.zeros((0, 2))
        norms = np.linalg.norm(used, axis=1)
        T = RigidTransform(R, t)
        return JointResult(T, cam, cov, self.sigma_px, _rms(used), float(norms.max()) if len(norms) else 0.0,
                           tuple(sources), intr_cov, tuple(warnings), self,
                           intrinsics_sensitivity=self.intrinsics_sensitivity(x))


def _all_on_one_height(boards: list[BoardView], points: list[PointsView], used: list[int]) -> bool:
    """Whether every used board placement and measured point lies within 5 cm of one height."""
    z = [float(boards[i].T_room_from_board.translation_m[2]) for i in used]
    z += [float(v) for p in points for v in p.points_room_m[:, 2]]
    return bool(z) and max(z) - min(z) < 0.05


def _reestimate_sigma(problem: _Problem, x: np.ndarray) -> tuple[_Problem, np.ndarray]:
    """Pixel noise from the residuals (degrees of freedom: corners less the pose each view fits), then re-solve."""
    n_views = sum(problem.active)
    all_res = problem.image_residuals(x)
    # The board corners' residuals tell the detection noise; measured points' also carry the tape's error.
    res = [r for r in (all_res[:len(problem.boards)] if n_views else all_res) if len(r)]
    n = sum(2 * len(r) for r in res)
    dof = n - 6 * n_views - problem.n_intr - (6 if not n_views else 0)
    ss = sum(float(np.sum(r**2)) for r in res)
    sigma = max(problem.cfg.min_pixel_sigma_px, math.sqrt(ss / max(dof, 1)))
    if not n_views:
        # Points alone: the whole residual is pixel noise plus the points' tape error; solve for the pixel part.
        tape = float(np.mean((problem.point_px_per_m * problem.cfg.points_sigma_m) ** 2))
        sigma = max(problem.cfg.min_pixel_sigma_px, math.sqrt(max(ss / max(dof, 1) - tape, 0.0)))
    if abs(sigma - problem.sigma_px) < 0.05 * problem.sigma_px:
        return problem, x
    p = problem.with_sigma(sigma)
    return p, p.solve(x)


def _initial_pixel_sigma(cam: CameraIntrinsics, boards: list[BoardView], points: list[PointsView],
                         cfg: JointConfig) -> float:
    """Pooled single-view PnP residuals -> a first pixel noise estimate."""
    ss, dof = 0.0, 0
    for obj, px in [(v.object_board_m, v.pixels_px) for v in boards] + [(p.points_room_m, p.pixels_px)
                                                                        for p in points]:
        if len(px) < 4:
            continue
        try:
            T = _pnp(cam, obj, px)
        except JointRoomError:
            continue
        r = cam.project(T.apply(obj)) - px
        ss += float(np.sum(r**2))
        dof += 2 * len(px) - 6
    return max(cfg.min_pixel_sigma_px, math.sqrt(ss / dof)) if dof > 0 else 0.3


def _initial_pose(cam: CameraIntrinsics, boards: list[BoardView], points: list[PointsView]) -> RigidTransform:
    """T_room_from_cam from PnP on the source with the most points."""
    cands = [(len(v.pixels_px), "board", i) for i, v in enumerate(boards)]
    cands += [(len(p.pixels_px), "points", i) for i, p in enumerate(points)]
    for _, kind, i in sorted(cands, reverse=True):
        try:
            if kind == "board":
                v = boards[i]
                T_cam_from_board = _pnp(cam, v.object_board_m, v.pixels_px)
                return v.T_room_from_board.compose(T_cam_from_board.inverse())
            p = points[i]
            return _pnp(cam, p.points_room_m, p.pixels_px).inverse()
        except JointRoomError:
            continue
    raise JointRoomError("no source has 4 or more points from which a first pose can be found")


def _pnp(cam: CameraIntrinsics, obj_m: np.ndarray, px: np.ndarray) -> RigidTransform:
    """(N, 3), (N, 2) -> T_cam_from_object: IPPE when planar in z (both solutions refined, best kept), else SQPnP."""
    obj = np.ascontiguousarray(obj_m, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(px, dtype=np.float64).reshape(-1, 1, 2)
    planar = bool(np.all(np.abs(obj[:, 0, 2] - obj[0, 0, 2]) < 1e-9)) and abs(float(obj[0, 0, 2])) < 1e-9
    flags = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, cam.K, cam.dist, flags=flags)
    except cv2.error as exc:
        raise JointRoomError(f"PnP failed ({exc.err})") from None
    best: tuple[float, RigidTransform] | None = None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for r, t in zip(rvecs[:n], tvecs[:n], strict=True):
        r, t = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, r.copy(), t.copy(), crit)
        T = RigidTransform(_rodrigues(r.ravel()), t.ravel())
        if np.any(T.apply(obj.reshape(-1, 3))[:, 2] <= 0):
            continue
        e = float(np.sum((cam.project(T.apply(obj.reshape(-1, 3))) - px) ** 2))
        if best is None or e < best[0]:
            best = (e, T)
    if best is None:
        raise JointRoomError("PnP found no pose with the points in front of the camera")
    return best[1]


def _intrinsics_prior(cam: CameraIntrinsics, cov: np.ndarray | None) -> np.ndarray:
    if cov is not None:
        C = np.asarray(cov, dtype=np.float64)
        if C.shape != (9, 9):
            raise ValueError(f"intrinsics_covariance must have shape (9, 9), got {C.shape}")
        # A covariance of exactly zero somewhere (a fixed parameter) would make the prior infinitely stiff.
        return C + np.diag(np.maximum(np.diag(C) * 1e-6, 1e-16))
    p = intrinsics_vector(cam)
    s = np.array([DEFAULT_INTRINSICS_SIGMA[n] * (abs(p[k]) if n in ("fx", "fy") else 1.0)
                  for k, n in enumerate(INTRINSICS_NAMES)])
    return np.diag(s**2)


def _own_pose_rms(cam: CameraIntrinsics, rvec: np.ndarray, t: np.ndarray, v: BoardView) -> float:
    """A rejected view's reprojection RMS through its own best board pose relative to the solved camera."""
    try:
        T_cam_from_board = _pnp(cam, v.object_board_m, v.pixels_px)
    except JointRoomError:
        return float("nan")
    return _rms(cam.project(T_cam_from_board.apply(v.object_board_m)) - v.pixels_px)


def _check_view(name: str, obj: np.ndarray, px: np.ndarray) -> None:
    o, p = np.asarray(obj), np.asarray(px)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"{name}: points must have shape (N, 3), got {o.shape}")
    if p.shape != (len(o), 2):
        raise ValueError(f"{name}: pixels must have shape ({len(o)}, 2), got {p.shape}")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(p))):
        raise ValueError(f"{name}: points and pixels must be finite")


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


__all__ = [
    "DEFAULT_INTRINSICS_SIGMA",
    "INTRINSICS_NAMES",
    "BoardView",
    "JointConfig",
    "JointResult",
    "JointRoomError",
    "PlacementSuggestion",
    "PointsView",
    "SourceReport",
    "covariance_in_rvec_chart",
    "head_height_error_mm",
    "intrinsics_vector",
    "pose_error",
    "pose_from_vector",
    "pose_vector",
    "predict_room_position_std_mm",
    "project_points",
    "room_position_covariance_xy",
    "room_position_jacobian",
    "solve_room_joint",
    "suggest_next_placement",
    "with_intrinsics",
]
