"""`rig sync` on recorded fixture sessions against the simulator's truth, and its refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rig.cli import main
from rig.media.video import VideoWriter, read_all_frames
from rig.sync.io import load_sync


def truth_of(session: Path, take: str = "take01") -> dict[str, Any]:
    data: dict[str, Any] = json.loads((session / "truth" / take / "truth.json").read_text())
    return data


def check_against_truth(sync_json: Path, truth: dict[str, Any]) -> dict[str, float]:
    """-> worst errors: wall onsets, ceiling onsets beyond their stated uncertainty, mapping at every wall frame."""
    data = json.loads(sync_json.read_text())
    for name in ("wall", "ceiling"):
        assert {"fps", "frames", "pulse_onsets"} <= set(data[name])
        assert data[name]["frames"] == truth[name]["frames"]
        assert data[name]["dropped_frames"] == truth[name]["dropped_sensor_frames"]
    wall_err = np.abs(np.array(data["wall"]["pulse_onsets"]) - truth["wall"]["pulse_onsets_video"])
    ceil_err = np.abs(np.array(data["ceiling"]["pulse_onsets"]) - truth["ceiling"]["pulse_onsets_video"])
    beyond = ceil_err - np.array(data["ceiling"]["onset_uncertainty"])
    sync = load_sync(sync_json)
    f = np.arange(truth["wall"]["frames"]) + 0.5
    t = truth["ceiling_frame_of_wall_frame"]
    wall_sensor = sync.wall.to_sensor(f)
    map_err = np.abs(sync.ceiling_sensor_of_wall_video(f) - (t["scale"] * wall_sensor + t["offset"]))
    return {"wall": float(wall_err.max()), "ceiling_beyond": float(beyond.max()), "map": float(map_err.max()),
            "ceiling_unc": float(max(data["ceiling"]["onset_uncertainty"]))}


def test_example_session(example_session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "example"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("processed"))
    assert main(["sync", "-q", str(session)]) == 0
    assert "ceiling_frame =" in capsys.readouterr().out
    out = session / "processed" / "take01" / "sync.json"
    err = check_against_truth(out, truth_of(session))
    # Measured: wall onsets within 0.005 frames. The ceiling camera exposes 0.35 of each frame, so an onset
    # whose edges fell between exposures is known to +-0.30 frames (stated in the file); the example fires
    # trains of three pulses, whose intervals cut each other down: the mapping is within 0.005 frames.
    assert err["wall"] < 0.05, err
    assert err["ceiling_beyond"] < 0.02, err
    assert err["ceiling_unc"] > 0.1 and err["map"] < 0.05, err
    assert (session / "processed" / "take01" / "sync_sync.png").stat().st_size > 20_000


def test_simulated_session_with_drops_and_timestamps(sim_session: Path, tmp_path: Path) -> None:
    session = tmp_path / "sim"
    shutil.copytree(sim_session, session, ignore=shutil.ignore_patterns("processed"))
    assert main(["sync", "-q", "--no-plot", str(session)]) == 0
    err = check_against_truth(session / "processed" / "take01" / "sync.json", truth_of(session))
    assert err["wall"] < 0.05 and err["ceiling_beyond"] < 0.02 and err["map"] < err["ceiling_unc"] + 0.02, err


@pytest.mark.slow
def test_contract_command_with_whole_frames(example_session: Path, tmp_path: Path) -> None:
    # No session: the light is found in the frames, the pulse length is the rig's default.
    raw = example_session / "raw" / "take01"
    out = tmp_path / "s.json"
    assert main(["sync", "-q", str(raw / "wall.mkv"), str(raw / "ceiling.avi"), "--out", str(out),
                 "--ceiling-timestamps", str(raw / "ceiling_timestamps.csv"), "--ceiling-shutter", "0.35"]) == 0
    data = json.loads(out.read_text())
    assert data["wall"]["roi_found"] and data["ceiling"]["roi_found"]
    x, y, w, h = data["ceiling"]["roi_px"]
    assert x <= 478 <= x + w and y <= 169 <= y + h  # the simulator's LED
    err = check_against_truth(out, truth_of(example_session))
    assert err["wall"] < 0.05 and err["map"] < err["ceiling_unc"] + 0.02, err


# ---------------------------------------------------------------------------------------------
# Refusals: a message naming the stream and the pulse, exit 2, nothing written


@pytest.fixture(scope="module")
def frames(sim_session: Path) -> dict[str, np.ndarray]:
    raw = sim_session / "raw" / "take01"
    return {"wall": read_all_frames(raw / "wall.mkv"), "ceiling": read_all_frames(raw / "ceiling.mkv")}


def write(path: Path, frames: np.ndarray, fps: float) -> Path:
    with VideoWriter(path, "FFV1", fps, (frames.shape[2], frames.shape[1])) as w:
        for f in frames:
            w.write(f)
    return path


def sync_args(sim_session: Path, wall: Path, ceiling: Path, out: Path, stamps: bool = True) -> list[str]:
    raw = sim_session / "raw" / "take01"
    args = ["sync", "-q", str(wall), str(ceiling), "--out", str(out), "--ceiling-shutter", "0.35",
            "--wall-roi", *[str(v) for v in _roi(sim_session, "wall")],
            "--ceiling-roi", *[str(v) for v in _roi(sim_session, "ceiling")]]
    if stamps:
        args += ["--ceiling-timestamps", str(raw / "ceiling_timestamps.csv"),
                 "--wall-timestamps", str(raw / "wall_timestamps.csv")]
    return args


def _roi(session: Path, cam: str) -> list[int]:
    import yaml

    manifest = yaml.safe_load((session / "session.yaml").read_text())
    roi: list[int] = manifest["cameras"][cam]["pulse_roi_px"]
    return roi


def refused(capsys: pytest.CaptureFixture[str], args: list[str], out: Path, cause: bool = True) -> str:
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    assert not out.exists()  # no sync JSON, but the plot of both signals, named in the message
    plot = out.with_name(out.stem + "_sync.png")
    assert "likely cause" in err or not cause
    if "signals plotted" in err:
        assert str(plot) in err and plot.stat().st_size > 10_000
    return err


def test_missing_pulse(sim_session: Path, frames: dict[str, np.ndarray], tmp_path: Path,
                       capsys: pytest.CaptureFixture[str]) -> None:
    t = truth_of(sim_session)
    cut = int(t["wall"]["pulse_onsets_video"][1]) - 3  # the wall recording stopped before the stop pulse
    wall = write(tmp_path / "wall.mkv", frames["wall"][:cut], t["wall"]["fps"])
    ceiling = sim_session / "raw" / "take01" / "ceiling.mkv"
    out = tmp_path / "sync.json"
    err = refused(capsys, sync_args(sim_session, wall, ceiling, out, stamps=False), out)
    assert "different numbers of light pulses" in err and "wall 1" in err and "ceiling 2" in err
    assert "ceiling pulse 2" in err and "no counterpart in wall" in err


def test_extra_flash(sim_session: Path, frames: dict[str, np.ndarray], tmp_path: Path,
                     capsys: pytest.CaptureFixture[str]) -> None:
    t = truth_of(sim_session)
    video = frames["wall"].copy()
    on = int(t["wall"]["pulse_onsets_video"][0])
    glow = video[on + 2].astype(np.int16) - video[on - 2].astype(np.int16)  # what the pulse light adds
    mid = int(np.mean(t["wall"]["pulse_onsets_video"]))
    # The button pressed once more in the middle of the take (a camera flash, lighting everything
    # evenly, is cancelled by the surround and never counts).
    video[mid:mid + 5] = np.clip(video[mid:mid + 5].astype(np.int16) + glow, 0, 255).astype(np.uint8)
    wall = write(tmp_path / "wall.mkv", video, t["wall"]["fps"])
    out = tmp_path / "sync.json"
    err = refused(capsys, sync_args(sim_session, wall, sim_session / "raw" / "take01" / "ceiling.mkv", out,
                                    stamps=False), out)
    assert "wall 3" in err and "wall pulse 2" in err and "extra flash in wall" in err


def test_dropped_frames_without_timestamps(sim_session: Path, frames: dict[str, np.ndarray], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    # The fixture's ceiling lost sensor frames 40, 41 and 90 between the pulses: with its timestamps the
    # sync is right (test above); without them the spacing of the pulses gives the loss away.
    t = truth_of(sim_session)
    assert t["ceiling"]["dropped_sensor_frames"] == [40, 41, 90]
    raw = sim_session / "raw" / "take01"
    out = tmp_path / "sync.json"
    err = refused(capsys, sync_args(sim_session, raw / "wall.mkv", raw / "ceiling.mkv", out, stamps=False), out)
    # Three frames of the ceiling's 30 fps: the mismatch names the stream and the count.
    assert "pulse 2" in err and "ceiling frames" in err and "3 frame(s) dropped in ceiling" in err
    assert "likely cause: frames dropped" in err


def test_no_pulse_at_all(sim_session: Path, frames: dict[str, np.ndarray], tmp_path: Path,
                         capsys: pytest.CaptureFixture[str]) -> None:
    t = truth_of(sim_session)
    video = frames["wall"].copy()
    for on, end in zip(t["wall"]["pulse_onsets_video"], t["wall"]["pulse_ends_video"], strict=True):
        video[int(on) - 1:int(end) + 2] = video[int(on) - 3]  # the light never fired
    wall = write(tmp_path / "wall.mkv", video, t["wall"]["fps"])
    out = tmp_path / "sync.json"
    err = refused(capsys, sync_args(sim_session, wall, sim_session / "raw" / "take01" / "ceiling.mkv", out), out)
    assert f"wall ({wall})" in err and "no light pulse found" in err and "Is the pulse light in view" in err


@pytest.mark.slow
def test_bad_options_and_files(sim_session: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    raw = sim_session / "raw" / "take01"
    out = tmp_path / "sync.json"
    err = refused(capsys, [*sync_args(sim_session, raw / "wall.mkv", raw / "ceiling.mkv", out), "--pulse-s", "x"], out,
                  cause=False)
    assert "--pulse-s" in err
    err = refused(capsys, ["sync", str(raw / "wall.mkv"), str(raw / "ceiling.mkv"), "--out", str(out),
                           "--wall-roi", "5000", "0", "10", "10"], out, cause=False)
    assert "pulse_roi_px" in err and "128x96" in err
    err = refused(capsys, ["sync", str(raw / "wall.mkv"), str(raw / "ceiling.mkv"), "--out", str(out),
                           "--ceiling-timestamps", str(raw / "wall_timestamps.csv")], out, cause=False)
    assert "not the timestamps of this video" in err
    err = refused(capsys, ["sync", str(raw / "wall.mkv"), str(tmp_path / "nope.mkv"), "--out", str(out)], out,
                  cause=False)
    assert "nope.mkv" in err


def test_camera_flash_lighting_everything_is_not_a_pulse(sim_session: Path, frames: dict[str, np.ndarray],
                                                          tmp_path: Path) -> None:
    t = truth_of(sim_session)
    video = frames["wall"].copy()
    mid = int(np.mean(t["wall"]["pulse_onsets_video"]))
    video[mid:mid + 3] = np.clip(video[mid:mid + 3].astype(np.int16) + 60, 0, 255).astype(np.uint8)
    wall = write(tmp_path / "wall.mkv", video, t["wall"]["fps"])
    raw = sim_session / "raw" / "take01"
    out = tmp_path / "sync.json"
    args = sync_args(sim_session, wall, raw / "ceiling.mkv", out)
    assert main([*args, "--wall-timestamps", str(raw / "wall_timestamps.csv")]) == 0
    assert len(json.loads(out.read_text())["wall"]["pulse_onsets"]) == 2


def small_session(folder: Path, seed: int, shutter: float, pulses_per_mark: int = 1, codec: str = "FFV1") -> Path:
    """A 3 s take in the default room, small images, 25 fps wall and 30 fps ceiling, clocks up to 500 ppm off."""
    from rig.sim.config import build_config
    from rig.sim.session import simulate_session

    cfg = build_config("default", overrides={
        "seed": seed, "charuco_frames": 0,
        "ceiling": {"fps": 30.0, "shutter": shutter, "width_px": 480, "height_px": 360, "drop_prob": 0.0,
                    "occlusions_per_min": 0, "codec": codec},
        "wall": {"fps": 25.0, "width_px": 160, "height_px": 120, "codec": codec},
        "timing": {"max_drift_ppm": 500.0, "start_spread_s": 1.5, "walk_s": 3.0, "pulses_per_mark": pulses_per_mark}})
    return simulate_session(folder, cfg).folder


@pytest.mark.slow
def test_whole_frame_exposures_within_five_hundredths_of_a_frame(tmp_path: Path) -> None:
    for codec, target in (("FFV1", 0.05), ("MJPG", 0.15)):
        session = small_session(tmp_path / codec, 101, 1.0, codec=codec)
        assert main(["sync", "-q", "--no-plot", str(session)]) == 0
        err = check_against_truth(session / "processed" / "take01" / "sync.json", truth_of(session))
        assert err["wall"] < target and err["map"] < target, (codec, err)


@pytest.mark.slow
def test_trains_of_pulses_pin_down_a_short_shutter(tmp_path: Path) -> None:
    # A 0.35 shutter leaves each single onset uncertain by +-0.3 frames; three pulses at each mark, at
    # different phases of the frames, cut the intervals down (this seed: 0.14 frames -> 0.01).
    session = small_session(tmp_path / "train", 102, 0.35, pulses_per_mark=3)
    assert main(["sync", "-q", "--no-plot", str(session)]) == 0
    out = session / "processed" / "take01" / "sync.json"
    assert len(json.loads(out.read_text())["ceiling"]["pulse_onsets"]) == 6
    err = check_against_truth(out, truth_of(session))
    assert err["ceiling_unc"] > 0.1 and err["map"] < 0.05, err
