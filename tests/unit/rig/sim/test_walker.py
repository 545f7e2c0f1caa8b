"""The supplement's walker: step lengths, turning, staying inside the room, reproducibility; the optional
acceleration bound (a person's turns and pace changes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nlos_core.config import ConfigError
from rig.sim.config import build_config
from rig.sim.walker import KeepClear, WalkerConfig, _distance_to_segment, head_motion, walk_2d

ROOM = (4.0, 3.0)


def test_steps_follow_the_supplement(rng: np.random.Generator) -> None:
    cfg = WalkerConfig()
    xy = walk_2d(rng, ROOM, 3000, cfg)
    steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert steps.min() >= 0.03 - 1e-12 and steps.max() <= 0.04 + 1e-12
    assert abs(steps.mean() - 0.035) < 0.001  # U(0.03, 0.04)


def test_walk_stays_inside_the_margin(rng: np.random.Generator) -> None:
    cfg = WalkerConfig(margin_m=0.4)
    xy = walk_2d(rng, ROOM, 5000, cfg)
    # The steering looks ahead a few steps: allow at most one step past the margin.
    assert xy[:, 0].min() > 0.4 - 0.04 and xy[:, 0].max() < ROOM[0] - 0.4 + 0.04
    assert xy[:, 1].min() > 0.4 - 0.04 and xy[:, 1].max() < ROOM[1] - 0.4 + 0.04
    # ...and it does explore the room rather than hugging one spot.
    assert np.ptp(xy[:, 0]) > 2.5 and np.ptp(xy[:, 1]) > 1.5


def test_turning_rate_controls_curvature() -> None:
    def mean_turn(tau: float) -> float:
        xy = walk_2d(np.random.default_rng(3), (40.0, 40.0), 400, WalkerConfig(turning_rate=tau, margin_m=1.0))
        heading = np.unwrap(np.arctan2(*np.diff(xy, axis=0).T[::-1]))
        return float(np.mean(np.abs(np.diff(heading))))

    assert mean_turn(0.05) < mean_turn(0.15) < mean_turn(0.5)


def test_same_seed_same_walk() -> None:
    a = walk_2d(np.random.default_rng(11), ROOM, 200, WalkerConfig())
    b = walk_2d(np.random.default_rng(11), ROOM, 200, WalkerConfig())
    c = walk_2d(np.random.default_rng(12), ROOM, 200, WalkerConfig())
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_head_motion_is_continuous_with_bob_and_tilt(rng: np.random.Generator) -> None:
    cfg = WalkerConfig()
    motion = head_motion(rng, ROOM, 0.0, 10.0, cfg)
    t = np.linspace(0, 10, 1001)
    p = motion.position_m(t)
    assert p.shape == (1001, 3)
    speed = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) / np.diff(t)
    assert 0.6 < np.median(speed) < 1.1  # 0.03-0.04 m per step at 25 steps/s
    assert np.ptp(p[:, 2]) == pytest.approx(2 * cfg.bob_m, rel=0.1)
    roll, pitch = motion.tilt_rad(t)
    assert np.abs(roll).max() <= cfg.tilt_max_rad and np.abs(pitch).max() <= cfg.tilt_max_rad
    T = motion.T_room_from_board(5.0)
    assert T.rotation[2, 2] > np.cos(2 * cfg.tilt_max_rad)  # board faces up
    np.testing.assert_allclose(T.translation_m, motion.position_m(np.array([5.0]))[0])


def test_room_smaller_than_margin_is_refused(rng: np.random.Generator) -> None:
    with pytest.raises(ValueError, match="no space inside a margin"):
        walk_2d(rng, (0.7, 3.0), 10, WalkerConfig(margin_m=0.4))


# --- The optional acceleration bound (walker.max_accel_m_s2) ---------------------------------------------------

def _reference_walk(rng: np.random.Generator, room_size_m: tuple[float, float], n_steps: int, cfg: WalkerConfig,
                    keep_clear: tuple[KeepClear, ...] = ()) -> np.ndarray:
    """The supplement's walker as it was before the bound existed (a frozen copy, steering included)."""
    W, D = room_size_m
    m = cfg.margin_m
    lo, hi = np.array([m, m]), np.array([W - m, D - m])
    p = lo + rng.random(2) * (hi - lo)
    angle = rng.uniform(0, 2 * np.pi)
    v = np.array([np.cos(angle), np.sin(angle)])
    out = np.empty((n_steps, 2))
    step_m = cfg.step_max_m * cfg.speed_factor
    for i in range(n_steps):
        out[i] = p
        v = v + cfg.turning_rate * rng.normal(size=2)
        v = v / np.linalg.norm(v)
        for k in [k for k in keep_clear if k.i0 <= i <= k.i1]:
            dist, away = k.away(p)
            if dist < k.radius_m:
                v = away
                break
            ahead, _ = k.away(p + v * 6 * step_m)
            if ahead < k.radius_m and v @ away < 0:
                v = v - 1.5 * (v @ away) * away
        v = v / np.linalg.norm(v)
        for axis in range(2):
            if p[axis] + v[axis] * 6 * step_m < lo[axis] and v[axis] < 0:
                v[axis] = abs(v[axis]) * 0.5
            elif p[axis] + v[axis] * 6 * step_m > hi[axis] and v[axis] > 0:
                v[axis] = -abs(v[axis]) * 0.5
        if np.linalg.norm(v) < 1e-6:
            v = (lo + hi) / 2 - p
        v = v / np.linalg.norm(v)
        p = p + v * rng.uniform(cfg.step_min_m, cfg.step_max_m) * cfg.speed_factor
    return out


# The ceiling camera's line of sight to the light, from the middle of the room to the wall y = 0 (a grid take's).
STRIP = KeepClear(60, 130, np.array([2.0, 1.5]), np.array([2.0, 0.3]), 0.38)


@pytest.mark.parametrize("speed_factor", [1.0, 2.3])
def test_without_the_bound_the_walk_is_the_supplement_walker_bit_for_bit(speed_factor: float) -> None:
    assert WalkerConfig().max_accel_m_s2 is None  # off by default: presets and session.yaml files walk as before
    cfg = WalkerConfig(speed_factor=speed_factor)
    for seed in range(4):
        old = _reference_walk(np.random.default_rng(seed), ROOM, 250, cfg, (STRIP,))
        trace: list[str] = []
        new = walk_2d(np.random.default_rng(seed), ROOM, 250, cfg, (STRIP,), trace=trace)
        assert old.tobytes() == new.tobytes()
        assert walk_2d(np.random.default_rng(seed), ROOM, 250, cfg, (STRIP,)).tobytes() == old.tobytes()
        assert len(trace) == 250 and set(trace) <= {"jitter", "wall", "clear"}


def test_the_bound_takes_the_same_draws() -> None:
    # The same number of draws in the same order: whatever follows the walk in a take draws the same numbers.
    free, bounded = np.random.default_rng(5), np.random.default_rng(5)
    walk_2d(free, ROOM, 200, WalkerConfig(speed_factor=2.3), (STRIP,))
    walk_2d(bounded, ROOM, 200, WalkerConfig(speed_factor=2.3, max_accel_m_s2=4.0), (STRIP,))
    assert free.random() == bounded.random()


def test_bounded_runner_stays_in_the_margin_box_and_out_of_the_strip() -> None:
    cfg = WalkerConfig(speed_factor=2.3, max_accel_m_s2=4.0)
    lo, hi = cfg.margin_m, np.array(ROOM) - cfg.margin_m
    for seed in range(10):  # 300 seeds pass too (a minute)
        trace: list[str] = []
        xy = walk_2d(np.random.default_rng(seed), ROOM, 150, cfg, (STRIP,), trace=trace)
        assert np.all(xy >= lo) and np.all(xy <= hi), seed  # no step past the margin, not even one
        assert _distance_to_segment(xy[STRIP.i0:STRIP.i1 + 1], STRIP.a_m, STRIP.b_m).min() >= STRIP.radius_m, seed
        # Escapes suffice: the last resort (braking and turning in, or a step cut short) only at a start that
        # leaves no escape (at a wall, or in the strip's way), never after the strip starts.
        assert "stop" not in trace[STRIP.i0:], seed


def test_bounded_runner_turns_and_accelerates_like_a_person() -> None:
    def motion_stats(accel: float | None) -> tuple[float, float, float]:
        cfg = WalkerConfig(speed_factor=2.3, max_accel_m_s2=accel)
        motion = head_motion(np.random.default_rng(2), ROOM, 0.0, 6.0, cfg)
        t = np.arange(1.0, 6.0, 1 / 30)  # a 30 fps camera, after the start
        rate_deg = np.abs(np.degrees(np.diff(np.unwrap(motion.yaw_rad(t)))))
        acc = np.linalg.norm(np.asarray(motion.spline_xy(t, 2)), axis=1)
        return float(rate_deg.max()), float(acc.max()), float(np.median(motion.velocity_m_s(t)[:, 0] ** 2
                                                                         + motion.velocity_m_s(t)[:, 1] ** 2) ** 0.5)

    rate, acc, pace = motion_stats(4.0)
    # At most the fastest turn (180 deg/s: 6 deg per frame) and about the bound on each of the two components.
    assert rate < 8.0 and acc < 2 * 4.0
    assert pace > 1.5  # still running
    free_rate, free_acc, _ = motion_stats(None)
    assert free_rate > 3 * rate and free_acc > 3 * acc  # the supplement's walker at 2.3x does not


def test_the_bound_is_checked_with_a_clear_message(tmp_path: Path) -> None:
    assert build_config("default", overrides={"walker": {"max_accel_m_s2": None}}).walker.max_accel_m_s2 is None
    assert build_config("default", overrides={"walker": {"max_accel_m_s2": 4}}).walker.max_accel_m_s2 == 4.0
    path = tmp_path / "sim.yaml"
    path.write_text("walker:\n  speed_factor: 2.3\n  max_accel_m_s2: 0\n")
    with pytest.raises(ConfigError) as info:
        build_config("default", file=path)
    assert str(path) in str(info.value) and "walker.max_accel_m_s2" in str(info.value)
    assert "a number > 0 (m/s^2) or null" in str(info.value)
