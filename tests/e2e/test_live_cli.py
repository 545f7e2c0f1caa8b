"""`rig live`: one CSV row per tracked frame, user errors, Ctrl-C keeps the track (frames preprocessed as packaging
does: tests/stages/test_live_frames.py)."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO

import numpy as np
import pytest
import torch

from model import build_model
from model.checkpoint import load_model, save_checkpoint
from nlos_core.atomic import partial_path
from rig.cli import main
from rig.live.frames import video_frames
from rig.session.manifest import load_session

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REPO = Path(__file__).resolve().parents[2]
WARMUP = 3
SIZE = 32


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(2)
    # PyTorch's initialisation and a bare linear output: positions that move (the authors' start at the centre).
    net = build_model("pacnet", warmup=WARMUP, hidden=8, backbone_width=8, linear_init="torch",
                      decoder_activation="none")
    with torch.no_grad():
        net.decoder[2].weight.mul_(20.0)
    path = tmp_path_factory.mktemp("ckpt") / "best.pt"
    save_checkpoint(path, model=net, optimizer=None, scheduler=None, epoch=1, step=1, config={}, metrics={}, best={})
    return path


def read_track(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_video_track_has_a_row_per_tracked_frame(checkpoint: Path, example_session: Path, tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    wall = example_session / "raw" / "take01" / "wall.mkv"
    short = tmp_path / "short.mkv"
    from rig.media.video import VideoWriter, iter_frames, probe_video

    info = probe_video(wall)
    with VideoWriter(short, "FFV1", info.fps, (info.width, info.height)) as w:
        for _, frame in iter_frames(wall, stop=20):
            w.write(frame)
    out, plot = tmp_path / "track.csv", tmp_path / "track.png"
    code = main(["live", str(checkpoint), "--video", str(short), "--session", str(example_session), "--size",
                 str(SIZE), "--out", str(out), "--plot", str(plot), "-q"])
    printed = capsys.readouterr().out
    assert code == 0
    rows = read_track(out)
    assert list(rows[0]) == ["frame", "t_s", "x_m", "y_m", "x_route", "y_route"]
    assert [int(r["frame"]) for r in rows] == list(range(WARMUP, 20))
    assert float(rows[2]["t_s"]) == pytest.approx((WARMUP + 2) / info.fps, abs=1e-4)
    assert printed.count(" m  y ") == 20 - WARMUP and "17 positions written" in printed
    # The positions are the offline model's on the same preprocessed frames, in metres with the room size.
    sess = load_session(example_session)
    frames = np.stack([f.image for f in video_frames(short, spec=sess.cameras.wall, size_px=SIZE)])
    net, _ = load_model(checkpoint)  # the checkpoint's options (activation, routing), not today's defaults
    with torch.no_grad():
        offline = net.eval()(torch.from_numpy(frames).float().div(255)[None])[0].numpy()
    route = np.array([[float(r["x_route"]), float(r["y_route"])] for r in rows])
    np.testing.assert_allclose(route, offline, atol=2e-5)
    metres = np.array([[float(r["x_m"]), float(r["y_m"])] for r in rows])
    np.testing.assert_allclose(metres, offline * np.array(sess.room_size_m), atol=2e-4)
    assert plot.stat().st_size > 1000
    # Windowed mode writes the same track.
    out4 = tmp_path / "track4.csv"
    assert main(["live", str(checkpoint), "--video", str(short), "--session", str(example_session), "--size",
                 str(SIZE), "--mode", "windowed", "--window", "4", "--out", str(out4), "-q", "--every", "0"]) == 0
    rows4 = read_track(out4)
    assert [r["frame"] for r in rows4] == [r["frame"] for r in rows]
    np.testing.assert_allclose([[float(r["x_route"]), float(r["y_route"])] for r in rows4], route, atol=2e-5)


def test_user_errors(checkpoint: Path, example_session: Path, tmp_path: Path,
                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["live", str(checkpoint)]) == 2
    assert "--video" in capsys.readouterr().err
    assert main(["live", str(tmp_path / "none.pt"), "--video", str(tmp_path / "v.mkv")]) == 2
    assert "none.pt" in capsys.readouterr().err
    bad = tmp_path / "v.mkv"
    bad.write_bytes(b"not a video")
    out = tmp_path / "t.csv"
    assert main(["live", str(checkpoint), "--video", str(bad), "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert "v.mkv" in err and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.glob("*partial*"))  # no track from a source that never opened


def _ctrl_c_as_in_a_terminal() -> None:
    """In the child, before exec: SIGINT at its default. A test run started in the background of a shell without
    job control (`pytest ... &` in a script) inherits SIGINT ignored, and Python then keeps ignoring it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _collect(stream: IO[str] | None, lines: list[str]) -> None:
    """Read ``stream`` line by line into ``lines`` until it closes."""
    assert stream is not None
    for line in stream:
        lines.append(line)


@pytest.mark.slow
def test_camera_session_stops_cleanly_on_ctrl_c(checkpoint: Path, example_session: Path, tmp_path: Path) -> None:
    session = tmp_path / "example"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("processed", "truth"))
    yaml_path = session / "session.yaml"
    text = yaml_path.read_text()
    yaml_path.write_text(text.replace("  wall:\n    source: 0\n", "  wall:\n    source: raw/take01/wall.mkv\n", 1))
    out = tmp_path / "live.csv"
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "live", str(checkpoint), "--session", str(session),
                             "--size", str(SIZE), "--out", str(out), "-q"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_ctrl_c_as_in_a_terminal)
    partial = partial_path(out)
    # Each position is printed once it is written to the partial CSV (whose buffer reaches the disk only now and
    # then): Ctrl-C once 8 positions are out, rather than after the first few kilobytes of CSV.
    printed: dict[str, list[str]] = {"out": [], "err": []}
    readers = [threading.Thread(target=_collect, args=(stream, printed[name]), daemon=True)
               for name, stream in (("out", proc.stdout), ("err", proc.stderr))]
    for reader in readers:
        reader.start()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and proc.poll() is None:
        if sum(line.startswith("frame ") for line in printed["out"]) >= 8:
            break
        time.sleep(0.05)
    assert proc.poll() is None, printed
    assert partial.is_file()  # the track is streamed under its partial name
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    for reader in readers:
        reader.join(timeout=10)
    stdout, stderr = "".join(printed["out"]), "".join(printed["err"])
    assert proc.returncode == 0, stderr
    assert "stopped (Ctrl-C)" in stdout
    rows = read_track(out)
    assert 8 <= len(rows) < 361 - WARMUP  # realtime replay of 361 frames: stopped early, what it had kept
    frames = [int(r["frame"]) for r in rows]
    assert frames == list(range(WARMUP, WARMUP + len(rows)))
    assert not partial.exists()
