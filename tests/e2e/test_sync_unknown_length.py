"""`rig sync WALL CEILING --out S.json` on pulse videos made outside the project (issue 14's case) and its refusals.

Two LED pulses of 0.12 s in each stream, wall 25 fps and ceiling 30 fps, 150 ppm drift, the LED also lighting
the whole scene a little; small videos written through the real codecs.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rig.cli import main
from rig.media.video import VideoWriter, read_all_frames
from tests.unit.rig.sync.pulse_videos import Camera, pulse_times, write_video

WALL = Camera(25.0, led_box=(40, 10, 6, 6))
CEILING = Camera(30.0, drift_ppm=150.0, start_s=-0.4, led_box=(12, 30, 5, 5))
PULSES = pulse_times([1.0, 4.0], 0.12)


@pytest.fixture(scope="module")
def videos(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path | np.ndarray]:
    folder = tmp_path_factory.mktemp("pulse_videos")
    return {"wall": folder / "wall.mkv", "ceiling": folder / "ceiling.mkv",
            "wall_truth": write_video(folder / "wall.mkv", WALL, PULSES, 5.5, 1),
            "ceiling_truth": write_video(folder / "ceiling.mkv", CEILING, PULSES, 5.5, 2)}


def run(capsys: pytest.CaptureFixture[str], args: list[str]) -> tuple[int, str, str]:
    code = main(["sync", "-q", *args])
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err
    return code, out, err


@pytest.mark.parametrize("extra", [[], ["--wall-roi", "40", "10", "6", "6", "--ceiling-roi", "12", "30", "5", "5"],
                                   ["--wall-roi", "36", "6", "14", "14"]], ids=["no-region", "tight", "margin"])
def test_issue_case_without_a_length(videos: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     extra: list[str]) -> None:
    out = tmp_path / "S.json"
    code, printed, err = run(capsys, [str(videos["wall"]), str(videos["ceiling"]), "--out", str(out), *extra])
    assert code == 0, err
    data = json.loads(out.read_text())
    assert abs(data["pulse_s_measured"] - 0.12) < 0.006 and "pulse length measured 0.120 s" in printed
    for name in ("wall", "ceiling"):
        err_frames = np.abs(np.array(data[name]["pulse_onsets"]) - videos[f"{name}_truth"])
        assert err_frames.max() < 0.05, (name, err_frames)
    # The mapping at every wall frame's mid-exposure, against the clocks' truth (150 ppm apart).
    fit = data["ceiling_frame_of_wall_frame"]
    f = np.arange(data["wall"]["frames"]) + 0.5
    truth = CEILING.frame_of(f / WALL.true_fps + WALL.start_s)
    assert np.abs(fit["scale"] * f + fit["offset"] - truth).max() < 0.05
    assert data["warnings"] == [] and (tmp_path / "S_sync.png").exists()


def test_a_given_length_the_data_disagree_with_is_named_and_the_measurement_wins(
        videos: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "S.json"
    code, printed, err = run(capsys, [str(videos["wall"]), str(videos["ceiling"]), "--out", str(out),
                                      "--pulse-s", "0.2", "--no-plot"])
    assert code == 0, err
    assert "pulses here last 0.120 s, --pulse-s says 0.2 s" in printed + err
    data = json.loads(out.read_text())
    assert data["settings"]["pulse_s"] == 0.2 and abs(data["pulse_s_measured"] - 0.12) < 0.006
    assert np.abs(np.array(data["wall"]["pulse_onsets"]) - videos["wall_truth"]).max() < 0.05


def write(path: Path, frames: np.ndarray, fps: float) -> Path:
    with VideoWriter(path, "FFV1", fps, (frames.shape[2], frames.shape[1])) as w:
        for f in frames:
            w.write(f)
    return path


def refused(capsys: pytest.CaptureFixture[str], args: list[str], out: Path) -> str:
    code, _, err = run(capsys, [*args, "--out", str(out)])
    assert code == 2, err
    assert not out.exists()
    plot = out.with_name(out.stem + "_sync.png")
    assert f"signals plotted in {plot}" in err and plot.stat().st_size > 10_000
    return err


def test_each_refusal_names_the_stream_the_pulse_and_the_likely_cause(
        videos: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wall, ceiling = str(videos["wall"]), videos["ceiling"]
    frames = read_all_frames(ceiling)
    truth = videos["ceiling_truth"]
    x, y, w, h = CEILING.led_box
    dark = frames[0, y:y + h, x:x + w].copy()

    # The light not in view: the LED's box covered in every frame (its glow over the scene is too faint).
    unseen = frames.copy()
    unseen[:, y - 1:y + h + 1, x - 1:x + w + 1] = frames[0, y - 1:y + h + 1, x - 1:x + w + 1]
    err = refused(capsys, [wall, str(write(tmp_path / "unseen.mkv", unseen, 30.0))], tmp_path / "a.json")
    assert "ceiling (" in err and "no light pulse found" in err and "likely cause: the light not in view" in err

    # A person in front of the light for the second half of the stop pulse.
    blocked = frames.copy()
    k = int(truth[1])
    blocked[k + 2:k + 6, y:y + h, x:x + w] = dark
    err = refused(capsys, [wall, str(write(tmp_path / "blocked.mkv", blocked, 30.0))], tmp_path / "b.json")
    assert "ceiling" in err and "pulse 2" in err and "likely cause: a person in front of the light" in err

    # Frames dropped between the pulses, without timestamps to show it.
    dropped = np.delete(frames, [60, 61, 62, 80], axis=0)
    err = refused(capsys, [wall, str(write(tmp_path / "dropped.mkv", dropped, 30.0))], tmp_path / "c.json")
    assert "pulse 2" in err and "ceiling frames" in err and "likely cause: frames dropped" in err

    # A wrong length given, and the pulses do not agree among themselves either (one partly blocked).
    half = frames.copy()
    half[k + 3:k + 6, y:y + h, x:x + w] = dark
    err = refused(capsys, [wall, str(write(tmp_path / "half.mkv", half, 30.0)), "--pulse-s", "0.5"],
                  tmp_path / "d.json")
    assert "ceiling pulse 2" in err and ("likely cause: wrong pulse length" in err
                                         or "likely cause: a person in front of the light" in err), err


def test_session_refusal_plots_next_to_its_sync_json(sim_session: Path, tmp_path: Path, edit_manifest: Any,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "s"
    shutil.copytree(sim_session, session, ignore=shutil.ignore_patterns("processed"))

    def elsewhere(data: dict[str, Any]) -> None:  # the wall's region drawn where the light is not
        data["cameras"]["wall"]["pulse_roi_px"] = [2, 2, 12, 12]

    edit_manifest(session, elsewhere)
    code, _, err = run(capsys, [str(session)])
    plot = session / "processed" / "take01" / "sync_sync.png"
    assert code == 2 and "wall (" in err and "no light pulse found" in err and "likely cause" in err, err
    assert f"signals plotted in {plot}" in err and plot.stat().st_size > 10_000
    assert not (session / "processed" / "take01" / "sync.json").exists()
