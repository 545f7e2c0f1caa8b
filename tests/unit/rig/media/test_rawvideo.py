"""The .rawv container: bit-exact round trips, cut-off and killed recordings, headers, and rig.media.video on it."""

from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from nlos_core.errors import ConfigError, MediaError
from rig.media.rawvideo import HEADER_BYTES, MAGIC, RawVideoReader, RawVideoWriter, encode_header
from rig.media.video import CODECS, VideoWriter, decoded_frames, iter_frames, open_video, probe_video, read_all_frames
from rig.session.check import check_session
from rig.session.manifest import load_session
from tests.conftest import ManifestEditor

REPO = Path(__file__).resolve().parents[4]
W, H = 64, 48


def _frames(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)


def _write(path: Path, frames: np.ndarray, fps: float = 25.0) -> Path:
    with RawVideoWriter(path, fps, (W, H)) as writer:
        for f in frames:
            writer.write(f)
    return path


def test_round_trip_is_bit_exact_with_random_access(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = _frames(rng, 7)
    path = tmp_path / "wall.rawv"
    with RawVideoWriter(path, 25.0, (W, H)) as writer:
        for f in frames:
            writer.write(f)
        assert writer.frames == 7
        assert writer.bytes_written == HEADER_BYTES + 7 * W * H * 3
    assert path.stat().st_size == HEADER_BYTES + 7 * W * H * 3
    reader = RawVideoReader(path)
    assert (reader.frames, reader.truncated_bytes, reader.size, reader.fps) == (7, 0, (W, H), 25.0)
    assert reader.header["pixel_order"] == "BGR" and reader.header["channels"] == 3
    assert reader.header["dtype"] == "uint8" and "created_utc" in reader.header and "software" in reader.header
    np.testing.assert_array_equal(reader.frame(4), frames[4])
    np.testing.assert_array_equal(reader.frame(-1), frames[-1])
    with pytest.raises(IndexError, match="out of range"):
        reader.frame(7)
    # The cv2.VideoCapture subset.
    assert reader.isOpened()
    assert reader.get(cv2.CAP_PROP_FRAME_COUNT) == 7 and reader.get(cv2.CAP_PROP_FPS) == 25.0
    assert (reader.get(cv2.CAP_PROP_FRAME_WIDTH), reader.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (W, H)
    code = int(reader.get(cv2.CAP_PROP_FOURCC))
    assert "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)) == "RAWV"
    got = []
    while True:
        ok, frame = reader.read()
        if not ok:
            break
        got.append(frame)
    np.testing.assert_array_equal(np.stack(got), frames)
    assert reader.get(cv2.CAP_PROP_POS_FRAMES) == 7 and not reader.grab()
    assert reader.set(cv2.CAP_PROP_POS_FRAMES, 2)
    assert reader.grab() and reader.get(cv2.CAP_PROP_POS_FRAMES) == 3
    ok, frame = reader.retrieve()
    assert ok
    np.testing.assert_array_equal(frame, frames[2])
    assert not reader.set(cv2.CAP_PROP_FPS, 30)
    reader.release()
    assert not reader.isOpened() and reader.read() == (False, None)
    np.testing.assert_array_equal(got[4], frames[4])  # frames handed out stay valid after release


def test_cut_off_file_reads_every_complete_frame(tmp_path: Path, rng: np.random.Generator,
                                                 caplog: pytest.LogCaptureFixture) -> None:
    frames = _frames(rng, 5)
    path = _write(tmp_path / "cut.rawv", frames)
    frame_bytes = W * H * 3
    os.truncate(path, HEADER_BYTES + 3 * frame_bytes + frame_bytes // 2)
    with caplog.at_level(logging.WARNING, logger="rig.media.rawvideo"):
        reader = RawVideoReader(path)
    assert (reader.frames, reader.truncated_bytes) == (3, frame_bytes // 2)
    assert "cut short" in caplog.text and "3 complete frames" in caplog.text
    np.testing.assert_array_equal(read_all_frames(path), frames[:3])
    assert probe_video(path, count_frames=True).frames == 3


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith("VmRSS:")) / 1024


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads the resident size from /proc")
def test_reading_a_file_through_does_not_keep_it_resident(tmp_path: Path) -> None:
    """A worker reads 18.7 GB of RAW wall per 2-minute take: its resident size must not grow with the file (a
    memory map read through did: every page read stayed mapped, and a cluster charges them to the worker)."""
    frame = np.full((480, 640, 3), 7, dtype=np.uint8)
    path = tmp_path / "long.rawv"
    with RawVideoWriter(path, 25.0, (640, 480)) as writer:
        for _ in range(160):  # 147 MB
            writer.write(frame)
    before, values = _rss_mb(), set()
    for n, got in enumerate(decoded_frames(path, buffer=4), start=1):
        values.add(int(got[0, 0, 0]))
        if n == 160:
            grown = _rss_mb() - before  # the reader still open: a map would hold the file's pages now
    assert n == 160 and values == {7}
    assert grown < 40, f"resident size grew by {grown:.0f} MB reading a 147 MB file"


def test_header_only_file_has_no_frames(tmp_path: Path) -> None:
    path = tmp_path / "empty.rawv"
    RawVideoWriter(path, 30.0, (W, H)).close()
    reader = RawVideoReader(path)
    assert reader.frames == 0 and reader.read() == (False, None)
    assert reader.frames_array().shape == (0, H, W, 3)
    with pytest.raises(MediaError, match="holds no frames"):
        probe_video(path)
    with pytest.raises(MediaError, match="holds no frames"):
        read_all_frames(path)


_KILLED_WRITER = """
import sys, time
import numpy as np
from rig.media.rawvideo import RawVideoWriter
w, h = 64, 48
writer = RawVideoWriter(sys.argv[1], 50.0, (w, h), fsync_every_s=1.0)
i = 0
while True:
    frame = np.full((h, w, 3), i % 256, dtype=np.uint8)
    frame[0, :4, 0] = np.frombuffer(np.uint32(i).tobytes(), dtype=np.uint8)
    writer.write(frame)
    print(i, time.monotonic(), flush=True)
    i += 1
    time.sleep(0.02)
"""


def test_recording_killed_with_sigkill_reads_back_up_to_the_kill(tmp_path: Path) -> None:
    path = tmp_path / "killed.rawv"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                            env=env, cwd=REPO)
    assert proc.stdout is not None
    reported: list[tuple[int, float]] = []
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        i, t = line.split()
        reported.append((int(i), float(t)))
        if reported[-1][1] - reported[0][1] > 1.6:  # past the first fsync
            break
    proc.send_signal(signal.SIGKILL)
    t_kill = time.monotonic()
    proc.wait(5)
    proc.stdout.close()
    assert reported, "the writer never started"
    reader = RawVideoReader(path)
    written_before = [i for i, t in reported if t <= t_kill - 1.0]
    assert written_before and reader.frames >= written_before[-1] + 1
    assert reader.frames <= reported[-1][0] + 2  # at most the frame in flight beyond the last one reported
    for k in range(reader.frames):  # every frame read back is the one written at that position
        frame = reader.frame(k)
        assert int(np.frombuffer(frame[0, :4, 0].tobytes(), dtype=np.uint32)[0]) == k
        assert frame[10, 10, 1] == k % 256


def test_bad_headers_name_the_file_and_what_was_expected(tmp_path: Path) -> None:
    wrong_magic = tmp_path / "a.rawv"
    wrong_magic.write_bytes(b"NOTRAWV1" + b"\0" * HEADER_BYTES)
    with pytest.raises(MediaError, match=r"a\.rawv: not a rig raw video: expected the magic b'RIGRAWV1'"):
        RawVideoReader(wrong_magic)
    short = tmp_path / "b.rawv"
    short.write_bytes(MAGIC + b"{}")
    with pytest.raises(MediaError, match=r"b\.rawv: raw video header cut short: expected 4096 bytes"):
        RawVideoReader(short)
    garbled = tmp_path / "c.rawv"
    garbled.write_bytes((MAGIC + b"{width: 64").ljust(HEADER_BYTES, b"\0"))
    with pytest.raises(MediaError, match=r"c\.rawv: raw video header is not valid JSON"):
        RawVideoReader(garbled)
    meta = json.loads(encode_header(W, H, 25.0)[len(MAGIC):].rstrip(b"\0"))
    # JSON reads Infinity, NaN and 1e400 (inf) as numbers: a header saying so is refused, not an OverflowError later.
    for i, (key, value, expected) in enumerate((
            ("channels", 1, "expected 3"), ("pixel_order", "RGB", "expected 'BGR'"),
            ("fps", 0, "a finite frame rate > 0"), ("fps", math.inf, "<= 10000, got inf"),
            ("fps", math.nan, "a finite frame rate > 0"), ("fps", 1e9, "<= 10000"), ("width", None, "lacks 'width'"),
            ("height", 10**9, "a whole number of pixels in 1..65535"))):
        bad = dict(meta)
        if value is None:
            del bad[key]
        else:
            bad[key] = value
        path = tmp_path / f"bad_{key}{i}.rawv"
        path.write_bytes((MAGIC + json.dumps(bad).encode()).ljust(HEADER_BYTES, b"\0"))
        with pytest.raises(MediaError, match=rf"bad_{key}{i}\.rawv: raw video header.*{re.escape(expected)}"):
            RawVideoReader(path)
    inf = tmp_path / "inf.rawv"  # the header as a hostile tester wrote it: Infinity in place of 25.0
    inf.write_bytes(encode_header(W, H, 25.0).replace(b'"fps": 25.0', b'"fps": Infinity'))
    with pytest.raises(MediaError, match=r"inf\.rawv: raw video header fps: .* got inf"):
        RawVideoReader(inf)
    with pytest.raises(MediaError, match="does not exist"):
        RawVideoReader(tmp_path / "missing.rawv")


def test_writer_rejects_wrong_frames_and_writes_after_close(tmp_path: Path) -> None:
    writer = RawVideoWriter(tmp_path / "w.rawv", 25.0, (W, H))
    with pytest.raises(ValueError, match=r"\(48, 64, 3\) uint8"):
        writer.write(np.zeros((H, W), dtype=np.uint8))
    with pytest.raises(ValueError):
        writer.write(np.zeros((H, W, 3), dtype=np.float32))
    writer.write(np.zeros((H, W, 3), dtype=np.uint8)[:, ::-1])  # a non-contiguous view is fine
    writer.close()
    writer.close()
    with pytest.raises(MediaError, match="write after close"):
        writer.write(np.zeros((H, W, 3), dtype=np.uint8))
    with pytest.raises(MediaError, match="frame size"):
        RawVideoWriter(tmp_path / "x.rawv", 25.0, (0, H))


_LIMITED_WRITER = """
import resource, signal, sys
import numpy as np
from nlos_core.errors import MediaError
from rig.media.rawvideo import RawVideoWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit then fail with EFBIG, like a full disk
limit = int(sys.argv[2])
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
writer = RawVideoWriter(sys.argv[1], 25.0, (64, 48))
try:
    for i in range(1000):
        writer.write(np.full((48, 64, 3), i, dtype=np.uint8))
except MediaError as exc:
    print(writer.frames, exc.__cause__.errno, exc)
writer.close()
"""


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE and EFBIG as on Linux")
def test_a_failed_write_is_a_media_error_and_earlier_frames_stay(tmp_path: Path) -> None:
    path = tmp_path / "limited.rawv"
    frame_bytes = W * H * 3
    limit = HEADER_BYTES + 5 * frame_bytes + 1000  # room for 5 frames and a bit of the sixth
    out = subprocess.run([sys.executable, "-c", _LIMITED_WRITER, str(path), str(limit)], capture_output=True,
                         text=True, env={**os.environ, "PYTHONPATH": str(REPO)}, cwd=REPO, timeout=60, check=True)
    frames, errno_, message = out.stdout.strip().split(" ", 2)
    assert (int(frames), int(errno_)) == (5, 27)  # EFBIG
    assert "cannot write frame 5" in message and "5 frames before it are kept" in message
    reader = RawVideoReader(path)
    assert (reader.frames, reader.truncated_bytes) == (5, 1000)
    assert [int(reader.frame(k)[0, 0, 0]) for k in range(5)] == [0, 1, 2, 3, 4]


def test_rig_video_functions_read_rawv(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = _frames(rng, 6)
    path = _write(tmp_path / "w.rawv", frames, fps=30.0)
    cap = open_video(path)
    assert isinstance(cap, RawVideoReader)
    cap.release()
    info = probe_video(path)
    assert (info.frames, info.fps, info.width, info.height, info.fourcc) == (6, 30.0, W, H, "RAWV")
    assert probe_video(path, count_frames=True).frames == 6
    got = list(iter_frames(path, start=2, stop=5))
    assert [i for i, _ in got] == [2, 3, 4]
    np.testing.assert_array_equal(np.stack([f for _, f in got]), frames[2:5])
    np.testing.assert_array_equal(read_all_frames(path), frames)
    np.testing.assert_array_equal(np.stack(list(decoded_frames(path, buffer=2))), frames)


@pytest.mark.parametrize("threaded", [False, True])
def test_video_writer_writes_raw_under_a_partial_name(tmp_path: Path, rng: np.random.Generator,
                                                      threaded: bool) -> None:
    assert CODECS["RAW"] == ("RAWV", ".rawv", True)
    frames = _frames(rng, 4)
    path = tmp_path / "out" / "wall.rawv"
    with VideoWriter(path, "RAW", 25.0, (W, H), threaded=threaded) as writer:
        for f in frames:
            writer.write(f)
        assert not path.exists() and (tmp_path / "out" / ".wall.partial.rawv").exists()
    assert path.exists() and not (tmp_path / "out" / ".wall.partial.rawv").exists()
    np.testing.assert_array_equal(read_all_frames(path), frames)
    with pytest.raises(RuntimeError), VideoWriter(tmp_path / "aborted.rawv", "RAW", 25.0, (W, H)) as writer:
        writer.write(frames[0])
        raise RuntimeError("stop")
    assert list(tmp_path.glob("aborted*")) == []
    with pytest.raises(MediaError, match=r"RAW is written in a \.rawv container"):
        VideoWriter(tmp_path / "wall.mkv", "RAW", 25.0, (W, H))


def test_rig_check_opens_raw_recordings(tiny_session: Path, rng: np.random.Generator,
                                        edit_manifest: ManifestEditor) -> None:
    _write(tiny_session / "raw/walk01/wall.rawv", _frames(rng, 10))

    def to_raw(data: dict) -> None:
        data["cameras"]["wall"]["codec"] = "RAW"
        data["takes"][0]["wall"] = "raw/walk01/wall.rawv"

    edit_manifest(tiny_session, to_raw)
    report = check_session(tiny_session)
    assert report.ok, report.format()
    assert report.takes[0].wall.frames == 10
    assert "RAW (lossless, raw frames)" in report.format()
    # A cut-off recording is checked and named.
    os.truncate(tiny_session / "raw/walk01/wall.rawv", HEADER_BYTES + 9 * W * H * 3 + 100)
    report = check_session(tiny_session)
    assert any("cut-off frame" in p.message for p in report.warnings), report.format()
    assert any("holds 10 rows" in p.message for p in report.errors), report.format()


def test_old_manifest_with_hdf5_is_told_to_use_raw(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    edit_manifest(tiny_session, lambda d: d["cameras"]["ceiling"].update(codec="HDF5"))
    with pytest.raises(ConfigError, match=r"cameras\.ceiling\.codec.*HDF5 is no longer.*use RAW") as info:
        load_session(tiny_session)
    assert info.value.key == "cameras.ceiling.codec"
