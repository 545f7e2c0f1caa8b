"""The authors' split arithmetic, the too-small warnings and the card's label accuracy (pure functions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from rig.package.card import render_card
from rig.package.export import authors_split, authors_train_batches, min_clips_for_authors, small_dataset_warnings


def _manifest(splits: list[str], frames: int = 250, **clip: Any) -> dict[str, Any]:
    clips = [{"id": f"{i:04d}", "split": s, "session": "lab", "take": f"t{i}", "frames": frames, **clip}
             for i, s in enumerate(splits)]
    takes = [{"session": "lab", "take": f"t{i}", "split": s} for i, s in enumerate(splits)]
    return {"clips": clips, "takes": takes, "config": {"clip_frames": frames, "stride": frames, "size_px": 128}}


def test_the_authors_split_of_few_clips_gives_no_training_batch() -> None:
    assert authors_split(1) == (0, 1) and authors_split(10) == (8, 2)
    assert authors_train_batches(39) == 0 and authors_train_batches(40) == 1 and min_clips_for_authors() == 40


def test_warnings_name_empty_splits_the_authors_batches_and_short_clips(tmp_path: Path) -> None:
    assert small_dataset_warnings(tmp_path, {"clips": [], "takes": []}) == []
    big = _manifest(["train"] * 30 + ["val"] * 5 + ["test"] * 5)
    assert small_dataset_warnings(tmp_path, big) == []
    few = "\n".join(small_dataset_warnings(tmp_path, _manifest(["train", "train", "test"], frames=100)))
    assert "train 2, val 0, test 1 clip(s) from 3 take(s): val empty" in few
    assert "2 training clip(s) and 0 training batches from 3 clip(s)" in few
    assert "clips of 100 frames" in few and "--clip-frames 250" in few


def test_the_card_shows_the_error_budget_where_clips_record_it(tmp_path: Path) -> None:
    budget = {"rms": 12.0, "p95": 20.5, "sources": {"intrinsics": 3.0, "room": 11.0}}
    card = render_card(tmp_path / "ds", _manifest(["train", "val"], label_error_mm=budget))
    assert "RMS median 12.0 mm" in card and "up to 20.5 mm" in card and "room 11.0 mm, intrinsics 3.0 mm" in card
    assert "not measured" not in card
    assert "not measured" in render_card(tmp_path / "ds", _manifest(["train"]))
