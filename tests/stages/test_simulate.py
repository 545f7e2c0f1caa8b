"""A simulated session is a real session: its files open and match the contracts, and its ground
truth agrees with what was rendered into the videos (``sim_session``, simulated once per run, and the committed
example). A killed `rig simulate` is in tests/e2e/test_cli.py."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.boards import load_board
from calibration.camera import load_camera_info
from calibration.room import load_room
from rig.cli import main
from rig.media.timestamps import load_timestamps
from rig.media.video import probe_video, read_all_frames
from rig.session.check import check_session
from rig.session.manifest import load_session
from rig.sim.config import build_config
from rig.sim.session import simulate_session
from rig.sim.truth import load_take_truth

SESSIONS = ["sim_session", "example_session"]


@pytest.fixture(params=SESSIONS)
def session(request: pytest.FixtureRequest) -> Path:
    return Path(request.getfixturevalue(request.param))


def test_session_loads_and_checks_clean(session: Path) -> None:
    sess = load_session(session)
    report = check_session(session)
    assert report.ok, report.format()
    assert len(sess.takes) >= 1
    for take in sess.takes:
        for stream in ("wall", "ceiling"):
            cam = getattr(sess.cameras, stream)
            info = probe_video(sess.path(getattr(take, stream)), count_frames=True)
            assert (info.width, info.height) == cam.resolution
            assert info.fps == pytest.approx(cam.fps)
            truth = load_take_truth(session, take.name)
            assert info.frames == truth.info[stream]["frames"]


def test_calibration_files_match_the_contracts(session: Path) -> None:
    sess = load_session(session)
    assert sess.calibration.ceiling_intrinsics and sess.calibration.room
    cam = load_camera_info(sess.path(sess.calibration.ceiling_intrinsics))
    assert cam.size == sess.cameras.ceiling.resolution
    room = load_room(sess.path(sess.calibration.room))
    assert room.room_size_m == sess.room_size_m
    # The ceiling camera hangs at the ceiling looking down.
    assert room.T_room_from_cam.translation_m[2] > 2.0
    assert room.T_room_from_cam.rotation[:, 2] @ np.array([0, 0, -1.0]) > 0.95
    board = load_board(sess.path(sess.boards.head))
    assert len(board.ids) == 4


def _detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params)


def test_board_truth_projects_onto_the_rendered_board(session: Path) -> None:
    """Projecting the true board pose with the written calibration lands on the detected markers."""
    sess = load_session(session)
    take = sess.takes[0]
    cam = load_camera_info(sess.path(sess.calibration.ceiling_intrinsics))  # type: ignore[arg-type]
    T_cam_from_room = load_room(sess.path(sess.calibration.room)).T_room_from_cam.inverse()  # type: ignore[arg-type]
    board = load_board(sess.path(sess.boards.head))
    truth = load_take_truth(session, take.name).ceiling
    frames = read_all_frames(sess.path(take.ceiling))
    detector = _detector(board.dictionary)
    from calibration.room import RigidTransform, rotation_from_rpy

    errors, seen, expected, origin_inside = [], 0, 0, 0
    for j in range(0, len(frames), 3):
        if not truth["board_in_view"][j] or truth["hidden_markers"][j]:
            continue
        expected += 1
        R = rotation_from_rpy(truth["roll_rad"][j], truth["pitch_rad"][j], truth["yaw_rad"][j])
        T = T_cam_from_room.compose(RigidTransform(R, np.array([truth[k][j] for k in ("x_m", "y_m", "z_m")])))
        proj = cam.project(T.apply(board.corners_board_m().reshape(-1, 3))).reshape(-1, 4, 2)
        corners, ids, _ = detector.detectMarkers(frames[j])
        if ids is None or len(ids) < 4:
            continue
        seen += 1
        for c, i in zip(corners, ids.ravel(), strict=True):
            errors.append(np.linalg.norm(c.reshape(4, 2) - proj[list(board.ids).index(i)], axis=1))
        origin_px = cam.project(T.apply(np.zeros((1, 3))))[0]
        quad = np.array([c.reshape(4, 2).mean(axis=0) for c in corners], np.float32)
        hull = cv2.convexHull(quad)
        origin_inside += cv2.pointPolygonTest(hull, (float(origin_px[0]), float(origin_px[1])), False) > 0
    err = np.concatenate(errors)
    assert expected > 10
    assert seen / expected > 0.6, f"all four markers found in only {seen} of {expected} frames"
    assert origin_inside == seen
    # Motion blur and lossy video move detected corners; the truth must still sit within ~1 px.
    assert np.median(err) < 0.8, f"median corner error {np.median(err):.2f} px"
    assert np.percentile(err, 95) < 2.0


def _roi_signal(path: Path, roi: tuple[int, int, int, int]) -> np.ndarray:
    x, y, w, h = roi
    frames = read_all_frames(path)
    return frames[:, y:y + h, x:x + w].astype(float).mean(axis=(1, 2, 3))


def _exposed(truth_stream: dict, sensor: np.ndarray) -> np.ndarray:
    """Fraction of each recorded frame's exposure with the light on, from the true pulse times."""
    shutter = truth_stream["shutter"]
    frac = np.zeros(len(sensor))
    for on, off in zip(truth_stream["pulse_onsets"], truth_stream["pulse_ends"], strict=True):
        lo = sensor + 0.5 - shutter / 2
        frac += np.clip(np.minimum(lo + shutter, off) - np.maximum(lo, on), 0, None) / shutter
    return frac


@pytest.mark.parametrize("stream", ["wall", "ceiling"])
def test_pulse_frames_are_brighter_exactly_where_truth_says(session: Path, stream: str) -> None:
    sess = load_session(session)
    take = sess.takes[0]
    truth = load_take_truth(session, take.name).info[stream]
    cam = getattr(sess.cameras, stream)
    assert cam.pulse_roi_px is not None
    signal_dn = _roi_signal(sess.path(getattr(take, stream)), cam.pulse_roi_px)
    ts_path = getattr(take, f"{stream}_timestamps")
    sensor = (load_timestamps(sess.path(ts_path)).sensor_frame if ts_path else np.arange(len(signal_dn)))
    frac = _exposed(truth, sensor.astype(float))
    for on, end in zip(truth["pulse_onsets"], truth["pulse_ends"], strict=True):
        # Around each pulse: a local baseline, since a person walking near the light changes it slowly.
        near = (sensor >= on - 5) & (sensor <= end + 5)
        dark, lit = near & (frac == 0), near & (frac > 0.999)
        assert dark.sum() >= 4 and lit.sum() >= 2
        base = np.median(signal_dn[dark])
        noise = max(float(np.std(signal_dn[dark])), 0.2)
        step = signal_dn[lit].min() - base
        assert step > 8 * noise, f"{stream}: lit frames only {step:.1f} DN above the baseline"
        assert np.all(np.abs(signal_dn[dark] - base) < step / 4)
        # Partly exposed frames are partly bright: brightness is proportional to the exposed fraction.
        slope = float(np.median(signal_dn[lit] - base))
        resid = signal_dn[near] - base - slope * frac[near]
        assert np.abs(resid).max() < 0.05 * slope + 4 * noise, f"{stream}: brightness departs from the fraction lit"


def test_timestamps_show_the_true_drops(sim_session: Path) -> None:
    sess = load_session(sim_session)
    take = sess.takes[0]
    truth = load_take_truth(sim_session, take.name)
    ts = load_timestamps(sess.path(take.ceiling_timestamps))  # type: ignore[arg-type]
    assert ts.dropped_sensor_frames().tolist() == truth.info["ceiling"]["dropped_sensor_frames"]
    assert {40, 41, 90} <= set(truth.info["ceiling"]["dropped_sensor_frames"])
    np.testing.assert_array_equal(ts.sensor_frame, truth.ceiling["sensor_frame"].astype(int))
    period_ns = truth.info["ceiling"]["period_s"] * 1e9
    intervals = np.diff(ts.t_host_after_ns) / np.diff(ts.sensor_frame)
    assert np.median(intervals) == pytest.approx(period_ns, rel=0.02)
    wall_ts = load_timestamps(sess.path(take.wall_timestamps))  # type: ignore[arg-type]
    assert len(wall_ts) == truth.info["wall"]["frames"]


def test_true_mapping_agrees_with_per_frame_truth(session: Path) -> None:
    truth = load_take_truth(session, load_session(session).takes[0].name)
    scale, offset = truth.scale_offset
    c = truth.info["ceiling"]
    w = truth.info["wall"]
    # Wall frame k's mid-exposure, mapped, is the ceiling sensor frame coordinate of the same instant.
    t_wall = truth.wall["t_mid_s"]
    f_ceiling = scale * (truth.wall["frame"] + 0.5) + offset
    np.testing.assert_allclose(c["start_s"] + f_ceiling * c["period_s"], t_wall, atol=1e-5)
    onsets_mapped = scale * np.array(w["pulse_onsets"]) + offset
    np.testing.assert_allclose(onsets_mapped, c["pulse_onsets"], atol=1e-6)
    assert w["fps"] != c["fps"] or abs(w["drift_ppm"] - c["drift_ppm"]) > 0


def test_wall_changes_with_position_but_faintly(example_session: Path) -> None:
    sess = load_session(example_session)
    take = sess.takes[0]
    frames = read_all_frames(sess.path(take.wall)).astype(np.float32)
    truth = load_take_truth(example_session, take.name)
    roi = sess.cameras.wall.pulse_roi_px
    onsets, ends = truth.info["wall"]["pulse_onsets"], truth.info["wall"]["pulse_ends"]
    marks = len(onsets) // 2  # pulses at the start mark; as many at the stop mark
    walking = np.arange(int(ends[marks - 1]) + 8, int(onsets[marks]) - 2)
    x, y, w, h = roi  # type: ignore[misc]
    mask = np.ones(frames.shape[1:3], bool)
    mask[max(0, y - 20):y + h + 20, max(0, x - 20):x + w + 20] = False  # away from the LED
    diff = frames[walking[1:]] - frames[walking[:-1]]
    per_pixel = diff[:, mask].std()
    # Frame-to-frame differences are mostly noise (sqrt(2) * sigma) ...
    assert per_pixel < 4.0
    # ... but the mean wall brightness follows the person: it varies more than noise averaged away.
    mean_level = frames[walking][:, mask].mean(axis=(1, 2))
    noise_of_mean = per_pixel / np.sqrt(mask.sum() * 3) / np.sqrt(2)
    assert mean_level.std() > 5 * noise_of_mean


def test_config_saved_beside_output_loads_back(sim_session: Path) -> None:
    cfg = build_config("default", sim_session / "truth" / "sim_config.yaml")
    assert cfg.seed == 7 and cfg.ceiling.drop_frames == (40, 41, 90)


def test_truth_files_are_plain_csv_and_json(sim_session: Path) -> None:
    folder = sim_session / "truth" / "take01"
    info = json.loads((folder / "truth.json").read_text())
    assert set(info) >= {"pulses_s", "wall", "ceiling", "ceiling_frame_of_wall_frame", "occlusions"}
    with (folder / "ceiling.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header[:6] == ["frame", "sensor_frame", "t_mid_s", "x_m", "y_m", "z_m"]


def test_each_session_is_named_after_its_folder(sim_session: Path, example_session: Path) -> None:
    # Two simulated sessions in two folders have two names, so they can be processed together.
    assert load_session(sim_session).name == sim_session.name == "tiny"
    assert load_session(example_session).name == "example"  # the preset's name, as recorded


@pytest.fixture(scope="module")
def blocked_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny take in which the walker stands between the ceiling camera and the light at the stop mark."""
    out = tmp_path_factory.mktemp("blocked") / "blocked-stop"
    small = {"ceiling": {"width_px": 480, "height_px": 360}, "wall": {"width_px": 96, "height_px": 72},
             "timing": {"walk_s": 2.5}}
    simulate_session(out, build_config("tiny", overrides={"seed": 3, "pulse_light": {"occlude_mark": "stop"}, **small}))
    return out


def _led_patch_signal(session: Path) -> tuple[np.ndarray, np.ndarray]:
    """-> (brightness of a 5x5 patch on the light per ceiling frame, the take's sensor frames)."""
    sess = load_session(session)
    take = sess.takes[0]
    light_m = np.array(load_take_truth(session, take.name).info["pulse_light_m"])
    cam = load_camera_info(sess.path(sess.calibration.ceiling_intrinsics))  # type: ignore[arg-type]
    T_cam_from_room = load_room(sess.path(sess.calibration.room)).T_room_from_cam.inverse()  # type: ignore[arg-type]
    x, y = np.round(cam.project(T_cam_from_room.apply(light_m[None]))[0]).astype(int)
    frames = read_all_frames(sess.path(take.ceiling))
    sensor = load_timestamps(sess.path(take.ceiling_timestamps)).sensor_frame  # type: ignore[arg-type]
    return frames[:, y - 2:y + 3, x - 2:x + 3].astype(float).mean(axis=(1, 2, 3)), sensor.astype(float)


def test_a_walker_in_front_of_the_light_hides_its_pulse_from_the_ceiling(blocked_session: Path) -> None:
    info = load_take_truth(blocked_session, "take01").info
    assert info["light_blocked_fraction"] == [0.0, 1.0]
    signal, sensor = _led_patch_signal(blocked_session)
    frac = _exposed(info["ceiling"], sensor)
    steps = []
    for on, end in zip(info["ceiling"]["pulse_onsets"], info["ceiling"]["pulse_ends"], strict=True):
        near = (sensor >= on - 6) & (sensor <= end + 6)
        dark, lit = near & (frac == 0), near & (frac > 0.999)
        steps.append(float(np.median(signal[lit]) - np.median(signal[dark])))
    start, stop = steps
    assert start > 40, f"the start pulse rose only {start:.1f} DN on the light"  # seen
    assert abs(stop) < 3, f"the hidden stop pulse still moved the light's pixels by {stop:.1f} DN"


def test_rig_process_refuses_the_take_whose_mark_was_hidden(blocked_session: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / blocked_session.name
    shutil.copytree(blocked_session, session)
    code = main(["process", "-q", str(session), "--out", str(tmp_path / "ds"), "--no-report"])
    out = capsys.readouterr()
    text = out.out + out.err
    assert code != 0 and "Traceback" not in text
    failed = [line for line in text.splitlines() if "failed" in line and "take01" in line]
    assert failed and "ceiling" in failed[0], text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["blocked-stop", "ds"]  # nothing written elsewhere


def test_a_raw_wall_holds_the_frames_the_lossless_video_does(tmp_path: Path) -> None:
    """`wall.codec: RAW` writes the recorder's .rawv (what a lab's 1080p wall camera records): the same frames as
    the FFV1 default, which is lossless too, and a session `rig check` accepts."""
    small = {"charuco_frames": 0, "ceiling": {"width_px": 320, "height_px": 240},
             "wall": {"width_px": 96, "height_px": 72}, "timing": {"walk_s": 0.5}}
    walls = {}
    for codec in ("FFV1", "RAW"):
        out = tmp_path / codec
        simulate_session(out, build_config("tiny", overrides={"seed": 5, **small,
                                                              "wall": {**small["wall"], "codec": codec}}))
        sess = load_session(out)
        walls[codec] = sess.path(sess.takes[0].wall)
        assert sess.cameras.wall.codec == codec
    assert walls["RAW"].suffix == ".rawv" and walls["FFV1"].suffix == ".mkv"
    assert np.array_equal(read_all_frames(walls["RAW"]), read_all_frames(walls["FFV1"]))
    report = check_session(tmp_path / "RAW")
    assert report.ok, report.format()
