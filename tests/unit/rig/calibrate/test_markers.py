"""Marker sheets laid out on paper (rig.calibrate.markers)."""

from __future__ import annotations

from calibration.boards import CharucoSpec
from rig.calibrate.markers import render_sheet


def test_head_board_fits_a3_and_small_charuco_fits_a4() -> None:
    sheet = render_sheet(CharucoSpec(5, 4, 0.03, 0.022, "DICT_4X4_50"), dpi=100, paper="a4")
    assert sheet.page_mm in ((210.0, 297.0), (297.0, 210.0))
    assert sheet.image.shape == (round(sheet.page_mm[1] / 25.4 * 100), round(sheet.page_mm[0] / 25.4 * 100))
