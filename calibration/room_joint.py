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

This module is the solve (:func:`solve_room_joint`, the outlier tests); its parts live apart, their public names
re-exported here: the inputs, settings and result (:mod:`calibration.room_joint_types`), the bundle's
parameters, residuals and covariance (:mod:`calibration.room_joint_bundle`), the geometry
(:mod:`calibration.room_joint_geometry`), the covariance's propagation to room positions
(:mod:`calibration.room_joint_covariance`) and the next-placement suggestion (:mod:`calibration.room_joint_suggest`).

Frames and conventions as in :mod:`calibration.room_pose` (``T_a_from_b``: ``p_a = R p_b + t``).
"""
from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform
from calibration.room_joint_bundle import (
    _all_on_one_height,
    _check_view,
    _initial_pixel_sigma,
    _initial_pose,
    _intrinsics_prior,
    _Problem,
    _reestimate_sigma,
)
from calibration.room_joint_covariance import (
    head_height_error_mm,
    predict_room_position_std_mm,
    room_position_covariance_xy,
    room_position_jacobian,
)
from calibration.room_joint_geometry import (
    INTRINSICS_NAMES,
    covariance_in_rvec_chart,
    intrinsics_vector,
    pose_error,
    pose_from_vector,
    pose_vector,
    project_points,
    with_intrinsics,
)
from calibration.room_joint_suggest import PlacementSuggestion, suggest_next_placement
from calibration.room_joint_types import (
    DEFAULT_INTRINSICS_SIGMA,
    MIN_PLACEMENTS_TO_REJECT,
    BoardView,
    JointConfig,
    JointResult,
    JointRoomError,
    PointsView,
    SourceReport,
)

log = logging.getLogger(__name__)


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
