"""``rig calibrate room`` end to end on real files: the example floor board, measured points, refusals."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from calibration.boards import MarkerBoard, load_board, save_board
from calibration.camera import load_camera_info
from calibration.room import RigidTransform, load_room, load_transform, rotation_angle_deg
from nlos_core.errors import UserError
from rig.calibrate.room import calibrate_room, load_floor_points
from rig.cli import main
from rig.media.video import VideoWriter

CONTRACT_EXTRAS = ("residual_px", "residual_max_px", "points_used", "markers_used", "method", "source",
                   "intrinsics", "calibrated_at")


@pytest.fixture(scope="module")
def cal(example_session: Path) -> Path:
    return example_session / "calibration"


@pytest.fixture(scope="module")
def truth(example_session: Path) -> RigidTransform:
    return load_room(example_session / "truth" / "room.yaml").T_room_from_cam


def run(capsys: pytest.CaptureFixture[str], *args: object) -> tuple[int, str, str]:
    code = main(["calibrate", "room", *map(str, args)])
    out = capsys.readouterr()
    return code, out.out, out.err


def board_args(cal: Path, image: Path | None = None) -> list[str]:
    return [str(image or cal / "floor_board.png"), "--intrinsics", str(cal / "ceiling_camera_info.yaml"),
            "--board", str(cal / "floor_board.yaml"), "--room-size", "3", "2.5"]


def assert_close(T: RigidTransform, T_true: RigidTransform, max_mm: float, max_deg: float) -> None:
    err_mm = 1000.0 * float(np.linalg.norm(T.translation_m - T_true.translation_m))
    err_deg = rotation_angle_deg(T.rotation, T_true.rotation)
    assert err_mm < max_mm and err_deg < max_deg, (err_mm, err_deg)


# ---------------------------------------------------------------------------------------------
# Floor board


def test_board_pose_file(cal: Path, truth: RigidTransform, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "room.yaml"
    code, stdout, stderr = run(capsys, *board_args(cal), "--board-pose", cal / "floor_board_pose.yaml", "--out", out)
    assert code == 0, stderr
    assert "residual" in stdout and "above the floor" in stdout and "tilt" in stdout
    room = load_room(out)
    assert room.room_size_m == (3.0, 2.5)
    # 9.0 mm, 0.17 deg measured (see tests/unit/calibration/test_room_pose.py).
    assert_close(room.T_room_from_cam, truth, 13.0, 0.25)
    data = yaml.safe_load(out.read_text())
    assert set(CONTRACT_EXTRAS) <= set(data)
    assert data["method"] == "board" and data["points_used"] == 16 and data["markers_used"] == 4
    assert data["residual_px"] < 0.1 and data["residual_max_px"] >= data["residual_px"]
    assert data["source"].endswith("floor_board.png") and data["intrinsics"].endswith("ceiling_camera_info.yaml")
    check = cv2.imread(str(tmp_path / "room_check.png"))
    assert check is not None and check.shape == (1200, 1600, 3)


def test_board_at_inline_matches_the_pose_file(cal: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    T = load_transform(cal / "floor_board_pose.yaml", "board_to_room")
    yaw_deg = math.degrees(math.atan2(T.rotation[1, 0], T.rotation[0, 0]))
    x, y = T.translation_m[:2]
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    assert run(capsys, *board_args(cal), "--board-pose", cal / "floor_board_pose.yaml", "--out", a,
               "--no-plot")[0] == 0
    assert run(capsys, *board_args(cal), "--board-at", x, y, yaw_deg, "--out", b, "--no-plot")[0] == 0
    assert not (tmp_path / "a_check.png").exists()
    assert_close(load_room(b).T_room_from_cam, load_room(a).T_room_from_cam, 1e-3, 1e-5)
    assert yaml.safe_load(b.read_text())["board_pose"]["translation_m"][:2] == pytest.approx([x, y])


def test_video_source_averages_frames(cal: Path, truth: RigidTransform, tmp_path: Path,
                                      rng: np.random.Generator) -> None:
    image = cv2.imread(str(cal / "floor_board.png"))
    assert image is not None
    video = tmp_path / "floor.mkv"
    with VideoWriter(video, "FFV1", 10.0, (image.shape[1], image.shape[0])) as writer:
        for _ in range(6):
            noisy = np.clip(image + rng.normal(0.0, 2.0, image.shape), 0, 255).astype(np.uint8)
            writer.write(noisy)
    report = calibrate_room(video, cal / "ceiling_camera_info.yaml", board_path=cal / "floor_board.yaml",
                            board_pose_path=cal / "floor_board_pose.yaml", room_size_m=(3.0, 2.5),
                            out_path=tmp_path / "room.yaml", plot=False)
    assert report.frames_used == 6 and report.method == "board"
    assert_close(report.room.T_room_from_cam, truth, 13.0, 0.25)
    assert load_room(tmp_path / "room.yaml").extra is not None


# ---------------------------------------------------------------------------------------------
# Measured floor points


def true_points(example_session: Path) -> tuple[np.ndarray, np.ndarray]:
    """-> (N, 2) room x, y of floor points over the room and their (N, 2) true pixels."""
    cam = load_camera_info(example_session / "calibration" / "ceiling_camera_info.yaml")
    T = load_room(example_session / "truth" / "room.yaml").T_room_from_cam
    g = np.stack(np.meshgrid([0.25, 1.0, 1.75, 2.75], [0.25, 1.25, 2.25]), axis=-1).reshape(-1, 2)
    px = cam.project(T.inverse().apply(np.column_stack([g, np.zeros(len(g))])))
    return g, px


def test_points_csv_via_cli(example_session: Path, cal: Path, truth: RigidTransform, tmp_path: Path,
                            capsys: pytest.CaptureFixture[str]) -> None:
    xy_m, px = true_points(example_session)
    lines = ["# tape-measured floor points", "name,x_m,y_m,u_px,v_px"]
    lines += [f"p{i},{x:.4f},{y:.4f},{u:.3f},{v:.3f}" for i, ((x, y), (u, v)) in enumerate(zip(xy_m, px, strict=True))]
    points = tmp_path / "points.csv"
    points.write_text("\n".join(lines) + "\n")
    out = tmp_path / "room.yaml"
    code, stdout, stderr = run(capsys, cal / "floor_board.png", "--intrinsics", cal / "ceiling_camera_info.yaml",
                               "--points", points, "--room-size", "3", "2.5", "--out", out)
    assert code == 0, stderr
    assert "12 measured points" in stdout
    # Only the rounding of the file's numbers (1e-4 m, 1e-3 px) is left.
    assert_close(load_room(out).T_room_from_cam, truth, 1.0, 0.02)
    data = yaml.safe_load(out.read_text())
    assert data["method"] == "points" and data["markers_used"] == 0 and data["residual_px"] < 0.01
    assert (tmp_path / "room_check.png").is_file()


def test_points_yaml_file(example_session: Path, tmp_path: Path) -> None:
    xy_m, px = true_points(example_session)
    items: list[object] = [{"name": f"p{i}", "x_m": float(x), "y_m": float(y), "u_px": float(u), "v_px": float(v)}
             for i, ((x, y), (u, v)) in enumerate(zip(xy_m, px, strict=True))]
    items[0] = [float(xy_m[0, 0]), float(xy_m[0, 1]), float(px[0, 0]), float(px[0, 1])]
    path = tmp_path / "points.yaml"
    path.write_text(yaml.safe_dump({"points": items}))
    points = load_floor_points(path)
    assert points.points_room_m.shape == (12, 3) and np.allclose(points.points_px, px)
    assert points.names[1] == "p1"


def test_fewer_than_four_points_refused(example_session: Path, cal: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    xy_m, px = true_points(example_session)
    points = tmp_path / "points.csv"
    points.write_text("x_m,y_m,u_px,v_px\n" + "".join(f"{x},{y},{u},{v}\n" for (x, y), (u, v) in
                                                       zip(xy_m[:3], px[:3], strict=True)))
    out = tmp_path / "room.yaml"
    code, _, stderr = run(capsys, cal / "floor_board.png", "--intrinsics", cal / "ceiling_camera_info.yaml",
                          "--points", points, "--room-size", "3", "2.5", "--out", out)
    assert code == 2 and "at least 4" in stderr and str(points) in stderr
    assert not out.exists() and not (tmp_path / "room_check.png").exists()


def test_points_file_errors_name_the_line(cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    points = tmp_path / "points.csv"
    points.write_text("x_m,y_m,u_px,v_px\n0,0,1,2\n1,0,oops,3\n")
    code, _, stderr = run(capsys, cal / "floor_board.png", "--intrinsics", cal / "ceiling_camera_info.yaml",
                          "--points", points, "--room-size", "3", "2.5", "--out", tmp_path / "r.yaml")
    assert code == 2 and "line 3" in stderr and "u_px" in stderr


# ---------------------------------------------------------------------------------------------
# Refusals


def test_blank_image_board_not_found(cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((600, 800, 3), 128, np.uint8))
    out = tmp_path / "room.yaml"
    code, _, stderr = run(capsys, *board_args(cal, blank), "--board-pose", cal / "floor_board_pose.yaml",
                          "--out", out)
    assert code == 2 and "Traceback" not in stderr
    assert str(blank) in stderr and "not found" in stderr and "no ArUco marker" in stderr
    assert "DICT_4X4_50 ids [10, 11, 12, 13]" in stderr
    assert not out.exists() and not (tmp_path / "room_check.png").exists()


def test_wrong_dictionary_says_what_was_seen(cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    board = load_board(cal / "floor_board.yaml")
    wrong = tmp_path / "board_5x5.yaml"
    save_board(wrong, MarkerBoard("DICT_5X5_50", board.marker_length_m, board.ids, board.centers_m))
    args = board_args(cal)
    args[args.index("--board") + 1] = str(wrong)
    out = tmp_path / "room.yaml"
    code, _, stderr = run(capsys, *args, "--board-pose", cal / "floor_board_pose.yaml", "--out", out)
    assert code == 2
    assert "DICT_5X5_50" in stderr and "DICT_4X4_1000 ids [10, 11, 12, 13]" in stderr
    assert "wrong dictionary" in stderr
    assert not out.exists()


def test_image_size_must_match_intrinsics(cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    small = tmp_path / "small.png"
    image = cv2.imread(str(cal / "floor_board.png"))
    assert image is not None
    cv2.imwrite(str(small), cv2.resize(image, (640, 480)))
    out = tmp_path / "room.yaml"
    code, _, stderr = run(capsys, *board_args(cal, small), "--board-pose", cal / "floor_board_pose.yaml",
                          "--out", out)
    assert code == 2
    assert str(small) in stderr and "ceiling_camera_info.yaml" in stderr
    assert "640x480" in stderr and "800x600" in stderr
    assert not out.exists()


def test_ambiguous_single_marker_refused(cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    board = load_board(cal / "floor_board.yaml")
    one = tmp_path / "one_marker.yaml"
    save_board(one, MarkerBoard(board.dictionary, board.marker_length_m, board.ids[:1], board.centers_m[:1]))
    args = board_args(cal)
    args[args.index("--board") + 1] = str(one)
    out = tmp_path / "room.yaml"
    code, _, stderr = run(capsys, *args, "--board-pose", cal / "floor_board_pose.yaml", "--out", out)
    assert code == 2 and "ambiguous" in stderr and "floor_board.png" in stderr
    assert not out.exists() and not (tmp_path / "room_check.png").exists()


def test_reference_options_are_checked(cal: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "room.yaml"
    code, _, stderr = run(capsys, *board_args(cal), "--out", out)
    assert code == 2 and "--board-pose" in stderr and "--board-at" in stderr
    code, _, stderr = run(capsys, *board_args(cal), "--board-pose", cal / "floor_board_pose.yaml",
                          "--points", tmp_path / "p.csv", "--out", out)
    assert code == 2 and "not both" in stderr
    with pytest.raises(UserError, match="room size"):
        calibrate_room(cal / "floor_board.png", cal / "ceiling_camera_info.yaml", board_path=cal / "floor_board.yaml",
                       board_pose_path=cal / "floor_board_pose.yaml", room_size_m=(0.0, 2.5), out_path=out)
    assert not out.exists()


def test_fresh_simulated_session_is_right_or_refused(sim_session: Path, tmp_path: Path) -> None:
    # The tiny preset's floor board is small (640x480, markers ~12 px, 2 of 4 detected): with OpenCV's
    # corners the pose was ambiguous (best solution 515 mm off) and refused; with edge-refined corners
    # it is found 32 mm off, with a warning about the missing markers. Either way never written wrong.
    cal, out = sim_session / "calibration", tmp_path / "room.yaml"
    truth = load_room(sim_session / "truth" / "room.yaml")
    try:
        report = calibrate_room(cal / "floor_board.png", cal / "ceiling_camera_info.yaml",
                                board_path=cal / "floor_board.yaml", board_pose_path=cal / "floor_board_pose.yaml",
                                room_size_m=truth.room_size_m, out_path=out)
    except UserError as exc:
        assert "ambiguous" in str(exc) or "not found" in str(exc), str(exc)
        assert not out.exists()
        return
    assert_close(report.room.T_room_from_cam, truth.T_room_from_cam, 45.0, 1.0)
    assert any("not detected" in w for w in report.pose.warnings)


# ---------------------------------------------------------------------------------------------
# Set-up check: the walking area at head height in the new pose's view


def test_setup_check_warns_and_draws_the_walking_area(example_session: Path, cal: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    pose = ["--board-pose", str(cal / "floor_board_pose.yaml")]
    out = tmp_path / "room.yaml"
    # The example's own walking area (the room less 0.4 m) at its subject's 1.7 m: in view, markers large enough.
    code, stdout, stderr = run(capsys, *board_args(cal), *pose, "--out", out, "--session", example_session)
    assert code == 0, stderr
    assert "walking area [0.4, 0.4, 2.6, 2.1] m at head height 1.7 m: 100% in view" in stdout
    assert "the detector needs 15.0 px" in stdout and "outside the ceiling camera's view" not in stdout
    kept = yaml.safe_load(out.read_text())["setup_check"]  # room.yaml keeps what the check found
    assert kept["walking_area_m"] == [0.4, 0.4, 2.6, 2.1] and kept["warnings"] == []
    assert kept["heights"][0]["head_height_m"] == 1.7 and kept["heights"][0]["fraction_in_view"] == 1.0
    assert kept["heights"][0]["smallest_marker_px"] > kept["heights"][0]["detector_min_marker_px"] == 15.0

    # Out to the walls with a tall subject: a warning that says how much, which sides and what to do; the check
    # image draws the area at head height in red where the board cannot be measured, green where it can.
    code, stdout, stderr = run(capsys, *board_args(cal), *pose, "--out", out, "--session", example_session,
                               "--walking-area", "0", "0", "3", "2.5", "--head-height", "1.9")
    assert code == 0, stderr
    (warning,) = [line for line in stdout.splitlines() if "outside the ceiling camera's view" in line]
    assert warning.startswith("  warning: ") and "of the walking area [0.00, 0.00, 3.00, 2.50] m at head height " \
                                                  "1.9 m" in warning
    assert "the y0 side (y = 0 m) 100% out" in warning and "make walking_area_m smaller (e.g. [" in warning
    kept = yaml.safe_load(out.read_text())["setup_check"]
    assert [w in warning for w in kept["warnings"]] == [True] and kept["heights"][0]["fraction_in_view"] < 1.0
    check = cv2.imread(str(tmp_path / "room_check.png"))
    assert check is not None
    red = (check[..., 2] > 200) & (check[..., 1] < 60) & (check[..., 0] < 60)
    green = (check[..., 1] > 150) & (check[..., 2] < 60) & (check[..., 0] < 60)
    assert red.sum() > 500 and green.sum() > 500


def test_setup_check_finds_the_session_from_out_or_says_how_to_ask(example_session: Path, cal: Path, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    pose = ["--board-pose", str(cal / "floor_board_pose.yaml")]
    code, stdout, _ = run(capsys, *board_args(cal), *pose, "--out", tmp_path / "room.yaml")
    assert code == 0 and "no set-up check: give --session SESSION or --head-board FILE" in stdout

    # ROOM.yaml written into SESSION/calibration/: that session's walking area and head board are used.
    session = tmp_path / "lab"
    (session / "calibration").mkdir(parents=True)
    (session / "session.yaml").write_text((example_session / "session.yaml").read_text())
    (session / "calibration" / "head_board.yaml").write_text((cal / "head_board.yaml").read_text())
    code, stdout, _ = run(capsys, *board_args(cal), *pose, "--out", session / "calibration" / "room.yaml")
    assert code == 0 and "walking area [0.4, 0.4, 2.6, 2.1] m at head height 1.7 m" in stdout

    code, _, stderr = run(capsys, *board_args(cal), *pose, "--out", tmp_path / "bad.yaml",
                          "--head-board", cal / "head_board.yaml", "--head-height", "4")
    assert code == 2 and "--head-height must be the head board's height above the floor, 0.3..2.5 m" in stderr
    assert "Traceback" not in stderr and not (tmp_path / "bad.yaml").exists()
