"""Board pose round trips, planar twins and the prior, and edge-refined marker corners on rendered images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibration.boards import MarkerBoard, aruco_dictionary, square_board
from calibration.camera import CameraIntrinsics
from calibration.detect import DetectorConfig, MarkerDetections, MarkerDetector, board_object_points
from calibration.edges import refine_corners_by_edges
from calibration.headpose import (
    board_bbox_px,
    estimate_board_pose,
    reprojection_rms_px,
    yaw_roll_pitch,
)
from calibration.room import RigidTransform, rotation_angle_deg, rotation_from_rpy

CAM = CameraIntrinsics(1280, 960, np.array([[700.0, 0, 639.5], [0, 702.0, 479.5], [0, 0, 1]]),
                       np.array([-0.1, 0.012, 0.0005, -0.0004, 0.0]), "test")
BOARD = square_board("DICT_4X4_50", 0.08, 0.19)


def pose(roll: float, pitch: float, yaw: float, t: tuple[float, float, float]) -> RigidTransform:
    # Board facing the camera: its w axis points back along -z of the camera.
    R = rotation_from_rpy(np.pi + roll, pitch, yaw)
    return RigidTransform(R, np.array(t))


def detections_from(T: RigidTransform, board: MarkerBoard, noise_px: float, rng: np.random.Generator
                    ) -> MarkerDetections:
    obj = board.corners_board_m().reshape(-1, 3)
    px = CAM.project(T.apply(obj)) + rng.normal(0.0, noise_px, (len(obj), 2))
    return MarkerDetections(board.ids, px.reshape(-1, 4, 2))


@pytest.mark.parametrize("T", [pose(0.05, -0.08, 0.3, (0.4, -0.3, 1.2)), pose(-0.1, 0.02, 2.5, (-0.6, 0.5, 1.5)),
                               pose(0.0, 0.0, 0.0, (0.0, 0.0, 1.0))])
def test_round_trip_recovers_the_pose(T: RigidTransform, rng: np.random.Generator) -> None:
    exact = estimate_board_pose(detections_from(T, BOARD, 0.0, rng), BOARD, CAM)
    assert exact is not None and exact.markers == 4
    assert np.linalg.norm(exact.T_cam_from_board.translation_m - T.translation_m) < 1e-7
    assert rotation_angle_deg(exact.T_cam_from_board.rotation, T.rotation) < 1e-5
    noisy = estimate_board_pose(detections_from(T, BOARD, 0.05, rng), BOARD, CAM)
    assert noisy is not None and noisy.reproj_px < 0.1
    assert 1000 * np.linalg.norm(noisy.T_cam_from_board.translation_m - T.translation_m) < 2.0


def test_prior_picks_the_right_planar_twin(rng: np.random.Generator) -> None:
    # One small marker far away, seen nearly face-on: two poses explain its corners about equally well.
    one = MarkerBoard("DICT_4X4_50", 0.05, np.array([0]), np.zeros((1, 2)))
    T = pose(0.2, 0.0, 0.4, (0.1, 0.05, 2.0))
    free_err: list[float] = []
    seeded_err: list[float] = []
    ambiguity: list[float] = []
    for _ in range(20):
        det = detections_from(T, one, 0.05, rng)
        free = estimate_board_pose(det, one, CAM)
        seeded = estimate_board_pose(det, one, CAM, prior=T)
        assert free is not None and seeded is not None
        assert seeded.ambiguity == pytest.approx(free.ambiguity, rel=1e-6)
        ambiguity.append(free.ambiguity)
        free_err.append(rotation_angle_deg(free.T_cam_from_board.rotation, T.rotation))
        seeded_err.append(rotation_angle_deg(seeded.T_cam_from_board.rotation, T.rotation))
    assert min(ambiguity) < 2.0  # reported as ambiguous
    assert max(free_err) > 12.0  # left to itself it sometimes takes the mirrored twin
    assert max(seeded_err) < 5.0, seeded_err


def test_partial_board_and_nothing(rng: np.random.Generator) -> None:
    T = pose(0.05, 0.05, 1.0, (0.2, 0.1, 1.3))
    det = detections_from(T, BOARD, 0.05, rng).select(np.array([0, 2, 3]))
    result = estimate_board_pose(det, BOARD, CAM)
    assert result is not None and result.markers == 3
    assert 1000 * np.linalg.norm(result.T_cam_from_board.translation_m - T.translation_m) < 3.0
    assert estimate_board_pose(MarkerDetections.empty(), BOARD, CAM) is None
    with pytest.raises(ValueError, match="not on the board"):
        board_object_points(BOARD, np.array([7]))


def test_bbox_and_angles(rng: np.random.Generator) -> None:
    T = pose(0.05, -0.05, 0.7, (0.3, -0.2, 1.4))
    x, y, w, h = board_bbox_px(T, BOARD, CAM, 0.0)
    px = CAM.project(T.apply(BOARD.corners_board_m().reshape(-1, 3)))
    assert np.all(px[:, 0] >= x - 1) and np.all(px[:, 0] <= x + w + 1) and np.all(px[:, 1] <= y + h + 1)
    bigger = board_bbox_px(T, BOARD, CAM, 0.1)
    assert bigger[2] > w + 50 and bigger[3] > h + 50
    for roll, pitch, yaw in rng.uniform(-1.2, 1.2, (10, 3)):
        assert np.allclose(yaw_roll_pitch(rotation_from_rpy(roll, pitch, yaw)), (yaw, roll, pitch), atol=1e-9)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        yaw_roll_pitch(np.eye(2))
    assert reprojection_rms_px(T, BOARD.corners_board_m().reshape(-1, 3), px, CAM) < 1e-9


# ---------------------------------------------------------------------------------------------
# Edge refinement on rendered markers


def render_marker(marker_id: int, corners_px: np.ndarray, size: tuple[int, int], blur_px: float,
                  noise: float, rng: np.random.Generator, supersample: int = 8) -> np.ndarray:
    """A marker warped onto the image by the homography that puts its square on ``corners_px``, area-sampled."""
    bits = aruco_dictionary("DICT_4X4_50").markerSize
    tile = cv2.aruco.generateImageMarker(aruco_dictionary("DICT_4X4_50"), marker_id, (bits + 2) * 40)
    n = tile.shape[0]
    page = np.full((3 * n, 3 * n), 255, np.uint8)  # the marker with a white surround
    page[n:2 * n, n:2 * n] = tile
    src = np.array([[n, n], [2 * n, n], [2 * n, 2 * n], [n, 2 * n]], np.float32)
    s = supersample
    # Pixel centres: output pixel (x, y) covers [x - 0.5, x + 0.5); super-sample i covers x = (i + 0.5) / s - 0.5.
    dst = ((corners_px + 0.5) * s - 0.5).astype(np.float32)
    H = cv2.getPerspectiveTransform(src - 0.5, dst)
    big = cv2.warpPerspective(page.astype(np.float32), H, (size[0] * s, size[1] * s), flags=cv2.INTER_LINEAR,
                              borderValue=255.0)
    img = cv2.resize(big, size, interpolation=cv2.INTER_AREA) * 0.7 + 20.0
    if blur_px > 0:
        k = np.ones((1, round(blur_px) * 2 + 1), np.float32)
        img = cv2.filter2D(img, -1, k / k.sum())  # symmetric horizontal motion blur
    img += rng.normal(0.0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("blur_px", [0.0, 1.0])
def test_edges_beat_corner_windows_on_small_markers(blur_px: float, rng: np.random.Generator) -> None:
    board = MarkerBoard("DICT_4X4_50", 0.1, np.array([3]), np.zeros((1, 2)))
    errs = {"edges": [], "subpix": []}
    for _ in range(12):
        centre = rng.uniform([60, 60], [140, 100])
        side, angle = rng.uniform(22, 34), rng.uniform(0, np.pi / 2)
        c, s_ = np.cos(angle), np.sin(angle)
        square = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * side / 2
        corners = centre + square @ np.array([[c, s_], [-s_, c]]) + rng.normal(0, 1.0, (4, 2))  # a little perspective
        img = render_marker(3, corners, (200, 160), blur_px, 1.5, rng)
        for name, cfg in (("edges", DetectorConfig()), ("subpix", DetectorConfig(edge_refine=False))):
            det = MarkerDetector(board, cfg).detect(img)
            assert det.ids.tolist() == [3]
            errs[name].append(np.linalg.norm(det.corners_px[0] - corners, axis=1))
    edges, subpix = np.concatenate(errs["edges"]), np.concatenate(errs["subpix"])
    assert np.median(edges) < 0.1 and edges.max() < 0.35, (np.median(edges), edges.max())
    assert np.median(edges) < 0.6 * np.median(subpix), (np.median(edges), np.median(subpix))


def test_edge_refinement_input_checks_and_flat_images(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match=r"\(M, 4, 2\)"):
        refine_corners_by_edges(np.zeros((50, 50), np.uint8), np.zeros((2, 3, 2)), 4)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        refine_corners_by_edges(np.zeros((50, 50, 3), np.uint8), np.zeros((1, 4, 2)), 4)
    flat = np.full((80, 80), 128, np.uint8)
    corners = np.array([[[20.0, 20.0], [50.0, 20.0], [50.0, 50.0], [20.0, 50.0]]])
    out, ok = refine_corners_by_edges(flat, corners, 4)
    assert not ok[0] and np.array_equal(out, corners)  # no edges: corners kept, flagged
