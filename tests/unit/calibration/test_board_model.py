"""The board model's pieces: the point-spread function, the fast projection, the rendering's geometry."""

from __future__ import annotations

import numpy as np

from calibration.board_model import board_appearance, markers_px, project_px, psf_kernel, render_board, window_rays
from calibration.boards import square_board
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform, rotation_from_rpy


def _camera() -> CameraIntrinsics:
    K = np.array([[400.0, 0, 159.5], [0, 401.0, 119.5], [0, 0, 1]])
    return CameraIntrinsics(320, 240, K, np.array([-0.12, 0.015, 0.0008, -0.0006, 0.0]))


def test_psf_is_a_centred_line_of_the_given_length() -> None:
    k = psf_kernel(np.array([8.0, 0.0]), 0.45, 8, 25)
    assert k.shape == (17, 17) and abs(float(k.sum()) - 1.0) < 1e-5
    ys, xs = np.mgrid[-8:9, -8:9]
    assert abs(float((k * xs).sum())) < 1e-4 and abs(float((k * ys).sum())) < 1e-4
    # A box of length 8 has variance 8^2 / 12; the Gaussian adds its own.
    assert abs(float((k * xs**2).sum()) - (64 / 12 + 0.45**2)) < 0.1
    assert float((k * ys**2).sum()) < 0.3


def test_fast_projection_matches_opencv(rng: np.random.Generator) -> None:
    cam = _camera()
    pts = np.column_stack([rng.uniform(-0.4, 0.4, (200, 2)), rng.uniform(0.8, 1.5, 200)])
    assert np.abs(project_px(cam, pts) - cam.project(pts)).max() < 1e-9


def test_rendering_puts_the_markers_where_the_camera_projects_them() -> None:
    cam, board = _camera(), square_board("DICT_4X4_50", 0.08, 0.2)
    T = RigidTransform(rotation_from_rpy(0.05, -0.03, 0.3) @ np.diag([1.0, -1.0, -1.0]), np.array([0.05, -0.02, 1.1]))
    img = render_board(board_appearance(board), cam, T, window_rays(cam, 0, 0, 320, 240), np.zeros(2), 0.0, 3, 1)
    corners = markers_px(board, cam, T)
    for quad in corners:
        # Just inside each marker's outer corners the border is ink; the board's centre is paper.
        centre = quad.mean(axis=0)
        for c in quad:
            x, y = np.round(c + 0.25 * (centre - c)).astype(int)
            assert img[y, x] < 0.2
    x, y = np.round(corners.reshape(-1, 2).mean(axis=0)).astype(int)
    assert img[y, x] > 0.95
