"""The supplement's walker: step lengths, turning, staying inside the room, reproducibility."""

from __future__ import annotations

import numpy as np
import pytest

from rig.sim.walker import WalkerConfig, head_motion, walk_2d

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
