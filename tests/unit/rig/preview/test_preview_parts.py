"""rig preview's pure parts: regions in full-resolution px, histograms, the signal view, the non-blocking tap."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from rig.capture.camera import Frame
from rig.preview.analysis import SignalView, histogram, polygon_at_height
from rig.preview.feed import FrameTap, roi_mean
from rig.preview.run import check_host
from rig.preview.server import region_value


def _frame(image: np.ndarray, i: int) -> Frame:
    t = time.monotonic_ns()
    return Frame(image, i, i, t, t, None)


def test_regions_are_full_resolution_pixels_clipped_to_the_image() -> None:
    assert region_value("pulse_roi", [[120.4, 30.6], [100.0, 10.0]], (640, 480)) == ("pulse_roi_px", [100, 10, 20, 21])
    assert region_value("crop_square", [[10, 10], [60, 40]], (128, 96)) == ("crop", {"square_px": [10, 10, 30]})
    key, value = region_value("crop_quad", [[-5, 0], [200, 0], [127, 95], [0, 95]], (128, 96))
    assert key == "crop" and value == {"quad_px": [[0.0, 0.0], [127.0, 0.0], [127.0, 95.0], [0.0, 95.0]]}
    for kind, pts in (("pulse_roi", [[3, 3], [3, 9]]), ("crop_quad", [[0, 0]] * 3), ("lasso", [[0, 0], [1, 1]])):
        with pytest.raises(ValueError):
            region_value(kind, pts, (128, 96))


def test_histogram_counts_clipped_pixels() -> None:
    img = np.full((10, 10, 3), 100, np.uint8)
    img[:2] = 255
    img[9, :5] = 0
    h = histogram(img, bins=16)
    assert h["clipped_high"] == pytest.approx(0.2) and h["clipped_low"] == pytest.approx(0.05)
    assert sum(h["counts"]) == pytest.approx(1.0)


def test_signal_view_shows_a_change_and_forgets_a_static_scene() -> None:
    view = SignalView(gain=20.0, tau_frames=5.0)
    still = np.full((20, 20, 3), 120, np.uint8)
    for _ in range(30):
        out = view.update(still)
    assert np.all(out == 128)
    shadow = still.copy()
    shadow[5:10, 5:10] -= 2  # two grey levels: a person's shadow on the wall
    out = view.update(shadow)
    assert out[7, 7] < 100 and out[0, 0] == 128


def test_roi_mean_and_walking_area_outline() -> None:
    img = np.zeros((10, 10, 3), np.uint8)
    img[2:4, 2:4] = 200
    assert roi_mean(img, (2, 2, 2, 2)) == 200.0 and roi_mean(img, (8, 8, 50, 50)) == 0.0
    ring = polygon_at_height((0.5, 0.5, 2.5, 2.0), 1.7)
    assert ring.shape[1] == 3 and np.all(ring[:, 2] == 1.7) and np.allclose(ring[0], ring[-1])


def test_tap_never_blocks_the_grab_thread() -> None:
    tap = FrameTap("wall", None)
    img = np.zeros((4, 4, 3), np.uint8)
    tap.offer(_frame(img, 0))
    with tap.lock:  # the preview is reading: the recorder's offer returns at once, dropping the preview's copy
        t = threading.Thread(target=tap.offer, args=(_frame(img, 1),))
        t0 = time.perf_counter()
        t.start()
        t.join(1.0)
        assert not t.is_alive() and time.perf_counter() - t0 < 0.5
    assert tap.skipped == 1 and tap.snapshot().frames == 1
    tap.offer(_frame(img, 2))
    assert tap.snapshot().frames == 2


def test_only_a_loopback_host_goes_without_a_warning() -> None:
    assert check_host("127.0.0.1") is None and check_host("::1") is None and check_host("localhost") is None
    warning = check_host("0.0.0.0")
    assert warning is not None and "token" in warning


def test_before_calibration_the_charuco_corners_fill_a_coverage_grid() -> None:
    """No intrinsics, no room.yaml: the ceiling view still finds the ChArUco board and counts where it has been."""
    import cv2

    from calibration.boards import CharucoSpec
    from rig.preview.analysis import CeilingAnalyser

    spec = CharucoSpec(5, 4, 0.04, 0.03, "DICT_4X4_50")
    board_img = spec.cv_board().generateImage((250, 200), marginSize=10)
    analyser = CeilingAnalyser(None, spec, None, None, (640, 480))
    seen: list[int] = []
    for x0, y0 in ((0, 0), (380, 270)):  # the board in the top-left, then the bottom-right corner of the image
        image = np.full((480, 640), 255, np.uint8)
        image[y0:y0 + 200, x0:x0 + 250] = board_img
        out = analyser.analyse(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
        assert len(out.charuco_corners) == 12 and out.markers == [] and out.board_room_m is None
        assert out.coverage is not None
        seen.append(len(out.coverage["seen"]))
    assert out.coverage["cols"] * out.coverage["rows"] > seen[1] > seen[0] > 0
