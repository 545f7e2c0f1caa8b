"""What `rig track` made of the committed example take (run once per test run: ``tracked_example``), against the
simulator's ground truth: the contract layout, accuracy, covered markers, the detail file, the CSV reader."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rig.groundtruth.io import COLUMNS, CONTRACT_COLUMNS, load_track_csv, read_track_h5
from tests.conftest import load_truth


def test_every_frame_has_a_row_in_the_contract_layout(tracked_example: Path, example_session: Path) -> None:
    with tracked_example.open(newline="") as fh:
        header = next(csv.reader(fh))
    assert tuple(header[:len(CONTRACT_COLUMNS)]) == CONTRACT_COLUMNS and tuple(header) == COLUMNS
    track = load_track_csv(tracked_example)
    n_truth = len(load_truth(example_session).xy_m)
    assert len(track.frame) == n_truth > 300
    assert np.array_equal(track.frame, np.arange(n_truth))
    assert np.all(np.isnan(track.position_room_m[~track.valid]))
    # Detected rows (the paper's rule) and, where detection failed, model fits of all four markers.
    assert np.all(track.markers[track.valid] == 4) and set(track.rule[track.valid]) <= {"all", "model"}
    assert np.sum(track.rule == "all") > 300


def test_accuracy_against_ground_truth(tracked_example: Path, example_session: Path) -> None:
    # Measured on this 800x600 MJPG take: RMS 0.22 mm, max 0.94 mm, 348 of 353 clear frames.
    truth, track = load_truth(example_session), load_track_csv(tracked_example)
    err_mm = 1000.0 * np.linalg.norm(track.position_room_m[track.valid, :2] - truth.xy_m[track.valid], axis=1)
    assert np.sqrt(np.mean(err_mm ** 2)) <= 2.0 and err_mm.max() <= 6.0, (np.sqrt(np.mean(err_mm ** 2)), err_mm.max())
    assert np.mean(track.valid[truth.clear]) >= 0.95
    assert np.nanmedian(track.reproj_px[track.valid]) < 0.2


def test_covered_marker_frames_are_invalid_by_default(tracked_example: Path, example_session: Path) -> None:
    truth, track = load_truth(example_session), load_track_csv(tracked_example)
    assert truth.covered.sum() >= 10  # the fixture take has a hand over the board for a while
    assert not track.valid[truth.covered].any()


def test_detail_file_keeps_corners_poses_and_settings(tracked_example: Path) -> None:
    track, attrs = read_track_h5(tracked_example.with_suffix(".h5"))
    csv_track = load_track_csv(tracked_example)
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
    assert tracked_example.with_name("take01_track.png").stat().st_size > 10_000


def test_track_csv_reader_names_the_problem(tmp_path: Path, tracked_example: Path) -> None:
    from nlos_core.errors import ConfigError

    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x_m,y_m\n0,1,2\n")
    with pytest.raises(ConfigError, match="missing column"):
        load_track_csv(bad)
    lines = tracked_example.read_text().splitlines()
    skipped = tmp_path / "skip.csv"
    skipped.write_text("\n".join([lines[0], lines[1], lines[3]]) + "\n")
    with pytest.raises(ConfigError, match=r"row 3\.frame"):
        load_track_csv(skipped)
    shutil.copy(tracked_example, tmp_path / "copy.csv")
    assert len(load_track_csv(tmp_path / "copy.csv").frame) == len(lines) - 1
