"""The labels' error budget end to end: in the manifest after `rig process`, in `rig check` with a warning over
quality.max_route_error_mm and a map, and a mistyped quality key refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from PIL import Image

from rig.cli import main
from tests.conftest import ManifestEditor

SOURCES = {"intrinsics", "room_pose", "tracker", "sync", "sampling", "gap_fill"}


def test_manifest_records_each_clips_budget(example_dataset: Path) -> None:
    manifest = json.loads((example_dataset / "manifest.json").read_text())
    clips = manifest["clips"]
    assert clips and [t["label_error_flagged"] for t in manifest["takes"]] == [False]
    for clip in clips:
        b = clip["label_error_mm"]
        assert set(b["sources"]) == SOURCES and 0 < b["rms"] <= b["p95"]
        # The simulator's own calibration files state no uncertainty: what is left is the tracker, sync, sampling.
        assert b["sources"]["intrinsics"] == b["sources"]["room_pose"] == 0 and b["sources"]["tracker"] > 0
        assert b["rms"] == pytest.approx(sum(v ** 2 for v in b["sources"].values()) ** 0.5, abs=0.01)
        assert clip["label_error_flagged"] is False  # under the default 5 mm


def test_check_reports_the_budget_and_flags_a_take_over_the_limit(
        processed_example: tuple[Path, Path], tmp_path: Path, edit_manifest: ManifestEditor,
        capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "example"
    shutil.copytree(processed_example[0], session)  # with processed/take01: the track and sync the budget needs
    edit_manifest(session, lambda d: d.update(quality={"max_route_error_mm": 0.05}))
    before = {p: p.stat().st_mtime_ns for p in session.rglob("*") if p.is_file()}
    assert main(["check", "-q", str(session)]) == 0  # a warning, not an error
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    lines = out.out.splitlines()
    take = [line for line in lines if "label error   take01: expected route error" in line]
    assert len(take) == 1 and all(f"{s} " in take[0] for s in SOURCES), out.out
    assert any("label error   calibration at head height" in line for line in lines)
    flag = [line for line in lines if "quality.max_route_error_mm" in line and line.lstrip().startswith("warning")]
    assert len(flag) == 1 and "take take01" in flag[0] and "exceeds 0.05 mm" in flag[0], out.out
    # The map is the one file written, in the session's processed/ folder.
    made = session / "processed" / "label_error_map.png"
    with Image.open(made) as im:
        assert im.size[0] >= 600
    after = {p: p.stat().st_mtime_ns for p in session.rglob("*") if p.is_file()}
    assert set(after) - set(before) == {made} and all(after[p] == t for p, t in before.items())



def test_a_mistyped_quality_key_is_refused(example_session: Path, tmp_path: Path, edit_manifest: ManifestEditor,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "example"
    shutil.copytree(example_session, session, ignore=shutil.ignore_patterns("processed", "raw"))
    edit_manifest(session, lambda d: d.update(quality={"max_route_eror_mm": 3}))
    assert main(["check", "-q", str(session)]) == 1
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    assert "session.yaml" in out.out + out.err and "quality.max_route_eror_mm" in out.out + out.err
