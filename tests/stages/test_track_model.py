"""Model-based tracking through motion blur and defocus (issue 19), on rendered runs whose true pose is known.

Each scene (tests/stages/track_scenes.py): the board runs back and forth across a small ceiling image, a hand
lies over one marker for a while, then the board runs out of the view. Running: about 10 px of motion blur
(rendered by integrating the scene over the shutter); defocus: a Gaussian of sigma 1.5 px; and both.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from rig.groundtruth.track import BoardTracker, FrameMeasurement, TrackConfig
from tests.stages.track_scenes import Scene, render_scene

CASES = {"running": (2.3, 0.0), "defocus": (1.0, 1.5), "running_defocus": (2.3, 1.5)}


@cache
def tracked(case: str, model_tracking: bool = True) -> tuple[Scene, list[FrameMeasurement]]:
    speed, defocus = CASES[case]
    scene = rendered(speed, defocus)
    tracker = BoardTracker(scene.board, scene.cam, scene.room,
                           TrackConfig(model_tracking=model_tracking, exposure_ms=scene.exposure_ms), 1 / scene.fps)
    return scene, [tracker.measure(frame) for frame in scene.frames]


@cache
def rendered(speed: float, defocus: float) -> Scene:
    return render_scene(speed, defocus, frames=40)


@pytest.mark.parametrize("case", list(CASES))
def test_model_tracking_measures_blurred_and_defocused_frames(case: str) -> None:
    scene, ms = tracked(case)
    valid = np.array([m.valid for m in ms])
    rule = np.array([m.rule for m in ms])
    clear = scene.in_view & ~scene.covered
    assert scene.covered.sum() >= 3 and (~scene.in_view).sum() >= 3 and clear.sum() >= 25
    # The hard part: detection alone loses most of these frames (checked below for the running case).
    assert (rule == "model").sum() >= 10, dict(zip(*np.unique(rule, return_counts=True), strict=True))
    assert np.mean(valid[clear]) >= 0.95, (np.flatnonzero(clear & ~valid), [ms[i].reason for i in range(len(ms))])
    pos = np.array([m.position_room_m[:2] if m.position_room_m is not None and m.valid else (np.nan, np.nan)
                    for m in ms])
    err_mm = 1000.0 * np.linalg.norm(pos[valid] - scene.xy_m[valid], axis=1)
    assert np.sqrt(np.mean(err_mm ** 2)) <= 1.0 and err_mm.max() <= 3.0, (np.sqrt(np.mean(err_mm ** 2)), err_mm.max())
    # Never a guess: no frame with a hand over a marker, none after the board has left the view.
    assert not valid[scene.covered].any(), np.flatnonzero(valid & scene.covered)
    assert not valid[~scene.in_view].any(), np.flatnonzero(valid & ~scene.in_view)
    # Model rows: all four markers; their reason is empty, that of refused fits says so.
    assert all(m.rule in ("all", "model") for m in ms if m.valid)
    assert {m.reason for m in ms if not m.valid} <= {"model_fit", "no_markers", "too_few_markers", "no_pose", "reproj"}


def test_without_model_tracking_detection_alone_loses_the_running_frames() -> None:
    scene, ms = tracked("running_defocus", model_tracking=False)
    valid = np.array([m.valid for m in ms])
    clear = scene.in_view & ~scene.covered
    assert np.mean(valid[clear]) < 0.5 and all(m.rule != "model" for m in ms)
