"""The route terms of the error budget (rig.package.budget) on synthetic arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.package import budget as pb


def test_two_pulses_state_their_interval_everywhere() -> None:
    """One pulse per mark, each onset known to +-h: the mapping is anywhere in a box, std h / sqrt(3)."""
    f = np.array([10.0, 155.0, 300.0])
    std = pb.mapping_std_frames(np.array([10.0, 300.0]), np.array([12.0, 312.0]), np.array([0.3, 0.3]), f)
    np.testing.assert_allclose(std, 0.3 / math.sqrt(3), rtol=1e-9)


def test_a_train_cuts_the_intervals_down() -> None:
    """Trains of three pulses at different phases: the intervals intersect to a narrower band."""
    u = np.array([10.0, 20.3, 30.6, 300.0, 310.3, 320.6])
    v = 1.2 * u + 5.0 + np.array([0.25, -0.25, 0.1, -0.2, 0.25, 0.0])
    h = np.full(6, 0.33)
    f = np.linspace(10, 320, 5)
    narrow = pb.mapping_std_frames(u, v, h, f)
    wide = pb.mapping_std_frames(u[[0, 3]], v[[0, 3]], h[[0, 3]], f)
    assert np.all(narrow < 0.7 * wide) and np.all(narrow > 0)
    # Intervals that do not intersect fall back to least squares, still finite.
    bad = pb.mapping_std_frames(u, v + np.array([0, 2.0, 0, 0, 0, 0]), np.full(6, 0.01), f)
    assert np.all(np.isfinite(bad)) and np.all(bad > 0)


def test_p95_of_a_constant_variance_is_rayleigh() -> None:
    v = np.full(100, 4e-6)  # 2 mm RMS x-y error
    assert pb.p95_radial(v) == pytest.approx(math.sqrt(-4e-6 * math.log(0.05)), rel=1e-6)
    assert pb.p95_radial(np.zeros(3)) == 0.0


def test_sampling_error_of_a_parabola_is_exact_for_straight_lines() -> None:
    """x = a k^2 (ceiling frames): a straight line between k and k+1 is off by d tau (1 - tau) / 2, d = 2a."""
    a = 0.004
    k = np.arange(40.0)
    xyz = np.column_stack([a * k ** 2, np.zeros(40), np.full(40, 1.7)])
    measured = np.ones(40, bool)
    pos = np.array([10.5, 20.25, 30.9])
    lin, gap = pb.sampling_errors_m(xyz, measured, np.zeros(40, bool), pos, "linear")
    k0 = np.floor(pos)
    true = np.abs(a * k0 ** 2 + (pos - k0) * (a * (k0 + 1) ** 2 - a * k0 ** 2) - a * pos ** 2)
    np.testing.assert_allclose(lin, true, rtol=1e-9)
    assert np.all(gap == 0)
    akima, _ = pb.sampling_errors_m(xyz, measured, np.zeros(40, bool), pos, "akima")
    np.testing.assert_allclose(akima, pb.AKIMA_FACTOR * lin)


def test_gap_fill_error_grows_to_the_middle_of_the_gap() -> None:
    a = 0.004
    k = np.arange(40.0)
    xyz = np.column_stack([a * k ** 2, np.zeros(40), np.full(40, 1.7)])
    measured = np.ones(40, bool)
    measured[20:26] = False  # a gap of 6 frames: N = 7
    filled = ~measured
    _, gap = pb.sampling_errors_m(xyz, measured, filled, np.array([19.0, 21.0, 23.0]), "linear")
    d = 2 * a
    np.testing.assert_allclose(gap, [0.0, d * 2 * 5 / 2, d * 4 * 3 / 2])


def test_sources_add_in_quadrature() -> None:
    var = {"intrinsics": np.full(10, 9e-6), "tracker": np.full(10, 16e-6)}
    out = pb.summarize(var, np.array([False] * 8 + [True] * 2))
    assert out["rms"] == pytest.approx(5.0) and out["sources"] == {"intrinsics": 3.0, "tracker": 4.0}
    assert out["measured_frames_rms"] == pytest.approx(5.0) and out["gap_filled_frames_rms"] == pytest.approx(5.0)
