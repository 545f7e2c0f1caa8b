"""The error budget's propagation (calibration.budget) on synthetic cameras: analytic cases and Monte Carlo."""

from __future__ import annotations

import numpy as np
import pytest

from calibration import budget as cb
from calibration.boards import square_board
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform

CAM = CameraIntrinsics(800, 600, np.array([[300.0, 0, 400], [0, 301, 300], [0, 0, 1]]),
                       np.array([-0.05, 0.01, 0.0, 0.0, 0.0]), "ceiling")
# Looking straight down from 2.9 m over the middle of a 3 x 2.5 m room: camera x = room x, y = -room y.
T_ROOM = RigidTransform(np.diag([1.0, -1.0, -1.0]), np.array([1.5, 1.25, 2.9]))
HEAD = square_board("DICT_4X4_50", 0.10, 0.20)
FLOOR = square_board("DICT_4X4_50", 0.15, 0.40, first_id=10)
T_FLOOR = RigidTransform(np.eye(3), np.array([1.3, 1.4, 0.0]))
POINTS = np.array([[0.5, 0.5, 1.75], [1.5, 1.25, 1.75], [2.5, 2.0, 1.75]])


def test_translation_covariance_moves_every_point_alike() -> None:
    """A room pose known but for its translation (sigma_x, sigma_y): the x-y error is exactly that, everywhere."""
    cov = np.zeros((6, 6))
    cov[3, 3], cov[4, 4], cov[5, 5] = 0.002 ** 2, 0.003 ** 2, 0.01 ** 2
    c = cb.room_pose_covariance_xy(cov, T_ROOM, POINTS)
    np.testing.assert_allclose(c, np.broadcast_to(np.diag([0.002 ** 2, 0.003 ** 2]), (3, 2, 2)), atol=1e-12)
    np.testing.assert_allclose(cb.radial_std_m(c), np.hypot(0.002, 0.003))


def test_tilt_moves_a_point_by_its_height_below_the_camera() -> None:
    """A tilt of sigma about the room's x axis (rotation-vector x here) moves a head-height point in y by
    sigma times its depth below the camera (2.9 - 1.75 m), to first order."""
    cov = np.zeros((6, 6))
    cov[0, 0] = 1e-3 ** 2
    v = cb.pose_vector(T_ROOM)
    assert np.allclose(v[:3], [np.pi, 0, 0])  # the rotation vector of diag(1, -1, -1)
    std = cb.radial_std_m(cb.room_pose_covariance_xy(cov, T_ROOM, POINTS[1:2]))
    assert std[0] == pytest.approx(1e-3 * 1.15, rel=0.02)


def _mc_tracker(sigma_px: float, rng: np.random.Generator, n: int = 200) -> np.ndarray:
    board_m = HEAD.corners_board_m().reshape(-1, 3)
    out = []
    for p in POINTS:
        T = cb._cam_from_level_board(T_ROOM, p)
        px = cb._project(CAM, T, board_m)
        solved = [cb._solve(CAM, board_m, px + rng.normal(0, sigma_px, px.shape), T) for _ in range(n)]
        xy = [T_ROOM.apply(s.translation_m[None])[0, :2] for s in solved]
        out.append(np.sqrt(np.mean(np.sum((np.array(xy) - p[:2]) ** 2, axis=1))))
    return np.array(out)


def test_tracker_noise_agrees_with_monte_carlo(rng: np.random.Generator) -> None:
    lin = cb.radial_std_m(cb.tracker_covariance_xy(CAM, T_ROOM, HEAD, POINTS, 0.05))
    np.testing.assert_allclose(lin, _mc_tracker(0.05, rng), rtol=0.15)
    # Linear in the noise, and larger away from the optical axis (depth error turns into floor position error).
    np.testing.assert_allclose(cb.radial_std_m(cb.tracker_covariance_xy(CAM, T_ROOM, HEAD, POINTS, 0.1)), 2 * lin)
    assert lin[0] > 2 * lin[1]


def test_room_and_intrinsics_agree_with_monte_carlo(rng: np.random.Generator) -> None:
    floor = cb.floor_observation(CAM, T_ROOM, FLOOR, T_FLOOR)
    board_m = HEAD.corners_board_m().reshape(-1, 3)
    poses = [cb._cam_from_level_board(T_ROOM, p) for p in POINTS]
    px = [cb._project(CAM, T, board_m) for T in poses]
    # Room pose from one noisy floor-board image.
    cov_room = cb.single_image_pose_covariance(CAM, T_ROOM, floor, 0.05)
    lin = cb.radial_std_m(cb.room_pose_covariance_xy(cov_room, T_ROOM, POINTS))
    errs = []
    for _ in range(150):
        noisy = floor.pixels_px + rng.normal(0, 0.05, floor.pixels_px.shape)
        T = cb._solve(CAM, floor.points_room_m, noisy, T_ROOM.inverse()).inverse()
        errs.append(cb._tracked_xy(CAM, T, board_m, px, poses) - POINTS[:, :2])
    mc = np.sqrt(np.mean(np.sum(np.array(errs) ** 2, axis=2), axis=0))
    np.testing.assert_allclose(lin, mc, rtol=0.15)
    # Intrinsics with the room pose re-solved from the same floor pixels: a focal-length error alone is absorbed
    # at the floor board but not at head height.
    cov_k = np.diag([0.5, 0.5, 0.3, 0.3, 1e-6, 0, 0, 0, 0]) ** 2
    lin = cb.radial_std_m(cb.intrinsics_covariance_xy(CAM, cov_k, T_ROOM, HEAD, POINTS, floor))
    theta0 = cb.intrinsic_vector(CAM)
    errs = []
    for _ in range(100):
        c = cb.with_intrinsics(CAM, theta0 + np.sqrt(np.diag(cov_k)) * rng.normal(size=9))
        T = cb._solve(c, floor.points_room_m, floor.pixels_px, T_ROOM.inverse()).inverse()
        errs.append(cb._tracked_xy(c, T, board_m, px, poses) - POINTS[:, :2])
    mc = np.sqrt(np.mean(np.sum(np.array(errs) ** 2, axis=2), axis=0))
    np.testing.assert_allclose(lin, mc, rtol=0.2)
    held = cb.radial_std_m(cb.intrinsics_covariance_xy(CAM, cov_k, T_ROOM, HEAD, POINTS, None))
    assert np.all(held > 0) and not np.allclose(held, lin, rtol=0.05)


def test_grid_covers_the_walking_area() -> None:
    xs, ys, pts = cb.head_grid_m((0.4, 0.4, 2.6, 2.1), 1.7, 9)
    assert xs[0] == 0.4 and xs[-1] == 2.6 and ys[0] == 0.4 and ys[-1] == 2.1
    assert pts.shape == (len(xs) * len(ys), 3) and np.all(pts[:, 2] == 1.7)


def test_room_solve_sensitivity_agrees_with_the_single_image_re_solve() -> None:
    """The intrinsics term moved by the room solve's own d pose / d intrinsics (room.yaml
    camera_to_room_intrinsics_sensitivity) equals the single-image re-solve for a solve of that one image (its
    tape prior made negligible): one rule, whichever the budget has. (A camera tilted a little, as mounted: the
    rotation-vector chart is singular at exactly a half turn.)"""
    import math

    from calibration.detect import board_object_points
    from calibration.room import rotation_from_rpy
    from calibration.room_joint import BoardView, JointConfig, project_points, solve_room_joint

    T = RigidTransform(rotation_from_rpy(math.pi + 0.04, -0.03, 0.1), np.array([1.5, 1.25, 2.9]))
    obj = board_object_points(FLOOR, FLOOR.ids).reshape(-1, 3)
    view = BoardView("floor", obj, project_points(CAM, T, T_FLOOR.apply(obj)), T_FLOOR)
    cfg = JointConfig(sigma_m=1e-5, sigma_deg=5e-4, floor_sigma_m=1e-5, floor_tilt_sigma_deg=5e-4)
    res = solve_room_joint(CAM, [view], config=cfg, T_initial=T)
    cov = np.diag(np.array([0.5, 0.5, 0.3, 0.3, 1e-3, 1e-4, 1e-5, 1e-5, 1e-4]) ** 2)
    floor = cb.floor_observation(CAM, T, FLOOR, T_FLOOR)
    by_resolve = cb.radial_std_m(cb.intrinsics_covariance_xy(CAM, cov, T, HEAD, POINTS, floor))
    by_sensitivity = cb.radial_std_m(cb.intrinsics_covariance_xy(CAM, cov, T, HEAD, POINTS,
                                                                 sensitivity=res.intrinsics_sensitivity))
    held = cb.radial_std_m(cb.intrinsics_covariance_xy(CAM, cov, T, HEAD, POINTS))
    np.testing.assert_allclose(by_sensitivity, by_resolve, rtol=0.01)
    assert np.all(np.abs(held - by_resolve) > 0.3 * by_resolve)  # the pose's response matters


def test_the_intrinsics_term_equals_re_solving_the_head_board_with_perturbed_intrinsics() -> None:
    """The head board's response to the intrinsics is taken to first order from the solve's Jacobians: it agrees
    with central differences of the board re-solved (Levenberg-Marquardt) with each intrinsic moved, as the budget
    computed it before, for a room pose held and one re-solved from the floor board."""
    floor = cb.floor_observation(CAM, T_ROOM, FLOOR, T_FLOOR)
    board_m = HEAD.corners_board_m().reshape(-1, 3)
    poses = [cb._cam_from_level_board(T_ROOM, p) for p in POINTS]
    px = [cb._project(CAM, T, board_m) for T in poses]
    theta0 = cb.intrinsic_vector(CAM)
    steps = np.array([1e-4 * theta0[0], 1e-4 * theta0[1], 0.05, 0.05, 1e-4, 1e-4, 1e-5, 1e-5, 1e-4])
    cov = np.diag(np.array([0.5, 0.5, 0.3, 0.3, 1e-3, 1e-4, 1e-5, 1e-5, 1e-4]) ** 2)
    for with_floor in (None, floor):
        J = np.zeros((len(POINTS), 2, 9))
        for i in range(9):
            xy = []
            for sign in (1.0, -1.0):
                theta = theta0.copy()
                theta[i] += sign * steps[i]
                c = cb.with_intrinsics(CAM, theta)
                T = T_ROOM if with_floor is None else cb._solve(c, floor.points_room_m, floor.pixels_px,
                                                                 T_ROOM.inverse()).inverse()
                xy.append(cb._tracked_xy(c, T, board_m, px, poses))
            J[:, :, i] = (xy[0] - xy[1]) / (2 * steps[i])
        re_solved = np.einsum("gai,ij,gbj->gab", J, cov, J)
        np.testing.assert_allclose(cb.intrinsics_covariance_xy(CAM, cov, T_ROOM, HEAD, POINTS, with_floor),
                                   re_solved, rtol=2e-3, atol=1e-3 * np.abs(re_solved).max())
