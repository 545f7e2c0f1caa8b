"""``rig record``: real threads, real files, file-backed cameras, the pulse light simulator on a pty.

The camera sources are the committed example take (wall 160x120 FFV1, ceiling 800x600 MJPG with a
timestamps CSV whose sensor frames show 3 drops); the recorder writes the wall as RAW and the
ceiling as MJPG. Kills and Ctrl-C go to a real ``python -m rig.cli record`` subprocess.
"""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from nlos_core.errors import ConfigError, UserError
from rig.media.rawvideo import RawVideoReader
from rig.media.timestamps import load_timestamps, save_timestamps
from rig.media.video import iter_frames, probe_video
from rig.record.config import RecordConfig
from rig.record.recorder import record_take
from rig.record.recover import recover_take
from rig.session.check import check_session
from rig.session.take import effective_state, read_manifest, unfinished_takes
from rig.sim.pulse_device import simulated_pulse_light

REPO = Path(__file__).resolve().parents[2]
WALL_SRC = "raw/take01/wall.mkv"
CEILING_SRC = "raw/take01/ceiling.avi"
FAST = RecordConfig(replay="fast", lead_s=0.0, trail_s=0.0, disk_reserve_mb=10.0)


def _edit(folder: Path, change: Callable[[dict[str, Any]], None]) -> None:
    path = folder / "session.yaml"
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    change(data)
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")


@pytest.fixture
def rec_session(tmp_path: Path, example_session: Path) -> Path:
    """A copy of the example session whose cameras are its own take's files (wall -> RAW, ceiling -> MJPG)."""
    folder = tmp_path / "lab"
    shutil.copytree(example_session, folder, ignore=shutil.ignore_patterns("processed", "truth", "charuco.avi"))

    def change(d: dict[str, Any]) -> None:
        d["cameras"]["wall"].update(source=WALL_SRC, codec="RAW")
        d["cameras"]["ceiling"].update(source=CEILING_SRC, codec="MJPG")
        d["calibration"].pop("charuco_video", None)
        d["pulse_light"].update(pulses=1, pulse_s=0.1, gap_s=0.1)

    _edit(folder, change)
    return folder


@pytest.fixture
def pulse_session(rec_session: Path) -> Iterator[tuple[Path, Any]]:
    """``rec_session`` with its pulse_light.port on a simulated pulse light (real pyserial on a pty)."""
    with simulated_pulse_light() as dev:
        _edit(rec_session, lambda d: d["pulse_light"].update(port=dev.port))
        yield rec_session, dev


def _cli(folder: Path, *args: str, **kw: Any) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "rig.cli", "record", str(folder), *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _wait_frames(take: Path, frames: int, proc: subprocess.Popen[str], timeout_s: float = 15.0) -> None:
    """Wait until take.json says the wall stream has ``frames`` frames on disk."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            written = json.loads((take / "take.json").read_text())["streams"]["wall"].get("frames", 0)
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            written = 0
        if written >= frames:
            return
        time.sleep(0.05)
    raise AssertionError(f"the recorder did not reach {frames} wall frames in {timeout_s} s")


@pytest.mark.slow
def test_recording_from_files_matches_the_sources(rec_session: Path) -> None:
    result = record_take(rec_session, "walk", config=FAST, pulses=False, skip_preflight=True)
    assert result.ok, result.summary
    take = rec_session / "raw/walk"
    src_ceiling_ts = load_timestamps(rec_session / "raw/take01/ceiling_timestamps.csv")
    # Every source frame, bit for bit on the lossless wall stream.
    with RawVideoReader(take / "wall.rawv") as wall:
        src = [f for _, f in iter_frames(rec_session / WALL_SRC)]
        assert wall.frames == len(src) == 361
        for i in (0, 180, 360):
            assert np.array_equal(wall.frame(i), src[i])
    assert probe_video(take / "ceiling.avi", count_frames=True).frames == len(src_ceiling_ts) == 376
    wall_ts = load_timestamps(take / "wall_timestamps.csv")
    ceiling_ts = load_timestamps(take / "ceiling_timestamps.csv")
    assert np.array_equal(wall_ts.sensor_frame, np.arange(361))
    # The source's camera drops come through as sensor-frame gaps, and are counted as the camera's.
    assert np.array_equal(ceiling_ts.sensor_frame, src_ceiling_ts.sensor_frame)
    assert ceiling_ts.t_device_ns is not None and src_ceiling_ts.t_device_ns is not None
    assert np.array_equal(ceiling_ts.t_device_ns, src_ceiling_ts.t_device_ns)
    streams = result.manifest["streams"]
    assert streams["ceiling"]["dropped_camera"] == len(src_ceiling_ts.dropped_sensor_frames()) == 3
    assert streams["wall"]["dropped_queue"] == streams["ceiling"]["dropped_queue"] == 0
    # Registered, and rig check accepts it.
    report = check_session(rec_session)
    assert report.ok, report.format()
    walk = next(t for t in report.takes if t.name == "walk")
    assert (walk.wall.frames, walk.ceiling.frames) == (361, 376)
    assert read_manifest(take)["state"] == "complete"
    assert "361 frames" in (take / "summary.txt").read_text()
    # Never overwrite a recording.
    with pytest.raises(UserError, match=r"already in .*session.yaml"):
        record_take(rec_session, "walk", config=FAST, pulses=False, skip_preflight=True)


@pytest.mark.slow
def test_preflight_pulses_and_marks_in_real_time(pulse_session: tuple[Path, Any]) -> None:
    folder, dev = pulse_session
    cfg = RecordConfig(lead_s=0.3, trail_s=0.3, preflight_s=0.5, disk_reserve_mb=10.0)
    result = record_take(folder, "marks", duration_s=2.2, config=cfg)
    assert result.ok, result.summary
    checks = {c["name"]: c["ok"] for c in result.manifest["preflight"]["checks"]}
    assert checks == {"wall settings": True, "wall rate": True, "ceiling settings": True, "ceiling rate": True,
                      "wall write": True, "ceiling write": True, "disk": True, "head board": True,
                      "pulse light": True}
    pulses = result.manifest["pulses"]
    assert [p["mark"] for p in pulses] == ["start", "stop"] and len(dev.pulses) == 2
    take = folder / "raw/marks"
    wall_ts = load_timestamps(take / "wall_timestamps.csv")
    t0 = result.manifest["t0_ns"]
    start, stop = (p["t_host_before_ns"] for p in pulses)
    assert 0.25 < (start - t0) / 1e9 < 0.6  # fired lead_s after both cameras deliver
    assert stop < wall_ts.t_host_after_ns[-1] - 0.25e9  # then trail_s more of recording
    assert 2.0 < (wall_ts.t_host_after_ns[-1] - wall_ts.t_host_after_ns[0]) / 1e9 < 2.6
    assert (take / "pulses.csv").read_text().count("\n") == 3
    src = [f for _, f in iter_frames(folder / WALL_SRC, 0, len(wall_ts))]
    with RawVideoReader(take / "wall.rawv") as wall:
        assert wall.frames == len(wall_ts) and np.array_equal(wall.frame(-1), src[-1])


def test_cli_preflight_failure_prints_the_report_once_and_exits_2(rec_session: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    _edit(rec_session, lambda d: d["cameras"]["wall"].update(source=97))  # no such device
    before = (rec_session / "session.yaml").read_text()
    assert main(["record", str(rec_session), "--take", "t1", "--duration", "3", "--no-pulses"]) == 2
    out, err = capsys.readouterr()
    assert "FAIL  wall camera" in out and "device 97" in out and "ok    ceiling rate" in out
    assert err.count("\n") == 1 and "preflight failed, nothing recorded: wall camera" in err
    assert "device 97" not in err and "Traceback" not in err  # the report above says why; not again
    assert not (rec_session / "raw/t1").exists() and (rec_session / "session.yaml").read_text() == before


def test_preflight_failures_write_nothing(rec_session: Path) -> None:
    _edit(rec_session, lambda d: d["cameras"]["wall"]["settings"].update(auto_exposure=True))
    with pytest.raises(UserError, match=r"preflight failed.*wall settings: .*auto exposure.*pulse light"):
        record_take(rec_session, "nope", config=RecordConfig(preflight_s=0.3), skip=frozenset({"board", "disk"}))
    assert not (rec_session / "raw/nope").exists()
    _edit(rec_session, lambda d: d["cameras"]["ceiling"].update(codec="mp4v"))
    with pytest.raises(ConfigError, match=r"cameras.ceiling.codec.*MJPG"):
        record_take(rec_session, "nope", pulses=False, skip_preflight=True)


def test_a_camera_that_stops_delivering_is_reported(rec_session: Path) -> None:
    # A wall source whose camera went silent after 20 frames: its timestamps jump 200 frames (8 s) ahead.
    src = rec_session / "raw/take01"
    shutil.copy(src / "wall.mkv", src / "silent.mkv")
    n = probe_video(src / "silent.mkv").frames
    sensor = np.arange(n, dtype=np.int64) + np.where(np.arange(n) >= 20, 200, 0)
    t = 1_000_000_000 + sensor * 40_000_000
    from rig.media.timestamps import FrameTimestamps

    save_timestamps(src / "silent_timestamps.csv", FrameTimestamps(np.arange(n), sensor, t, t + 1000, t))
    _edit(rec_session, lambda d: d["cameras"]["wall"].update(source="raw/take01/silent.mkv"))
    t_start = time.monotonic()
    result = record_take(rec_session, "stall", config=RecordConfig(stall_timeout_s=0.5, lead_s=0.0, trail_s=0.0,
                                                                   disk_reserve_mb=10.0),
                         pulses=False, skip_preflight=True)
    assert time.monotonic() - t_start < 5.0
    assert result.state == "failed" and not result.ok
    assert "camera wall stalled" in result.manifest["error"] and "0.5 s" in result.manifest["error"]
    assert result.manifest["streams"]["wall"]["frames"] == 20
    assert load_timestamps(rec_session / "raw/stall/wall_timestamps.csv").sensor_frame[-1] == 19
    assert "stall" not in [t.name for t in check_session(rec_session).session.takes]  # type: ignore[union-attr]
    assert [u.state for u in unfinished_takes(rec_session)] == ["failed"]


def test_disk_reserve_stops_the_take_cleanly(rec_session: Path) -> None:
    free_mb = shutil.disk_usage(rec_session).free / 2**20
    cfg = RecordConfig(replay="fast", lead_s=0.0, trail_s=0.0, disk_reserve_mb=free_mb - 4.0)
    result = record_take(rec_session, "full", config=cfg, pulses=False, skip_preflight=True)
    assert result.ok, result.summary  # a planned stop: the take is complete and registered
    assert "reserve" in result.manifest["stop_reason"]
    frames = result.manifest["streams"]["wall"]["frames"]
    assert 0 < frames < 361
    with RawVideoReader(rec_session / "raw/full/wall.rawv") as wall:
        assert wall.frames == frames == len(load_timestamps(rec_session / "raw/full/wall_timestamps.csv"))


def _fsize_limit(limit_bytes: int) -> Callable[[], None]:
    def apply() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return apply


def test_a_full_disk_stops_with_a_clear_message_and_a_readable_take(rec_session: Path) -> None:
    proc = _cli(rec_session, "--take", "efbig", "--no-pulses", "--skip-preflight", "--replay", "fast",
                "--disk-reserve-mb", "1", preexec_fn=_fsize_limit(2_000_000))
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 1, (out, err)
    assert "writing camera wall's video failed" in err and "File too large" in err and "--recover efbig" in err
    take = rec_session / "raw/efbig"
    with RawVideoReader(take / "wall.rawv") as wall:
        kept = wall.frames
    assert kept == (2_000_000 - 4096) // (160 * 120 * 3)  # every whole frame below the limit
    assert len(load_timestamps(take / "wall_timestamps.csv")) == kept
    manifest = recover_take(rec_session, "efbig")
    assert manifest["state"] == "complete" and manifest["streams"]["wall"]["frames"] == kept
    assert check_session(rec_session).ok


@pytest.mark.slow
def test_sigkill_keeps_all_but_the_last_second_and_recovers(rec_session: Path) -> None:
    proc = _cli(rec_session, "--take", "killed", "--no-pulses", "--skip-preflight", "--set", "fsync_every_s=0.5")
    take = rec_session / "raw/killed"
    _wait_frames(take, 25, proc)
    time.sleep(1.5)
    kill_ns = time.monotonic_ns()
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    assert effective_state(read_manifest(take)) == "interrupted"
    [unfinished] = unfinished_takes(rec_session)
    assert unfinished.state == "interrupted" and "--recover killed" in unfinished.message
    with pytest.raises(UserError, match=r"was interrupted.*--recover killed"):
        record_take(rec_session, "killed", pulses=False, skip_preflight=True)
    assert any("--recover killed" in w.message for w in check_session(rec_session).warnings)  # rig check says so too
    manifest = recover_take(rec_session, "killed")
    assert manifest["recovered"] and manifest["state"] == "complete"
    for cam, video in (("wall", "wall.rawv"), ("ceiling", "ceiling.avi")):
        ts = load_timestamps(take / f"{cam}_timestamps.csv")
        assert probe_video(take / video).frames == len(ts) == manifest["streams"][cam]["frames"]  # indexed now
        assert (kill_ns - ts.t_host_after_ns[-1]) / 1e9 < 1.2, cam  # kept up to about a second before the kill
    report = check_session(rec_session)
    assert report.ok, report.format()


@pytest.mark.slow
def test_ctrl_c_stops_cleanly_fires_the_stop_mark_and_registers(pulse_session: tuple[Path, Any]) -> None:
    folder, dev = pulse_session
    proc = _cli(folder, "--take", "ctrlc", "--skip-preflight", "--lead-s", "0.2", "--trail-s", "0.2")
    _wait_frames(folder / "raw/ctrlc", 25, proc)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, (out, err)
    assert "stopped by Ctrl-C" in out and "registered in session.yaml" in out
    manifest = read_manifest(folder / "raw/ctrlc")
    assert manifest["state"] == "complete" and [p["mark"] for p in manifest["pulses"]] == ["start", "stop"]
    assert len(dev.pulses) == 2
    assert check_session(folder).ok


def test_a_source_slower_than_asked_fails_the_take_and_rig_check_names_it(rec_session: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    from rig.cli import main

    # The ceiling asks 50 fps of a file that plays at 25: a real source that cannot keep up.
    _edit(rec_session, lambda d: d["cameras"]["ceiling"].update(fps=50.0))
    before = (rec_session / "session.yaml").read_text()
    assert main(["record", str(rec_session), "--take", "slow", "--duration", "2.2", "--no-pulses",
                 "--skip-preflight", "--lead-s", "0", "--trail-s", "0"]) == 1
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    rate = r"camera ceiling delivered 2[45]\.\d\d fps, below 0.98 x the asked 50 fps"
    durations = r"camera wall's frames cover 2\.\d\d s at 25 fps but camera ceiling's 1\.\d\d s at 50 fps"
    assert re.search(rf"error: {rate}.*{durations}", out), out  # the summary
    assert re.search(rf"rig record: error: take slow failed: {rate}", err) and "--recover slow" in err
    manifest = read_manifest(rec_session / "raw/slow")
    assert manifest["state"] == "failed" and not manifest["registered"] and len(manifest["timing_errors"]) == 2
    assert (rec_session / "session.yaml").read_text() == before  # not registered as if it were fine
    # Registered anyway (--recover), rig check says what is wrong with it, from the timestamps.
    assert main(["record", str(rec_session), "--recover", "slow"]) == 0
    capsys.readouterr()
    assert main(["check", str(rec_session)]) == 1
    out, err = capsys.readouterr()
    assert "No problems found" not in out and "Traceback" not in out + err
    assert re.search(rf"error +raw/slow/ceiling_timestamps.csv: take slow: {rate}", out), out
    assert re.search(rf"error +session.yaml: takes\[1\]: take slow: {durations}", out), out


def test_sources_that_end_say_so_and_that_no_stop_mark_was_fired(pulse_session: tuple[Path, Any]) -> None:
    folder, dev = pulse_session
    # Both cameras from the small wall file, replayed as fast as it decodes: the sources end within a second.
    _edit(folder, lambda d: d["cameras"]["ceiling"].update(source=WALL_SRC, resolution=[160, 120]))
    result = record_take(folder, "ended", duration_s=30.0, config=FAST, skip_preflight=True)
    assert result.ok, result.summary  # everything is on disk; the warning says what is missing
    [warning] = result.manifest["warnings"]
    assert "ended at" in warning and "because its sources ended" in warning and "short of --duration 30 s" in warning
    assert "no stop mark was fired" in warning
    assert [p["mark"] for p in result.manifest["pulses"]] == ["start"] and len(dev.pulses) == 1
    assert f"warning: {warning}" in result.summary
    assert f"warning: {warning}" in (folder / "raw/ended/summary.txt").read_text()


def test_a_writer_stall_longer_than_the_old_queue_drops_nothing(rec_session: Path) -> None:
    stalled: list[str] = []

    def stall(camera: str, frame: int) -> None:
        if frame == 5:  # a disk stall: both writers stop for 2.4 s, in the real writer threads
            stalled.append(camera)
            time.sleep(2.4)

    cfg = RecordConfig(lead_s=0.0, trail_s=0.0, disk_reserve_mb=10.0)
    result = record_take(rec_session, "stall", duration_s=3.0, config=cfg, pulses=False, skip_preflight=True,
                         before_write=stall)
    assert result.ok, result.summary
    assert sorted(stalled) == ["ceiling", "wall"]
    for cam in ("wall", "ceiling"):
        s = result.manifest["streams"][cam]
        assert s["dropped_queue"] == s["dropped_camera"] == 0, s
        assert s["frames"] == s["grabbed"] == s["last_sensor_frame"] - s["first_sensor_frame"] + 1
        assert s["max_queue"] > 48  # more than the old fixed queue held: it would have dropped frames
        assert s["queue_s"] > 2.4
    ts = load_timestamps(rec_session / "raw/stall/wall_timestamps.csv")
    assert np.array_equal(np.diff(ts.sensor_frame), np.ones(len(ts) - 1))
    assert re.search(r"largest queue \d+ of \d+ \(absorbs a \d+\.\d s writer stall", result.summary)
