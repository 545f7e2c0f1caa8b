"""The decode thread behind rig.media.video.decoded_frames: its errors reach the caller as one clear error, and it
never outlives its caller (an error, Ctrl-C, SIGTERM)."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from nlos_core.cpus import usable_cpus
from nlos_core.errors import MediaError
from rig.cli import main
from rig.media.rawvideo import RawVideoReader, RawVideoWriter
from rig.media.video import DecodeStoppedError, decoded_frames, decodes_stopped_on_error, iter_frames
from tests.conftest import track_args

REPO = Path(__file__).resolve().parents[4]


def _raw_video(path: Path, frames: int, size: tuple[int, int] = (64, 48)) -> Path:
    rng = np.random.default_rng(3)
    with RawVideoWriter(path, 25.0, size) as writer:
        for _ in range(frames):
            writer.write(rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
    return path


def _decode_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("decode ")]


@pytest.fixture
def failing_read(monkeypatch: pytest.MonkeyPatch) -> int:
    """Frame 5 of any .rawv file fails to read, as on a disk that gives EIO (a fault the OS gives, injected)."""
    bad = 5
    real = RawVideoReader.frame

    def frame(self: RawVideoReader, i: int) -> np.ndarray:
        if i == bad:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return real(self, i)

    monkeypatch.setattr(RawVideoReader, "frame", frame)
    return bad


def test_a_read_error_in_the_decode_thread_is_raised_in_the_caller_naming_the_file(
        tmp_path: Path, failing_read: int, capsys: pytest.CaptureFixture[str]) -> None:
    video = _raw_video(tmp_path / "wall.rawv", 12)
    got = []
    with pytest.raises(MediaError) as err:
        for frame in decoded_frames(video, buffer=2):
            got.append(frame)
    assert str(err.value) == f"{video}: cannot be read (Input/output error)"
    assert len(got) == failing_read  # every frame before the bad one arrived, in order
    assert _decode_threads() == []
    assert "Traceback" not in capsys.readouterr().err  # not printed by the thread either


def test_rig_track_reports_a_decode_error_as_one_line(tmp_path: Path, example_session: Path, failing_read: int,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    video = tmp_path / "ceiling.rawv"  # the example's first frames, in the raw container (so the fault applies)
    frames = [f for _, f in iter_frames(example_session / "raw" / "take01" / "ceiling.avi", stop=8)]
    with RawVideoWriter(video, 30.0, (frames[0].shape[1], frames[0].shape[0])) as writer:
        for f in frames:
            writer.write(f)
    out = tmp_path / "track.csv"
    started = time.monotonic()
    code = main(["track", *track_args(example_session, video=video), "--out", str(out), "--no-plot"])
    err = capsys.readouterr().err
    assert code == MediaError.exit_code and time.monotonic() - started < 30
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines[-1] == f"rig track: error: {video}: cannot be read (Input/output error)"
    assert "Traceback" not in err and not out.exists() and _decode_threads() == []


def test_a_caller_that_stops_early_leaves_no_decode_thread(tmp_path: Path) -> None:
    video = _raw_video(tmp_path / "wall.rawv", 40)
    interval = sys.getswitchinterval()
    with pytest.raises(KeyboardInterrupt):
        for i, _ in enumerate(decoded_frames(video, buffer=2)):
            assert sys.getswitchinterval() <= 0.001  # the decode thread gets the GIL back quickly
            if i == 3:
                raise KeyboardInterrupt  # Ctrl-C while the thread waits on a full queue
    assert _decode_threads() == [] and sys.getswitchinterval() == interval


def test_decodes_in_other_threads_stop_when_the_run_is_interrupted(tmp_path: Path) -> None:
    video = _raw_video(tmp_path / "wall.rawv", 400)  # read slowly, 20 s of work
    seen: list[int] = []

    def slow_pass() -> None:
        for frame in decoded_frames(video, buffer=2):
            seen.append(len(frame))
            time.sleep(0.05)

    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt), ThreadPoolExecutor(max_workers=1) as pool, \
            decodes_stopped_on_error() as ctx:
        future = pool.submit(ctx.copy().run, slow_pass)
        while len(seen) < 3:
            time.sleep(0.01)
        raise KeyboardInterrupt  # what Ctrl-C (or SIGTERM, in rig process) raises in the main thread
    assert isinstance(future.exception(), DecodeStoppedError)
    assert time.monotonic() - started < 5 and len(seen) < 100 and _decode_threads() == []


@pytest.mark.slow
def test_sigterm_stops_rig_process_while_it_decodes(example_session: Path, tmp_path: Path) -> None:
    session = tmp_path / "example"
    subprocess.run(["cp", "-r", str(example_session), str(session)], check=True)
    subprocess.run(["rm", "-rf", str(session / "processed")], check=True)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "process", "-q", str(session), "--out",
                             str(tmp_path / "ds")], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    work = session / "processed" / "take01"
    deadline = time.monotonic() + 60
    while not (work.is_dir() and any(work.iterdir())) and time.monotonic() < deadline:  # the wall pass is writing
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    sent = time.monotonic()
    _, err = proc.communicate(timeout=60)
    # Without stopping the passes' decodes, the run went on to the end of both videos first (about 8 s here).
    assert time.monotonic() - sent < 4, err
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "rig process: interrupted"
    assert "Traceback" not in err


def test_compute_pools_keep_to_one_thread_while_takes_overlap_and_are_given_back() -> None:
    import cv2
    from threadpoolctl import threadpool_info

    from rig.media.video import compute_threads_beside_decode

    def blas() -> set[int]:
        return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}

    cv2.setNumThreads(2)
    before_blas = blas()
    seen: list[tuple[str, int, set[int]]] = []

    def take(name: str) -> None:
        with compute_threads_beside_decode():
            seen.append((name, cv2.getNumThreads(), blas()))

    # Two takes in one process (a Dask worker's threads): the inner one ends while the outer still runs, which
    # must still see one thread; the settings come back when both are done.
    with compute_threads_beside_decode():
        inner = threading.Thread(target=take, args=("inner",))
        inner.start()
        inner.join(10)
        take("outer")
    assert [(name, n) for name, n, _ in seen] == [("inner", 1), ("outer", 1)]
    assert all(b <= {1} for _, _, b in seen)
    assert cv2.getNumThreads() == 2 and blas() == before_blas


def test_a_pass_decodes_large_frames_with_more_decoder_threads_and_the_same_frames(
        tmp_path: Path, rng: np.random.Generator) -> None:
    import cv2

    from rig.media.video import MANY_DECODER_THREADS_MIN_PX, VideoWriter, open_video, pass_decoder_threads

    assert MANY_DECODER_THREADS_MIN_PX <= 640 * 480
    assert pass_decoder_threads(640, 480) == max(2, min(16, 2 * usable_cpus()))
    assert pass_decoder_threads(320, 240) is None  # small frames: OpenCV's default decodes them faster
    video = tmp_path / "v.mkv"
    frames = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(6)]
    with VideoWriter(video, "FFV1", 25.0, (640, 480)) as writer:
        for frame in frames:
            writer.write(frame)
    threads = pass_decoder_threads(640, 480)
    cap = open_video(video, decoder_threads=threads)
    assert int(cap.get(cv2.CAP_PROP_N_THREADS)) == threads  # asked of FFmpeg, not OpenCV's one per core
    cap.release()
    got = list(decoded_frames(video))
    assert len(got) == len(frames) and all(np.array_equal(a, b) for a, b in zip(got, frames, strict=True))


def test_a_header_is_read_once_while_the_file_is_unchanged_and_a_pass_opens_its_video_once(
        tmp_path: Path, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch) -> None:
    from rig.media import video as media

    def write(path: Path, frames: int) -> None:
        with media.VideoWriter(path, "FFV1", 25.0, (640, 480)) as writer:
            for _ in range(frames):
                writer.write(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))

    path = tmp_path / "v.mkv"
    write(path, 4)
    opened: list[Path] = []
    real = media.open_video
    monkeypatch.setattr(media, "open_video", lambda p, **kw: opened.append(Path(p)) or real(p, **kw))
    assert media.probe_video(path).frames == 4
    assert media.probe_video(tmp_path / "." / "v.mkv").path == tmp_path / "." / "v.mkv"  # the caller's path
    assert len(list(decoded_frames(path))) == 4
    assert len(opened) == 2  # one header read, one decode (with its decoder threads: 640x480 takes them)
    write(path, 6)  # rewritten in place: a new size and ctime
    assert media.probe_video(path).frames == 6 and len(opened) == 3


def test_the_blas_libraries_are_looked_for_again_after_an_import(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib

    from rig.media import video as media

    first = media._blas_controller()
    assert media._blas_controller() is first  # not /proc/self/maps again for every take
    (tmp_path / "nlos_probe_module_x.py").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    try:
        importlib.import_module("nlos_probe_module_x")
        assert media._blas_controller() is not first
    finally:
        sys.modules.pop("nlos_probe_module_x", None)
