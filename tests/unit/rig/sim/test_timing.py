"""Clocks, the frame mapping, the pulse light's exposure fraction, timestamps."""

from __future__ import annotations

import numpy as np
import pytest

from rig.sim import timing


def test_frame_map_is_the_same_instant() -> None:
    wall = timing.StreamClock(25.0, 0.3, 150.0, 400)
    ceiling = timing.StreamClock(30.0, 0.0, -80.0, 500)
    scale, offset = timing.frame_map(wall, ceiling)
    f_wall = np.array([0.0, 10.25, 399.5])
    t = wall.frame_start_s(f_wall)
    np.testing.assert_allclose(ceiling.frame_coord(t), scale * f_wall + offset, atol=1e-9)
    assert scale == pytest.approx(30.0 / 25.0 * (1 - 80e-6) / (1 + 150e-6), rel=1e-12)


def test_exposure_fraction_is_the_overlap() -> None:
    clock = timing.StreamClock(25.0, 0.0, 0.0, 100)
    pulses = np.array([[10.25 * 0.04, 12.5 * 0.04]])  # on at frame 10.25, off at 12.5
    rows = np.array([0])
    frac = [float(timing.exposure_fraction(clock, k, pulses, rows, 1)[0]) for k in range(9, 14)]
    np.testing.assert_allclose(frac, [0.0, 0.75, 1.0, 0.5, 0.0], atol=1e-9)


def test_short_shutter_is_centred_on_mid_frame() -> None:
    clock = timing.StreamClock(30.0, 0.0, 0.0, 100)
    t_open, t_close = timing.exposure_window_s(clock, 10, shutter=0.5)
    assert (t_open + t_close) / 2 == pytest.approx(clock.frame_start_s(10.5))
    assert t_close - t_open == pytest.approx(0.5 / 30.0)


def test_rolling_shutter_rows_see_the_edge_at_different_times() -> None:
    clock = timing.StreamClock(25.0, 0.0, 0.0, 100, readout=0.8)
    pulses = np.array([[10.5 * 0.04, 20 * 0.04]])
    rows = np.arange(100)
    frac = timing.exposure_fraction(clock, 10, pulses, rows, 100)
    # Row r opens 0.8 * (r + 0.5) / 100 of a period after row 0, so it sees more of a pulse that
    # switched on half-way through row 0's exposure.
    np.testing.assert_allclose(frac, np.minimum(1.0, 0.5 + 0.8 * (rows + 0.5) / 100), atol=1e-9)


def test_drops_and_timestamps(rng: np.random.Generator) -> None:
    clock = timing.StreamClock(30.0, 0.2, 50.0, 300)
    drops = timing.choose_drops(rng, 300, 0.0, forced=(5, 6, 100))
    sensor = np.flatnonzero(~drops)
    before, after = timing.host_timestamps_ns(rng, clock, sensor, 500.0)
    assert np.all(before < after) and np.all(np.diff(after) > 0)
    gaps = np.diff(after) / 1e9
    # The drops show as gaps of about 3 and 2 periods in the host times.
    big = np.flatnonzero(gaps > 1.5 * clock.period_s)
    assert set(sensor[big + 1]) == {7, 101}
    device = timing.device_timestamps_ns(clock, sensor, 10.0)
    np.testing.assert_allclose(np.diff(device)[np.diff(sensor) == 1], 1e9 / 30.0, atol=1)
