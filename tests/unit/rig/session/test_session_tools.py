"""rig.session.check: ``rig init`` (session folder from the template) and ``rig check`` (every problem)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.boards import load_board, load_charuco
from calibration.camera import CameraIntrinsics, save_camera_info
from nlos_core.errors import UserError
from rig.session.check import Problem, SessionReport
from rig.session.check import check_session as _check_session
from rig.session.init import init_session
from rig.session.manifest import load_session

VideoFactory = Callable[..., Path]
TimestampsFactory = Callable[..., Path]
ManifestEditor = Callable[[Path, Callable[[dict[str, Any]], None]], None]

# tiny_session (conftest): take walk01, wall 64x48 FFV1 25 fps 10 frames, ceiling 64x48 MJPG 30 fps 12 frames.


SETUP_KEYS = ("walking_area_m", "boards.head")


def check_session(folder: Path, **kwargs: Any) -> SessionReport:
    """rig check less the set-up check's warnings: tiny_session's 64x48 ceiling camera cannot see its room
    (that check has its own tests in test_walking_area.py); every other finding is kept."""
    report = _check_session(folder, **kwargs)
    kept = tuple(p for p in report.problems if not (p.ref == "calibration.room" and p.key in SETUP_KEYS))
    return dataclasses.replace(report, problems=kept)


def problems_at(report: SessionReport, key: str, severity: str = "error") -> list[Problem]:
    return [p for p in report.problems if p.key == key and p.severity == severity]


def only_problem(report: SessionReport) -> Problem:
    assert len(report.problems) == 1, report.format()
    return report.problems[0]


# ---------------------------------------------------------------------------------------------- init


def test_init_creates_the_layout_and_default_boards(tmp_path: Path) -> None:
    folder = tmp_path / "capture_sessions" / "lab01"
    manifest = init_session(folder)
    assert manifest == folder / "session.yaml"
    assert (folder / "calibration").is_dir() and (folder / "raw").is_dir()
    sess = load_session(folder, require_files=True)
    assert sess.name == "lab01"

    head = load_board(folder / "calibration/head_board.yaml")
    assert head.dictionary == "DICT_4X4_50" and head.marker_length_m == 0.08
    assert head.ids.tolist() == [0, 1, 2, 3]
    np.testing.assert_allclose(head.centers_m, [[-0.095, 0.095], [0.095, 0.095], [0.095, -0.095], [-0.095, -0.095]])
    floor = load_board(folder / "calibration/floor_board.yaml")
    assert floor.dictionary == "DICT_4X4_50" and floor.ids.tolist() == [10, 11, 12, 13]
    assert floor.marker_length_m == 0.15
    np.testing.assert_allclose(np.abs(floor.centers_m), 0.2)
    charuco = load_charuco(folder / "calibration/charuco_board.yaml")
    assert (charuco.squares_x, charuco.squares_y) == (7, 5)
    assert charuco.dictionary != head.dictionary  # no ChArUco marker can pass for a head marker


def test_init_then_check_is_clean(tmp_path: Path) -> None:
    init_session(tmp_path / "fresh")
    report = check_session(tmp_path / "fresh")
    assert report.ok and report.problems == (), report.format()
    assert "takes        none yet" in report.format()
    # ...but it says what is still to do instead of looking finished.
    todo = " ".join(report.todo)
    for key in ("calibration.ceiling_intrinsics", "calibration.room", "cameras.wall.pulse_roi_px",
                "cameras.ceiling.pulse_roi_px", "cameras.wall.crop", "takes:"):
        assert key in todo, todo
    assert "Still to do" in report.format() and "6 thing(s) still to do" in report.format()


def test_init_takes_an_explicit_name_that_yaml_would_misread(tmp_path: Path) -> None:
    init_session(tmp_path / "s", name="2024-05-01")
    assert load_session(tmp_path / "s").name == "2024-05-01"  # a string, not a date


def test_init_refuses_to_overwrite_a_session(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    init_session(folder)
    manifest = folder / "session.yaml"
    manifest.write_text(manifest.read_text(encoding="utf-8") + "# my edits\n", encoding="utf-8")
    before = manifest.read_text(encoding="utf-8")
    with pytest.raises(UserError, match=r"session\.yaml already exists: not overwriting it"):
        init_session(folder)
    assert manifest.read_text(encoding="utf-8") == before


def test_init_keeps_existing_board_files(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    board = folder / "calibration/head_board.yaml"
    board.parent.mkdir(parents=True)
    board.write_text("dictionary: DICT_6X6_50\nmarker_length_m: 0.1\nmarkers:\n  - {id: 7, center_m: [0, 0]}\n",
                     encoding="utf-8")
    init_session(folder)
    assert load_board(board).ids.tolist() == [7]


def test_init_refuses_a_file_in_place_of_the_folder(tmp_path: Path) -> None:
    (tmp_path / "s").write_text("", encoding="utf-8")
    with pytest.raises(UserError, match="is not a folder"):
        init_session(tmp_path / "s")


# --------------------------------------------------------------------------------------------- check


def test_complete_session_is_ok_and_summarised(tiny_session: Path) -> None:
    report = check_session(tiny_session)
    assert report.ok and report.problems == (), report.format()
    text = report.format()
    assert "Session 'tiny'" in text
    assert "4 m x 3 m" in text
    assert "64x48 @ 25 fps, FFV1 (lossless)" in text and "64x48 @ 30 fps, MJPG (lossy)" in text
    assert "walk01" in text
    assert "wall 10 frames (0.40 s" in text and "ceiling 12 frames (0.40 s" in text
    assert "timestamps 10 rows, 0 dropped" in text and "timestamps 12 rows, 0 dropped" in text
    assert "ceiling_intrinsics" in text and "64x48, reprojection 0.25 px" in text
    assert "No problems found." in text
    assert report.takes[0].wall.frames == 10 and report.takes[0].ceiling.frames == 12
    assert report.takes[0].wall.measured_fps == pytest.approx(25.0, rel=1e-3)


def test_several_problems_are_all_reported(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    def change(data: dict[str, Any]) -> None:
        data["cameras"]["wall"]["resolution"] = [80, 60]
        data["takes"][0]["ceiling_timestamps"] = "raw/walk01/lost.csv"

    edit_manifest(tiny_session, change)
    (tiny_session / "calibration/room.yaml").unlink()
    save_camera_info(tiny_session / "calibration/ceiling_camera_info.yaml",
                     CameraIntrinsics(640, 480, np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), np.zeros(5)))

    report = check_session(tiny_session)
    assert not report.ok
    manifest = tiny_session / "session.yaml"
    [resolution] = problems_at(report, "takes[0].wall")
    assert resolution.file == manifest
    assert "is 64x48, expected cameras.wall.resolution 80x60" in resolution.message
    [lost] = problems_at(report, "takes[0].ceiling_timestamps")
    assert "raw/walk01/lost.csv does not exist" in lost.message
    [room] = problems_at(report, "calibration.room")
    assert "room.yaml does not exist" in room.message
    [size] = problems_at(report, "image_width, image_height")
    assert size.file == tiny_session / "calibration/ceiling_camera_info.yaml"
    assert size.ref == "calibration.ceiling_intrinsics"
    assert "calibrated for 640x480, but cameras.ceiling.resolution is 64x48" in size.message
    # The wall crop/ROI defaults are null, so nothing else is wrong.
    assert len(report.errors) == 4, report.format()
    text = report.format()
    assert "4 errors, 0 warnings:" in text
    assert "error   session.yaml: takes[0].wall: raw/walk01/wall.mkv is 64x48" in text
    assert "room                 calibration/room.yaml MISSING" in text
    assert "timestamps MISSING" in text


@pytest.mark.parametrize("damage", ["garbage", "empty", "header only"])
def test_unreadable_video_is_an_error_not_a_traceback(tiny_session: Path, damage: str) -> None:
    video = tiny_session / "raw/walk01/ceiling.avi"
    data = video.read_bytes()
    video.write_bytes({"garbage": b"not a video at all " * 20, "empty": b"", "header only": data[:64]}[damage])
    report = check_session(tiny_session)
    [problem] = report.errors
    assert problem.file == video and problem.ref == "takes[0].ceiling"
    assert "cannot be opened as a video" in problem.message
    text = report.format()
    assert "ceiling unreadable, timestamps 12 rows" in text
    assert "raw/walk01/ceiling.avi: cannot be opened as a video" in text


@pytest.mark.parametrize(("camera", "video", "rows"), [("wall", "wall.mkv", 10), ("ceiling", "ceiling.avi", 12)])
def test_truncated_video_shows_as_a_frame_count_mismatch(tiny_session: Path, camera: str, video: str,
                                                         rows: int) -> None:
    path = tiny_session / "raw/walk01" / video
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # a recording killed mid-write: the first frames still decode
    report = check_session(tiny_session)
    cut, problem = report.errors  # the video against its container's count, then the timestamps against it
    assert cut.file == path and cut.ref == f"takes[0].{camera}" and "the file is cut short" in cut.message
    assert problem.file == tiny_session / f"raw/walk01/{camera}_timestamps.csv"
    assert problem.ref == f"takes[0].{camera}_timestamps"
    assert f"holds {rows} rows, expected one per video frame: raw/walk01/{video} holds" in problem.message
    frames = getattr(report.takes[0], camera).frames
    assert frames is not None and 0 < frames < rows


def test_gap_in_sensor_frames_is_a_warning_naming_the_drop(tiny_session: Path,
                                                           make_timestamps: TimestampsFactory) -> None:
    make_timestamps(tiny_session / "raw/walk01/wall_timestamps.csv", 10, 25.0, drops={4: 3, 7: 1})
    report = check_session(tiny_session)
    assert report.ok  # dropped frames are worth knowing, not a broken session
    warning = only_problem(report)
    assert warning.severity == "warning" and warning.key == "sensor_frame"
    assert warning.file == tiny_session / "raw/walk01/wall_timestamps.csv"
    assert warning.message == ("4 dropped frames: 3 after video frame 4 (sensor frames 1005-1007), "
                               "1 after video frame 7 (sensor frame 1011)")
    assert "timestamps 10 rows, 4 dropped" in report.format()
    assert report.takes[0].wall.measured_fps == pytest.approx(25.0, rel=1e-3)  # per sensor frame


def test_timestamps_at_a_lower_rate_than_set_are_a_warning(tiny_session: Path,
                                                            make_timestamps: TimestampsFactory) -> None:
    make_timestamps(tiny_session / "raw/walk01/ceiling_timestamps.csv", 12, 15.0, device=False)
    warning = only_problem(check_session(tiny_session))
    assert warning.severity == "warning"
    assert "frames arrived at 15.00 fps (median interval), expected 30 fps" in warning.message


def test_bad_timestamps_csv_is_an_error_naming_the_line(tiny_session: Path) -> None:
    csv = tiny_session / "raw/walk01/wall_timestamps.csv"
    lines = csv.read_text(encoding="utf-8").splitlines()
    lines[3] = "2,abc,1,2,3"
    csv.write_text("\n".join(lines) + "\n", encoding="utf-8")
    problem = only_problem(check_session(tiny_session))
    assert problem.severity == "error" and problem.file == csv and problem.key == "line 4"
    assert "expected 5 whole numbers" in problem.message


def test_timestamp_rows_must_match_the_frames(tiny_session: Path, make_timestamps: TimestampsFactory) -> None:
    make_timestamps(tiny_session / "raw/walk01/ceiling_timestamps.csv", 11, 30.0)
    problem = only_problem(check_session(tiny_session))
    assert problem.message == ("holds 11 rows, expected one per video frame: "
                               "raw/walk01/ceiling.avi holds 12 frames")


@pytest.mark.parametrize(("fps", "ok"), [(25.2, True), (25.3, False), (30.0, False)])
def test_video_fps_must_be_within_one_percent(tiny_session: Path, edit_manifest: ManifestEditor,
                                              fps: float, ok: bool) -> None:
    edit_manifest(tiny_session, lambda d: d["cameras"]["wall"].update(fps=fps))
    report = check_session(tiny_session)
    fps_problems = [p for p in report.errors if "plays at 25 fps" in p.message]
    assert (not fps_problems) == ok, report.format()
    if not ok:
        assert fps_problems[0].key == "takes[0].wall"
        assert f"expected cameras.wall.fps {fps:g} (within 1%)" in fps_problems[0].message


def test_codec_other_than_declared_is_a_warning(tiny_session: Path, make_video: VideoFactory,
                                                edit_manifest: ManifestEditor) -> None:
    make_video(tiny_session / "raw/walk01/wall.avi", "MJPG", 25.0, (64, 48), 10)
    edit_manifest(tiny_session, lambda d: d["takes"][0].update(wall="raw/walk01/wall.avi"))
    warning = only_problem(check_session(tiny_session))
    assert warning.severity == "warning" and warning.key == "takes[0].wall"
    assert "encoded as 'MJPG', expected cameras.wall.codec FFV1" in warning.message


def test_wall_auto_exposure_is_an_error_unless_allowed(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d["cameras"]["wall"]["settings"].update(auto_exposure=True))
    problem = only_problem(check_session(tiny_session))
    assert problem.severity == "error" and problem.key == "cameras.wall.settings.auto_exposure"
    assert "expected false" in problem.message and "allow_auto_exposure: true" in problem.message

    edit_manifest(tiny_session, lambda d: d["cameras"]["wall"].update(allow_auto_exposure=True))
    assert check_session(tiny_session).problems == ()


def test_exposure_longer_than_the_frame_is_a_warning(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d["cameras"]["ceiling"]["settings"].update(exposure_ms=40.0))
    warning = only_problem(check_session(tiny_session))
    assert warning.severity == "warning" and warning.key == "cameras.ceiling.settings.exposure_ms"
    assert "longer than the frame period 33.3 ms" in warning.message


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("pulse_roi_px", [60, 0, 8, 8], "x + w <= 64, y + h <= 48"),
    ("crop", {"square_px": [20, 10, 40]}, "x + size <= 64, y + size <= 48"),
    ("crop", {"quad_px": [[0, 0], [64, 0], [64, 49], [0, 48]]}, "0 <= x <= 64, 0 <= y <= 48"),
])
def test_regions_must_lie_inside_the_image(tiny_session: Path, edit_manifest: ManifestEditor,
                                          key: str, value: Any, expected: str) -> None:
    edit_manifest(tiny_session, lambda d: d["cameras"]["wall"].update({key: value}))
    problem = only_problem(check_session(tiny_session))
    assert problem.severity == "error" and problem.key.startswith(f"cameras.wall.{key}")
    assert "inside the 64x48 image of cameras.wall.resolution" in problem.message and expected in problem.message


def test_regions_inside_the_image_pass(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d["cameras"]["wall"].update(pulse_roi_px=[56, 40, 8, 8],
                                                                      crop={"square_px": [16, 0, 48]}))
    assert check_session(tiny_session).problems == ()


def test_room_size_must_match_the_manifest(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d.update(room_size_m=[5.0, 3.0]))
    problem = only_problem(check_session(tiny_session))
    assert problem.file == tiny_session / "calibration/room.yaml" and problem.key == "room_size_m"
    assert problem.message == "is [4.0, 3.0], but session.yaml room_size_m is [5.0, 3.0]"


def test_broken_board_file_names_its_key(tiny_session: Path) -> None:
    board = tiny_session / "calibration/floor_board.yaml"
    board.write_text("dictionary: DICT_4X4_50\nmarker_length_m: -1\nmarkers: []\n", encoding="utf-8")
    problem = only_problem(check_session(tiny_session))
    assert problem.file == board and problem.key == "marker_length_m" and problem.ref == "boards.floor"
    assert "expected a number > 0, got -1" in problem.message
    assert "calibration/floor_board.yaml: marker_length_m: expected a number > 0" in check_session(
        tiny_session).format()


def test_boards_sharing_ids_are_a_warning(tiny_session: Path) -> None:
    (tiny_session / "calibration/floor_board.yaml").write_text(
        "dictionary: DICT_4X4_50\nmarker_length_m: 0.1\nmarkers:\n  - {id: 2, center_m: [0, 0]}\n", encoding="utf-8")
    warning = only_problem(check_session(tiny_session))
    assert warning.severity == "warning" and warning.key == "boards.floor"
    assert "shares marker ids [2] of DICT_4X4_50 with the head board" in warning.message


def test_missing_files_are_each_reported_once(tiny_session: Path) -> None:
    for name in ("wall.mkv", "ceiling.avi"):
        (tiny_session / "raw/walk01" / name).unlink()
    report = check_session(tiny_session)
    assert [(p.key, p.message) for p in report.problems] == [
        ("takes[0].wall", "file raw/walk01/wall.mkv does not exist"),
        ("takes[0].ceiling", "file raw/walk01/ceiling.avi does not exist"),
    ]
    assert "wall MISSING, timestamps 10 rows" in report.format()


def test_uncalibrated_session_with_takes_warns(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d.pop("calibration"))
    report = check_session(tiny_session)
    assert report.ok
    assert [p.key for p in report.warnings] == ["calibration.ceiling_intrinsics", "calibration.room"]
    assert "ceiling_intrinsics   not set" in report.format()


def test_manifest_that_does_not_load_is_one_error_and_ends_the_check(tiny_session: Path,
                                                                     edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d["cameras"]["wall"].update(fps="fast"))
    (tiny_session / "raw/walk01/wall.mkv").unlink()  # not looked at: the check stops at the manifest
    report = check_session(tiny_session)
    problem = only_problem(report)
    assert report.session is None and not report.ok
    assert problem.file == tiny_session / "session.yaml" and problem.key == "cameras.wall.fps"
    assert problem.where == f"{tiny_session / 'session.yaml'}: cameras.wall.fps"
    assert "cannot be loaded" in report.format() and "expected a number, got a string ('fast')" in report.format()


def test_invalid_yaml_is_reported_with_its_line(tiny_session: Path) -> None:
    (tiny_session / "session.yaml").write_text("name: x\ntakes: [\n", encoding="utf-8")
    problem = only_problem(check_session(tiny_session))
    assert problem.key == "" and "is not valid YAML at line 3" in problem.message


def test_missing_session_folder_is_reported(tmp_path: Path) -> None:
    report = check_session(tmp_path / "nowhere")
    problem = only_problem(report)
    assert "no such session folder" in problem.message and str(tmp_path / "nowhere") in report.format()
