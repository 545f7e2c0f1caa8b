"""The session commands with a relative session path (run from the folder above it); and what they refuse before any
work: a session name that is a path, a frame rate that is not the video's, ``--stride 0``.

The sessions are copies of the processed example (with its processed/ results, which are reused: no decoding) or,
for ``rig record``, of the example session whose cameras replay its own take's files.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rig.cli import main
from rig.media.timestamps import load_timestamps
from rig.session.manifest import load_session
from tests.conftest import ManifestEditor

REUSE = ("-q", "--min-markers", "3")  # the settings processed_example was made with: its results are reused


@pytest.fixture
def here(processed_example: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A folder holding ``lab/``, a copy of the processed example, and the current folder for the test."""
    root = tmp_path / "here"
    shutil.copytree(processed_example[0], root / "lab")
    monkeypatch.chdir(root)
    return root


def _tree(folder: Path) -> dict[str, tuple[int, int]]:
    """-> every file and folder under ``folder``: (size, mtime in ns)."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def test_every_session_command_takes_a_relative_session_path(here: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "-q", "lab"]) == 0
    assert main(["track", *REUSE, "lab"]) == 0
    assert main(["sync", "-q", "lab"]) == 0
    assert main(["process", *REUSE, "--no-report", "lab", "--out", "ds"]) == 0
    assert main(["verify", "ds"]) == 0
    out, err = capsys.readouterr()
    assert "Traceback" not in out + err and "error" not in err
    assert sorted(p.name for p in here.iterdir()) == ["ds", "lab"] and not (here / "lab/lab").exists()
    assert json.loads((here / "ds/manifest.json").read_text())["clips"]


@pytest.fixture
def rec_here(example_session: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
             edit_manifest: ManifestEditor) -> Path:
    """A folder holding ``lab/``: the example session whose cameras replay its own take (the ceiling's timestamps CSV,
    with 3 camera drops, lies beside its video inside the session)."""
    root = tmp_path / "here"
    shutil.copytree(example_session, root / "lab", ignore=shutil.ignore_patterns("processed", "truth", "charuco.avi"))

    def change(d: dict[str, Any]) -> None:
        d["cameras"]["wall"].update(source="raw/take01/wall.mkv", codec="RAW")
        d["cameras"]["ceiling"].update(source="raw/take01/ceiling.avi", codec="MJPG")
        d["calibration"].pop("charuco_video", None)

    edit_manifest(root / "lab", change)
    monkeypatch.chdir(root)
    return root


def test_rig_record_takes_a_relative_session_path(rec_here: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The timestamps CSV beside a file source was joined to the session folder twice: lab/lab/raw/take01/...
    assert main(["record", "lab", "--take", "rel", "--no-pulses", "--skip-preflight", "--replay", "fast",
                 "--lead-s", "0", "--trail-s", "0", "--disk-reserve-mb", "10"]) == 0
    out, err = capsys.readouterr()
    assert "take rel recorded in lab/raw/rel" in out and "Traceback" not in out + err
    assert [t.name for t in load_session(Path("lab")).takes] == ["take01", "rel"]
    source = load_timestamps(rec_here / "lab/raw/take01/ceiling_timestamps.csv")
    recorded = load_timestamps(rec_here / "lab/raw/rel/ceiling_timestamps.csv")
    assert np.array_equal(recorded.sensor_frame, source.sensor_frame)  # the CSV was found and replayed
    assert sorted(p.name for p in rec_here.iterdir()) == ["lab"]


def test_a_session_name_that_is_a_path_is_refused_by_every_command(here: Path, tmp_path: Path,
                                                                   edit_manifest: ManifestEditor,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    edit_manifest(here / "lab", lambda d: d.update(name="../../escape"))
    before = _tree(tmp_path)
    expected = "lab/session.yaml: name: expected a name of letters"
    assert main(["check", "-q", "lab"]) == 1
    assert expected in capsys.readouterr().out.replace("\n  ", " ")
    assert main(["process", *REUSE, "lab", "--out", "ds"]) == 1  # the session fails; nothing is made of it
    out, err = capsys.readouterr()
    assert expected in out and "Traceback" not in out + err
    for command in (["track", *REUSE, "lab"], ["sync", "-q", "lab"],
                    ["record", "lab", "--take", "t", "--no-pulses", "--skip-preflight"]):
        assert main(command) == 2, command
        out, err = capsys.readouterr()
        assert expected in err and err.count("\n") == 1 and "Traceback" not in out + err, command
    # --out itself may be made (rig process checks it can write there before any work); nothing else anywhere...
    after = _tree(tmp_path)
    made = sorted(k for k in after if k == "here/ds" or k.startswith("here/ds/"))
    # ... with its lock and a manifest that records the failed run and lists no clip.
    assert made == ["here/ds", "here/ds/.lock", "here/ds/manifest.json"], made
    manifest = json.loads((here / "ds" / "manifest.json").read_text())
    assert manifest["clips"] == [] and manifest["run"]["status"] == "partial"
    assert {k: v for k, v in after.items() if k not in made and k != "here"} == \
        {k: v for k, v in before.items() if k != "here"}


def test_a_frame_rate_that_is_not_the_videos_is_refused(here: Path, edit_manifest: ManifestEditor,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    edit_manifest(here / "lab", lambda d: d["cameras"]["wall"].update(fps=12.5))
    assert main(["process", *REUSE, "--no-report", "lab", "--out", "ds"]) == 1
    out, err = capsys.readouterr()
    assert "lab/session.yaml: cameras.wall.fps: is 12.5, but lab/raw/take01/wall.mkv plays at 25 fps" in out
    assert "Traceback" not in out + err and not (here / "ds/real-shot").exists()
    assert main(["sync", "-q", "lab"]) == 2
    assert "cameras.wall.fps: is 12.5" in capsys.readouterr().err


@pytest.mark.parametrize("stride", ["0", "-4"])
def test_a_stride_below_one_is_an_error_naming_it(here: Path, stride: str, capsys: pytest.CaptureFixture[str]
                                                  ) -> None:
    with pytest.raises(SystemExit) as info:
        main(["process", "lab", "--out", "ds", "--stride", stride])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --stride: expected a whole number of frames >= 1, got {stride}" in err and "omit --stride" in err
    assert not (here / "ds").exists()


def test_without_stride_clips_follow_one_another(processed_example: tuple[Path, Path]) -> None:
    config = json.loads((processed_example[1] / "manifest.json").read_text())["config"]
    assert config["stride"] == config["clip_frames"] == 250
