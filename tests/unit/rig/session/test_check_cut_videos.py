"""``rig check`` on a video cut short (copied before the recording finished) with no timestamps CSV to count against:
real files written by OpenCV, cut at 10, 50 and 99 % of their bytes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.cli import main
from rig.media.video import container_size_problem, missing_frames_problem
from rig.session.check import check_session
from tests.conftest import ManifestEditor
from tests.unit.rig.conftest import VideoFactory

FRAMES = 30


def _without_timestamps(session: Path, edit: ManifestEditor, wall: str) -> None:
    def change(d: dict[str, object]) -> None:
        take = d["takes"][0]  # type: ignore[index]
        take.update(wall=f"raw/walk01/{wall}")
        take.pop("wall_timestamps")
        take.pop("ceiling_timestamps")
        codec = "FFV1" if wall.startswith("ffv1") else "MJPG"
        d["cameras"]["wall"]["codec"] = codec  # type: ignore[index]

    edit(session, change)


def _cut(path: Path, fraction: float) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def _write(path: Path, fourcc: str, rng: np.random.Generator) -> Path:
    """A real 64x48 25 fps video of FRAMES noise frames, written by OpenCV's FFmpeg backend."""
    path.parent.mkdir(parents=True, exist_ok=True)
    out = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*fourcc), 25.0, (64, 48))
    for _ in range(FRAMES):
        out.write(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    out.release()
    return path


@pytest.mark.parametrize("wall", ["ffv1.mkv", "ffv1.avi", "mjpg.avi"])
def test_a_cut_video_is_an_error_naming_it(tiny_session: Path, edit_manifest: ManifestEditor,
                                           rng: np.random.Generator, wall: str) -> None:
    full = _write(tiny_session / "raw/full" / wall, wall.split(".")[0].upper(), rng)
    _without_timestamps(tiny_session, edit_manifest, wall)
    video = tiny_session / "raw/walk01" / wall
    video.write_bytes(full.read_bytes())
    assert check_session(tiny_session).ok  # the whole file: no problem
    for fraction in (0.99, 0.5, 0.1):
        video.write_bytes(full.read_bytes())
        _cut(video, fraction)
        report = check_session(tiny_session)
        cut = [p for p in report.errors if p.file == video]
        assert len(cut) == 1, (fraction, report.format())
        assert cut[0].ref == "takes[0].wall" and "the file is cut short" in cut[0].message
        if fraction <= 0.5:  # the first frames still decode: fewer than the container lists
            frames = report.takes[0].wall.frames
            assert frames is not None and f"decoded {frames} of the {FRAMES} frames the container lists" in \
                cut[0].message
            assert frames < FRAMES * fraction + 1
        assert f"raw/walk01/{wall}: " in report.format()


def test_rig_check_exits_1_naming_the_file_and_shows_no_bar_off_a_terminal(
        tiny_session: Path, edit_manifest: ManifestEditor, make_video: VideoFactory,
        capsys: pytest.CaptureFixture[str]) -> None:
    _without_timestamps(tiny_session, edit_manifest, "ffv1.mkv")
    video = make_video(tiny_session / "raw/walk01/ffv1.mkv", "FFV1", frames=FRAMES)
    _cut(video, 0.5)
    assert main(["check", str(tiny_session)]) == 1
    out, err = capsys.readouterr()
    assert "raw/walk01/ffv1.mkv: decoded" in out and "cut short (copied before the recording finished?)" in out
    assert "Traceback" not in out + err and "frame/s" not in err  # stderr is not a terminal here


def test_the_progress_bar_goes_to_stderr(tiny_session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert check_session(tiny_session, progress=True).ok
    out, err = capsys.readouterr()
    assert "checking raw/walk01/wall.mkv" in err and "checking raw/walk01/ceiling.avi" in err and out == ""


def test_a_container_without_counts_is_not_judged(tiny_session: Path, make_video: VideoFactory) -> None:
    assert missing_frames_problem(12, 0) is None  # no frame count in the header: nothing to compare with
    assert missing_frames_problem(29, 30) is None  # a count estimated from the duration may round up by one
    assert missing_frames_problem(28, 30) is not None
    # A Matroska written to a pipe has no segment size ("unknown": all ones): its length is not judged.
    video = make_video(tiny_session / "raw/pipe.mkv", "FFV1", frames=FRAMES)
    data = bytearray(video.read_bytes())
    at = data.index(b"\x18\x53\x80\x67") + 4
    assert data[at] == 0x01  # FFmpeg writes the size in 8 bytes
    data[at + 1:at + 8] = b"\xff" * 7
    video.write_bytes(bytes(data[: len(data) // 2]))
    assert container_size_problem(video) is None
    (tiny_session / "raw/other.bin").write_bytes(b"\0" * 100)
    assert container_size_problem(tiny_session / "raw/other.bin") is None
