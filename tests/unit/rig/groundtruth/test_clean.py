"""Trajectory cleaning: the paper's gap-filling formula, implausible-point flags, segments and summary."""

from __future__ import annotations

import numpy as np
import pytest

from rig.groundtruth.clean import CleanConfig, CleanTrack, clean_track, fill_gaps, flag_implausible

FPS = 30.0


def walk(rng: np.random.Generator, n: int, speed_m_s: float = 1.0) -> np.ndarray:
    """(n, 3) a person walking a straight line at ``speed_m_s`` with mm-level jitter, head at 1.6 m."""
    t = np.arange(n) / FPS
    xyz = np.column_stack([0.5 + speed_m_s * t, 1.0 + 0.3 * speed_m_s * t, np.full(n, 1.6)])
    return xyz + rng.normal(scale=0.002, size=(n, 3))


def reference_filled(known: np.ndarray, max_fill: int) -> np.ndarray:
    """(N,) which frames the rule fills, by a plain loop over the gaps (independent of the code)."""
    n = known.size
    out = np.zeros(n, dtype=bool)
    i = 0
    while i < n:
        if known[i]:
            i += 1
            continue
        j = i
        while j < n and not known[j]:
            j += 1
        if i > 0 and j < n and (j - i) + 1 <= max_fill:
            out[i:j] = True
        i = j
    return out


# --- fill_gaps -----------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_nine_missing_frames_filled_exactly_by_the_formula(rng: np.random.Generator, dim: int) -> None:
    values = rng.normal(size=(11, dim))
    known = np.zeros(11, dtype=bool)
    known[[0, 10]] = True
    garbage = values.copy()
    garbage[1:10] = 1e6  # whatever is stored in unknown frames must not matter
    out, filled = fill_gaps(garbage, known, max_fill=10)
    assert filled.tolist() == [False] + [True] * 9 + [False]
    p0, pn = values[0], values[10]
    for i in range(1, 10):
        np.testing.assert_allclose(out[i], p0 + (i / 10) * (pn - p0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[[0, 10]], values[[0, 10]])
    assert out.shape == (11, dim)


def test_ten_missing_frames_not_filled_at_all(rng: np.random.Generator) -> None:
    values = rng.normal(size=(12, 3))
    known = np.zeros(12, dtype=bool)
    known[[0, 11]] = True
    out, filled = fill_gaps(values, known, max_fill=10)
    assert not filled.any()
    assert np.isnan(out[1:11]).all()
    np.testing.assert_array_equal(out[[0, 11]], values[[0, 11]])


def test_max_fill_is_configurable(rng: np.random.Generator) -> None:
    # A gap of 2 (frames 2-3) and a gap of 3 (frames 6-8): max_fill=3 fills only the first.
    known = np.array([1, 1, 0, 0, 1, 1, 0, 0, 0, 1, 1], dtype=bool)
    values = rng.normal(size=(11, 2))
    out, filled = fill_gaps(values, known, max_fill=3)
    np.testing.assert_array_equal(filled, np.isin(np.arange(11), [2, 3]))
    np.testing.assert_allclose(out[2], values[1] + (1 / 3) * (values[4] - values[1]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[3], values[1] + (2 / 3) * (values[4] - values[1]), rtol=0, atol=1e-12)
    assert np.isnan(out[6:9]).all()
    # max_fill=4 fills both; max_fill=1 fills nothing, not even a single missing frame.
    assert fill_gaps(values, known, max_fill=4)[1].sum() == 5
    single = np.array([1, 0, 1], dtype=bool)
    assert not fill_gaps(values[:3], single, max_fill=1)[1].any()
    assert fill_gaps(values[:3], single, max_fill=2)[1].tolist() == [False, True, False]


def test_gaps_at_the_edges_are_never_filled(rng: np.random.Generator) -> None:
    known = np.array([0, 0, 1, 1, 0, 1, 0], dtype=bool)
    values = rng.normal(size=(7, 3))
    out, filled = fill_gaps(values, known, max_fill=10)
    assert filled.tolist() == [False, False, False, False, True, False, False]
    assert np.isnan(out[[0, 1, 6]]).all()
    # Nothing known, or everything known: nothing to fill.
    assert not fill_gaps(values, np.zeros(7, dtype=bool), 10)[1].any()
    out_all, filled_all = fill_gaps(values, np.ones(7, dtype=bool), 10)
    assert not filled_all.any()
    np.testing.assert_array_equal(out_all, values)


@pytest.mark.parametrize("max_fill", [1, 2, 5, 10])
def test_random_masks_fill_exactly_the_short_interior_gaps(rng: np.random.Generator, max_fill: int) -> None:
    known = rng.random(400) < 0.6
    values = rng.normal(size=(400, 3))
    out, filled = fill_gaps(values, known, max_fill)
    np.testing.assert_array_equal(filled, reference_filled(known, max_fill))
    assert np.isfinite(out[known | filled]).all()
    assert np.isnan(out[~(known | filled)]).all()


# --- flag_implausible ----------------------------------------------------------------------------


def test_speed_spike_flagged_alone(rng: np.random.Generator) -> None:
    xyz = walk(rng, 60)
    xyz[20, 0] += 0.8  # one frame 0.8 m off: 24 m/s
    known = np.ones(60, dtype=bool)
    flagged = flag_implausible(xyz, known, FPS, CleanConfig())
    assert np.flatnonzero(flagged).tolist() == [20]


@pytest.mark.parametrize("spike", [0, 1, 58, 59])
def test_spike_near_the_ends_flagged_alone(rng: np.random.Generator, spike: int) -> None:
    xyz = walk(rng, 60)
    xyz[spike, 1] -= 0.5
    flagged = flag_implausible(xyz, np.ones(60, dtype=bool), FPS, CleanConfig())
    assert np.flatnonzero(flagged).tolist() == [spike]


def test_short_burst_flagged_without_its_neighbours(rng: np.random.Generator) -> None:
    xyz = walk(rng, 60)
    xyz[30:32, :2] += 0.6  # two frames displaced together
    flagged = flag_implausible(xyz, np.ones(60, dtype=bool), FPS, CleanConfig())
    assert np.flatnonzero(flagged).tolist() == [30, 31]


@pytest.mark.parametrize("burst", [[1, 2], [57, 58]])
def test_burst_next_to_the_first_or_last_point_flagged_alone(rng: np.random.Generator, burst: list[int]) -> None:
    xyz = walk(rng, 60)
    xyz[burst, 0] -= 0.6
    flagged = flag_implausible(xyz, np.ones(60, dtype=bool), FPS, CleanConfig())
    assert np.flatnonzero(flagged).tolist() == burst


def test_spike_in_a_three_point_take_flagged_alone() -> None:
    xyz = np.array([[0.0, 0.0, 1.6], [1.0, 0.0, 1.6], [0.06, 0.0, 1.6]])
    flagged = flag_implausible(xyz, np.ones(3, dtype=bool), FPS, CleanConfig())
    assert flagged.tolist() == [False, True, False]


def test_allowed_jump_grows_across_a_gap(rng: np.random.Generator) -> None:
    xyz = walk(rng, 60)
    known = np.ones(60, dtype=bool)
    known[21:40] = False  # 19 missing frames: 20 frame times = 0.67 s between 20 and 40
    xyz[40:, 0] += 1.0  # 1.0 m more in 0.67 s (with the walk, ~2.2 m/s): plausible across the gap
    assert not flag_implausible(xyz, known, FPS, CleanConfig()).any()
    # The same jump between consecutive frames is not.
    xyz2 = walk(rng, 60)
    xyz2[20:, 0] += 1.0
    assert flag_implausible(xyz2, np.ones(60, dtype=bool), FPS, CleanConfig()).any()


def test_speed_threshold_is_configurable(rng: np.random.Generator) -> None:
    xyz = walk(rng, 40, speed_m_s=2.0)
    known = np.ones(40, dtype=bool)
    assert not flag_implausible(xyz, known, FPS, CleanConfig()).any()
    # 2 m/s walking is implausible when only 1 m/s is allowed: points are flagged.
    assert flag_implausible(xyz, known, FPS, CleanConfig(max_speed_m_s=1.0)).any()
    xyz[10, 0] += 0.8
    assert not flag_implausible(xyz, known, FPS, CleanConfig(max_speed_m_s=100.0)).any()


def test_height_outlier_flagged(rng: np.random.Generator) -> None:
    xyz = walk(rng, 50)
    xyz[12, 2] = 2.1  # 0.5 m above the median
    xyz[33, 2] = 1.4  # 0.2 m below: within 0.25 m
    known = np.ones(50, dtype=bool)
    assert np.flatnonzero(flag_implausible(xyz, known, FPS, CleanConfig())).tolist() == [12]
    tight = flag_implausible(xyz, known, FPS, CleanConfig(max_height_dev_m=0.1))
    assert np.flatnonzero(tight).tolist() == [12, 33]


def test_unknown_frames_never_flagged(rng: np.random.Generator) -> None:
    xyz = walk(rng, 30)
    xyz[5] = [50.0, -50.0, 9.0]  # absurd, but not known
    known = np.ones(30, dtype=bool)
    known[5] = False
    assert not flag_implausible(xyz, known, FPS, CleanConfig()).any()
    assert not flag_implausible(xyz, np.zeros(30, dtype=bool), FPS, CleanConfig()).any()


# --- clean_track, CleanTrack ---------------------------------------------------------------------


def test_spike_flagged_then_filled(rng: np.random.Generator) -> None:
    truth = walk(rng, 60)
    xyz = truth.copy()
    xyz[25, 0] += 1.0
    track = clean_track(xyz, np.ones(60, dtype=bool), FPS)
    assert np.flatnonzero(track.flagged).tolist() == [25]
    assert np.flatnonzero(track.filled).tolist() == [25]
    assert not track.measured[25]
    np.testing.assert_allclose(track.xyz_m[25], (truth[24] + truth[26]) / 2, rtol=0, atol=1e-12)
    assert track.usable.all()
    assert track.segments() == [(0, 60)]


def test_height_outlier_in_a_long_gap_stays_unusable(rng: np.random.Generator) -> None:
    xyz = walk(rng, 40)
    valid = np.ones(40, dtype=bool)
    valid[10:19] = False  # 9 missing ...
    xyz[19, 2] = 2.5  # ... and the next frame implausible: 10 in a row, too long to fill
    xyz[~valid] = np.nan
    track = clean_track(xyz, valid, FPS)
    assert np.flatnonzero(track.flagged).tolist() == [19]
    assert not track.filled.any()
    assert np.isnan(track.xyz_m[10:20]).all()  # the flagged value is dropped, not kept
    assert track.segments() == [(0, 10), (20, 40)]


def test_segments_split_at_long_gaps_and_hold_only_usable_frames(rng: np.random.Generator) -> None:
    n = 300
    xyz = walk(rng, n, speed_m_s=0.5)
    valid = rng.random(n) < 0.85
    valid[100:130] = False  # certainly one long gap
    valid[[0, n - 1]] = True
    xyz[~valid] = np.nan
    track = clean_track(xyz, valid, FPS, CleanConfig(max_fill=4))
    segments = track.segments()
    assert len(segments) >= 2
    covered = np.zeros(n, dtype=bool)
    for (start, stop), nxt in zip(segments, [*segments[1:], None], strict=True):
        assert 0 <= start < stop <= n
        assert track.usable[start:stop].all()
        assert np.isfinite(track.xyz_m[start:stop]).all()
        if nxt is not None:
            # Between two segments: at least one unusable frame, and only unusable frames.
            assert stop < nxt[0]
            assert not track.usable[stop:nxt[0]].any()
        covered[start:stop] = True
    np.testing.assert_array_equal(covered, track.usable)
    assert not any(start <= 110 < stop for start, stop in segments)


def test_summary_counts() -> None:
    n = 40
    xyz = np.column_stack([np.linspace(0.0, 1.0, n), np.zeros(n), np.full(n, 1.6)])
    valid = np.ones(n, dtype=bool)
    valid[0:2] = False  # edge gap: 2 unfilled
    valid[5:8] = False  # 3 missing: filled
    valid[20:32] = False  # 12 missing: unfilled
    xyz[~valid] = np.nan
    xyz[15, 2] = 2.2  # height outlier: flagged, then filled
    cfg = CleanConfig(max_fill=5, max_speed_m_s=2.0, max_height_dev_m=0.3)
    track = clean_track(xyz, valid, FPS, cfg)
    assert track.summary() == {
        "frames": 40,
        "measured": 40 - 2 - 3 - 12 - 1,
        "filled": 3 + 1,
        "flagged": 1,
        "unfilled": 2 + 12,
        "longest_gap": 12,
        "segments": 2,
        "max_fill": 5,
        "max_speed_m_s": 2.0,
        "max_height_dev_m": 0.3,
    }
    assert track.segments() == [(2, 20), (32, 40)]
    assert track.config is cfg


def test_valid_but_nan_treated_as_missing(rng: np.random.Generator) -> None:
    xyz = walk(rng, 10)
    xyz[4] = np.nan
    track = clean_track(xyz, np.ones(10, dtype=bool), FPS)
    assert not track.measured[4] and track.filled[4] and not track.flagged[4]


def test_track_arrays_are_read_only(rng: np.random.Generator) -> None:
    xyz = walk(rng, 10)
    track = clean_track(xyz, np.ones(10, dtype=bool), FPS)
    with pytest.raises(ValueError, match="read-only"):
        track.xyz_m[0, 0] = 0.0
    xyz[0, 0] = 99.0  # the caller's array is not shared
    assert track.xyz_m[0, 0] != 99.0


def test_empty_take() -> None:
    track = clean_track(np.zeros((0, 3)), np.zeros(0, dtype=bool), FPS)
    assert track.segments() == []
    assert track.summary()["frames"] == 0 and track.summary()["longest_gap"] == 0


# --- validation ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"max_fill": 0}, "max_fill"),
        ({"max_fill": 2.5}, "max_fill"),
        ({"max_fill": True}, "max_fill"),
        ({"max_speed_m_s": 0.0}, "max_speed_m_s"),
        ({"max_speed_m_s": float("nan")}, "max_speed_m_s"),
        ({"max_height_dev_m": -0.1}, "max_height_dev_m"),
    ],
)
def test_config_rejects_bad_values(kwargs: dict[str, float], field: str) -> None:
    value = next(iter(kwargs.values()))
    with pytest.raises(ValueError, match=rf"{field}.*{value!r}"):
        CleanConfig(**kwargs)  # type: ignore[arg-type]


def test_fill_gaps_rejects_bad_input() -> None:
    known = np.ones(5, dtype=bool)
    with pytest.raises(ValueError, match=r"\(5, 4\)"):
        fill_gaps(np.zeros((5, 4)), known, 10)
    with pytest.raises(ValueError, match=r"\(5,\)"):
        fill_gaps(np.zeros(5), known, 10)
    with pytest.raises(ValueError, match=r"known must have shape \(5,\).*\(4,\)"):
        fill_gaps(np.zeros((5, 2)), np.ones(4, dtype=bool), 10)
    with pytest.raises(ValueError, match="bool"):
        fill_gaps(np.zeros((5, 2)), np.ones(5, dtype=int), 10)
    with pytest.raises(ValueError, match="max_fill"):
        fill_gaps(np.zeros((5, 2)), known, 0)
    values = np.zeros((5, 2))
    values[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"finite.*\[3\]"):
        fill_gaps(values, known, 10)


def test_clean_track_and_flag_reject_bad_input() -> None:
    valid = np.ones(6, dtype=bool)
    with pytest.raises(ValueError, match=r"xyz_m must have shape \(N, 3\), got \(6, 2\)"):
        clean_track(np.zeros((6, 2)), valid, FPS)
    with pytest.raises(ValueError, match=r"valid must have shape \(6,\).*\(7,\)"):
        clean_track(np.zeros((6, 3)), np.ones(7, dtype=bool), FPS)
    with pytest.raises(ValueError, match="fps"):
        clean_track(np.zeros((6, 3)), valid, 0.0)
    with pytest.raises(ValueError, match=r"\(6, 3, 1\)"):
        flag_implausible(np.zeros((6, 3, 1)), valid, FPS, CleanConfig())
    xyz = np.zeros((6, 3))
    xyz[2] = np.inf
    with pytest.raises(ValueError, match="finite"):
        flag_implausible(xyz, valid, FPS, CleanConfig())


def test_clean_track_record_checks_its_invariants() -> None:
    xyz = np.zeros((3, 3))
    yes = np.ones(3, dtype=bool)
    no = np.zeros(3, dtype=bool)
    with pytest.raises(ValueError, match="both measured and filled"):
        CleanTrack(xyz, yes, yes, no, CleanConfig())
    with pytest.raises(ValueError, match="NaN elsewhere"):
        CleanTrack(xyz, no, no, no, CleanConfig())
    with pytest.raises(ValueError, match=r"flagged must have shape \(3,\)"):
        CleanTrack(xyz, yes, no, np.zeros(2, dtype=bool), CleanConfig())


def test_cleaning_fills_nine_but_not_ten() -> None:
    n = 60
    xyz = np.column_stack([np.linspace(0, 1, n), np.linspace(1, 2, n), np.full(n, 1.7)])
    valid = np.ones(n, dtype=bool)
    valid[10:19] = False  # 9 missing
    valid[30:40] = False  # 10 missing
    cleaned = clean_track(np.where(valid[:, None], xyz, np.nan), valid, 25.0, CleanConfig())
    assert cleaned.filled[10:19].all() and not cleaned.filled[30:40].any()
    assert np.allclose(cleaned.xyz_m[10:19], xyz[10:19])


def test_cubic_fill_follows_a_curve_the_straight_line_cuts() -> None:
    """``fill="cubic"``: the cubic through two measured frames each side reproduces a cubic path exactly; the
    default (the paper's straight line) does not, and a gap with one measured frame on a side stays straight."""
    from rig.groundtruth.clean import fill_gaps

    t = np.arange(30.0)
    path = np.column_stack([0.001 * t ** 3 - 0.02 * t ** 2, 0.01 * t])
    known = np.ones(30, dtype=bool)
    known[10:15] = False
    known[1] = False  # a gap with a single known frame (0) before it
    cubic, filled = fill_gaps(path, known, 10, "cubic")
    linear, _ = fill_gaps(path, known, 10)
    np.testing.assert_allclose(cubic[10:15], path[10:15], atol=1e-12)
    assert np.abs(linear[10:15, 0] - path[10:15, 0]).max() > 0.01
    np.testing.assert_allclose(cubic[1], linear[1])
    assert filled[10:15].all() and filled[1]
