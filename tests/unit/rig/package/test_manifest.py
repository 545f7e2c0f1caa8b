"""manifest.json as read back: crafted ids and fields refused before any read or delete; what verify reports;
a rerun's cheap size check and --verify's re-hash."""

from __future__ import annotations

import copy
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import pytest

from nlos_core.errors import ConfigError
from rig.package.dataset import (
    MANIFEST,
    SUBSET,
    check_manifest,
    clip_intact,
    drop_takes_after,
    load_manifest,
    verify,
)

FILES = {"video_128.npy": b"v" * 300, "route.mat": b"r" * 40}


def make_dataset(root: Path, clips: int = 2, run: dict[str, Any] | None = None) -> dict[str, Any]:
    """A small dataset in the packaged layout (file contents are stand-ins: verify and reruns read bytes only)."""
    entries = []
    for i in range(clips):
        folder = root / SUBSET / f"{i:04d}"
        folder.mkdir(parents=True)
        for name, data in FILES.items():
            (folder / name).write_bytes(data + bytes([i]))
        entries.append({"id": f"{i:04d}", "split": "train", "session": "lab", "take": f"take0{i + 1}",
                        "sha256": {n: hashlib.sha256(d + bytes([i])).hexdigest() for n, d in FILES.items()},
                        "bytes": {n: len(d) + 1 for n, d in FILES.items()}})
    manifest: dict[str, Any] = {"format": "NLOS-Track real-shot", "config": {}, "clips": entries,
                                "takes": [{"session": "lab", "take": c["take"], "provenance": "sha256:x"}
                                          for c in entries]}
    if run is not None:
        manifest["run"] = run
    (root / MANIFEST).write_text(json.dumps(manifest))
    return manifest


BAD = [
    (lambda m: m["clips"][0].update(id="../../victim"), "clips[0].id"),
    (lambda m: m["clips"][0].update(id=""), "clips[0].id"),
    (lambda m: m["clips"][0].update(id=7), "clips[0].id"),
    (lambda m: m["clips"][0].update(id="\u0663"), "clips[0].id"),  # a digit to str.isdigit, not a clip number
    (lambda m: m["clips"][1].update(id="0000"), "clips[1].id"),
    (lambda m: m["clips"].__setitem__(0, "0000"), "clips[0]"),
    (lambda m: m["clips"][0].pop("sha256"), "clips[0].sha256"),
    (lambda m: m["clips"][0].update(sha256=["route.mat"]), "clips[0].sha256"),
    (lambda m: m["clips"][0]["sha256"].update({"../../x": "0" * 64}), "clips[0].sha256"),
    (lambda m: m["clips"][0]["sha256"].update({"route.mat": None}), "clips[0].sha256.route.mat"),
    (lambda m: m["clips"][0]["bytes"].update({"route.mat": -1}), "clips[0].bytes"),
    (lambda m: m["clips"][0].update(split="holdout"), "clips[0].split"),
    (lambda m: m["clips"][0].update(session=None), "clips[0].session"),
    (lambda m: m["takes"].__setitem__(0, ["lab", "take01"]), "takes[0]"),
    (lambda m: m.update(run={"status": "done"}), "run.status"),
]


@pytest.mark.parametrize(("change", "field"), BAD)
def test_a_crafted_manifest_is_refused_naming_the_field(tmp_path: Path, change: Any, field: str) -> None:
    manifest = make_dataset(tmp_path)
    change(manifest)
    with pytest.raises(ConfigError) as exc:
        check_manifest(tmp_path / MANIFEST, manifest)
    assert exc.value.key == field and str(tmp_path / MANIFEST) in str(exc.value)


def test_nothing_is_deleted_for_a_crafted_id(tmp_path: Path) -> None:
    dataset = tmp_path / "ds"
    manifest = make_dataset(dataset)
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("mine")
    for cid in ("../../victim", ""):
        bad = copy.deepcopy(manifest)
        bad["clips"][1]["id"] = cid
        with pytest.raises(ConfigError, match=r"clips\[1\]\.id"):
            check_manifest(dataset / MANIFEST, bad)
        with pytest.raises(ConfigError):  # even a caller that skipped the check cannot delete through it
            drop_takes_after(dataset, bad, 0)
    assert (victim / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in (dataset / SUBSET).iterdir()) == ["0000", "0001"]


def test_verify_reports_extras_missing_clips_an_empty_dataset_and_the_run(tmp_path: Path) -> None:
    dataset = tmp_path / "ds"
    make_dataset(dataset, run={"status": "complete", "asked": [], "failed": []})
    (dataset / "reports").mkdir()
    (dataset / ".staging").mkdir()
    (dataset / "real_shot").symlink_to(SUBSET)  # the authors' loader's name for the same clips
    assert verify(dataset) == []
    (dataset / SUBSET / "0007").mkdir()  # a loader listing the folders would train on these
    (dataset / SUBSET / "notes.txt").write_text("x")
    (dataset / SUBSET / "0000" / "extra.npy").write_bytes(b"x")
    problems = "\n".join(verify(dataset))
    for extra in ("0007: not in the manifest", "notes.txt: not in the manifest", "extra.npy: not in the manifest"):
        assert extra in problems
    manifest = load_manifest(dataset)
    assert manifest is not None
    manifest["run"] = {"status": "partial", "failed": [{"take": "lab/take03", "reason": "sync: no pulse"}]}
    for c in manifest["clips"]:
        for name in c["sha256"]:
            (dataset / SUBSET / c["id"] / name).unlink()
        (dataset / SUBSET / c["id"]).rmdir() if c["id"] == "0001" else None
    (dataset / MANIFEST).write_text(json.dumps(manifest))
    problems = "\n".join(verify(dataset))
    assert "0001: missing" in problems and "0000/route.mat: missing" in problems
    assert "partial: 1 take(s) failed: lab/take03 (sync: no pulse)" in problems
    manifest["clips"], manifest["run"] = [], {"status": "running", "pid": 4321, "started_at": "2024-05-01"}
    (dataset / MANIFEST).write_text(json.dumps(manifest))
    problems = "\n".join(verify(dataset))
    assert "lists no clips" in problems and "unfinished" in problems and "pid 4321" in problems
    manifest["run"] = {"status": "interrupted", "reason": "signal SIGTERM"}
    (dataset / MANIFEST).write_text(json.dumps(manifest))
    assert "interrupted (signal SIGTERM)" in "\n".join(verify(dataset))


def test_real_shot_that_is_not_an_alias_is_reported(tmp_path: Path) -> None:
    make_dataset(tmp_path)
    (tmp_path / "real_shot" / "0000").mkdir(parents=True)
    assert any("real_shot: not an alias" in p for p in verify(tmp_path))


def test_a_rerun_checks_sizes_and_verify_rehashes(tmp_path: Path) -> None:
    manifest = make_dataset(tmp_path)
    clip = manifest["clips"][0]
    assert clip_intact(tmp_path, clip) and clip_intact(tmp_path, clip, rehash=True)
    video = tmp_path / SUBSET / "0000" / "video_128.npy"
    data = video.read_bytes()
    st = video.stat()
    video.write_bytes(b"w" + data[1:])  # same size, same mtime: only every byte tells
    os.utime(video, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert clip_intact(tmp_path, clip) and not clip_intact(tmp_path, clip, rehash=True)
    video.write_bytes(data[:-1])  # truncated
    assert not clip_intact(tmp_path, clip)
    video.write_bytes(data)
    older = {k: v for k, v in clip.items() if k != "bytes"}  # a manifest from before sizes were recorded
    assert clip_intact(tmp_path, older) and older["bytes"] == clip["bytes"]
