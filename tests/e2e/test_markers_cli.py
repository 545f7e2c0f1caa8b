"""``rig markers``: printable sheets at true scale, read back and detected with OpenCV."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from calibration.boards import MarkerBoard, aruco_dictionary, load_board, load_charuco
from rig.calibrate.markers import SheetError, marker_side_px, quiet_zone_warnings, render_sheet
from rig.cli import main

DPI = 150.0  # enough modules per marker for detection, and quick


@pytest.fixture(scope="module")
def sheets(example_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sheets")
    boards = [example_session / "calibration" / f"{n}.yaml" for n in ("head_board", "floor_board", "charuco_board")]
    assert main(["markers", *map(str, boards), "--out", str(out), "--dpi", str(DPI)]) == 0
    return out


def read_sheet(path: Path) -> tuple[np.ndarray, tuple[float, float]]:
    with Image.open(path) as im:
        dpi = im.info["dpi"]
        gray = np.asarray(im.convert("L"))
    return gray, dpi


def detect(gray: np.ndarray, dictionary: str) -> tuple[np.ndarray, np.ndarray]:
    """-> ((M,) ids, (M, 4, 2) corners px)."""
    detector = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(gray)
    assert ids is not None
    return ids.reshape(-1), np.asarray(corners).reshape(-1, 4, 2)


@pytest.mark.parametrize("name", ["head_board", "floor_board"])
def test_marker_board_sheet_is_true_scale(sheets: Path, example_session: Path, name: str) -> None:
    board = load_board(example_session / "calibration" / f"{name}.yaml")
    gray, dpi = read_sheet(sheets / f"{name}.png")
    assert dpi == pytest.approx((DPI, DPI), abs=0.05)
    ids, corners = detect(gray, board.dictionary)
    assert sorted(ids.tolist()) == sorted(board.ids.tolist())
    sides_px = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=2)
    assert np.allclose(sides_px, marker_side_px(board.marker_length_m, DPI), atol=1.5)
    # Layout: centres keep the board's geometry, v up = image rows up.
    centres = corners.mean(axis=1)[np.argsort(ids)]
    expected = board.centers_m[np.argsort(board.ids)] * np.array([1.0, -1.0]) * DPI / 0.0254
    assert np.allclose(centres - centres.mean(axis=0), expected - expected.mean(axis=0), atol=1.5)
    # The detected TL corner of each marker is its top-left in the image (markers unrotated).
    assert np.all(corners[:, 0, 0] < corners[:, 1, 0]) and np.all(corners[:, 0, 1] < corners[:, 3, 1])


def test_charuco_sheet_is_detected_at_true_scale(sheets: Path, example_session: Path) -> None:
    spec = load_charuco(example_session / "calibration" / "charuco_board.yaml")
    gray, dpi = read_sheet(sheets / "charuco_board.png")
    assert dpi == pytest.approx((DPI, DPI), abs=0.05)
    ids, corners = detect(gray, spec.dictionary)
    assert sorted(ids.tolist()) == list(range(len(spec.cv_board().getIds())))
    sides_px = np.linalg.norm(np.roll(corners, -1, axis=1) - corners, axis=2)
    assert np.allclose(sides_px, marker_side_px(spec.marker_length_m, DPI), atol=1.5)
    ch_corners, ch_ids, _, _ = cv2.aruco.CharucoDetector(spec.cv_board()).detectBoard(gray)
    assert ch_ids is not None and len(ch_ids) == (spec.squares_x - 1) * (spec.squares_y - 1)
    pts = ch_corners.reshape(-1, 2)[np.argsort(ch_ids.reshape(-1))]
    square_px = np.linalg.norm(pts[1] - pts[0])
    assert square_px == pytest.approx(spec.square_length_m * DPI / 0.0254, abs=1.0)


def test_scale_bar_is_100_mm(sheets: Path) -> None:
    gray, _ = read_sheet(sheets / "head_board.png")
    _, corners = detect(gray, "DICT_4X4_50")
    below = gray[int(corners[..., 1].max()) + 5:]
    # The bar is the longest unbroken dark run of any row below the markers (letters are short).
    assert longest_run(below) == pytest.approx(100 / 25.4 * DPI, abs=2)


def longest_run(gray: np.ndarray) -> int:
    """(H, W) uint8 -> the longest horizontal run of dark pixels in any row."""
    best = 0
    for row in gray < 128:
        edges = np.flatnonzero(np.diff(np.concatenate([[0], row.astype(np.int8), [0]])))
        if len(edges):
            best = max(best, int((edges[1::2] - edges[::2]).max()))
    return best


def test_pdf_has_the_paper_size(tmp_path: Path, example_session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    board = example_session / "calibration" / "charuco_board.yaml"
    assert main(["markers", str(board), "--out", str(tmp_path), "--format", "pdf", "--paper", "a3",
                 "--dpi", "100"]) == 0
    pdf = tmp_path / "charuco_board.pdf"
    data = pdf.read_bytes()
    assert data.startswith(b"%PDF") and len(data) > 2000
    box = re.search(rb"/MediaBox \[ *0 0 ([\d.]+) ([\d.]+) *\]", data)
    assert box is not None
    w_pt, h_pt = float(box.group(1)), float(box.group(2))
    assert (w_pt, h_pt) == pytest.approx((420 / 25.4 * 72, 297 / 25.4 * 72), abs=1.0)  # A3 landscape
    assert "charuco_board.pdf" in capsys.readouterr().out


def test_board_too_big_for_the_paper(tmp_path: Path, example_session: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    board = example_session / "calibration" / "floor_board.yaml"
    code = main(["markers", str(board), "--out", str(tmp_path / "out"), "--paper", "a4"])
    err = capsys.readouterr().err
    assert code == 2 and "does not fit A4" in err and "floor_board.yaml" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    with pytest.raises(SheetError, match="LETTER"):
        render_sheet(load_board(board), paper="letter")


def test_markers_without_a_quiet_zone_warn(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    # 4x4 markers of 60 mm have 10 mm modules; 65 mm between centres leaves only 5 mm of white.
    tight = MarkerBoard("DICT_4X4_50", 0.06, np.array([0, 1]), np.array([[0.0, 0.0], [0.065, 0.0]]))
    warnings = quiet_zone_warnings(tight, "tight.yaml")
    assert len(warnings) == 1 and "5.0 mm" in warnings[0] and "10.0 mm" in warnings[0]
    board_file = tmp_path / "tight.yaml"
    board_file.write_text("dictionary: DICT_4X4_50\nmarker_length_m: 0.06\nmarkers:\n"
                          "  - {id: 0, center_m: [0.0, 0.0]}\n  - {id: 1, center_m: [0.065, 0.0]}\n")
    assert main(["markers", str(board_file), "--out", str(tmp_path / "out"), "--dpi", "72"]) == 0
    assert "WARNING: tight.yaml: markers 0 and 1" in capsys.readouterr().out


def test_bad_board_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("dictionary: DICT_4X4_50\nmarker_length_m: -1\nmarkers: []\n")
    assert main(["markers", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml" in err and "marker_length_m" in err
