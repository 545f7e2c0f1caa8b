"""Camera pose in the room from a floor board or measured floor points (calibration.room_pose).

Real OpenCV on the committed example floor-board image (simulated, with its true pose in truth/room.yaml)
and on synthetic projections through CameraIntrinsics.project.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.boards import MarkerBoard, load_board
from calibration.camera import CameraIntrinsics, load_camera_info
from calibration.detect import DetectorConfig, MarkerDetections, MarkerDetector
from calibration.room import RigidTransform, load_room, load_transform, rotation_angle_deg, rotation_from_rpy
from calibration.room_pose import (
    AmbiguousPoseError,
    RoomPoseError,
    RoomPoseResult,
    camera_tilt_deg,
    pixels_to_floor,
    pose_from_board,
    pose_from_floor_points,
    project_room_points,
)

ROOM_SIZE = (3.0, 2.5)


@dataclass(frozen=True)
class Example:
    cam: CameraIntrinsics
    board: MarkerBoard
    image: np.ndarray
    T_room_from_board: RigidTransform
    T_room_from_cam_true: RigidTransform


@pytest.fixture(scope="module")
def example(example_session: Path) -> Example:
    cal = example_session / "calibration"
    image = cv2.imread(str(cal / "floor_board.png"))
    assert image is not None
    return Example(load_camera_info(cal / "ceiling_camera_info.yaml"), load_board(cal / "floor_board.yaml"), image,
                   load_transform(cal / "floor_board_pose.yaml", "board_to_room"),
                   load_room(example_session / "truth" / "room.yaml").T_room_from_cam)


def pose_errors(T_est: RigidTransform, T_true: RigidTransform) -> tuple[float, float]:
    """-> (camera position error mm, orientation error deg)."""
    err_mm = 1000.0 * float(np.linalg.norm(T_est.translation_m - T_true.translation_m))
    return err_mm, rotation_angle_deg(T_est.rotation, T_true.rotation)


def floor_grid_m(room_size_m: tuple[float, float], step_m: float = 0.5) -> np.ndarray:
    """-> (N, 3) floor points every step over the room, z = 0."""
    xs = np.arange(0.0, room_size_m[0] + 1e-9, step_m)
    ys = np.arange(0.0, room_size_m[1] + 1e-9, step_m)
    g = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    return np.column_stack([g, np.zeros(len(g))])


# ---------------------------------------------------------------------------------------------
# The committed example image


def test_example_board_with_shared_detector(example: Example) -> None:
    # Measured with the shared detector (edge-refined corners): 9.0 mm, 0.17 deg, 0.046 px RMS
    # (0.071 max); 0.021 px and 0.20 mm at the room centre; 0.39 px at worst over the floor (0.5 m grid).
    # The camera's position along its axis is what one 0.45 m board 2.9 m away pins down least.
    detections = MarkerDetector(example.board).detect(example.image)
    assert detections.ids.tolist() == [10, 11, 12, 13]
    result = pose_from_board(example.cam, example.board, detections, example.T_room_from_board,
                             room_size_m=ROOM_SIZE)
    err_mm, err_deg = pose_errors(result.T_room_from_cam, example.T_room_from_cam_true)
    assert err_mm < 13.0 and err_deg < 0.25, (err_mm, err_deg)
    assert result.residual_rms_px < 0.1 and result.residual_max_px < 0.15
    assert result.points_used == 16 and result.markers_used == 4
    assert result.warnings == ()
    assert np.isinf(result.ambiguity_ratio)  # the two IPPE poses converge to one: nothing to choose

    # Near the board the floor mapping is right even so.
    centre_m = np.array([[1.5, 1.25, 0.0]])
    px_true = project_room_points(example.cam, example.T_room_from_cam_true, centre_m)
    px_est = project_room_points(example.cam, result.T_room_from_cam, centre_m)
    assert np.linalg.norm(px_true - px_est) < 0.1
    back_m = pixels_to_floor(example.cam, result.T_room_from_cam, px_true)
    assert 1000.0 * np.linalg.norm(back_m - centre_m) < 1.0
    grid_m = floor_grid_m(ROOM_SIZE)
    diff_px = (project_room_points(example.cam, result.T_room_from_cam, grid_m)
               - project_room_points(example.cam, example.T_room_from_cam_true, grid_m))
    assert np.nanmax(np.linalg.norm(diff_px, axis=1)) < 0.6


def test_example_board_with_opencv_subpixel_corners_only(example: Example) -> None:
    # Without edge refinement (OpenCV's cornerSubPix, window 0.75 module): 11.9 mm, 0.256 deg, 0.241 px
    # RMS (0.333 max); 0.012 px and 0.12 mm at the room centre; 0.60 px at worst over the floor.
    detections = MarkerDetector(example.board, DetectorConfig(edge_refine=False)).detect(example.image)
    result = pose_from_board(example.cam, example.board, detections, example.T_room_from_board,
                             room_size_m=ROOM_SIZE)
    err_mm, err_deg = pose_errors(result.T_room_from_cam, example.T_room_from_cam_true)
    assert err_mm < 20.0 and err_deg < 0.4, (err_mm, err_deg)
    assert result.residual_rms_px < 0.35 and not result.residual_rms_px < 0.1  # edges do better (above)
    centre_m = np.array([[1.5, 1.25, 0.0]])
    px_true = project_room_points(example.cam, example.T_room_from_cam_true, centre_m)
    assert np.linalg.norm(px_true - project_room_points(example.cam, result.T_room_from_cam, centre_m)) < 0.1
    assert 1000.0 * np.linalg.norm(pixels_to_floor(example.cam, result.T_room_from_cam, px_true) - centre_m) < 1.0
    grid_m = floor_grid_m(ROOM_SIZE)
    diff_px = (project_room_points(example.cam, result.T_room_from_cam, grid_m)
               - project_room_points(example.cam, example.T_room_from_cam_true, grid_m))
    assert np.nanmax(np.linalg.norm(diff_px, axis=1)) < 1.0


def test_single_marker_of_the_example_is_ambiguous(example: Example) -> None:
    # One 15 px marker seen almost squarely from 2.9 m: a second pose ~2 m and ~40 deg away explains
    # its 4 corners as well (measured ratio 1.13).
    one = MarkerBoard(example.board.dictionary, example.board.marker_length_m, example.board.ids[:1],
                      example.board.centers_m[:1])
    detections = MarkerDetector(one).detect(example.image)
    assert len(detections) == 1
    with pytest.raises(AmbiguousPoseError, match="ambiguous"):
        pose_from_board(example.cam, one, detections, example.T_room_from_board)


def test_board_with_nothing_detected_is_refused(example: Example) -> None:
    with pytest.raises(RoomPoseError, match="no marker"):
        pose_from_board(example.cam, example.board, MarkerDetections.empty(), example.T_room_from_board)


# ---------------------------------------------------------------------------------------------
# Synthetic round trips


@pytest.fixture(scope="module")
def cam(example_session: Path) -> CameraIntrinsics:
    return load_camera_info(example_session / "calibration" / "ceiling_camera_info.yaml")


T_TRUE = RigidTransform(rotation_from_rpy(np.pi + np.radians(8.0), np.radians(-5.0), np.radians(40.0)),
                        np.array([1.2, 1.4, 2.7]))


def floor_points(cam: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """-> (25, 2) room x, y and their (25, 2) true pixels through T_TRUE (distortion included)."""
    g = np.stack(np.meshgrid(np.linspace(0.3, 2.7, 5), np.linspace(0.3, 2.2, 5)), axis=-1).reshape(-1, 2)
    pts_cam = T_TRUE.inverse().apply(np.column_stack([g, np.zeros(len(g))]))
    return g, cam.project(pts_cam)


def test_floor_points_round_trip_exact(cam: CameraIntrinsics) -> None:
    xy_m, px = floor_points(cam)
    for points in (xy_m, np.column_stack([xy_m, np.zeros(len(xy_m))])):
        result = pose_from_floor_points(cam, points, px, room_size_m=ROOM_SIZE)
        err_mm, err_deg = pose_errors(result.T_room_from_cam, T_TRUE)
        assert err_mm < 1e-6 and err_deg < 1e-6
        assert result.residual_rms_px < 1e-6 and result.markers_used == 0 and result.points_used == 25
        assert result.warnings == ()
    assert abs(result.height_m - 2.7) < 1e-9
    assert abs(result.tilt_deg - camera_tilt_deg(T_TRUE)) < 1e-6


def test_floor_points_round_trip_with_noise(cam: CameraIntrinsics, rng: np.random.Generator) -> None:
    # 0.3 px noise on 25 points spread over the image: over 50 draws the error reached 18 mm and 0.34 deg.
    xy_m, px = floor_points(cam)
    noisy_px = px + rng.normal(0.0, 0.3, px.shape)
    result = pose_from_floor_points(cam, xy_m, noisy_px, room_size_m=ROOM_SIZE)
    err_mm, err_deg = pose_errors(result.T_room_from_cam, T_TRUE)
    assert err_mm < 30.0 and err_deg < 0.6, (err_mm, err_deg)
    assert 0.2 < result.residual_rms_px < 0.6
    assert result.residuals_px.shape == (25, 2)


def test_points_off_the_floor_use_the_general_solver(cam: CameraIntrinsics) -> None:
    xy_m, _ = floor_points(cam)
    pts_m = np.column_stack([xy_m, np.tile([0.0, 0.4, 0.9, 1.3, 0.2], 5)])
    px = cam.project(T_TRUE.inverse().apply(pts_m))
    result = pose_from_floor_points(cam, pts_m, px)
    err_mm, err_deg = pose_errors(result.T_room_from_cam, T_TRUE)
    assert err_mm < 1e-3 and err_deg < 1e-4


def test_small_oblique_square_is_ambiguous(cam: CameraIntrinsics, rng: np.random.Generator) -> None:
    # A 15 cm square seen 30 deg off straight down from ~3 m, 0.3 px noise: IPPE's two poses stay apart
    # after refinement and fit equally well.
    T = RigidTransform(rotation_from_rpy(np.pi + np.radians(30.0), 0.0, 0.3), np.array([1.5, 1.25, 2.9]))
    centre_m = pixels_to_floor(cam, T, np.array([[399.5, 299.5]]))[0]
    square_m = centre_m + np.array([[-0.075, 0.075, 0], [0.075, 0.075, 0], [0.075, -0.075, 0], [-0.075, -0.075, 0]])
    px = project_room_points(cam, T, square_m) + rng.normal(0.0, 0.3, (4, 2))
    with pytest.raises(AmbiguousPoseError, match="ambiguous"):
        pose_from_floor_points(cam, square_m, px)


def test_too_few_or_degenerate_points_are_refused(cam: CameraIntrinsics) -> None:
    xy_m, px = floor_points(cam)
    with pytest.raises(RoomPoseError, match="at least 4"):
        pose_from_floor_points(cam, xy_m[:3], px[:3])
    line = [0, 1, 2, 3, 4]  # one row of the grid: collinear
    with pytest.raises(RoomPoseError, match="one line"):
        pose_from_floor_points(cam, xy_m[line], px[line])
    with pytest.raises(RoomPoseError, match="same room points"):
        pose_from_floor_points(cam, np.vstack([xy_m[:4], xy_m[:1]]), np.vstack([px[:4], px[:1] + 20]))


def test_bad_shapes_name_the_argument(cam: CameraIntrinsics) -> None:
    xy_m, px = floor_points(cam)
    with pytest.raises(ValueError, match="points_room_m"):
        pose_from_floor_points(cam, xy_m[:, :1], px)
    with pytest.raises(ValueError, match="points_px"):
        pose_from_floor_points(cam, xy_m, px[:-1])


def test_sanity_warnings(cam: CameraIntrinsics) -> None:
    xy_m, px = floor_points(cam)
    # x and y swapped: a mirrored floor, only explained by a camera under it.
    mirrored = pose_from_floor_points(cam, xy_m[:, ::-1], px)
    assert any("below the floor" in w for w in mirrored.warnings)
    # A room too small for where the camera is.
    outside = pose_from_floor_points(cam, xy_m, px, room_size_m=(0.5, 0.5))
    assert any("outside the 0.5 x 0.5 m room" in w for w in outside.warnings)


def test_result_is_frozen(cam: CameraIntrinsics) -> None:
    xy_m, px = floor_points(cam)
    result = pose_from_floor_points(cam, xy_m, px)
    assert isinstance(result, RoomPoseResult)
    with pytest.raises(AttributeError):
        result.residual_rms_px = 0.0  # type: ignore[misc]


def test_missing_markers_are_warned(example: Example) -> None:
    board = example.board
    bigger = MarkerBoard(board.dictionary, board.marker_length_m, np.append(board.ids, 14),
                         np.vstack([board.centers_m, [[0.8, 0.8]]]))
    detections = MarkerDetector(bigger).detect(example.image)
    result = pose_from_board(example.cam, bigger, detections, example.T_room_from_board)
    assert result.markers_used == 4
    assert any("[14]" in w and "4 of 5" in w for w in result.warnings)
