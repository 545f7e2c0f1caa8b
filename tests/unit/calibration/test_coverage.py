"""calibration.coverage and the detector's size limit: the room-to-pixel projection, the walking area in view,
the head board's marker size against the smallest marker the real detector finds."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.boards import aruco_dictionary, square_board
from calibration.camera import CameraIntrinsics, radial_fold
from calibration.coverage import board_in_view, marker_side_px, walking_area_coverage
from calibration.detect import MIN_MODULE_PX, DetectorConfig, MarkerDetector, min_marker_side_px
from calibration.room import RigidTransform, rotation_from_rpy
from calibration.room_pose import project_room_points

BOARD = square_board("DICT_4X4_50", 0.10, 0.20)
LOOK_DOWN = np.diag([1.0, -1.0, -1.0])  # camera x along room x, image y along room -y, optical axis down


def camera(f_px: float, size: tuple[int, int] = (640, 480), dist: tuple[float, ...] = (0.0,) * 5) -> CameraIntrinsics:
    w, h = size
    K = np.array([[f_px, 0.0, w / 2 - 0.5], [0.0, f_px, h / 2 - 0.5], [0.0, 0.0, 1.0]])
    return CameraIntrinsics(w, h, K, np.array(dist), "ceiling")


def over(x_m: float, y_m: float, height_m: float = 2.9) -> RigidTransform:
    return RigidTransform(LOOK_DOWN, np.array([x_m, y_m, height_m]))


def test_projection_round_trip_matches_cv2(rng: np.random.Generator) -> None:
    cam = camera(420.0, dist=(-0.12, 0.015, 0.0008, -0.0006, 0.0))
    T_room_from_cam = RigidTransform(LOOK_DOWN @ rotation_from_rpy(0.05, -0.03, 0.4), np.array([2.1, 1.4, 2.8]))
    pts = np.column_stack([rng.uniform(1.0, 3.0, 50), rng.uniform(0.5, 2.5, 50), rng.uniform(0.0, 1.9, 50)])
    T_cam_from_room = T_room_from_cam.inverse()
    rvec, _ = cv2.Rodrigues(T_cam_from_room.rotation)
    expected, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, T_cam_from_room.translation_m, cam.K, cam.dist)
    np.testing.assert_allclose(project_room_points(cam, T_room_from_cam, pts), expected.reshape(-1, 2), atol=1e-9)
    # ...and back: each pixel's ray meets its point's height at the point.
    from calibration.room_pose import pixels_to_floor
    px = project_room_points(cam, T_room_from_cam, pts[:5])
    for p, q in zip(pts[:5], px, strict=True):
        np.testing.assert_allclose(pixels_to_floor(cam, T_room_from_cam, q[None], p[2])[0], p, atol=1e-6)


def test_points_the_lens_model_folds_back_are_not_seen() -> None:
    cam = camera(300.0, dist=(-0.3, 0.0, 0.0, 0.0, 0.0))
    r_fold = radial_fold(cam.dist)[0]
    T = over(0.0, 0.0, 2.0)
    far = np.array([[1.2 * r_fold * 2.0, 0.0, 0.0]])  # beyond the fold: its pixel would land back in the image
    near = np.array([[0.5 * r_fold * 2.0, 0.0, 0.0]])
    behind = np.array([[0.0, 0.0, 3.0]])
    assert np.isnan(project_room_points(cam, T, far)).all() and np.isnan(project_room_points(cam, T, behind)).all()
    assert np.isfinite(project_room_points(cam, T, near)).all()


def test_a_room_fully_in_view_and_half_out() -> None:
    cam = camera(200.0)  # at head height, 1.2 m below it, it sees 3.84 x 2.88 m
    area = (0.4, 0.4, 3.6, 2.6)
    centred = walking_area_coverage(cam, over(2.0, 1.5), area, 1.7, BOARD)
    assert centred.fully_in_view and centred.sides_out == {} and centred.in_view_area_m == area
    assert centred.problems() == []

    # Over the x1 wall: the x0 half of the area leaves the image.
    shifted = walking_area_coverage(cam, over(3.6, 1.5), area, 1.7, BOARD)
    assert 0.3 < 1.0 - shifted.fraction_in_view < 0.7
    assert shifted.sides_out.get("x0") == 1.0 and "x1" not in shifted.sides_out
    (message,) = shifted.problems()
    assert "is outside the ceiling camera's view" in message and "the x0 side (x = 0.4 m) 100% out" in message
    assert "raise the camera, use a wider lens, or make walking_area_m smaller" in message
    suggested = shifted.in_view_area_m
    assert suggested is not None and suggested[0] > 1.5 and suggested[2] == 3.6
    assert walking_area_coverage(cam, over(3.6, 1.5), suggested, 1.7, BOARD).fully_in_view
    # A higher head sees less of the area.
    assert walking_area_coverage(cam, over(3.6, 1.5), area, 2.0, BOARD).fraction_in_view < shifted.fraction_in_view


def test_the_whole_board_must_be_in_view() -> None:
    cam = camera(300.0)
    T = over(2.0, 1.5)
    # The image's edge at head height 1.7 m (1.2 m below the camera): x = 2 + 319.5 / 300 * 1.2 m.
    edge_x = 2.0 + 320.0 / 300.0 * 1.2
    heads = np.array([[edge_x - 0.30, 1.5, 1.7], [edge_x - 0.10, 1.5, 1.7]])
    assert board_in_view(cam, T, heads, 0.2).tolist() == [True, False]


def test_marker_size_at_the_centre_and_a_far_corner_against_the_threshold() -> None:
    T = over(2.0, 1.5)
    centre = np.array([[2.0, 1.5, 1.7]])
    # A pinhole looking straight down sees the horizontal board at one scale: f * L / distance.
    assert marker_side_px(camera(300.0), T, centre, 0.1)[0] == pytest.approx(300.0 * 0.1 / 1.2, rel=1e-4)
    # Barrel distortion shrinks the markers towards the corners.
    barrel = camera(300.0, dist=(-0.2, 0.03, 0.0, 0.0, 0.0))
    corner = np.array([[3.4, 2.5, 1.7]])
    assert marker_side_px(barrel, T, corner, 0.1)[0] < 0.8 * marker_side_px(barrel, T, centre, 0.1)[0]

    area = (1.2, 0.9, 2.8, 2.1)
    limit = min_marker_side_px(DetectorConfig(), (640, 480), BOARD.dictionary).side_px
    assert limit == pytest.approx(15.0)
    # 20 px at the centre, under 15 px at the far corners: warned about, with the worst point at a corner.
    small = walking_area_coverage(camera(240.0, dist=(-0.25, 0.03, 0.0, 0.0, 0.0)), T, area, 1.7, BOARD)
    assert small.fully_in_view and not small.markers_large_enough
    assert small.marker_side_px is not None and small.marker_side_px < limit
    assert small.worst_point_m is not None
    assert abs(small.worst_point_m[0] - 2.0) > 0.6 and abs(small.worst_point_m[1] - 1.5) > 0.45
    (message,) = small.problems()
    assert f"are {small.marker_side_px:.1f} px" in message and "smaller than the 15.0 px" in message
    assert "minMarkerPerimeterRate 0.02 x 640 px / 4 = 3.2 px" in message and "640x480" in message
    assert 0.0 < small.fraction_measurable < 1.0
    # A longer lens with the same image: large enough everywhere.
    fine = walking_area_coverage(camera(300.0), T, area, 1.7, BOARD)
    assert fine.markers_large_enough and fine.problems() == []


def test_the_size_limit_comes_from_the_detector_settings() -> None:
    limit = min_marker_side_px(DetectorConfig(), (640, 480), "DICT_4X4_50")
    assert limit.modules == 6 and limit.module_side_px == pytest.approx(6 * MIN_MODULE_PX)
    assert limit.perimeter_side_px == pytest.approx(0.02 * 640 / 4)
    six = min_marker_side_px(DetectorConfig(), (640, 480), "DICT_6X6_50")
    assert six.side_px == pytest.approx(8 * MIN_MODULE_PX)
    # In a large image the perimeter rule binds.
    big = min_marker_side_px(DetectorConfig(min_perimeter_rate=0.03), (4000, 3000), "DICT_4X4_50")
    assert big.side_px == pytest.approx(0.03 * 4000 / 4) == big.perimeter_side_px


def _rendered_marker(side_px: float, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
    """A 640x480 grey image with the board's marker 0, ``side_px`` across, turned ``angle_deg``: area-sampled,
    a 0.6 px blur and 1.5 grey levels of noise (a sharp ceiling camera)."""
    marker = cv2.aruco.generateImageMarker(aruco_dictionary(BOARD.dictionary), int(BOARD.ids[0]), 600)
    flat = np.full((1200, 1200), 255, np.uint8)
    flat[300:900, 300:900] = marker
    turned = cv2.warpAffine(flat, cv2.getRotationMatrix2D((600, 600), angle_deg, 1.0), (1200, 1200),
                            flags=cv2.INTER_LINEAR, borderValue=255)
    n = round(2 * side_px)
    small = cv2.resize(turned.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    canvas = np.full((480, 640), 140.0, np.float32)
    canvas[240 - n // 2:240 - n // 2 + n, 320 - n // 2:320 - n // 2 + n] = 20.0 + 0.8 * small
    noisy = cv2.GaussianBlur(canvas, (0, 0), 0.6) + rng.normal(0.0, 1.5, canvas.shape)
    return np.asarray(np.clip(noisy, 0, 255).astype(np.uint8))


def test_the_limit_is_where_the_real_detector_stops(rng: np.random.Generator) -> None:
    limit = min_marker_side_px(DetectorConfig(), (640, 480), BOARD.dictionary).side_px
    detector = MarkerDetector(BOARD, DetectorConfig())
    angles = np.arange(0.0, 90.0, 5.0)

    def found(side_px: float) -> float:
        return float(np.mean([len(detector.detect(_rendered_marker(side_px, a, rng))) for a in angles]))

    # Above the limit the detector finds nearly every marker at any rotation, well below it fewer than half.
    assert found(1.2 * limit) >= 0.85
    assert found(0.7 * limit) <= 0.5
