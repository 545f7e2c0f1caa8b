"""The ``rig`` command end to end (version, help, init, check, simulate): exit codes and messages, never a traceback
for a user mistake."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def rig(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "rig.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_version_and_help() -> None:
    out = rig("--version")
    assert out.returncode == 0 and out.stdout.startswith("rig ")
    out = rig("--help")
    assert out.returncode == 0
    for command in ("init", "check", "simulate"):
        assert command in out.stdout


def test_no_command_prints_help_and_fails() -> None:
    out = rig()
    assert out.returncode == 2 and "usage" in out.stdout


def test_init_then_check(tmp_path: Path) -> None:
    folder = tmp_path / "lab"
    out = rig("init", str(folder))
    assert out.returncode == 0, out.stderr
    assert (folder / "session.yaml").is_file()
    out = rig("check", str(folder))
    assert out.returncode == 0, out.stdout + out.stderr
    again = rig("init", str(folder))
    assert again.returncode == 2 and "Traceback" not in again.stderr


def test_check_of_a_broken_manifest_names_file_and_key(tmp_path: Path) -> None:
    folder = tmp_path / "broken"
    assert rig("init", str(folder)).returncode == 0
    text = (folder / "session.yaml").read_text().replace("fps: 25", "fps: -25", 1)
    (folder / "session.yaml").write_text(text)
    out = rig("check", str(folder))
    assert out.returncode != 0
    assert "cameras.wall.fps" in out.stdout + out.stderr and "Traceback" not in out.stderr


def test_check_of_the_example_session(example_session: Path) -> None:
    out = rig("check", str(example_session))
    assert out.returncode == 0, out.stdout
    assert "take01" in out.stdout
    # The set-up check: the walking area (the room less 0.4 m) in view, the markers large enough; no warning.
    assert "walking area [0.4, 0.4, 2.6, 2.1] m (default), 100% in the ceiling view at 1.7 m" in out.stdout
    assert "walking_area_m:" not in out.stdout and "boards.head:" not in out.stdout


@pytest.mark.slow
def test_simulate_refuses_to_overwrite_and_rejects_unknown_settings(tmp_path: Path) -> None:
    (tmp_path / "keep.txt").write_text("recorded data")
    out = rig("simulate", str(tmp_path), "--preset", "tiny", "-q")
    assert out.returncode == 2 and "not empty" in out.stderr and "Traceback" not in out.stderr
    assert (tmp_path / "keep.txt").read_text() == "recorded data"
    out = rig("simulate", str(tmp_path / "new"), "--set", "wall.frame_rate=30")
    assert out.returncode == 2 and "wall.frame_rate" in out.stderr and "unknown key" in out.stderr
    out = rig("simulate", str(tmp_path / "new"), "--set", "ceiling.fps=-5")
    assert out.returncode == 2 and "ceiling.fps" in out.stderr
    assert not (tmp_path / "new").exists()


def test_simulate_lossy_writes_mjpg(tmp_path: Path) -> None:
    out = rig("simulate", str(tmp_path / "s"), "--preset", "tiny", "--lossy", "--walk-s", "1.5", "-q",
              "--set", "ceiling.width_px=320", "--set", "ceiling.height_px=240")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "s" / "raw" / "take01" / "wall.avi").is_file()
    assert (tmp_path / "s" / "raw" / "take01" / "ceiling.avi").is_file()
    assert rig("check", str(tmp_path / "s")).returncode == 0
    assert "\nname: s\n" in (tmp_path / "s" / "session.yaml").read_text()  # named after its folder


def test_simulate_refuses_a_folder_name_that_cannot_name_a_session_and_a_bad_light_setting(tmp_path: Path) -> None:
    out = rig("simulate", str(tmp_path / "my session"), "--preset", "tiny", "-q")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "my session" in out.stderr and "--set name=" in out.stderr
    out = rig("simulate", str(tmp_path / "s"), "--preset", "tiny", "--set", "pulse_light.occlude_mark=middle")
    assert out.returncode == 2 and "pulse_light.occlude_mark" in out.stderr and "Traceback" not in out.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_killed_simulation_leaves_no_session(tmp_path: Path) -> None:
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "simulate", str(out), "--preset", "tiny", "-q"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while not (tmp_path / "killed.partial" / "raw").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert (tmp_path / "killed.partial").exists()
    assert not out.exists()
