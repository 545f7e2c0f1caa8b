"""`rig process` and `rig verify` runs on the processed example (``processed_example``, made once per run): verify,
resume, a run killed while moving clips, other clip settings, the default marker policy, several sessions in worker
processes, refusals.

What the first run wrote (clips, routes, manifest, report) is checked in tests/stages/test_process.py.
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rig.cli import main
from rig.media.video import iter_frames, probe_video
from rig.package.dataset import SUBSET, verify
from rig.package.frames import quantize_frames, wall_transform
from rig.session.manifest import load_session


def test_verify_command_finds_a_changed_file(processed_example: tuple[Path, Path], tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    _, dataset = processed_example
    copy = tmp_path / "d"
    shutil.copytree(dataset, copy)
    assert main(["verify", str(copy)]) == 0
    assert "every file verifies" in capsys.readouterr().out
    route = copy / SUBSET / "0000" / "route.mat"
    route.write_bytes(route.read_bytes()[:-8] + b"\0" * 8)
    assert main(["verify", str(copy)]) == 1
    assert "route.mat: checksum differs" in capsys.readouterr().out


def test_rerun_resumes_and_other_settings_are_refused(processed_example: tuple[Path, Path],
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    session, dataset = processed_example
    before = (dataset / "manifest.json").read_text()
    assert main(["process", "-q", str(session), "--out", str(dataset), "--min-markers", "3"]) == 0
    assert "1 take(s) already in the dataset" in capsys.readouterr().out
    assert json.loads((dataset / "manifest.json").read_text())["clips"] == json.loads(before)["clips"]
    assert main(["process", "-q", str(session), "--out", str(dataset), "--min-markers", "3",
                 "--clip-frames", "100"]) == 2
    err = capsys.readouterr().err
    assert "manifest.json" in err and "--force" in err
    assert json.loads((dataset / "manifest.json").read_text())["clips"] == json.loads(before)["clips"]


def test_a_run_killed_while_moving_clips_is_redone(processed_example: tuple[Path, Path], tmp_path: Path) -> None:
    session, dataset = processed_example
    copy = tmp_path / "dataset"
    shutil.copytree(dataset, copy)
    # Killed after the manifest named the clip, before its folder was moved in; and a stale staging copy.
    shutil.rmtree(copy / SUBSET / "0000")
    (copy / ".staging" / "example-take01" / "0").mkdir(parents=True)
    assert verify(copy) != []
    assert main(["process", "-q", "--no-report", str(session), "--out", str(copy), "--min-markers", "3"]) == 0
    assert verify(copy) == [] and not (copy / ".staging").exists()
    assert sorted(p.name for p in (copy / SUBSET).iterdir()) == ["0000"]


def test_shorter_clips_with_stride_and_high_precision(processed_example: tuple[Path, Path], tmp_path: Path) -> None:
    # A copy: --high-precision redoes the wall pass (it keeps the frames before rounding too), which must not
    # change the shared fixture's processed/ under the tests that reuse its stages.
    session = tmp_path / "example"
    shutil.copytree(processed_example[0], session)
    out = tmp_path / "short"
    assert main(["process", "-q", "--no-report", str(session), "--out", str(out), "--min-markers", "3",
                 "--clip-frames", "100", "--stride", "50", "--high-precision"]) == 0
    clips = sorted((out / SUBSET).iterdir())
    assert len(clips) == 4  # 267 frames between the marks: starts 0, 50, 100, 150
    hi = np.load(clips[0] / "video_128_f16.npy")
    lo = np.load(clips[0] / "video_128.npy")
    assert hi.dtype == np.float16 and hi.shape == lo.shape == (3, 100, 128, 128)
    assert np.abs(hi.astype(np.float32) - lo).max() <= 0.5 + 1e-3 and np.any(hi != np.rint(hi))
    assert verify(out) == []
    # The wall pass keeps the frames rounded and, for this option, before rounding as float16 in a file of their
    # own: both equal the plain path's (each frame decoded with cv2, cropped, area-averaged), byte for byte.
    sess = load_session(session)
    video = sess.path(sess.takes[0].wall)
    info = probe_video(video)
    transform = wall_transform(sess.cameras.wall, 128, (info.width, info.height))
    a, b = json.loads((out / "manifest.json").read_text())["clips"][0]["wall_frames"]
    plain = np.stack([transform(f) for _, f in iter_frames(video, a, b)])  # (T, S, S, 3) float32
    assert hi.tobytes() == np.ascontiguousarray(np.transpose(plain.astype(np.float16), (3, 0, 1, 2))).tobytes()
    assert lo.tobytes() == np.ascontiguousarray(np.transpose(quantize_frames(plain), (3, 0, 1, 2))).tobytes()


def test_default_policy_leaves_covered_marker_frames_out(processed_example: tuple[Path, Path], tracked_example: Path,
                                                         tmp_path: Path) -> None:
    # With all four markers required (the paper's rule), frames with a hand over a marker are not measured:
    # filled when the run is short, splitting the take when it is long; never in a clip as measured.
    session, dataset = processed_example
    copy = tmp_path / "s"
    shutil.copytree(session, copy)  # with processed/: the sync is reused
    # The take tracked with all four markers is `rig track`'s run (tracked_example: the same settings, the same
    # file as `rig track SESSION` writes), put where `rig process` looks for it: reused too.
    track = copy / "processed" / "take01" / "track.csv"
    shutil.copy2(tracked_example, track)
    shutil.copy2(tracked_example.with_suffix(".h5"), track.with_suffix(".h5"))
    out = tmp_path / "d"
    assert main(["process", "-q", "--no-report", str(copy), "--out", str(out)]) == 0
    strict = json.loads((out / "manifest.json").read_text())["takes"][0]["clean"]
    relaxed = json.loads((dataset / "manifest.json").read_text())["takes"][0]["clean"]
    with (session / "truth" / "take01" / "ceiling.csv").open(newline="") as fh:
        covered = sum(1 for r in csv.DictReader(fh) if r["hidden_markers"])
    assert covered >= 10
    assert relaxed["measured"] - strict["measured"] >= covered - 2
    assert strict["filled"] + strict["unfilled"] > relaxed["filled"] + relaxed["unfilled"]
    assert verify(out) == []


@pytest.mark.slow
def test_several_sessions_in_worker_processes(processed_example: tuple[Path, Path], tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    import yaml

    session, _ = processed_example
    copies = []
    for name in ("lab-a", "lab-b"):
        copy = tmp_path / name
        shutil.copytree(session, copy)  # with processed/: the tracking is reused (the sync, older than the edit, not)
        manifest = yaml.safe_load((copy / "session.yaml").read_text())
        manifest["name"] = name
        (copy / "session.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
        copies.append(str(copy))
    out = tmp_path / "d"
    assert main(["process", "-q", "--no-report", *copies, "--out", str(out), "--min-markers", "3",
                 "--jobs", "2"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert [(c["id"], c["session"]) for c in manifest["clips"]] == [("0000", "lab-a"), ("0001", "lab-b")]
    assert verify(out) == []
    # Two sessions under one name would file their clips together: refused.
    assert main(["process", "-q", copies[0], copies[0], "--out", str(tmp_path / "e")]) == 2
    assert "also the name of" in capsys.readouterr().err
