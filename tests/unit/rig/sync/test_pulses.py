"""Pulse location on synthetic signals with known onsets: full and short exposures, rolling shutter, bumps."""

from __future__ import annotations

import numpy as np
import pytest

from rig.sync.io import FrameIndex
from rig.sync.pulses import PulseConfig, StreamSignal, detect_pulses, overlap_fraction


def synth(rng: np.random.Generator, onsets: list[float], length: float, *, n: int = 300, shutter: float = 1.0,
          bands: int = 1, readout: float = 0.0, noise: float = 0.5, amplitude: float = 40.0,
          sensor: np.ndarray | None = None) -> StreamSignal:
    """A stream whose frames integrate square pulses over their exposure, with a slow drift and noise."""
    k = np.arange(n) if sensor is None else sensor
    offset = readout * (np.arange(bands) + 0.5) / bands
    start = k[:, None] + 0.5 - shutter / 2 + offset[None, :]
    lit = sum(overlap_fraction(on, length, start, shutter) for on in onsets)
    gain = rng.uniform(0.7, 1.3, bands)  # the glow is uneven over the region
    drift = 100 + 5 * np.sin(k / 40.0)[:, None]
    values = drift + amplitude * gain[None, :] * lit + rng.normal(0, noise, (len(k), bands))
    return StreamSignal(values, k, offset, 25.0, shutter)


def test_overlap_fraction() -> None:
    w = np.array([0.0, 0.5, 1.0, 2.0])
    assert np.allclose(overlap_fraction(0.25, 1.0, w, 1.0), [0.75, 0.75, 0.25, 0.0])
    assert np.allclose(overlap_fraction(0.25, 1.0, w, 0.5), [0.5, 1.0, 0.5, 0.0])


def test_full_exposure_onsets_to_a_hundredth_of_a_frame(rng: np.random.Generator) -> None:
    errs = []
    for _ in range(10):
        onsets = [rng.uniform(30, 31), rng.uniform(230, 231)]
        det = detect_pulses(synth(rng, onsets, 5.0), pulse_frames=5.0)
        assert len(det.pulses) == 2
        errs += [abs(p.onset - o) for p, o in zip(det.pulses, onsets, strict=True)]
        assert all(p.onset_uncertainty < 0.05 for p in det.pulses)
    assert max(errs) < 0.04, max(errs)
    # Length measured rather than given: still sub-frame, and the end too.
    onsets = [40.37, 200.81]
    det = detect_pulses(synth(rng, onsets, 4.6), pulse_frames=None)
    assert np.allclose(det.onsets, onsets, atol=0.03) and np.allclose(det.ends, np.add(onsets, 4.6), atol=0.07)


def test_short_pulses_down_to_one_and_a_half_frames(rng: np.random.Generator) -> None:
    onsets = [50.6, 150.2]
    det = detect_pulses(synth(rng, onsets, 1.5, noise=0.3), pulse_frames=1.5)
    assert np.allclose(det.onsets, onsets, atol=0.03)


def test_short_shutter_reports_the_gap_it_cannot_see_into() -> None:
    rng = np.random.default_rng(5)
    inside_gap = []
    for _ in range(20):
        onsets = [rng.uniform(30, 31), rng.uniform(230, 231)]
        det = detect_pulses(synth(rng, onsets, 5.3, shutter=0.35), pulse_frames=5.3)
        for p, o in zip(det.pulses, onsets, strict=True):
            assert abs(p.onset - o) <= p.onset_uncertainty + 0.05, (p.onset, o, p.onset_uncertainty)
            assert p.onset_uncertainty <= (1 - 0.35) / 2 + 0.03
            inside_gap.append(p.onset_uncertainty > 0.1)
    assert any(inside_gap) and not all(inside_gap)  # some edges fall inside an exposure, some between


def test_rolling_shutter_rows_see_into_the_gap(rng: np.random.Generator) -> None:
    # A short exposure, but each band starts later: across the bands the edge is always caught.
    errs = []
    for _ in range(10):
        onsets = [rng.uniform(30, 31), rng.uniform(230, 231)]
        det = detect_pulses(synth(rng, onsets, 5.0, shutter=0.3, bands=12, readout=0.8), pulse_frames=5.0)
        errs += [abs(p.onset - o) for p, o in zip(det.pulses, onsets, strict=True)]
    assert max(errs) < 0.05, max(errs)


def test_bumps_that_are_not_pulses_are_rejected_and_reported(rng: np.random.Generator) -> None:
    sig = synth(rng, [60.3, 250.7], 5.0)
    values = sig.values.copy()
    values[120:136, 0] += 30 * np.hanning(16)  # a person in a white shirt walking through the region
    det = detect_pulses(StreamSignal(values, sig.sensor_frame, sig.band_offset, 25.0, 1.0), pulse_frames=5.0)
    assert len(det.pulses) == 2 and len(det.rejected) == 1
    first, last, why = det.rejected[0]
    assert first >= 118 and last <= 136 and ("flat" in why or "lit for" in why)


def test_no_pulse_and_dropped_frames(rng: np.random.Generator) -> None:
    flat = synth(rng, [], 5.0)
    det = detect_pulses(flat)
    assert det.pulses == () and det.largest_excursion < 10
    # Frames lost inside a pulse: the fit uses the sensor numbers, so the onset stays right.
    sensor = np.setdiff1d(np.arange(310), [61, 62, 140])
    det = detect_pulses(synth(rng, [60.4, 200.2], 5.0, sensor=sensor), pulse_frames=5.0)
    assert np.allclose(det.onsets, [60.4, 200.2], atol=0.03)


def test_frame_index_round_trip() -> None:
    idx = FrameIndex.from_dropped(10, [3, 7])
    assert idx.sensor_of_video.tolist() == [0, 1, 2, 4, 5, 6, 8, 9, 10, 11]
    assert idx.dropped.tolist() == [3, 7]
    f = np.array([0.25, 2.5, 3.75, 8.1])
    assert np.allclose(idx.to_video(idx.to_sensor(f)), f)
    assert idx.to_video(np.array([3.5]))[0] == 3.0  # inside a dropped frame: the next recorded frame's start


def test_config_checks() -> None:
    with pytest.raises(ValueError, match="min_fraction"):
        PulseConfig(min_fraction=0.0)
    with pytest.raises(ValueError, match="shutter"):
        StreamSignal(np.zeros((5, 1)), np.arange(5), np.zeros(1), 25.0, 1.5)


def test_interval_centre_narrows_gapped_onsets(rng: np.random.Generator) -> None:
    from rig.sync.fit import _interval_centre

    scale, offset = 1.2004, 17.3
    u = np.array([30.0, 37.5, 45.0, 330.0, 337.5, 345.0])  # trains of three at start and stop
    truth = scale * u + offset
    # Each onset known only to a 0.6-frame interval that holds the truth somewhere inside it.
    centres = truth + rng.uniform(-0.3, 0.3, len(u))
    s, o = _interval_centre(u, centres, np.full(len(u), 0.3), (0.0, 0.0))
    err = np.abs(s * u + o - truth)
    naive = np.abs(np.polyval(np.polyfit(u, centres, 1), u) - truth)
    assert err.max() < 0.2 and err.max() < naive.max() + 0.02, (err.max(), naive.max())
    # Intervals that cannot all hold: the fallback is returned.
    assert _interval_centre(u, centres + np.array([0, 0, 5, 0, 0, 0]), np.full(len(u), 0.3), (1.0, 2.0)) == (1.0, 2.0)
