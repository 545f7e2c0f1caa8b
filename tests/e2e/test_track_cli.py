"""`rig track` on the committed example session, against the simulator's ground truth, and its refusals."""

from __future__ import annotations

import csv
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml

from rig.cli import main
from rig.groundtruth.io import COLUMNS, CONTRACT_COLUMNS, load_track_csv, read_track_h5
from rig.groundtruth.track import TrackConfig, run_track


@dataclass(frozen=True)
class Truth:
    xy_m: np.ndarray  # (N, 2) board origin at mid-exposure
    clear: np.ndarray  # (N,) whole board in view, no marker covered
    covered: np.ndarray  # (N,) some marker covered by a hand


def load_truth(session: Path, take: str = "take01") -> Truth:
    with (session / "truth" / take / "ceiling.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    xy = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    covered = np.array([bool(r["hidden_markers"]) for r in rows])
    clear = np.array([r["board_in_view"] == "1" for r in rows]) & ~covered
    return Truth(xy, clear, covered)


def track_args(session: Path, video: Path | None = None, board: Path | None = None,
               intrinsics: Path | None = None) -> list[str]:
    cal = session / "calibration"
    return [str(video or session / "raw" / "take01" / "ceiling.avi"),
            "--intrinsics", str(intrinsics or cal / "ceiling_camera_info.yaml"), "--room", str(cal / "room.yaml"),
            "--board", str(board or cal / "head_board.yaml")]


@pytest.fixture(scope="module")
def tracked(example_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("track") / "take01.csv"
    assert main(["track", "-q", *track_args(example_session), "--out", str(out)]) == 0
    return out


def test_every_frame_has_a_row_in_the_contract_layout(tracked: Path, example_session: Path) -> None:
    with tracked.open(newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header[:len(CONTRACT_COLUMNS)]) == CONTRACT_COLUMNS and tuple(header) == COLUMNS
    track = load_track_csv(tracked)
    n_truth = len(load_truth(example_session).xy_m)
    assert len(track.frame) == n_truth > 300
    assert np.array_equal(track.frame, np.arange(n_truth))
    assert np.all(np.isnan(track.position_room_m[~track.valid]))
    assert np.all(track.markers[track.valid] == 4) and set(track.rule[track.valid]) == {"all"}


def test_accuracy_against_ground_truth(tracked: Path, example_session: Path) -> None:
    # Measured on this 800x600 MJPG take: RMS 0.22 mm, max 0.94 mm, 348 of 353 clear frames.
    truth, track = load_truth(example_session), load_track_csv(tracked)
    err_mm = 1000.0 * np.linalg.norm(track.position_room_m[track.valid, :2] - truth.xy_m[track.valid], axis=1)
    assert np.sqrt(np.mean(err_mm ** 2)) <= 2.0 and err_mm.max() <= 6.0, (np.sqrt(np.mean(err_mm ** 2)), err_mm.max())
    assert np.mean(track.valid[truth.clear]) >= 0.95
    assert np.nanmedian(track.reproj_px[track.valid]) < 0.2


def test_covered_marker_frames_are_invalid_by_default(tracked: Path, example_session: Path) -> None:
    truth, track = load_truth(example_session), load_track_csv(tracked)
    assert truth.covered.sum() >= 10  # the fixture take has a hand over the board for a while
    assert not track.valid[truth.covered].any()


def test_fewer_markers_accepted_on_request_and_labelled(example_session: Path, tmp_path: Path) -> None:
    cal = example_session / "calibration"
    out = tmp_path / "partial.csv"
    summary = run_track(example_session / "raw" / "take01" / "ceiling.avi", cal / "ceiling_camera_info.yaml",
                        cal / "room.yaml", cal / "head_board.yaml", out, config=TrackConfig(min_markers=3), plot=False)
    truth, track = load_truth(example_session), load_track_csv(out)
    partial = track.rule == "partial"
    assert summary.by_rule["partial"] == partial.sum() > 0
    assert np.all(track.markers[partial] == 3)
    assert track.valid[truth.covered].mean() > 0.9  # three markers still give the pose
    err_mm = 1000.0 * np.linalg.norm(track.position_room_m[partial, :2] - truth.xy_m[partial], axis=1)
    assert err_mm.max() < 6.0, err_mm.max()
    assert not (tmp_path / "partial_track.png").exists()


def test_detail_file_keeps_corners_poses_and_settings(tracked: Path) -> None:
    track, attrs = read_track_h5(tracked.with_suffix(".h5"))
    csv_track = load_track_csv(tracked)
    n = len(csv_track.frame)
    assert track.corners_px.shape == (n, 4, 4, 2) and track.T_cam_from_board.shape == (n, 4, 4)
    assert track.ids.tolist() == [0, 1, 2, 3]
    assert np.array_equal(track.valid, csv_track.valid)
    assert np.allclose(track.position_room_m[track.valid], csv_track.position_room_m[csv_track.valid], atol=1e-5)
    assert np.all(np.isnan(track.corners_px[~track.detected]))
    assert np.isfinite(track.corners_px[track.detected]).all()
    # The pose maps the board origin to the recorded room position through room.yaml; z is the head height.
    assert np.all((track.position_room_m[track.valid, 2] > 1.6) & (track.position_room_m[track.valid, 2] < 1.9))
    config = json.loads(attrs["config"])
    assert config["min_markers"] == 0 and attrs["frames"] == n and attrs["video"].endswith("ceiling.avi")
    assert tracked.with_name("take01_track.png").stat().st_size > 10_000


def test_window_search_agrees_with_whole_frame_search(tracked: Path, example_session: Path, tmp_path: Path) -> None:
    out = tmp_path / "full.csv"
    assert main(["track", "-q", "--no-roi", "--no-plot", *track_args(example_session), "--out", str(out)]) == 0
    roi, full = load_track_csv(tracked), load_track_csv(out)
    assert np.array_equal(roi.valid, full.valid)
    diff_mm = 1000.0 * np.abs(roi.position_room_m[roi.valid] - full.position_room_m[full.valid])
    # The window changes OpenCV's initial corners slightly, so the edge fit can start elsewhere.
    assert np.percentile(diff_mm, 99) < 0.05 and diff_mm.max() < 2.0
    detail, _ = read_track_h5(tracked.with_suffix(".h5"))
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


def test_track_csv_reader_names_the_problem(tmp_path: Path, tracked: Path) -> None:
    from nlos_core.errors import ConfigError

    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x_m,y_m\n0,1,2\n")
    with pytest.raises(ConfigError, match="missing column"):
        load_track_csv(bad)
    lines = tracked.read_text().splitlines()
    skipped = tmp_path / "skip.csv"
    skipped.write_text("\n".join([lines[0], lines[1], lines[3]]) + "\n")
    with pytest.raises(ConfigError, match=r"row 3\.frame"):
        load_track_csv(skipped)
    shutil.copy(tracked, tmp_path / "copy.csv")
    assert len(load_track_csv(tmp_path / "copy.csv").frame) == len(lines) - 1


def test_session_folder_tracks_every_take(example_session: Path, tracked: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "example"
    shutil.copytree(example_session, session)
    assert main(["track", "-q", "--no-plot", str(session)]) == 0
    assert "take01:" in capsys.readouterr().out
    out = session / "processed" / "take01" / "track.csv"
    assert out.read_text() == tracked.read_text()
    assert out.with_suffix(".h5").is_file()
    assert main(["track", "-q", str(session), "--room", "x.yaml"]) == 2
    assert "session folder" in capsys.readouterr().err
    assert main(["track", "-q", str(session), "--take", "take09"]) == 2
    assert "take09" in capsys.readouterr().err
    assert main(["track", "-q", str(example_session / "raw" / "take01" / "ceiling.avi")]) == 2
    assert "--intrinsics" in capsys.readouterr().err
