"""ChArUco intrinsic calibration on the committed example video: accuracy, view selection, outliers, warnings."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from calibration.boards import CharucoSpec, load_charuco
from calibration.camera import CameraIntrinsics, load_camera_info
from calibration.intrinsics import (
    CalibrationConfig,
    CharucoView,
    CharucoViewDetector,
    IntrinsicsResult,
    NotEnoughViewsError,
    SelectionConfig,
    calibrate_views,
    coverage_fraction,
    detect_charuco,
    diagnose_detection,
    select_views,
)
from rig.media.video import iter_frames

SIZE = (800, 600)


@pytest.fixture(scope="module")
def spec(example_session: Path) -> CharucoSpec:
    return load_charuco(example_session / "calibration" / "charuco_board.yaml")


@pytest.fixture(scope="module")
def truth(example_session: Path) -> CameraIntrinsics:
    return load_camera_info(example_session / "truth" / "ceiling_camera_info.yaml")


@pytest.fixture(scope="module")
def frames(example_session: Path) -> list[np.ndarray]:
    return [f for _, f in iter_frames(example_session / "calibration" / "charuco.avi")]


@pytest.fixture(scope="module")
def views(spec: CharucoSpec, frames: list[np.ndarray]) -> list[CharucoView]:
    detector = CharucoViewDetector(spec)
    return [detector.detect(f, frame=i) for i, f in enumerate(frames)]


@pytest.fixture(scope="module")
def calibrated(spec: CharucoSpec, views: list[CharucoView]) -> IntrinsicsResult:
    return calibrate_views(select_views(views, spec, SIZE), spec, SIZE, name="ceiling")


def test_detection_finds_the_board_in_every_frame(views: list[CharucoView], spec: CharucoSpec) -> None:
    n_corners = (spec.squares_x - 1) * (spec.squares_y - 1)
    assert len(views) == 30
    assert all(6 <= len(v) <= n_corners for v in views)
    assert all(v.sharpness > 0 for v in views)
    for v in views:
        assert v.corners_px.shape == (len(v), 2) and v.ids.dtype == np.int32
        assert np.all(np.diff(v.ids) > 0)
        assert np.all((v.corners_px >= 0) & (v.corners_px < SIZE))


def test_recovers_the_true_camera(calibrated: IntrinsicsResult, truth: CameraIntrinsics) -> None:
    K, K_true = calibrated.camera.K, truth.K
    assert abs(K[0, 0] / K_true[0, 0] - 1) < 0.005
    assert abs(K[1, 1] / K_true[1, 1] - 1) < 0.005
    assert abs(K[0, 2] - K_true[0, 2]) < 3.0 and abs(K[1, 2] - K_true[1, 2]) < 3.0
    assert calibrated.rms_px < 0.5
    assert calibrated.camera.name == "ceiling" and calibrated.camera.size == SIZE
    assert calibrated.rejected == () and calibrated.warnings == () and calibrated.ok
    assert calibrated.coverage > 0.8 and calibrated.corner_patches_empty == ()
    assert calibrated.view_err_px.shape == calibrated.frames_used.shape
    assert np.all(calibrated.std_intrinsics[:4] > 0)


def test_distortion_maps_the_whole_image_like_the_truth(calibrated: IntrinsicsResult,
                                                        truth: CameraIntrinsics) -> None:
    # The rays of a pixel grid under the true camera, re-projected by the estimate: focal length,
    # centre and distortion together. Inset 20 px: the board's corners reached 30 px from the edges.
    xs, ys = np.meshgrid(np.linspace(20, SIZE[0] - 21, 17), np.linspace(20, SIZE[1] - 21, 13))
    pixels = np.column_stack([xs.ravel(), ys.ravel()])
    reprojected = calibrated.camera.project(truth.pixel_rays(pixels))
    err_px = np.linalg.norm(reprojected - pixels, axis=1)
    assert err_px.max() < 1.0, f"worst {err_px.max():.2f} px at {pixels[err_px.argmax()]}"
    assert np.median(err_px) < 0.4
    # k3 (0 in truth) is not determined by the views, so it is held at 0.
    assert calibrated.camera.dist[4] == 0.0
    assert np.allclose(calibrated.camera.dist[:4], truth.dist[:4], atol=[0.005, 0.003, 0.0005, 0.0005])


def test_selection_drops_repeats_and_blurred_frames_but_keeps_coverage(
        views: list[CharucoView], spec: CharucoSpec, rng: np.random.Generator) -> None:
    # A hand-held video: every pose held for 3 frames (sub-pixel jitter), plus a motion-blurred copy.
    video: list[CharucoView] = []
    for v in views:
        for k in range(3):
            jitter = rng.normal(0.0, 0.2, v.corners_px.shape)
            video.append(dataclasses.replace(v, frame=len(video), corners_px=v.corners_px + jitter,
                                             sharpness=v.sharpness * (1.0 + 0.01 * k)))
        video.append(dataclasses.replace(v, frame=len(video), sharpness=v.sharpness * 0.1))
    chosen = select_views(video, spec, SIZE)
    assert len(views) * 0.8 <= len(chosen) <= len(views) < len(video)
    blurred = {f for f in range(3, len(video), 4)}
    assert not blurred & {v.frame for v in chosen}
    assert [v.frame for v in chosen] == sorted(v.frame for v in chosen)
    assert coverage_fraction(chosen, SIZE) == pytest.approx(coverage_fraction(views, SIZE))

    # A cap: the greedy choice covers most of what all views cover.
    few = select_views(video, spec, SIZE, SelectionConfig(max_views=12))
    assert len(few) == 12
    assert coverage_fraction(few, SIZE) >= 0.8 * coverage_fraction(views, SIZE)


def test_selection_skips_views_with_too_few_corners(views: list[CharucoView], spec: CharucoSpec) -> None:
    sparse = [dataclasses.replace(v, ids=v.ids[:5], corners_px=v.corners_px[:5]) for v in views]
    assert select_views(sparse, spec, SIZE) == []


def test_a_corrupted_view_is_rejected_and_reported(views: list[CharucoView], spec: CharucoSpec,
                                                   truth: CameraIntrinsics, rng: np.random.Generator) -> None:
    bad = 11
    corrupted = [dataclasses.replace(v, corners_px=v.corners_px + rng.normal(0.0, 4.0, v.corners_px.shape))
                 if v.frame == bad else v for v in views]
    result = calibrate_views(corrupted, spec, SIZE)
    assert [r.frame for r in result.rejected] == [bad]
    assert result.rejected[0].err_px > 2.0 and "median" in result.rejected[0].reason
    assert bad not in result.frames_used.tolist() and len(result.frames_used) == len(views) - 1
    assert abs(result.camera.K[0, 0] / truth.K[0, 0] - 1) < 0.005
    assert result.rms_px < 0.5


def test_corners_only_in_the_centre_warn(views: list[CharucoView], spec: CharucoSpec) -> None:
    centre: list[CharucoView] = []
    for v in views:
        inside = np.all(np.abs(v.corners_px - np.array(SIZE) / 2) < np.array(SIZE) * 0.22, axis=1)
        if inside.sum() >= 6:
            centre.append(dataclasses.replace(v, ids=v.ids[inside], corners_px=v.corners_px[inside]))
    assert len(centre) >= 4
    result = calibrate_views(centre, spec, SIZE)
    assert result.corner_patches_empty == ("top-left", "top-right", "bottom-right", "bottom-left")
    assert any("cover only" in w for w in result.warnings)
    assert any("corner(s) of the image" in w for w in result.warnings)
    assert not result.ok


def test_four_views_warn_and_three_raise(views: list[CharucoView], spec: CharucoSpec) -> None:
    result = calibrate_views(views[:4], spec, SIZE)
    assert any("only 4 views" in w for w in result.warnings)
    with pytest.raises(NotEnoughViewsError, match="only 3 usable"):
        calibrate_views(views[:3], spec, SIZE)


def test_bad_inputs_raise_value_errors_naming_the_value(views: list[CharucoView], spec: CharucoSpec) -> None:
    with pytest.raises(ValueError, match="corners_px"):
        CharucoView(0, np.arange(3), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="image_size"):
        select_views(views, spec, (800, 0))
    with pytest.raises(ValueError, match="image must"):
        detect_charuco(np.zeros((10, 10, 4), np.uint8), spec)
    with pytest.raises(ValueError, match="distinct frames"):
        calibrate_views([views[0]] * 5, spec, SIZE)
    with pytest.raises(ValueError, match="max_views"):
        SelectionConfig(max_views=0)
    with pytest.raises(ValueError, match="min_views"):
        CalibrationConfig(min_views=2)


def test_diagnosis_names_the_dictionary_actually_printed(spec: CharucoSpec, frames: list[np.ndarray]) -> None:
    wrong = dataclasses.replace(spec, dictionary="DICT_4X4_50")
    detector = CharucoViewDetector(wrong)
    seen = [detector.detect(f, frame=i) for i, f in enumerate(frames[::6])]
    assert all(len(v) == 0 for v in seen)
    hints = diagnose_detection(seen, frames[::6], wrong)
    assert any("found markers of DICT_5X5_100" in h and "DICT_4X4_50" in h for h in hints), hints


def test_diagnosis_spots_swapped_squares(spec: CharucoSpec, frames: list[np.ndarray]) -> None:
    swapped = dataclasses.replace(spec, squares_x=spec.squares_y, squares_y=spec.squares_x)
    detector = CharucoViewDetector(swapped)
    seen = [detector.detect(f, frame=i) for i, f in enumerate(frames[::6])]
    hints = diagnose_detection(seen, frames[::6], swapped)
    assert any("squares_x: 7, squares_y: 5" in h for h in hints), hints


@pytest.fixture(scope="module")
def tiny_charuco(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A freshly simulated tiny session (640x480, wide angle) with a 25-frame ChArUco video.

    Only its calibration is used: the take is cut to a fifth of a second (the calibration files come from their own
    seeded generator, so the ChArUco frames are those of the preset's 3 s take, pixel for pixel).
    """
    from rig.sim.config import build_config
    from rig.sim.session import simulate_session

    out = tmp_path_factory.mktemp("tiny_charuco") / "session"
    short_take = {"walk_s": 0.2, "lead_in_s": 0.1, "tail_s": 0.1, "start_spread_s": 0.0}
    simulate_session(out, build_config("tiny", overrides={"charuco_frames": 25, "seed": 3, "timing": short_take}),
                     progress=False)
    return out


def test_wide_angle_camera_does_not_settle_in_a_wrong_minimum(tiny_charuco: Path) -> None:
    # OpenCV's default start lands at fx 20 % too long on this session (RMS 0.4 px): the staged start must win.
    spec = load_charuco(tiny_charuco / "calibration" / "charuco_board.yaml")
    truth = load_camera_info(tiny_charuco / "truth" / "ceiling_camera_info.yaml")
    video = next((tiny_charuco / "calibration").glob("charuco.*"))
    detector = CharucoViewDetector(spec)
    views = [detector.detect(f, frame=i) for i, f in iter_frames(video)]
    result = calibrate_views(select_views(views, spec, truth.size), spec, truth.size)
    assert abs(result.camera.K[0, 0] / truth.K[0, 0] - 1) < 0.01
    assert abs(result.camera.K[1, 1] / truth.K[1, 1] - 1) < 0.01
    assert abs(result.camera.K[0, 2] - truth.K[0, 2]) < 3.0 and abs(result.camera.K[1, 2] - truth.K[1, 2]) < 3.0
    assert result.rms_px < 0.5
