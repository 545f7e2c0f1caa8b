"""``rig calibrate intrinsics`` end to end on real files: the written camera_info, the plot, and user errors."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from PIL import Image

from calibration.camera import load_camera_info
from rig.calibrate.intrinsics import calibrate_intrinsics, format_report
from rig.cli import main
from rig.media.video import iter_frames


@pytest.fixture(scope="module")
def video(example_session: Path) -> Path:
    return example_session / "calibration" / "charuco.avi"


@pytest.fixture(scope="module")
def board(example_session: Path) -> Path:
    return example_session / "calibration" / "charuco_board.yaml"


def calibrate(*args: str | Path) -> list[str]:
    return ["calibrate", "intrinsics", *(str(a) for a in args)]


def assert_failed_cleanly(code: int, err: str, out_dir: Path, *names: str) -> None:
    assert code == 2, err
    assert "Traceback" not in err
    for name in names:
        assert name in err, err
    assert list(out_dir.iterdir()) == [], "nothing may be left behind"


def test_cli_writes_camera_info_with_provenance_and_a_plot(tmp_path: Path, video: Path, board: Path,
                                                            example_session: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cal" / "ceiling_camera_info.yaml"
    assert main(calibrate(video, "--board", board, "--out", out, "-q", "--name", "ceil")) == 0
    printed = capsys.readouterr().out
    assert "RMS reprojection error" in printed and "WARNING" not in printed

    cam = load_camera_info(out)
    truth = load_camera_info(example_session / "truth" / "ceiling_camera_info.yaml")
    assert cam.name == "ceil" and cam.size == truth.size
    assert abs(cam.K[0, 0] / truth.K[0, 0] - 1) < 0.005
    raw = yaml.safe_load(out.read_text())
    # The contract's keys, exactly as other tools read them.
    assert raw["distortion_model"] == "plumb_bob"
    assert raw["camera_matrix"]["rows"] == 3 and len(raw["camera_matrix"]["data"]) == 9
    assert raw["distortion_coefficients"]["cols"] == 5 and len(raw["distortion_coefficients"]["data"]) == 5
    assert raw["reprojection_error_px"] < 0.5
    assert raw["views_rejected"] == [] and raw["source"] == "charuco.avi" and raw["board"] == board.name
    assert raw["views_used"] == raw["frames_used"] == len(raw["view_frames"]) >= 20
    assert 0.8 < raw["coverage"] <= 1.0 and "calibrated_at" in raw and raw["warnings"] == []
    # The agreed extra key: the full covariance of the 9 parameters; the true values within a few of its sigmas.
    cov = raw["intrinsics_covariance"]
    assert cov["names"][:4] == ["fx", "fy", "cx", "cy"] and len(cov["matrix"]) == len(cov["names"]) == 9
    std = np.sqrt(np.diag(np.array(cov["matrix"])))
    assert 0 < std[0] < 3 and 0 < std[2] < 3
    assert abs(cam.K[0, 0] - truth.K[0, 0]) < 4 * std[0] and abs(cam.K[0, 2] - truth.K[0, 2]) < 4 * std[2]
    plot = tmp_path / "cal" / "ceiling_camera_info_coverage.png"
    with Image.open(plot) as im:
        assert im.size[0] > 600
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name, plot.name]


def test_image_folder_and_report(tmp_path: Path, video: Path, board: Path) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for i, frame in iter_frames(video, stop=14):
        cv2.imwrite(str(images / f"img_{i:03d}.{'png' if i % 2 else 'jpg'}"), frame)
    (images / "notes.txt").write_text("not an image")
    out = tmp_path / "cam.yaml"
    run = calibrate_intrinsics(images, board, out, progress=False, plot=False)
    assert run.frames_read == 14 and run.plot_path is None
    raw = yaml.safe_load(out.read_text())
    assert raw["images_used"][0] == "img_000.jpg" and raw["source"] == "images"
    report = format_report(run)
    assert "img_013.png" in report and "coverage" in report and "err_px" in report
    assert len(report.splitlines()) >= len(run.result.frames_used) + 5


def test_image_of_another_size_is_named(tmp_path: Path, video: Path, board: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    images = tmp_path / "images"
    images.mkdir()
    for i, frame in iter_frames(video, stop=5):
        cv2.imwrite(str(images / f"{i}.png"), frame if i != 3 else frame[:500])
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = main(calibrate(images, "--board", board, "--out", out_dir / "cam.yaml", "-q"))
    assert_failed_cleanly(code, capsys.readouterr().err, out_dir, "3.png", "800x500")


def test_empty_image_folder(tmp_path: Path, board: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = main(calibrate(tmp_path / "empty", "--board", board, "--out", out_dir / "cam.yaml", "-q"))
    assert_failed_cleanly(code, capsys.readouterr().err, out_dir, "empty", "no images")


def test_truncated_and_unreadable_videos_fail_without_traceback(tmp_path: Path, video: Path, board: Path) -> None:
    truncated = tmp_path / "cut.avi"
    truncated.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    junk = tmp_path / "junk.avi"
    junk.write_bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    for bad, why in ((truncated, "truncated"), (junk, "cannot be opened")):
        proc = subprocess.run([sys.executable, "-m", "rig.cli", *calibrate(bad, "--board", board, "--out",
                                                                             out_dir / "cam.yaml", "-q")],
                              capture_output=True, text=True, timeout=120)
        assert_failed_cleanly(proc.returncode, proc.stderr, out_dir, bad.name, why)


def test_wrong_dictionary_gives_the_hint(tmp_path: Path, video: Path, board: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    wrong = tmp_path / "wrong_board.yaml"
    wrong.write_text(board.read_text().replace("DICT_5X5_100", "DICT_4X4_50"))
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = main(calibrate(video, "--board", wrong, "--out", out_dir / "cam.yaml", "-q"))
    err = capsys.readouterr().err
    assert_failed_cleanly(code, err, out_dir, "0 of 30 frames", "found markers of DICT_5X5_100",
                          "board file says DICT_4X4_50")


def test_missing_board_file_and_missing_option(tmp_path: Path, video: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = main(calibrate(video, "--board", tmp_path / "nope.yaml", "--out", out_dir / "cam.yaml"))
    assert_failed_cleanly(code, capsys.readouterr().err, out_dir, "nope.yaml", "does not exist")
    with pytest.raises(SystemExit) as exc:
        main(calibrate(video, "--out", out_dir / "cam.yaml"))
    assert exc.value.code == 2 and "--board" in capsys.readouterr().err


def test_source_that_does_not_exist(tmp_path: Path, board: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    code = main(calibrate(tmp_path / "missing.avi", "--board", board, "--out", out_dir / "cam.yaml"))
    assert_failed_cleanly(code, capsys.readouterr().err, out_dir, "missing.avi", "does not exist")


def test_quality_warnings_are_printed_and_stored(tmp_path: Path, video: Path, board: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    # Five frames only: calibrated, but with the few-views warning (exit 0, documented in --help).
    few = tmp_path / "few"
    few.mkdir()
    for i, frame in iter_frames(video, stop=5):
        cv2.imwrite(str(few / f"{i}.png"), frame)
    out = tmp_path / "cam.yaml"
    assert main(calibrate(few, "--board", board, "--out", out, "-q", "--no-plot")) == 0
    assert "WARNING: only 5 views" in capsys.readouterr().out
    assert any("only 5 views" in w for w in yaml.safe_load(out.read_text())["warnings"])
    assert not (tmp_path / "cam_coverage.png").exists()


def test_help_documents_the_exit_status(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["calibrate", "intrinsics", "--help"])
    text = capsys.readouterr().out
    assert "Exit status" in text and "WARNING" in text and "--max-views" in text


def test_existing_output_survives_a_failed_run(tmp_path: Path, board: Path, video: Path) -> None:
    out = tmp_path / "cam.yaml"
    shutil.copy(board, out)  # any earlier file
    before = out.read_text()
    (tmp_path / "empty").mkdir()
    assert main(calibrate(tmp_path / "empty", "--board", board, "--out", out, "-q")) == 2
    assert out.read_text() == before
