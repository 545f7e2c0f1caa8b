"""Cached results are reused only when provably current; a bad take never sinks a run; datasets are reproducible."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from rig.cli import main
from rig.package.dataset import SUBSET, verify
from rig.sim.config import build_config
from rig.sim.session import simulate_session

CLIP = ["--clip-frames", "32", "--no-report", "-q"]


@pytest.fixture(scope="module")
def processed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A tiny simulated session of two takes (same cameras), processed once: (session, dataset)."""
    root = tmp_path_factory.mktemp("prov")
    session = root / "s2"
    simulate_session(session, build_config("tiny", overrides={"seed": 11, "takes": 2}))
    assert main(["process", str(session), "--out", str(root / "ds"), *CLIP]) == 0
    return session, root / "ds"


def _copy(processed: tuple[Path, Path], where: Path, *, results: bool = True) -> tuple[Path, Path]:
    session, dataset = processed
    ignore = None if results else shutil.ignore_patterns("processed")
    shutil.copytree(session, where / session.name, ignore=ignore)
    shutil.copytree(dataset, where / "ds")
    return where / session.name, where / "ds"


def _content(dataset: Path) -> tuple[dict[str, object], dict[str, bytes]]:
    manifest = json.loads((dataset / "manifest.json").read_text())
    manifest.pop("updated_at")
    manifest.pop("run")  # when, where, and the paths as typed
    files = {str(p.relative_to(dataset)): p.read_bytes() for p in sorted((dataset / SUBSET).rglob("*")) if p.is_file()}
    return manifest, files


def _clips_of(dataset: Path, take: str) -> list[tuple[np.ndarray, np.ndarray]]:
    manifest = json.loads((dataset / "manifest.json").read_text())
    out = []
    for c in manifest["clips"]:
        if c["take"] == take:
            folder = dataset / SUBSET / c["id"]
            out.append((np.load(folder / "video_128.npy"), scipy.io.loadmat(folder / "route.mat")["route"]))
    return out


def test_a_fresh_run_elsewhere_gives_identical_files_and_leaves_a_work_folder_session_untouched(
        processed: tuple[Path, Path], tmp_path: Path) -> None:
    session, dataset = processed
    copy = tmp_path / "elsewhere" / session.name
    shutil.copytree(session, copy, ignore=shutil.ignore_patterns("processed"))
    work = tmp_path / "work"
    assert main(["process", str(copy), "--out", str(tmp_path / "ds"), "--work", str(work), *CLIP]) == 0
    assert not (copy / "processed").exists()
    assert (work / session.name / "take01" / "ceiling.provenance.json").is_file()  # filed by the session's name
    mine, theirs = _content(tmp_path / "ds"), _content(dataset)
    assert len(mine[1]) >= 4
    assert mine == theirs  # byte-identical clips (route.mat has no creation time), equal manifests


def test_swapped_videos_with_old_mtimes_are_recomputed(processed: tuple[Path, Path], tmp_path: Path,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    session, dataset = _copy(processed, tmp_path)
    raw = session / "raw"
    # Take 1's files replaced by take 2's, keeping the old files' mtimes (as cp -p, rsync -a, tar x do).
    for old in sorted((raw / "take01").iterdir()):
        st = old.stat()
        shutil.copyfile(raw / "take02" / old.name, old)
        os.utime(old, ns=(st.st_atime_ns, st.st_mtime_ns))
    with caplog.at_level("WARNING"):
        assert main(["process", str(session), "--out", str(dataset), *CLIP]) == 0
    assert "take01: ceiling: recomputing (input changed: ceiling_timestamps, ceiling_video)" in caplog.text
    assert "take01: wall: recomputing (input changed: wall_video)" in caplog.text
    p1, p2 = session / "processed" / "take01", session / "processed" / "take02"
    assert (p1 / "track.csv").read_bytes() == (p2 / "track.csv").read_bytes()
    a, b = _clips_of(dataset, "take01"), _clips_of(dataset, "take02")
    assert len(a) == len(b) > 0
    for (va, ra), (vb, rb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(va, vb)
        np.testing.assert_array_equal(ra, rb)
    assert verify(dataset) == []


def test_hand_edited_track_and_sync_and_a_corrupt_cache_file_are_recomputed(
        processed: tuple[Path, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    session, _ = _copy(processed, tmp_path)
    take1, take2 = session / "processed" / "take01", session / "processed" / "take02"
    lines = (take1 / "track.csv").read_text().splitlines()
    edited = [lines[0]]
    for row in lines[1:]:
        cells = row.split(",")
        if cells[1]:
            cells[1] = f"{float(cells[1]) + 0.5:.6f}"  # x + 0.5 m
        edited.append(",".join(cells))
    (take1 / "track.csv").write_text("\n".join(edited) + "\n")
    sync = json.loads((take2 / "sync.json").read_text())
    sync["ceiling_frame_of_wall_frame"]["offset"] += 3.0
    (take2 / "sync.json").write_text(json.dumps(sync))
    (take2 / "wall_signal.npy").write_bytes(b"not a signal")
    with caplog.at_level("WARNING"):
        assert main(["process", str(session), "--out", str(tmp_path / "ds2"), *CLIP]) == 0
    assert "track.csv was changed after it was written" in caplog.text
    assert "sync.json was changed after it was written" in caplog.text
    assert "wall_signal was changed after it was written" in caplog.text
    assert _content(tmp_path / "ds2") == _content(processed[1])
    assert (take1 / "track.csv").read_bytes() == (processed[0] / "processed" / "take01" / "track.csv").read_bytes()


def test_one_bad_take_never_sinks_the_run(processed: tuple[Path, Path], tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    session, dataset = _copy(processed, tmp_path)
    wall = next((session / "raw" / "take02").glob("wall.*"))
    wall.write_bytes(wall.read_bytes()[: wall.stat().st_size // 3])  # a damaged copy
    assert main(["process", str(session), "--out", str(dataset), *CLIP]) == 1
    out = capsys.readouterr()
    row = next(line for line in out.out.splitlines() if "take02" in line)
    assert "failed" in row and "wall:" in row and str(wall) in row
    assert "1 failed" in out.out and "1 take(s) failed" in out.err
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert [t["take"] for t in manifest["takes"]] == ["take01"]
    assert manifest["run"]["status"] == "partial"
    problems = verify(dataset)  # the clips in place verify; the run says what it could not do
    assert manifest["clips"] and len(problems) == 1 and "partial" in problems[0] and "take02" in problems[0]
    # Left out on purpose, the take is reported as such and the run succeeds.
    assert main(["process", str(session), "--out", str(dataset), "--skip", f"{session}/take02", *CLIP]) == 0
    assert "excluded" in next(line for line in capsys.readouterr().out.splitlines() if "take02" in line)
    assert verify(dataset) == []


def test_settings_change_names_only_what_differs(processed: tuple[Path, Path], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    session, dataset = _copy(processed, tmp_path)
    assert main(["process", str(session), "--out", str(dataset), *CLIP, "--min-markers", "3"]) == 2
    err = capsys.readouterr().err
    assert "tracking.min_markers: 0 -> 3" in err and "clip_frames" not in err


def test_current_results_are_reused_without_decoding(processed: tuple[Path, Path], tmp_path: Path) -> None:
    session, _ = _copy(processed, tmp_path)
    folder = session / "processed" / "take01"
    stamps = {p.name: p.stat().st_mtime_ns for p in folder.iterdir()}
    assert main(["process", str(session), "--out", str(tmp_path / "ds-new"), *CLIP]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in folder.iterdir()} == stamps  # nothing recomputed
    assert _content(tmp_path / "ds-new") == _content(processed[1])


def test_a_take_without_clips_says_why_and_what_would_change_it(processed: tuple[Path, Path], tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    session, _ = _copy(processed, tmp_path)
    assert main(["process", str(session), "--out", str(tmp_path / "long"), "--clip-frames", "5000", "--no-report",
                 "-q"]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if "take01" in line)
    assert "0 clip(s)" in row and "no clip:" in row and "--clip-frames" in row


def test_an_unreadable_session_is_reported_and_the_others_go_on(processed: tuple[Path, Path], tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    session, _ = _copy(processed, tmp_path)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "session.yaml").write_text("room_size_m: [3, 2]\ncameras: 5\n")
    assert main(["process", str(bad), str(session), "--out", str(tmp_path / "d"), *CLIP]) == 1
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith(f"{bad}/*"))
    assert "failed" in row and "cameras" in row
    assert json.loads((tmp_path / "d" / "manifest.json").read_text())["clips"]


def test_a_dataset_written_with_the_flat_cleaning_keys_is_the_same_settings(
        processed: tuple[Path, Path], tmp_path: Path) -> None:
    session, dataset = _copy(processed, tmp_path)
    manifest = json.loads((dataset / "manifest.json").read_text())
    clean = manifest["config"].pop("clean")
    # The form written before `clean` was nested (and before it had `fill`, linear then).
    assert clean["fill"] == "linear"
    manifest["config"].update({k: v for k, v in clean.items() if k != "fill"})
    (dataset / "manifest.json").write_text(json.dumps(manifest))
    before = {p: p.stat().st_mtime_ns for p in (dataset / SUBSET).rglob("*") if p.is_file()}
    assert main(["process", str(session), "--out", str(dataset), "--force", *CLIP]) == 0  # not refused, not wiped
    assert {p: p.stat().st_mtime_ns for p in (dataset / SUBSET).rglob("*") if p.is_file()} == before
    assert json.loads((dataset / "manifest.json").read_text())["config"]["clean"] == clean
