"""Provenance records: a result is current only when inputs, settings, code and its own files are as recorded."""

from __future__ import annotations

from pathlib import Path

from nlos_core.digest import file_digest
from nlos_core.provenance import read_record, record_path, why_stale, write_record


def _setup(tmp_path: Path) -> tuple[dict[str, str], dict[str, Path]]:
    src = tmp_path / "input.bin"
    src.write_bytes(b"video")
    out = tmp_path / "result.csv"
    out.write_text("frame,x_m\n0,1.0\n")
    inputs = {"video": file_digest(src)}
    outputs = {"result.csv": out}
    write_record(tmp_path, "track", "code-1", inputs, {"tracking": {"min_markers": 0}}, outputs)
    return inputs, outputs


def test_current_result_is_reused(tmp_path: Path) -> None:
    inputs, outputs = _setup(tmp_path)
    assert why_stale(tmp_path, "track", "code-1", inputs, {"tracking": {"min_markers": 0}}, outputs) is None
    rec = read_record(tmp_path, "track")
    assert rec is not None and rec.outputs["result.csv"].startswith("sha256:")


def test_every_kind_of_change_is_named(tmp_path: Path) -> None:
    inputs, outputs = _setup(tmp_path)
    settings = {"tracking": {"min_markers": 0}}
    assert why_stale(tmp_path, "track", "code-1", {"video": "sha256:other"}, settings, outputs) == \
        "input changed: video"
    why = why_stale(tmp_path, "track", "code-1", inputs, {"tracking": {"min_markers": 3}}, outputs)
    assert why == "settings changed: tracking.min_markers: 0 -> 3"
    assert why_stale(tmp_path, "track", "code-2", inputs, settings, outputs) == "the stage's code changed"
    outputs["result.csv"].write_text("frame,x_m\n0,1.5\n")
    assert "result.csv was changed after it was written" in str(
        why_stale(tmp_path, "track", "code-1", inputs, settings, outputs))
    outputs["result.csv"].unlink()
    assert why_stale(tmp_path, "track", "code-1", inputs, settings, outputs) == "output result.csv is missing"


def test_a_missing_or_corrupt_record_means_recompute(tmp_path: Path) -> None:
    assert why_stale(tmp_path, "sync", "c", {}, {}, {}) == "no earlier result"
    record_path(tmp_path, "sync").write_text("{ not json")
    assert why_stale(tmp_path, "sync", "c", {}, {}, {}) == "its provenance file is unreadable"
