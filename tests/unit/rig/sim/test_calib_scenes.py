"""Calibration scenes against real OpenCV: ChArUco detection and calibration, video codecs, floor-board pose.

The ChArUco tests use a modest 640x480 camera with strong barrel distortion; the floor-board test a
1280x960 one, since ArUco marker corners (cornerSubPix on an L-shaped corner) carry a detector bias of
0.1-0.3 px that at 640 px wide and 3 m is about 1 cm of pose error on its own.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.boards import CharucoSpec, MarkerBoard, square_board
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform, rotation_from_rpy
from rig.media.video import probe_video, read_all_frames
from rig.sim.calib_scenes import (
    charuco_poses,
    render_charuco_frames,
    render_floor_board_image,
    write_charuco_video,
)
from rig.sim.render import RayCaster, look_at

DIST = np.array([-0.28, 0.08, 0.001, -0.0005, -0.01])
CAM = CameraIntrinsics(640, 480, np.array([[400.0, 0.0, 322.0], [0.0, 401.0, 238.0], [0.0, 0.0, 1.0]]), DIST)
SPEC = CharucoSpec(6, 5, 0.05, 0.037, "DICT_4X4_50")


@pytest.fixture(scope="module")
def caster() -> RayCaster:
    return RayCaster(CAM, supersample=2)


@pytest.fixture(scope="module")
def default_poses() -> list[RigidTransform]:
    return charuco_poses(np.random.default_rng(11), CAM, SPEC, 25)


@pytest.fixture(scope="module")
def default_frames(caster: RayCaster, default_poses: list[RigidTransform]) -> list[np.ndarray]:
    return list(render_charuco_frames(caster, SPEC, default_poses, np.random.default_rng(12)))


def _detect(frame: np.ndarray, spec: CharucoSpec) -> tuple[np.ndarray, np.ndarray] | None:
    """(H, W, 3) uint8 -> ((K, 2) float px corners, (K,) int ids), or None when fewer than 6 corners."""
    corners, ids, _, _ = cv2.aruco.CharucoDetector(spec.cv_board()).detectBoard(frame)
    if ids is None or len(ids) < 6:
        return None
    return corners.reshape(-1, 2).astype(np.float64), ids.ravel()


def _true_corners_px(cam: CameraIntrinsics, spec: CharucoSpec, T_cam_from_board: RigidTransform) -> np.ndarray:
    """-> (N, 2) float px: every chessboard corner of the board projected with the true pose and lens."""
    corners_board_m = np.asarray(spec.cv_board().getChessboardCorners(), dtype=np.float64)
    return cam.project(T_cam_from_board.apply(corners_board_m))


def _rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """(3, 3), (3, 3) -> angle of R_a^T R_b in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1.0) / 2.0, -1.0, 1.0))))


def _patch_away_from_board(T_cam_from_board: RigidTransform) -> tuple[slice, slice]:
    """-> (rows, cols) of a 40 x 40 px patch of the 640x480 image at least 40 px from the board."""
    W_m, H_m = SPEC.size_m()
    uu, vv = np.meshgrid(np.linspace(-0.01, W_m + 0.01, 15), np.linspace(-0.01, H_m + 0.01, 15))
    board_px = CAM.project(T_cam_from_board.apply(np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)])))
    for r, c in [(220, 300), (0, 0), (0, 600), (440, 0), (440, 600)]:
        centre = np.array([c + 20, r + 20])
        if np.min(np.linalg.norm(board_px - centre, axis=1)) > 70:
            return slice(r, r + 40), slice(c, c + 40)
    raise AssertionError("no patch away from the board")


# ---------------------------------------------------------------------------------------------
# Poses


def test_charuco_poses_are_deterministic_and_hand_held(default_poses: list[RigidTransform]) -> None:
    again = charuco_poses(np.random.default_rng(11), CAM, SPEC, 25)
    other = charuco_poses(np.random.default_rng(99), CAM, SPEC, 25)
    assert len(default_poses) == 25
    for a, b in zip(default_poses, again, strict=True):
        np.testing.assert_array_equal(a.matrix(), b.matrix())
    assert not np.allclose(default_poses[0].matrix(), other[0].matrix())

    W_m, H_m = SPEC.size_m()
    uu, vv = np.meshgrid(np.linspace(0, W_m, 9), np.linspace(0, H_m, 9))
    grid_m = np.column_stack([uu.ravel(), vv.ravel(), np.zeros(uu.size)])
    for T in default_poses:
        pts_cam_m = T.apply(grid_m)
        assert np.all(pts_cam_m[:, 2] > 0.05)  # the whole board in front of the camera
        distance_m = np.linalg.norm(T.apply(np.array([[W_m / 2, H_m / 2, 0.0]]))[0])
        assert 0.3 <= distance_m <= 1.0 + 1e-9
        tilt_deg = np.degrees(np.arccos(T.rotation[2, 2]))  # board normal vs the optical axis
        assert tilt_deg <= 45.0 + 1e-6
        px = CAM.project(pts_cam_m)
        inside = (px[:, 0] >= 0) & (px[:, 0] <= 639) & (px[:, 1] >= 0) & (px[:, 1] <= 479)
        assert inside.mean() >= 0.7

    # Over the sequence, visible chessboard corners reach every corner of the image (within 12%).
    visible = np.concatenate([_true_corners_px(CAM, SPEC, T) for T in default_poses])
    visible = visible[(visible[:, 0] >= 0) & (visible[:, 0] <= 639) & (visible[:, 1] >= 0) & (visible[:, 1] <= 479)]
    for cx, cy in [(0, 0), (639, 0), (639, 479), (0, 479)]:
        near = (np.abs(visible[:, 0] - cx) < 0.12 * 640) & (np.abs(visible[:, 1] - cy) < 0.12 * 480)
        assert near.any(), f"no board corner near image corner ({cx}, {cy})"
    rolls = np.array([np.arctan2(T.rotation[1, 0], T.rotation[0, 0]) for T in default_poses])
    assert np.ptp(rolls) > np.pi  # rolled every which way


@pytest.mark.parametrize(("squares", "square_m", "near_m", "far_m"), [
    ((6, 5), 0.05, 0.3, 1.0),        # fits the 0.3-1.0 m band
    ((4, 3), 0.025, 0.3, 0.417),     # small board: close, to fill >= 15% of the width
    ((10, 7), 0.08, 0.833, 1.0),     # large board: far, to fill <= 60%
    ((3, 2), 0.015, 0.052, 0.209),   # tiny board: the band cannot hold it, the fill decides
])
def test_charuco_poses_adapt_distance_to_board_size(squares: tuple[int, int], square_m: float, near_m: float,
                                                    far_m: float) -> None:
    spec = CharucoSpec(squares[0], squares[1], square_m, 0.75 * square_m, "DICT_4X4_50")
    poses = charuco_poses(np.random.default_rng(3), CAM, spec, 12)
    W_m, H_m = spec.size_m()
    distances_m = np.array([np.linalg.norm(T.apply(np.array([[W_m / 2, H_m / 2, 0.0]]))[0]) for T in poses])
    assert np.all(distances_m >= near_m - 2e-3)
    assert np.all(distances_m <= far_m + 2e-3)


def test_charuco_poses_refuse_an_impossible_board() -> None:
    with pytest.raises(ValueError, match="cannot place"):
        charuco_poses(np.random.default_rng(0), CAM, CharucoSpec(6, 5, 0.05, 0.037, "DICT_4X4_50"), 1,
                      fill_range=(3.0, 4.0), min_inside=0.99)


# ---------------------------------------------------------------------------------------------
# ChArUco frames


def test_frames_are_uint8_bgr_deterministic_and_noisy(caster: RayCaster, default_poses: list[RigidTransform],
                                                      default_frames: list[np.ndarray]) -> None:
    assert len(default_frames) == len(default_poses)
    assert all(f.shape == (480, 640, 3) and f.dtype == np.uint8 for f in default_frames)
    again = list(render_charuco_frames(caster, SPEC, default_poses[:2], np.random.default_rng(12)))
    np.testing.assert_array_equal(again[0], default_frames[0])
    # Noise-free, plain background: a pixel far from the board is the background level (G channel).
    plain = next(render_charuco_frames(caster, SPEC, default_poses[:1], np.random.default_rng(0),
                                       noise_sigma=0.0, background_texture=0.0))
    noisy = next(render_charuco_frames(caster, SPEC, default_poses[:1], np.random.default_rng(0),
                                       noise_sigma=4.0, background_texture=0.0))
    far = _patch_away_from_board(default_poses[0])
    assert np.all(plain[far][..., 1] == 90)
    assert 3.0 < float(noisy[far][..., 1].astype(np.float64).std()) < 5.0
    blurred = next(render_charuco_frames(caster, SPEC, default_poses[:1], np.random.default_rng(0),
                                         noise_sigma=0.0, blur_px=1.5))
    sharp = next(render_charuco_frames(caster, SPEC, default_poses[:1], np.random.default_rng(0), noise_sigma=0.0))
    assert np.abs(np.diff(blurred.astype(np.float64), axis=1)).max() < np.abs(np.diff(sharp.astype(np.float64),
                                                                                         axis=1)).max()


def test_detected_charuco_corners_match_projected_truth(default_poses: list[RigidTransform],
                                                        default_frames: list[np.ndarray]) -> None:
    errors_px = []
    detected = 0
    for T, frame in zip(default_poses, default_frames, strict=True):
        found = _detect(frame, SPEC)
        if found is None:
            continue
        detected += 1
        corners_px, ids = found
        errors_px.append(np.linalg.norm(corners_px - _true_corners_px(CAM, SPEC, T)[ids], axis=1))
    err = np.concatenate(errors_px)
    assert detected >= 0.8 * len(default_frames)
    # Measured: 25/25 frames, 14 corners each, median 0.07 px, 95th percentile 0.43 px (far, steep views).
    assert np.median(err) < 0.15
    assert np.percentile(err, 95) < 0.6


def test_calibrate_camera_recovers_the_lens(caster: RayCaster) -> None:
    # Boards filling 25-60% of this small image, so that squares span enough pixels for clean corners.
    poses = charuco_poses(np.random.default_rng(7), CAM, SPEC, 25, fill_range=(0.25, 0.6))
    board = SPEC.cv_board()
    object_points, image_points = [], []
    for frame in render_charuco_frames(caster, SPEC, poses, np.random.default_rng(8)):
        corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(frame)
        if ids is None or len(ids) < 6:
            continue
        obj, img = board.matchImagePoints(corners, ids)  # type: ignore[call-overload]  # ChArUco: one array
        object_points.append(obj)
        image_points.append(img)
    assert len(object_points) >= 20
    rms_px, K, dist, _, _ = cv2.calibrateCamera(object_points, image_points, CAM.size, None, None)
    # Measured (seed 7): rms 0.17 px, fx/fy +0.03%, cx -1.1 px, cy +0.9 px, k1 +0.002.
    assert rms_px < 0.5
    assert abs(K[0, 0] / CAM.K[0, 0] - 1) < 0.01
    assert abs(K[1, 1] / CAM.K[1, 1] - 1) < 0.01
    assert abs(K[0, 2] - CAM.K[0, 2]) < 2.0
    assert abs(K[1, 2] - CAM.K[1, 2]) < 2.0
    assert abs(dist.ravel()[0] - DIST[0]) < 0.02


def test_charuco_video_round_trips(caster: RayCaster, default_poses: list[RigidTransform], tmp_path: Path) -> None:
    poses = default_poses[:4]
    rendered = np.stack(list(render_charuco_frames(caster, SPEC, poses, np.random.default_rng(5))))
    lossless = tmp_path / "charuco.mkv"
    assert write_charuco_video(lossless, caster, SPEC, poses, np.random.default_rng(5), fps=10.0) == 4
    assert probe_video(lossless).fps == pytest.approx(10.0)
    np.testing.assert_array_equal(read_all_frames(lossless), rendered)
    lossy = tmp_path / "charuco.avi"
    assert write_charuco_video(lossy, caster, SPEC, poses, np.random.default_rng(5), codec="MJPG") == 4
    decoded = read_all_frames(lossy).astype(np.float64)
    assert decoded.shape == rendered.shape
    assert np.abs(decoded - rendered).mean() < 3.0
    assert _detect(read_all_frames(lossy)[0], SPEC) is not None


# ---------------------------------------------------------------------------------------------
# Floor board


FLOOR_CAM = CameraIntrinsics(1280, 960, np.array([[800.0, 0.0, 642.0], [0.0, 802.0, 478.0], [0.0, 0.0, 1.0]]), DIST)
FLOOR_BOARD: MarkerBoard = square_board("DICT_4X4_50", 0.18, 0.45)


@pytest.fixture(scope="module")
def floor_caster() -> RayCaster:
    return RayCaster(FLOOR_CAM, supersample=2)


def _floor_background(rng: np.random.Generator, cam: CameraIntrinsics) -> np.ndarray:
    """-> (H, W, 3) float32 0..255: a smooth grey floor."""
    coarse = rng.standard_normal((6, 8)).astype(np.float32)
    field = cv2.resize(coarse, cam.size, interpolation=cv2.INTER_CUBIC)
    return np.repeat((110.0 + 12.0 * field)[..., None], 3, axis=2).astype(np.float32)


def _T_cam_from_floor_board(x_m: float, y_m: float, yaw_rad: float) -> RigidTransform:
    """The board lying face up on the floor at room (x, y, 0), camera 3 m up near the wall, looking down at 56°."""
    T_room_from_cam = look_at(np.array([2.0, 0.3, 3.0]), np.array([2.0, 2.3, 0.0]), np.array([0.0, 1.0, 0.0]))
    T_room_from_board = RigidTransform(rotation_from_rpy(0.0, 0.0, yaw_rad), np.array([x_m, y_m, 0.0]))
    return T_room_from_cam.inverse().compose(T_room_from_board)


@pytest.mark.parametrize(("x_m", "y_m", "yaw_rad"), [(2.0, 2.5, 0.3), (1.2, 2.0, 1.2), (2.8, 3.0, -0.7)])
def test_floor_board_pose_is_recovered(floor_caster: RayCaster, x_m: float, y_m: float, yaw_rad: float) -> None:
    T_true = _T_cam_from_floor_board(x_m, y_m, yaw_rad)
    background = _floor_background(np.random.default_rng(1), FLOOR_CAM)
    image = render_floor_board_image(floor_caster, background, FLOOR_BOARD, T_true, np.random.default_rng(2))
    assert image.shape == (960, 1280, 3) and image.dtype == np.uint8
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    corners, ids, _ = detector.detectMarkers(image)
    assert ids is not None and sorted(ids.ravel().tolist()) == [0, 1, 2, 3]
    obj, img = FLOOR_BOARD.cv_board().matchImagePoints(corners, ids)
    assert len(obj) == 16
    ok, rvec, tvec = cv2.solvePnP(obj, img, FLOOR_CAM.K, FLOOR_CAM.dist, flags=cv2.SOLVEPNP_IPPE)
    assert ok
    R, _ = cv2.Rodrigues(rvec)
    # Measured: 0.2-0.6 cm and 0.08-0.11° at 3.5-4.1 m (without SUBPIX refinement 1.1-1.8 cm, 0.2-0.3°).
    assert np.linalg.norm(tvec.ravel() - T_true.translation_m) < 0.01
    assert _rotation_error_deg(R, T_true.rotation) < 0.5


def test_floor_board_image_leaves_the_floor_alone(floor_caster: RayCaster) -> None:
    background = _floor_background(np.random.default_rng(1), FLOOR_CAM)
    kept = background.copy()
    T = _T_cam_from_floor_board(2.0, 2.5, 0.3)
    image = render_floor_board_image(floor_caster, background, FLOOR_BOARD, T, np.random.default_rng(0),
                                     noise_sigma=0.0)
    np.testing.assert_array_equal(background, kept)
    centre_px = FLOOR_CAM.project(T.apply(np.zeros((1, 3))))[0]
    assert image[int(centre_px[1]), int(centre_px[0])].min() > 200  # white paper at the board's centre
    np.testing.assert_array_equal(image[:20, :20], np.rint(background[:20, :20]).astype(np.uint8))
    with pytest.raises(ValueError, match="background"):
        render_floor_board_image(floor_caster, background[:10], FLOOR_BOARD, T, np.random.default_rng(0))
