"""The cause a spacing refusal names follows from the mismatch itself (small synthetic videos, real codecs).

Neither stream has timestamps. The ceiling sees the stop pulse later than the wall by ``shift_s``: a whole number
of the wall's frame periods is what frames lost by the wall would do (it is taken as constant-rate); a fraction of
a frame is no lost frame but a pulse's onset measured off (the light partly hidden), which the message must say.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from rig.sync.fit import CAUSE_DROPPED, CAUSE_PERSON, SyncError, sync_streams
from rig.sync.signals import SignalSource
from tests.unit.rig.sync.pulse_videos import Camera, pulse_times, write_video

WALL_LED, CEIL_LED = (40, 10, 6, 6), (12, 30, 5, 5)


@pytest.mark.parametrize(("shift_s", "cause", "says"), [
    (0.08, CAUSE_DROPPED, "2 frame(s) dropped in wall"),  # two of the wall's 25 fps frames
    (0.05, CAUSE_PERSON, "not a whole number of frames"),  # 1.25 wall frames (1.5 of the ceiling's)
])
def test_the_named_cause_fits_the_mismatch(tmp_path: Path, shift_s: float, cause: str, says: str) -> None:
    wall = Camera(25.0, led_box=WALL_LED)
    ceiling = Camera(30.0, drift_ppm=150.0, start_s=-0.37, led_box=CEIL_LED)
    seen_by_wall = pulse_times([1.03, 3.5], 0.2)
    seen_by_ceiling = [seen_by_wall[0], (seen_by_wall[1][0] + shift_s, seen_by_wall[1][1] + shift_s)]
    write_video(tmp_path / "wall.mkv", wall, seen_by_wall, 5.0, 1)
    write_video(tmp_path / "ceiling.mkv", ceiling, seen_by_ceiling, 5.0, 2)
    with pytest.raises(SyncError) as refused:
        sync_streams(SignalSource(tmp_path / "wall.mkv", WALL_LED), SignalSource(tmp_path / "ceiling.mkv", CEIL_LED),
                     pulse_s=0.2)
    message = str(refused.value)
    assert "pulse 2" in message and f"+{shift_s:.3f} s" in message
    assert says in message and cause in message
    assert (CAUSE_DROPPED in message) == (cause == CAUSE_DROPPED)
