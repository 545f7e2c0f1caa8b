"""calibration.room_joint: the joint room calibration over several tape-measured placements (synthetic projections)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.boards import square_board
from calibration.camera import CameraIntrinsics
from calibration.detect import board_object_points
from calibration.room import RigidTransform, rotation_from_rpy
from calibration.room_joint import (
    BoardView,
    PointsView,
    covariance_in_rvec_chart,
    head_height_error_mm,
    predict_room_position_std_mm,
    project_points,
    solve_room_joint,
    suggest_next_placement,
)

CAM = CameraIntrinsics(800, 600, np.array([[560.0, 0, 399.5], [0, 560.0, 299.5], [0, 0, 1]]),
                       np.array([-0.1, 0.02, 0.0, 0.0, 0.0]))
T_TRUE = RigidTransform(rotation_from_rpy(math.pi + 0.03, -0.02, 0.1), np.array([1.5, 1.2, 2.9]))
BOARD = square_board("DICT_4X4_50", 0.15, 0.4, first_id=10)
OBJ = board_object_points(BOARD, BOARD.ids).reshape(-1, 3)
HEADS = np.array([[x, y, 1.7] for x in np.linspace(0.4, 2.6, 6) for y in np.linspace(0.4, 2.1, 5)])
PLACES = [(0.6, 0.5), (1.5, 0.5), (2.4, 0.5), (0.6, 1.8), (1.5, 1.8), (2.4, 1.8)]


def view(rng: np.random.Generator, name: str, x: float, y: float, *, off_m: float = 0.0) -> BoardView:
    """The board at (x, y), seen with 0.1 px noise; its pose tape-measured (2 mm, 0.3 deg) and ``off_m`` off in x."""
    yaw = float(rng.uniform(-0.4, 0.4))
    T = RigidTransform(rotation_from_rpy(0, 0, yaw), np.array([x, y, 0.0]))
    px = project_points(CAM, T_TRUE, T.apply(OBJ)) + rng.normal(0.0, 0.1, (len(OBJ), 2))
    measured = RigidTransform(rotation_from_rpy(0, 0, yaw + math.radians(rng.normal(0.0, 0.3))),
                              np.array([x + rng.normal(0.0, 0.002) + off_m, y + rng.normal(0.0, 0.002), 0.0]))
    return BoardView(name, OBJ, px, measured)


def head_rms_mm(T: RigidTransform) -> float:
    return float(np.sqrt(np.mean(head_height_error_mm(CAM, T_TRUE, CAM, T, HEADS) ** 2)))


def test_joint_beats_every_single_placement(rng: np.random.Generator) -> None:
    views = [view(rng, f"p{i}", x, y) for i, (x, y) in enumerate(PLACES)]
    singles = [head_rms_mm(solve_room_joint(CAM, [v]).T_room_from_cam) for v in views]
    joint = solve_room_joint(CAM, views)
    assert joint.rejected == ()
    assert head_rms_mm(joint.T_room_from_cam) < min(singles), (head_rms_mm(joint.T_room_from_cam), singles)
    # The covariance is the agreed 6x6 layout, symmetric and positive definite, and the predicted head-height
    # error shrinks with the number of placements.
    C = joint.covariance
    assert C.shape == (6, 6) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    pred_joint = predict_room_position_std_mm(C, CAM, joint.T_room_from_cam, HEADS)
    single = solve_room_joint(CAM, views[:1])
    pred_single = predict_room_position_std_mm(single.covariance, CAM, single.T_room_from_cam, HEADS)
    assert np.all(pred_joint < pred_single)
    assert [s.name for s in joint.sources] == [v.name for v in views]
    assert all(s.used and s.rms_px < 0.3 and s.deviation_mm is not None for s in joint.sources)


def test_wrong_placement_is_rejected_and_named(rng: np.random.Generator) -> None:
    views = [view(rng, f"p{i}", x, y, off_m=0.05 if i == 2 else 0.0) for i, (x, y) in enumerate(PLACES[:5])]
    result = solve_room_joint(CAM, views)
    assert result.rejected == ("p2",)
    bad = result.sources[2]
    assert not bad.used and "disagrees" in bad.reason and bad.chi2 is not None and bad.chi2 > 22.4
    assert all(s.used for k, s in enumerate(result.sources) if k != 2)
    good = solve_room_joint(CAM, views[:2] + views[3:])
    assert head_rms_mm(result.T_room_from_cam) == pytest.approx(head_rms_mm(good.T_room_from_cam), abs=0.3)
    # The suggestion: a candidate in view, lowering the predicted error.
    cands = np.array([[x, y, 0.0] for x in (0.5, 1.5, 2.5) for y in (0.5, 2.0)])
    sug = suggest_next_placement(result, OBJ, cands, HEADS)
    assert sug is not None and sug.rms_mm < sug.rms_now_mm


def test_measured_points_join_the_bundle(rng: np.random.Generator) -> None:
    pts = np.array([[x, y, 0.0] for x in (0.3, 1.5, 2.7) for y in (0.3, 1.2, 2.1)])
    px = project_points(CAM, T_TRUE, pts) + rng.normal(0.0, 0.1, (len(pts), 2))
    noisy = pts + np.column_stack([rng.normal(0.0, 0.002, (len(pts), 2)), np.zeros(len(pts))])
    points = PointsView("floor.csv", noisy, px)
    views = [view(rng, f"p{i}", x, y) for i, (x, y) in enumerate(PLACES[:2])]
    result = solve_room_joint(CAM, views, [points])
    assert [s.kind for s in result.sources] == ["placement", "placement", "points"]
    assert result.sources[2].points == 9 and result.sources[2].rms_px < 1.0
    # Over 8 draws: 2 placements alone 4.8 mm RMS at head height, the 9 points alone 4.6, both 2.6.
    assert head_rms_mm(result.T_room_from_cam) < 6.0


def test_predicted_std_of_a_camera_shift_is_that_shift() -> None:
    cov = np.zeros((6, 6))
    cov[3, 3] = cov[4, 4] = (0.002) ** 2 / 2  # 2 mm horizontally in all
    std = predict_room_position_std_mm(cov, CAM, T_TRUE, HEADS)
    assert std.shape == (len(HEADS),) and np.allclose(std, 2.0, atol=1e-3)
    # Rotation: the local chart and the rotation vector's agree to first order on translation-only blocks.
    C = covariance_in_rvec_chart(T_TRUE.rotation, cov)
    assert np.allclose(C[3:, 3:], cov[3:, 3:])


def test_intrinsics_sensitivity_is_how_the_solve_follows_the_intrinsics(rng: np.random.Generator) -> None:
    # The pose written with room.yaml's camera_to_room_intrinsics_sensitivity must be where the bundle lands when
    # solved again with slightly other intrinsics (the error budget moves the room pose by it).
    from calibration.room_joint import intrinsics_vector, pose_vector, with_intrinsics

    views = [view(rng, f"p{i}", x, y) for i, (x, y) in enumerate(PLACES[:3])]
    base = solve_room_joint(CAM, views)
    S = base.intrinsics_sensitivity
    assert S is not None and S.shape == (6, 9)
    for k, step in ((0, 0.5), (2, 0.5)):  # fx +0.5 px, cx +0.5 px
        p = intrinsics_vector(CAM)
        p[k] += step
        moved = solve_room_joint(with_intrinsics(CAM, p), views, T_initial=base.T_room_from_cam)
        d = pose_vector(moved.T_room_from_cam) - pose_vector(base.T_room_from_cam)
        assert np.linalg.norm(d - S[:, k] * step) < 0.03 * np.linalg.norm(S[:, k] * step), (d, S[:, k] * step)
