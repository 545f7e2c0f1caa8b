"""Model-based tracking through motion blur and defocus (issue 19), on rendered runs whose true pose is known.

Each scene (tests/stages/track_scenes.py): the board runs back and forth across a small ceiling image, a hand
lies over one marker for a while, then the board runs out of the view. Running: about 10 px of motion blur
(rendered by integrating the scene over the shutter); defocus: a Gaussian of sigma 1.5 px; and both.
"""

from __future__ import annotations

import csv
import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from rig.groundtruth.track import BoardTracker, FrameMeasurement, TrackConfig
from tests.stages.track_scenes import Scene, render_scene

CASES = {"running": (2.3, 0.0), "defocus": (1.0, 1.5), "running_defocus": (2.3, 1.5)}


@cache
def tracked(case: str, model_tracking: bool = True) -> tuple[Scene, list[FrameMeasurement]]:
    speed, defocus = CASES[case]
    scene = rendered(speed, defocus)
    tracker = BoardTracker(scene.board, scene.cam, scene.room,
                           TrackConfig(model_tracking=model_tracking, exposure_ms=scene.exposure_ms), 1 / scene.fps)
    return scene, [tracker.measure(frame) for frame in scene.frames]


@cache
def rendered(speed: float, defocus: float) -> Scene:
    return render_scene(speed, defocus, frames=40)


@pytest.mark.parametrize("case", list(CASES))
def test_model_tracking_measures_blurred_and_defocused_frames(case: str) -> None:
    scene, ms = tracked(case)
    valid = np.array([m.valid for m in ms])
    rule = np.array([m.rule for m in ms])
    clear = scene.in_view & ~scene.covered
    assert scene.covered.sum() >= 3 and (~scene.in_view).sum() >= 3 and clear.sum() >= 25
    # The hard part: detection alone loses most of these frames (checked below for the running case).
    assert (rule == "model").sum() >= 10, dict(zip(*np.unique(rule, return_counts=True), strict=True))
    assert np.mean(valid[clear]) >= 0.95, (np.flatnonzero(clear & ~valid), [ms[i].reason for i in range(len(ms))])
    pos = np.array([m.position_room_m[:2] if m.position_room_m is not None and m.valid else (np.nan, np.nan)
                    for m in ms])
    err_mm = 1000.0 * np.linalg.norm(pos[valid] - scene.xy_m[valid], axis=1)
    assert np.sqrt(np.mean(err_mm ** 2)) <= 1.0 and err_mm.max() <= 3.0, (np.sqrt(np.mean(err_mm ** 2)), err_mm.max())
    # Never a guess: no frame with a hand over a marker, none after the board has left the view.
    assert not valid[scene.covered].any(), np.flatnonzero(valid & scene.covered)
    assert not valid[~scene.in_view].any(), np.flatnonzero(valid & ~scene.in_view)
    # Model rows: all four markers; their reason is empty, that of refused fits says so.
    assert all(m.rule in ("all", "model") for m in ms if m.valid)
    assert {m.reason for m in ms if not m.valid} <= {"model_fit", "no_markers", "too_few_markers", "no_pose", "reproj"}


def test_refining_detected_blurred_frames_by_the_model() -> None:
    """model_refine_blur_px: a detected frame smeared that far is fitted from its detected pose and takes the fit's
    pose (rule model) when it fits; the rows of other frames and the refusals stay as they were."""
    scene = rendered(*CASES["running"])
    tracker = BoardTracker(scene.board, scene.cam, scene.room,
                           TrackConfig(exposure_ms=scene.exposure_ms, model_refine_blur_px=4.0), 1 / scene.fps)
    ms = [tracker.measure(frame) for frame in scene.frames[:13]]  # detections at 0, 1, 9, 10, 11 (seconds of CPU)
    _, plain = tracked("running")
    refined = [i for i, (a, b) in enumerate(zip(plain[:13], ms, strict=True)) if a.rule == "all" and b.rule == "model"]
    assert refined, [m.rule for m in ms]
    for i in refined:
        assert ms[i].fit is not None and np.isnan(ms[i].reproj_px)
        p_model, p_detected = ms[i].position_room_m, plain[i].position_room_m
        assert p_model is not None and p_detected is not None
        shift_mm = 1000.0 * np.linalg.norm(p_model[:2] - p_detected[:2])
        err_mm = 1000.0 * np.linalg.norm(p_model[:2] - scene.xy_m[i])
        assert shift_mm <= 10.0 and err_mm <= 3.0, (i, shift_mm, err_mm)
    valid = np.array([m.valid for m in ms])
    assert not valid[scene.covered[:13]].any() and not valid[~scene.in_view[:13]].any()


def test_a_fit_over_a_covered_marker_stops_early() -> None:
    """Under the hand one marker stays far off after the first full iteration: the fit stops there (a few
    renderings, not a converged fit's 6-15) and the frame is refused as before."""
    scene, ms = tracked("running")
    covered = [ms[i] for i in np.flatnonzero(scene.covered)]
    stopped = [m for m in covered if m.fit is not None and 1 < m.fit.evaluations <= 5]
    assert stopped and not any(m.valid for m in covered), [(m.fit and m.fit.evaluations, m.reason) for m in covered]
    assert all(np.max(m.fit.marker_residual) > 0.3 for m in stopped if m.fit is not None)


def test_one_smeared_pose_starts_the_next_fit_where_the_board_went() -> None:
    """A run's start: one pose known (a fit's, at full speed), nothing detected. Standing still the next fit starts a
    frame's motion away and is refused; moved on by the speed its own fit's smear gives (either sign tried), it is
    measured. The tracker is put into that state directly (its history and last fit), since the rendered scene
    always offers a partial detection at its run's start."""
    scene, ms = tracked("running_defocus")
    for k in (3, 4, 5, 25, 26, 27):
        m = ms[k]
        assert m.rule == "model" and m.fit is not None and m.T_cam_from_board is not None
        assert float(np.hypot(*m.fit.blur_px)) > 5.0  # running: 6-11 px of smear
        for from_smear in (True, False):
            tracker = BoardTracker(scene.board, scene.cam, scene.room, TrackConfig(exposure_ms=scene.exposure_ms),
                                   1 / scene.fps)
            tracker._frame, tracker._history, tracker._measured = k, [(k, m.T_cam_from_board)], {k}
            tracker._fit_blur = (k, m.fit.blur_px) if from_smear else None
            nxt = tracker.measure(scene.frames[k + 1], k + 1)
            if from_smear:
                assert nxt.valid and nxt.position_room_m is not None, (k, nxt.reason)
                assert 1000.0 * np.linalg.norm(nxt.position_room_m[:2] - scene.xy_m[k + 1]) <= 1.0
            else:
                assert not nxt.valid and nxt.reason == "model_fit", k


def test_dropped_frames_are_spanned_by_the_camera_frame_numbers() -> None:
    """Two frames the camera dropped (5 and 6 of the running, defocused scene): told the camera's frame numbers,
    the tracker predicts three frames of motion and measures the next frames; counting decoded frames it predicts
    one and loses them (refused, not guessed)."""
    scene = rendered(*CASES["running_defocus"])
    kept = [0, 1, 2, 3, 4, 7, 8, 9]
    rows = {}
    for numbered in (True, False):
        tracker = BoardTracker(scene.board, scene.cam, scene.room, TrackConfig(exposure_ms=scene.exposure_ms),
                               1 / scene.fps)
        rows[numbered] = {i: tracker.measure(scene.frames[i], i if numbered else None) for i in kept}
    for i in (7, 8):
        m = rows[True][i]
        assert m.valid and m.position_room_m is not None, (i, m.reason)
        assert 1000.0 * np.linalg.norm(m.position_room_m[:2] - scene.xy_m[i]) <= 1.0
    assert not rows[False][7].valid and rows[False][7].reason == "model_fit"


def test_without_model_tracking_detection_alone_loses_the_running_frames() -> None:
    scene, ms = tracked("running_defocus", model_tracking=False)
    valid = np.array([m.valid for m in ms])
    clear = scene.in_view & ~scene.covered
    assert np.mean(valid[clear]) < 0.5 and all(m.rule != "model" for m in ms)


def test_rig_track_options_reach_the_tracker(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`rig track VIDEO` on the first frames of the running scene: model rows by default, none with
    --no-model-tracking; --exposure-ms is kept with the settings; a bad value is one line naming the option."""
    import cv2

    from calibration.boards import save_board
    from calibration.camera import save_camera_info
    from calibration.room import save_room
    from rig.cli import main
    from rig.groundtruth.io import load_track_csv, read_track_h5
    from rig.media.timestamps import FrameTimestamps, save_timestamps
    from rig.media.video import VideoWriter

    scene = rendered(*CASES["running"])
    video = tmp_path / "ceiling.mkv"
    with VideoWriter(video, "FFV1", scene.fps, scene.cam.size) as writer:
        for frame in scene.frames[:12]:
            writer.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    save_camera_info(tmp_path / "cam.yaml", scene.cam)
    save_room(tmp_path / "room.yaml", scene.room)
    save_board(tmp_path / "board.yaml", scene.board)
    args = ["track", str(video), "--intrinsics", str(tmp_path / "cam.yaml"), "--room", str(tmp_path / "room.yaml"),
            "--board", str(tmp_path / "board.yaml"), "-q", "--no-plot"]
    before = sorted(p.name for p in tmp_path.iterdir())
    assert main([*args, "--out", str(tmp_path / "a.csv"), "--exposure-ms", f"{scene.exposure_ms:.3f}"]) == 0
    assert "model" in capsys.readouterr().out
    track, attrs = read_track_h5(tmp_path / "a.h5")
    assert json.loads(attrs["config"])["exposure_ms"] == pytest.approx(scene.exposure_ms, abs=1e-3)
    assert set(load_track_csv(tmp_path / "a.csv").rule) >= {"all", "model"} and np.isfinite(track.fit_residual).any()
    with (tmp_path / "a.csv").open(newline="") as f:  # the method column: which way each row was measured
        rows = list(csv.DictReader(f))
    assert {(r["rule"], r["method"]) for r in rows} >= {("all", "detected"), ("model", "model")}
    assert all(r["method"] == "" for r in rows if r["valid"] == "0")
    assert main([*args, "--out", str(tmp_path / "b.csv"), "--no-model-tracking"]) == 0
    assert "model" not in set(load_track_csv(tmp_path / "b.csv").rule)
    # The camera's frame numbers: sensor frames 2-13 (none dropped) track as the video's own count does.
    n = np.arange(12)
    stamps = tmp_path / "ceiling_timestamps.csv"
    save_timestamps(stamps, FrameTimestamps(n, n + 2, 1000 * n, 1000 * n + 10))
    assert main([*args, "--out", str(tmp_path / "t.csv"), "--exposure-ms", f"{scene.exposure_ms:.3f}",
                 "--timestamps", str(stamps)]) == 0
    assert (tmp_path / "t.csv").read_bytes() == (tmp_path / "a.csv").read_bytes()
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "u.csv"), "--timestamps", str(tmp_path / "none.csv")]) == 2
    captured = capsys.readouterr()
    assert "none.csv" in captured.err and "Traceback" not in captured.err + captured.out
    assert main([*args, "--out", str(tmp_path / "c.csv"), "--exposure-ms", "-3"]) == 2
    captured = capsys.readouterr()
    assert "exposure_ms" in captured.err and "Traceback" not in captured.err + captured.out
    assert not (tmp_path / "c.csv").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*before, "a.csv", "a.h5", "b.csv", "b.h5",
                                                                 "ceiling_timestamps.csv", "t.csv", "t.h5"])


def test_tracking_settings_in_the_ceiling_stage_digest(example_session: Path) -> None:
    """The stage's settings (what its provenance digests) carry the model settings and the session's shutter."""
    from rig.pipeline.stages import ceiling_stage
    from rig.pipeline.takes import session_takes

    ref = session_takes(example_session)[0]
    on = ceiling_stage(ref.session, ref.take, ref.paths, TrackConfig()).settings["tracking"]
    off = ceiling_stage(ref.session, ref.take, ref.paths, TrackConfig(model_tracking=False)).settings["tracking"]
    assert on["model_tracking"] is True and off["model_tracking"] is False and on != off
    assert on["exposure_ms"] == ref.session.cameras.ceiling.settings.exposure_ms is not None


def test_the_same_poses_whatever_opencv_thread_count() -> None:
    """`rig process` keeps OpenCV to one thread beside the decode (rig.media.video.compute_threads_beside_decode):
    the poses must not depend on it, detected or fitted (the running, defocused scene has both)."""
    import cv2

    scene, ms = tracked("running_defocus")
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1 if before != 1 else 4)
        tracker = BoardTracker(scene.board, scene.cam, scene.room, TrackConfig(exposure_ms=scene.exposure_ms),
                               1 / scene.fps)
        again = [tracker.measure(frame) for frame in scene.frames]
    finally:
        cv2.setNumThreads(before)
    assert {m.rule for m in ms} >= {"all", "model"}
    for a, b in zip(ms, again, strict=True):
        assert (a.valid, a.rule) == (b.valid, b.rule)
        if a.position_room_m is not None and b.position_room_m is not None:
            assert np.array_equal(a.position_room_m, b.position_room_m)
