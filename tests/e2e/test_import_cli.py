"""``rig import``: real files through the real CLI; each bad file is refused before anything is copied."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from nlos_core.errors import MediaError
from rig.cli import main
from rig.record.importer import check_video
from rig.session.check import check_session
from rig.session.manifest import load_session
from rig.session.take import read_manifest


@pytest.fixture
def card(tmp_path: Path, example_session: Path) -> Path:
    """Videos 'from the cameras' own cards': the example take's files, outside any session."""
    folder = tmp_path / "card"
    folder.mkdir()
    for name in ("wall.mkv", "ceiling.avi", "ceiling_timestamps.csv"):
        shutil.copy(example_session / "raw/take01" / name, folder / name)
    return folder


@pytest.fixture
def empty_session(tmp_path: Path, example_session: Path) -> Path:
    """The example session's manifest and calibration, with no takes (and no raw/ files)."""
    folder = tmp_path / "lab"
    shutil.copytree(example_session, folder, ignore=shutil.ignore_patterns("processed", "truth", "raw", "charuco.avi"))
    path = folder / "session.yaml"
    data = yaml.safe_load(path.read_text(encoding="utf-8"))
    data["calibration"].pop("charuco_video", None)
    data["takes"] = []
    path.write_text("# lab notes: keep this comment\n" + yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return folder


def _import(session: Path, *args: str) -> int:
    return main(["import", str(session), *args])


def test_a_good_take_is_imported_registered_and_checks(empty_session: Path, card: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    rc = _import(empty_session, "--take", "walk01", "--wall", str(card / "wall.mkv"), "--ceiling",
                 str(card / "ceiling.avi"), "--ceiling-timestamps", str(card / "ceiling_timestamps.csv"))
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "wall     361 frames, 160x120 ffv1 at 25 fps, timing constant" in out
    take = empty_session / "raw/walk01"
    assert (take / "wall.mkv").read_bytes() == (card / "wall.mkv").read_bytes()
    assert (card / "wall.mkv").is_file()  # copied, not moved
    manifest = read_manifest(take)
    assert manifest["state"] == "complete" and manifest["imported"] and manifest["registered"]
    assert manifest["streams"]["ceiling"]["check"]["frames"] == 376
    sess = load_session(empty_session)
    [t] = sess.takes
    assert (t.wall, t.ceiling, t.ceiling_timestamps, t.wall_timestamps) == (
        Path("raw/walk01/wall.mkv"), Path("raw/walk01/ceiling.avi"), Path("raw/walk01/ceiling_timestamps.csv"), None)
    assert (empty_session / "session.yaml").read_text().startswith("# lab notes: keep this comment\n")
    report = check_session(empty_session)
    assert report.ok, report.format()
    # The same name again is refused, and nothing changes.
    rc = _import(empty_session, "--take", "walk01", "--wall", str(card / "wall.mkv"), "--ceiling",
                 str(card / "ceiling.avi"))
    assert rc == 2 and "already in" in capsys.readouterr().err
    # A better wall video for that take, from the camera's card: only the wall stream is replaced.
    rc = _import(empty_session, "--take", "walk01", "--wall", str(card / "wall.mkv"), "--link")
    assert rc == 0, capsys.readouterr()
    [t] = load_session(empty_session).takes
    assert t.wall == Path("raw/walk01/wall_imported.mkv") and t.ceiling == Path("raw/walk01/ceiling.avi")
    assert os.stat(empty_session / t.wall).st_nlink == 2  # hard-linked


def test_move_takes_the_files_away(empty_session: Path, card: Path) -> None:
    assert _import(empty_session, "--take", "moved", "--wall", str(card / "wall.mkv"), "--ceiling",
                   str(card / "ceiling.avi"), "--move") == 0
    assert not (card / "wall.mkv").exists() and not (card / "ceiling.avi").exists()
    assert check_session(empty_session).ok


def _refused(session: Path, capsys: pytest.CaptureFixture[str], *args: str) -> str:
    before = (session / "session.yaml").read_text()
    rc = _import(session, "--take", "bad", *args)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    assert not (session / "raw/bad").exists() and (session / "session.yaml").read_text() == before
    return err


def test_a_truncated_file_is_refused(empty_session: Path, card: Path, capsys: pytest.CaptureFixture[str]) -> None:
    wall = card / "wall.mkv"
    with wall.open("r+b") as fh:
        fh.truncate(int(wall.stat().st_size * 0.6))
    err = _refused(empty_session, capsys, "--wall", str(wall), "--ceiling", str(card / "ceiling.avi"))
    assert "wall.mkv: decodes to" in err and "header announces 361" in err and "truncated" in err


def _vfr_video(path: Path, pts: list[int], size: tuple[int, int]) -> Path:
    """An MJPG Matroska whose frames carry the given presentation times (in frame periods of 25 fps)."""
    out = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"), 25.0, size,
                          [cv2.VIDEOWRITER_PROP_RAW_VIDEO, 1])
    assert out.isOpened()
    rng = np.random.default_rng(3)
    for p in pts:
        ok, jpeg = cv2.imencode(".jpg", rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
        assert ok
        out.set(cv2.VIDEOWRITER_PROP_PTS, p)
        out.write(jpeg.reshape(1, -1))
    out.release()
    return path


def test_a_variable_rate_file_is_refused(empty_session: Path, card: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    vfr = _vfr_video(tmp_path / "vfr.mkv", [0, 1, 2, 3, 5, 6, 7, 10, 11, 12], (160, 120))
    with pytest.raises(MediaError, match=r"variable frame rate .* 2 of 9 intervals .*frames 3 and 4 \(80.0 ms\)"):
        check_video(vfr)
    err = _refused(empty_session, capsys, "--wall", str(vfr), "--ceiling", str(card / "ceiling.avi"))
    assert "variable frame rate" in err
    # Evenly spaced frames of the same kind pass.
    assert check_video(_vfr_video(tmp_path / "cfr.mkv", list(range(10)), (160, 120))).frames == 10


def test_a_file_that_does_not_match_the_manifest_is_refused(empty_session: Path, card: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    err = _refused(empty_session, capsys, "--wall", str(card / "wall.mkv"), "--ceiling", str(card / "wall.mkv"))
    assert "frames are 160x120, expected cameras.ceiling.resolution 800x600" in err
    err = _refused(empty_session, capsys, "--wall", str(card / "wall.mkv"), "--ceiling", str(card / "ceiling.avi"),
                   "--ceiling-timestamps", str(card / "ceiling_timestamps.csv"), "--wall-timestamps",
                   str(card / "ceiling_timestamps.csv"))
    assert "holds 376 rows, but" in err and "361 frames" in err
    err = _refused(empty_session, capsys, "--wall", str(card / "nothing.mkv"), "--ceiling", str(card / "ceiling.avi"))
    assert "nothing.mkv: no such file" in err


def test_takes_are_appended_to_the_template_keeping_its_comments(tmp_path: Path, card: Path) -> None:
    from nlos_core.errors import ConfigError
    from rig.session.edit import append_take, take_entry
    from rig.session.init import init_session

    folder = tmp_path / "fresh"
    init_session(folder)
    template = (folder / "session.yaml").read_text()
    comments = [line for line in template.splitlines() if "#" in line and not line.startswith("takes:")]
    for name in ("a", "b"):
        (folder / "raw" / name).mkdir(parents=True)
        for f in ("wall.mkv", "ceiling.avi"):
            shutil.copy(card / f, folder / "raw" / name / f)
        append_take(folder, take_entry(name, Path(f"raw/{name}/wall.mkv"), Path(f"raw/{name}/ceiling.avi"),
                                       notes="said: 'hi'"))
    text = (folder / "session.yaml").read_text()
    assert all(line in text for line in comments)
    assert [(t.name, t.notes) for t in load_session(folder).takes] == [("a", "said: 'hi'"), ("b", "said: 'hi'")]
    before = text
    with pytest.raises(ConfigError, match="a take named 'a' is already registered"):
        append_take(folder, take_entry("a", Path("raw/a/wall.mkv"), Path("raw/a/ceiling.avi")))
    with pytest.raises(ConfigError, match=r"takes\[2\].wall: file .*missing.mkv does not exist"):
        append_take(folder, take_entry("c", Path("raw/a/missing.mkv"), Path("raw/a/ceiling.avi")))
    assert (folder / "session.yaml").read_text() == before
    assert not list(folder.glob("*.partial*"))
    # A flow-style list (as yaml.safe_dump writes it) gets a block item of the same indentation.
    (folder / "session.yaml").write_text(before.split("takes:")[0] + "takes:\n  - {name: a, wall: raw/a/wall.mkv, "
                                         "ceiling: raw/a/ceiling.avi}\n# trailing comment\n")
    append_take(folder, take_entry("b", Path("raw/b/wall.mkv"), Path("raw/b/ceiling.avi")))
    assert [t.name for t in load_session(folder).takes] == ["a", "b"]
    assert "# trailing comment" in (folder / "session.yaml").read_text()
