"""The contract formats owned by calibration/: round trips and errors that name file and key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration.boards import load_board, save_board, square_board
from calibration.camera import CameraIntrinsics, load_camera_info, save_camera_info
from calibration.room import RigidTransform, RoomCalibration, load_room, rotation_from_rpy, save_room
from nlos_core.errors import FormatError

CONTRACT_CAMERA_INFO = """\
image_width: 1920
image_height: 1080
camera_name: ceiling
camera_matrix: {rows: 3, cols: 3, data: [1400.0, 0, 960.0, 0, 1401.0, 540.0, 0, 0, 1]}
distortion_model: plumb_bob
distortion_coefficients: {rows: 1, cols: 5, data: [-0.1, 0.02, 0.001, -0.001, 0.0]}
reprojection_error_px: 0.21
"""


def test_camera_info_contract_example_loads_and_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "cam.yaml"
    path.write_text(CONTRACT_CAMERA_INFO)
    cam = load_camera_info(path)
    assert cam.size == (1920, 1080) and cam.K[0, 0] == 1400.0 and cam.dist[0] == -0.1
    assert cam.extra == {"reprojection_error_px": 0.21}
    save_camera_info(tmp_path / "again.yaml", cam)
    again = load_camera_info(tmp_path / "again.yaml")
    np.testing.assert_array_equal(again.K, cam.K)
    np.testing.assert_array_equal(again.dist, cam.dist)
    assert yaml.safe_load((tmp_path / "again.yaml").read_text())["distortion_model"] == "plumb_bob"


@pytest.mark.parametrize(("edit", "key"), [
    (("image_width: 1920", "image_width: wide"), "image_width"),
    (("distortion_model: plumb_bob", "distortion_model: fisheye"), "distortion_model"),
    (("data: [-0.1, 0.02, 0.001, -0.001, 0.0]", "data: [-0.1, 0.02]"), "distortion_coefficients.data"),
    (("1400.0, 0, 960.0", "-1400.0, 0, 960.0"), "camera_matrix.data"),
])
def test_camera_info_errors_name_the_key(tmp_path: Path, edit: tuple[str, str], key: str) -> None:
    path = tmp_path / "cam.yaml"
    path.write_text(CONTRACT_CAMERA_INFO.replace(*edit))
    with pytest.raises(FormatError) as info:
        load_camera_info(path)
    assert info.value.key == key and str(path) in str(info.value)


def test_project_and_pixel_rays_are_inverse(rng: np.random.Generator) -> None:
    cam = CameraIntrinsics(800, 600, np.array([[420.0, 0, 399.5], [0, 421.0, 299.5], [0, 0, 1]]),
                           np.array([-0.2, 0.04, 0.001, -0.0005, 0.0]))
    px = rng.uniform([0, 0], [799, 599], size=(200, 2))
    rays = cam.pixel_rays(px)
    np.testing.assert_allclose(cam.project(rays * 2.5), px, atol=1e-6)


def test_room_round_trip(tmp_path: Path) -> None:
    T = RigidTransform(rotation_from_rpy(np.pi, 0.02, 0.3), np.array([2.0, 1.5, 2.9]))
    save_room(tmp_path / "room.yaml", RoomCalibration((4.0, 3.0), T, {"residual_px": 0.4}))
    room = load_room(tmp_path / "room.yaml")
    assert room.room_size_m == (4.0, 3.0) and room.extra == {"residual_px": 0.4}
    np.testing.assert_allclose(room.T_room_from_cam.matrix(), T.matrix(), atol=1e-12)
    p = np.array([[0.1, -0.2, 1.0]])
    np.testing.assert_allclose(T.inverse().apply(T.apply(p)), p, atol=1e-12)


def test_room_rejects_a_non_rotation(tmp_path: Path) -> None:
    path = tmp_path / "room.yaml"
    path.write_text("room_size_m: [4, 3]\ncamera_to_room:\n  rotation: [[2, 0, 0], [0, 1, 0], [0, 0, 1]]\n"
                    "  translation_m: [0, 0, 3]\n")
    with pytest.raises(FormatError, match=r"camera_to_room\.rotation"):
        load_room(path)


def test_board_contract_example_and_duplicate_ids(tmp_path: Path) -> None:
    board = square_board("DICT_4X4_50", 0.08, 0.19)
    save_board(tmp_path / "b.yaml", board)
    loaded = load_board(tmp_path / "b.yaml")
    np.testing.assert_allclose(loaded.centers_m, [[-0.095, 0.095], [0.095, 0.095], [0.095, -0.095],
                                                  [-0.095, -0.095]])
    # Corner order per the contract: TL, TR, BR, BL at (u-h, v+h), (u+h, v+h), (u+h, v-h), (u-h, v-h).
    np.testing.assert_allclose(loaded.corners_board_m()[0, :, :2],
                               [[-0.135, 0.135], [-0.055, 0.135], [-0.055, 0.055], [-0.135, 0.055]])
    text = (tmp_path / "b.yaml").read_text().replace("id: 3", "id: 1")
    (tmp_path / "dup.yaml").write_text(text)
    with pytest.raises(FormatError, match=r"markers\[3\]\.id: duplicate marker id 1"):
        load_board(tmp_path / "dup.yaml")
    (tmp_path / "dict.yaml").write_text(text.replace("DICT_4X4_50", "DICT_4X4_5O"))
    with pytest.raises(FormatError, match="dictionary"):
        load_board(tmp_path / "dict.yaml")


def test_radial_fold() -> None:
    from calibration.camera import radial_fold

    assert radial_fold(np.array([-0.12, 0.015, 0, 0, 0])) == (float("inf"), float("inf"))
    r, rd = radial_fold(np.array([-0.3, 0.0, 0, 0, 0]))
    assert r == pytest.approx(np.sqrt(1 / 0.9), abs=1e-3)  # d/dr r(1 - 0.3 r^2) = 1 - 0.9 r^2
    assert rd == pytest.approx(r * (1 - 0.3 * r**2), abs=1e-3)
