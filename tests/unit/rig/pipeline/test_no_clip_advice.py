"""What ``rig process`` tells a user whose take gave no clip: the cause and the option or check that changes it."""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any, cast

from rig.groundtruth.track import TrackConfig
from rig.package.take import PackageConfig, TakeResult
from rig.pipeline.process import _no_clip_advice


def _result(window: int, usable: int, run: int) -> TakeResult:
    summary: dict[str, Any] = {"window_frames": window, "usable_in_window": usable, "longest_usable_run": run}
    return cast(TakeResult, SimpleNamespace(summary=summary))


def test_mostly_unmeasured_points_to_the_set_up_check_and_fewer_markers() -> None:
    text = _no_clip_advice(_result(300, 40, 20), PackageConfig(clip_frames=100), TrackConfig())
    assert text.startswith("no clip: 40 of 300 wall frames")
    assert "`rig check`" in text and "--min-markers 3" in text and "--clip-frames 20" in text


def test_short_gaps_only_point_to_a_shorter_clip() -> None:
    text = _no_clip_advice(_result(300, 280, 90), PackageConfig(clip_frames=100), TrackConfig())
    assert "--clip-frames 90" in text and "rig check" not in text and "--min-markers" not in text
