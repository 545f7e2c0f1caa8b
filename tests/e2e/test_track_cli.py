"""`rig track` runs on the committed example session: three markers on request, the whole-frame search, a
session folder, and the refusals. What the default run (``tracked_example``, made once per run) wrote is checked in
tests/stages/test_track.py."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from threadpoolctl import threadpool_info

from rig.cli import main
from rig.groundtruth.io import load_track_csv, read_track_h5
from rig.groundtruth.track import TrackConfig, run_track
from tests.conftest import load_truth, track_args


def test_fewer_markers_accepted_on_request_and_labelled(example_session: Path, tmp_path: Path) -> None:
    cal = example_session / "calibration"
    out = tmp_path / "partial.csv"

    def blas_threads() -> set[int]:
        return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}

    before, during = blas_threads(), set[int]()
    cv_before = cv2.getNumThreads()
    cv2.setNumThreads(2)  # a known count to see given back (restored below for the tests after this one)
    cv_during: list[int] = []

    def look(frame: np.ndarray) -> None:
        if not during:
            during.update(blas_threads())
            cv_during.append(cv2.getNumThreads())

    try:
        summary = run_track(example_session / "raw" / "take01" / "ceiling.avi", cal / "ceiling_camera_info.yaml",
                            cal / "room.yaml", cal / "head_board.yaml", out, config=TrackConfig(min_markers=3),
                            plot=False, also=look)
        cv_after = cv2.getNumThreads()
    finally:
        cv2.setNumThreads(cv_before)
    # BLAS and OpenCV keep to one thread beside the decode's while tracking (benchmarks/README.md), given back after.
    assert during == {1} and blas_threads() == before
    assert cv_during == [1] and cv_after == 2
    truth, track = load_truth(example_session), load_track_csv(out)
    partial = track.rule == "partial"
    assert summary.by_rule["partial"] == partial.sum() > 0
    assert np.all(track.markers[partial] == 3)
    assert track.valid[truth.covered].mean() > 0.9  # three markers still give the pose
    err_mm = 1000.0 * np.linalg.norm(track.position_room_m[partial, :2] - truth.xy_m[partial], axis=1)
    assert err_mm.max() < 6.0, err_mm.max()
    assert not (tmp_path / "partial_track.png").exists()


@pytest.mark.slow
def test_window_search_agrees_with_whole_frame_search(tracked_example: Path, example_session: Path,
                                                       tmp_path: Path) -> None:
    out = tmp_path / "full.csv"
    assert main(["track", "-q", "--no-roi", "--no-plot", *track_args(example_session), "--out", str(out)]) == 0
    roi, full = load_track_csv(tracked_example), load_track_csv(out)
    assert np.array_equal(roi.valid, full.valid)
    diff_mm = 1000.0 * np.abs(roi.position_room_m[roi.valid] - full.position_room_m[full.valid])
    # The window changes OpenCV's initial corners slightly, so the edge fit can start elsewhere.
    assert np.percentile(diff_mm, 99) < 0.05 and diff_mm.max() < 2.0
    detail, _ = read_track_h5(tracked_example.with_suffix(".h5"))
    assert np.mean(detail.search == 1) > 0.9  # most frames were found in the window


# ---------------------------------------------------------------------------------------------
# Refusals: a message naming the file, exit 2, nothing left behind


def refused(capsys: pytest.CaptureFixture[str], args: list[str], out: Path) -> str:
    code = main(["track", "-q", *args, "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    assert not list(out.parent.glob(out.stem + "*")), list(out.parent.iterdir())
    return err


def test_unreadable_video(example_session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "ceiling.avi"
    bad.write_bytes(b"not a video at all" * 100)
    err = refused(capsys, track_args(example_session, video=bad), tmp_path / "out" / "t.csv")
    assert str(bad) in err


def test_truncated_video(example_session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = example_session / "raw" / "take01" / "ceiling.avi"
    cut = tmp_path / "cut.avi"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    out = tmp_path / "out" / "t.csv"
    n = len(load_truth(example_session).xy_m)
    err = refused(capsys, track_args(example_session, video=cut), out)
    assert str(cut) in err and "truncated" in err and str(n) in err
    assert main(["track", "-q", "--allow-truncated", "--no-plot", *track_args(example_session, video=cut),
                 "--out", str(out)]) == 0
    track, attrs = read_track_h5(out.with_suffix(".h5"))
    assert 100 < len(track) < n and attrs["frames_expected"] == n


def test_timestamps_of_another_video(example_session: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    """The camera's frame numbers come from the video's own timestamps file: one with another count of frames (a
    different take's, a cut-off recording's) is refused before any decoding, as the sync refuses it."""
    rows = (example_session / "raw" / "take01" / "ceiling_timestamps.csv").read_text().splitlines()
    short = tmp_path / "other_timestamps.csv"
    short.write_text("\n".join(rows[:-40]) + "\n")
    err = refused(capsys, [*track_args(example_session), "--timestamps", str(short)], tmp_path / "t.csv")
    n = len(load_truth(example_session).xy_m)
    assert str(short) in err and f"has {n - 40} frames" in err and f"holds {n}" in err
    assert err.count("\n") == 1


def test_board_with_duplicate_ids(example_session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = yaml.safe_load((example_session / "calibration" / "head_board.yaml").read_text())
    data["markers"][1]["id"] = data["markers"][0]["id"]
    board = tmp_path / "board.yaml"
    board.write_text(yaml.safe_dump(data))
    err = refused(capsys, track_args(example_session, board=board), tmp_path / "t.csv")
    assert str(board) in err and "markers" in err and "duplicate" in err


def test_intrinsics_for_another_image_size(example_session: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    data = yaml.safe_load((example_session / "calibration" / "ceiling_camera_info.yaml").read_text())
    data["image_width"], data["image_height"] = 1920, 1080
    intr = tmp_path / "cam.yaml"
    intr.write_text(yaml.safe_dump(data))
    err = refused(capsys, track_args(example_session, intrinsics=intr), tmp_path / "t.csv")
    assert str(intr) in err and "1920x1080" in err and "800x600" in err


def test_missing_inputs_and_bad_options(example_session: Path, tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    err = refused(capsys, track_args(example_session, board=tmp_path / "nope.yaml"), tmp_path / "t.csv")
    assert "nope.yaml" in err
    err = refused(capsys, [*track_args(example_session), "--min-markers", "5"], tmp_path / "t.csv")
    assert "min_markers" in err and "4 markers" in err


def test_session_folder_tracks_every_take(example_session: Path, tracked_example: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "example"
    shutil.copytree(example_session, session)
    assert main(["track", "-q", "--no-plot", str(session)]) == 0
    assert "take01:" in capsys.readouterr().out
    out = session / "processed" / "take01" / "track.csv"
    # The same rows, but where the model fitted the board: there the session's exposure_ms (14 ms) seeds the blur,
    # not the standalone run's half frame, and the fit stops (0.05 mm steps) a little apart.
    ours, theirs = out.read_text().splitlines(), tracked_example.read_text().splitlines()
    assert len(ours) == len(theirs)
    assert [a for a in ours if ",model," not in a] == [b for b in theirs if ",model," not in b]
    a_model, b_model = load_track_csv(out), load_track_csv(tracked_example)
    assert np.array_equal(a_model.valid, b_model.valid) and np.array_equal(a_model.rule, b_model.rule)
    assert np.allclose(a_model.position_room_m[:, :2], b_model.position_room_m[:, :2], atol=3e-4, equal_nan=True)
    assert out.with_suffix(".h5").is_file()
    assert main(["track", "-q", str(session), "--room", "x.yaml"]) == 2
    assert "session folder" in capsys.readouterr().err
    assert main(["track", "-q", str(session), "--take", "take09"]) == 2
    assert "take09" in capsys.readouterr().err
    assert main(["track", "-q", str(example_session / "raw" / "take01" / "ceiling.avi")]) == 2
    assert "--intrinsics" in capsys.readouterr().err
