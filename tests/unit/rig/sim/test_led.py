"""Where the simulator stands the pulse light, and when the walker comes between it and the ceiling camera.

Geometry only (no rendering): the walk, the cameras and the light's position are what ``rig simulate`` would use
for the same settings; tests/stages/test_simulate.py renders a blocked mark and shows `rig process` refusing it.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibration.room import RigidTransform, rotation_from_rpy
from nlos_core.errors import ConfigError
from rig.sim import led
from rig.sim.config import build_config
from rig.sim.session import plan_take, scene_geometry, take_rngs
from rig.sim.walker import Hold, WalkerConfig, head_motion
from rig.sim.wall import wall_camera, wall_view

WALKING_MARGIN_M = 0.4  # the walking area is the room less this (the walker's margin_m, the set-up checks' margin)


def _in_view(cam: object, T_room_from_cam: RigidTransform, point_m: np.ndarray, margin_px: float = 4.0) -> bool:
    px = cam.project(T_room_from_cam.inverse().apply(point_m[None]))[0]  # type: ignore[attr-defined]
    w, h = cam.size  # type: ignore[attr-defined]
    depth = T_room_from_cam.inverse().apply(point_m[None])[0, 2]
    return bool(depth > 0 and margin_px <= px[0] < w - margin_px and margin_px <= px[1] < h - margin_px)


@pytest.mark.parametrize("preset", ["default", "tiny", "example"])
@pytest.mark.parametrize("room", [None, (5.0, 3.5), (2.6, 2.2)])
def test_default_light_is_out_of_the_walking_area_and_in_both_views(preset: str, room: tuple[float, float] | None
                                                                    ) -> None:
    for seed in (0, 1, 2):
        cfg = build_config(preset, assignments={"seed": seed, **({"room_size_m": list(room)} if room else {})})
        geo = scene_geometry(cfg)
        assert not led.in_walking_area(geo.led_m[:2], cfg.room_size_m, WALKING_MARGIN_M)
        assert cfg.walker.margin_m == WALKING_MARGIN_M
        assert 0.0 < geo.led_m[1] < WALKING_MARGIN_M and 0.0 < geo.led_m[2] < cfg.walker.head_height_m
        assert _in_view(geo.ceiling_cam, geo.T_room_from_ceiling, geo.led_m), "not in the ceiling camera's view"
        wall_cam, T_room_from_wall = wall_camera(cfg.wall, cfg.room_size_m)
        assert _in_view(wall_cam, T_room_from_wall, geo.led_m), "not in the wall camera's view"
        # As high in the wall camera's view as it goes: its line of sight from the ceiling passes over the heads
        # close to the wall.
        centre, _, half_h = wall_view(cfg.wall, cfg.room_size_m)
        assert geo.led_m[2] > centre[2] + 0.5 * half_h


def _blocked_marks(assignments: dict[str, object], preset: str = "default") -> list[list[float]]:
    cfg = build_config(preset, assignments=assignments)
    geo = scene_geometry(cfg)
    return [plan_take(cfg, geo, rng).light_blocked for rng in take_rngs(cfg)[2]]


def test_eight_default_takes_keep_the_light_in_the_ceilings_view_at_every_mark() -> None:
    """``rig simulate OUT --takes 8`` (and another seed): nobody between the ceiling camera and the light."""
    for seed in (0, 1):
        blocked = _blocked_marks({"takes": 8, "seed": seed})
        assert sum(any(b) for b in blocked) == 0, blocked
    # The same takes with the light low on the wall (where it used to stand) and a walker who takes no care:
    # the check does find a walker in the way.
    cfg = build_config("default")
    centre, half_w, half_h = wall_view(cfg.wall, cfg.room_size_m)
    low = (centre + np.array([-0.85 * half_w, 0.03, -0.8 * half_h])).tolist()
    careless = _blocked_marks({"takes": 8, "pulse_light.position_m": low, "walker.light_clearance_m": None})
    assert sum(any(b) for b in careless) >= 1


def test_the_lossy_tiny_takes_that_were_refused_keep_the_light_in_view() -> None:
    """``rig simulate X --preset tiny --lossy --takes 2 --seed 5 --walk-s 12 --set wall.fps=20``."""
    blocked = _blocked_marks({"takes": 2, "seed": 5, "timing.walk_s": 12.0, "wall.fps": 20.0,
                              "wall.codec": "MJPG", "ceiling.codec": "MJPG"}, "tiny")
    assert blocked == [[0.0, 0.0], [0.0, 0.0]]


@pytest.mark.parametrize("mark", ["start", "stop"])
def test_occlude_mark_puts_the_walker_in_front_of_the_light_at_that_mark_only(mark: str) -> None:
    blocked = _blocked_marks({"takes": 3, "pulse_light.occlude_mark": mark}, "tiny")
    which = 0 if mark == "start" else 1
    for b in blocked:
        assert b[which] == 1.0 and b[1 - which] == 0.0


def test_view_blocked_by_the_board_on_the_line_and_not_beside_it() -> None:
    cfg = build_config("tiny")
    geo = scene_geometry(cfg)
    camera, light = geo.T_room_from_ceiling.translation_m, geo.led_m
    extent = led.board_extent_m(geo.head_board)
    spot = led.stand_in_front(camera, light, 1.75, cfg.room_size_m)
    for yaw in (0.0, 0.7, 2.0):
        R = rotation_from_rpy(0.05, -0.04, yaw)
        assert led.view_blocked(RigidTransform(R, np.array([*spot, 1.75])), camera, light, extent)
        inward = spot + 0.6 * (camera[:2] - spot) / np.linalg.norm(camera[:2] - spot)  # the line is over the head
        assert not led.view_blocked(RigidTransform(R, np.array([*inward, 1.75])), camera, light, extent)
        along = spot + np.array([0.5, 0.0])
        assert not led.view_blocked(RigidTransform(R, np.array([*along, 1.75])), camera, light, extent)
    # A light low on the wall is hidden by the torso of a walker standing where the line passes at 1 m, under
    # the shoulders (which are not on the line there).
    low = np.array([light[0], 0.03, 0.3])
    at_1m = low[:2] + (1.0 - 0.3) / (camera[2] - 0.3) * (camera[:2] - low[:2])
    body = np.array([*at_1m, 1.75])
    assert led.view_blocked(RigidTransform(np.eye(3), body), camera, low, extent)
    assert led.torso_blocks_segment(body, camera, low)
    assert not led.torso_blocks_segment(body + np.array([0.3, 0.0, 0.0]), camera, low)


def test_a_light_above_the_heads_cannot_be_occluded() -> None:
    cfg = build_config("tiny", assignments={"pulse_light.position_m": [1.0, 0.03, 2.2]})
    geo = scene_geometry(cfg)
    with pytest.raises(ConfigError, match=r"pulse_light\.occlude_mark: the light at 2\.20 m is not below"):
        led.stand_in_front(geo.T_room_from_ceiling.translation_m, geo.led_m, 1.75, cfg.room_size_m)


def test_a_hold_walks_to_the_spot_and_away_continuously() -> None:
    motion = head_motion(np.random.default_rng(4), (4.0, 3.0), 0.0, 12.0, WalkerConfig())
    spot = (2.0, 0.5)
    held = type(motion)(motion.spline_xy, motion.t0_s, motion.t1_s, motion.cfg, motion.phase,
                        Hold(spot, 5.0, 6.0))
    t = np.linspace(0.0, 12.0, 2401)
    p = held.position_m(t)
    np.testing.assert_allclose(p[(t >= 5.0) & (t <= 6.0), :2], np.tile(spot, (201, 1)), atol=1e-12)
    np.testing.assert_allclose(p[t < 2.0], motion.position_m(t[t < 2.0]))
    np.testing.assert_allclose(p[t > 9.0], motion.position_m(t[t > 9.0]))
    speed = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1) / np.diff(t)
    assert speed.max() < 2.5  # no jump
    v = held.velocity_m_s(t)
    mid = 0.5 * (t[1:] + t[:-1])
    np.testing.assert_allclose(np.diff(p[:, :2], axis=0) / np.diff(t)[:, None],
                               0.5 * (v[1:] + v[:-1]), atol=0.02)
    assert np.all(np.isfinite(held.yaw_rad(mid)))
