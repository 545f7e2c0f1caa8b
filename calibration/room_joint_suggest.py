"""Where one more floor-board placement would help the joint room calibration most.

Each candidate placement (x, y, yaw on the floor) adds the board's corners as the camera would see them there
(with the solution's pixel noise) and its own placement unknowns with the tape prior to the solved bundle's
information matrix; the candidate that lowers the predicted head-height error over the walking area most wins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.room import RigidTransform
from calibration.room_joint_covariance import predict_room_position_std_mm
from calibration.room_joint_geometry import _rz, project_points
from calibration.room_joint_types import BoardView, JointResult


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
