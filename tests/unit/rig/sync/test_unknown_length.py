"""Pulses of unknown length on small videos written through the real codecs: onsets, intervals, length.

Wall 25 fps (exposed the whole frame), ceiling 30 fps with 150 ppm of drift and its own exposure; the light
fires single pulses or trains at a start and a stop mark and also lights the whole scene a little. Each case
is synced with no pulse length given, like ``rig sync WALL CEILING`` with ``--pulse-s auto``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rig.sync.fit import sync_streams
from rig.sync.signals import SignalSource
from tests.unit.rig.sync.pulse_videos import Camera, pulse_times, write_video

WALL_LED = (40, 10, 6, 6)
CEIL_LED = (12, 30, 5, 5)

# (pulse length s, pulses per mark, codec, region: None / "tight" / "margin", ceiling shutter, ceiling readout)
CASES = [
    (0.06, 1, "FFV1", None, 1.0, 0.0),  # 1.5 frame periods of the slower (25 fps) stream
    (0.06, 1, "MJPG", "tight", 1.0, 0.6),
    (0.12, 3, "FFV1", "tight", 0.5, 0.7),  # rolling shutter, half-frame exposure, trains
    (0.12, 1, "MJPG", None, 1.0, 0.0),
    (0.2, 3, "MJPG", "margin", 0.35, 0.0),  # a short global shutter: trains cut the intervals down
    (0.2, 1, "FFV1", "margin", 1.0, 0.5),
    (1.0, 1, "FFV1", None, 0.5, 0.6),
    (1.0, 2, "MJPG", "tight", 1.0, 0.0),
]


def region(kind: str | None, box: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
    if kind is None:
        return None
    x, y, w, h = box
    return box if kind == "tight" else (x - 4, y - 4, w + 8, h + 8)


@pytest.mark.parametrize(("pulse_s", "train", "codec", "roi", "shutter", "readout"), CASES,
                         ids=[f"{c[0]}s-x{c[1]}-{c[2]}-{c[3] or 'auto'}-sh{c[4]}-ro{c[5]}" for c in CASES])
def test_unknown_length(tmp_path: Path, pulse_s: float, train: int, codec: str, roi: str | None, shutter: float,
                        readout: float) -> None:
    wall = Camera(25.0, codec=codec, led_box=WALL_LED)
    ceiling = Camera(30.0, drift_ppm=150.0, start_s=-0.37, shutter=shutter, readout=readout, codec=codec,
                     led_box=CEIL_LED)
    gap_s = pulse_s + 0.213  # a train's pulses fall at different phases of the frames
    stop = 2.2 + train * (pulse_s + gap_s) + 2.5 * pulse_s
    pulses = pulse_times([1.03, stop], pulse_s, train, gap_s)
    duration = stop + train * (pulse_s + gap_s) + max(1.0, 2.5 * pulse_s)
    ext = ".avi" if codec == "MJPG" else ".mkv"
    videos = {name: tmp_path / f"{name}{ext}" for name in ("wall", "ceiling")}
    truth = {"wall": write_video(videos["wall"], wall, pulses, duration, 1),
             "ceiling": write_video(videos["ceiling"], ceiling, pulses, duration, 2)}
    result = sync_streams(SignalSource(videos["wall"], region(roi, WALL_LED)),
                          SignalSource(videos["ceiling"], region(roi, CEIL_LED), shutter=shutter, readout=readout))
    assert result.pulse_s_measured is not None
    assert abs(result.pulse_s_measured - pulse_s) <= 0.05 * pulse_s, result.pulse_s_measured
    target = 0.15 if codec == "MJPG" else 0.05
    for name, s in (("wall", result.wall), ("ceiling", result.ceiling)):
        unc = np.array([p.onset_uncertainty for p in s.detection.pulses])
        err = np.abs(s.index.to_video(s.onsets_sensor) - truth[name])
        assert len(err) == len(pulses)
        # Within max(target, the stated uncertainty) of the truth, and the truth inside the stated interval
        # (give or take 0.02 frames: the interval's edge is found on a grid of a few thousandths).
        assert np.all(err <= np.maximum(target, unc)), (name, err, unc)
        assert np.all(err <= unc + 0.02 + (0.1 if codec == "MJPG" else 0.0)), (name, err, unc)
    # The mapping is right at every wall frame (the truth: both clocks' rates and starts).
    f = np.arange(result.wall.data.frames) + 0.5
    t_s = f / wall.true_fps + wall.start_s
    mapped = result.ceiling_of_wall_video(f)
    stated = max(p.onset_uncertainty for s in (result.wall, result.ceiling) for p in s.detection.pulses)
    assert np.max(np.abs(mapped - ceiling.frame_of(t_s))) <= max(target, stated + 0.02)
