"""The board model's pieces: the point-spread function, the fast projection, the rendering's geometry."""

from __future__ import annotations

import numpy as np

from calibration.board_model import (
    PixelRays,
    board_appearance,
    image_gradient,
    markers_px,
    project_px,
    psf_kernel,
    render_board,
    render_board_moving,
    render_moving,
    window_rays,
)
from calibration.boards import square_board
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform, is_rotation, rotation_from_rpy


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


def test_integrated_blur_matches_the_line_kernel_for_a_slide_and_smears_the_far_side_of_a_turn() -> None:
    """The shutter integrated over instants: still, it is the sharp rendering; sliding, it is the line kernel's smear
    (up to the lens's distortion over the motion); turning about the board's normal, the markers far from the axis
    smear, the axis itself does not."""
    cam, board = _camera(), square_board("DICT_4X4_50", 0.08, 0.2)
    app = board_appearance(board)
    T = RigidTransform(rotation_from_rpy(0.02, -0.01, 0.3) @ np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1.1]))
    rays = window_rays(cam, 0, 0, 320, 240)
    still = render_board_moving(app, cam, T, rays, np.zeros(2), 0.0, 0.5, 4, 1)
    assert np.abs(still - render_board(app, cam, T, rays, np.zeros(2), 0.5, 4, 1)).max() < 1e-3
    blur = np.array([6.0, -3.0])
    slide = render_board_moving(app, cam, T, rays, blur, 0.0, 0.5, 4, 12)
    line = render_board(app, cam, T, rays, blur, 0.5, 8, 12)
    smear = float(np.abs(slide - still).mean())
    assert smear > 0.003 and float(np.abs(slide - line).mean()) < 0.1 * smear
    turn = render_board_moving(app, cam, T, rays, np.zeros(2), 0.1, 0.5, 4, 16)
    change = np.abs(turn - still)
    centre = np.round(cam.project(T.apply(np.zeros((1, 3))))[0]).astype(int)
    corners = markers_px(board, cam, T).reshape(-1, 2)
    far = np.round(corners[np.argmax(np.hypot(*(corners - centre).T))]).astype(int)
    assert change[far[1] - 3:far[1] + 4, far[0] - 3:far[0] + 4].max() > 0.1
    assert change[centre[1] - 3:centre[1] + 4, centre[0] - 3:centre[0] + 4].max() < 0.02


def test_is_rotation_agrees_with_its_definition(rng: np.random.Generator) -> None:
    """The written-out check (speed) gives np.allclose(R R^T, I, atol) and det within tol, NaN included."""
    def definition(R: np.ndarray, tol: float = 1e-6) -> bool:
        return bool(np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol)

    R = rotation_from_rpy(0.3, -0.2, 1.0)
    cases = [R, -R, np.diag([1.0, 1.0, -1.0]), np.full((3, 3), np.nan), R * (1 + 2e-6)]
    cases += [R + rng.normal(0.0, s, (3, 3)) for s in (1e-8, 1e-7, 3e-7, 1e-6, 1e-5) for _ in range(100)]
    got = [is_rotation(c) for c in cases]
    assert got == [definition(c) for c in cases] and 0 < sum(got) < len(got)


def test_pixel_rays_kept_by_tile_are_the_window_rays() -> None:
    cam = _camera()
    rays = PixelRays(cam, tile_px=64)
    for x0, y0, w, h in ((0, 0, 40, 30), (50, 20, 100, 90), (250, 200, 70, 40), (0, 0, 320, 240), (63, 63, 2, 2)):
        assert np.array_equal(rays.window(x0, y0, w, h), window_rays(cam, x0, y0, w, h)), (x0, y0, w, h)


def test_image_derivative_reads_sharp_slopes() -> None:
    """The fourth-order difference on a ramp is exact and on a sinusoid of 5 px within 10 % (the two-point one
    reads it 24 % low)."""
    ys, xs = np.mgrid[0:40, 0:50].astype(np.float32)
    g = image_gradient(0.3 * xs - 0.2 * ys)
    assert np.allclose(g[5:-5, 5:-5, 0], 0.3, atol=1e-5) and np.allclose(g[5:-5, 5:-5, 1], -0.2, atol=1e-5)
    w = 2 * np.pi / 5
    g = image_gradient(np.sin(w * xs).astype(np.float32))[5:-5, 5:-5, 0]
    assert abs(float(np.abs(g).max()) / w - 1.0) < 0.1


def test_moment_image_gives_the_rendering_derivative_in_the_blur() -> None:
    """Sliding every instant by its time in the shutter: the rendering changes by minus the moment image's gradient
    along the change of blur (what the fit uses instead of rendering once more per blur parameter)."""
    cam, board = _camera(), square_board("DICT_4X4_50", 0.08, 0.2)
    app = board_appearance(board)
    T = RigidTransform(rotation_from_rpy(0.02, -0.01, 0.3) @ np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 1.1]))
    rays = window_rays(cam, 0, 0, 320, 240)
    blur, step = np.array([6.0, -3.0]), 0.1
    base = render_moving(app, cam, T, rays, blur, 0.05, 0.5, 4, 16)
    for k in range(2):
        moved = render_moving(app, cam, T, rays, blur + step * np.eye(2)[k], 0.05, 0.5, 4, 16).image
        numeric = ((moved - base.image) / step).ravel()
        predicted = -image_gradient(base.moment)[..., k].ravel()
        on = np.abs(numeric) > 1e-3
        assert on.sum() > 500
        scale = float(predicted[on] @ numeric[on] / (predicted[on] @ predicted[on]))
        assert abs(scale - 1.0) < 0.1 and float(np.corrcoef(predicted[on], numeric[on])[0, 1]) > 0.95, (k, scale)
