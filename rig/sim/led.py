"""The pulse light in the simulated room: where a lab stands it, and when the walker hides it from the ceiling.

A lab puts the LED where nobody walks and both cameras see it. By default it stands on the relay wall
(3 cm in front of it: outside the walking area, which is the room less ``walker.margin_m``), near the
top left corner of the wall camera's view, as high as that view allows: the higher it is, the
nearer the wall the ceiling camera's line of sight to it passes over the walkers' heads, so only a
walker at the very edge of the walking area, right in front of it, can come between.

The ceiling camera's view of the light is blocked where the walker's body is on the straight line
from the camera's centre to the LED: the shoulders, the head board and a hand over it (the layers the
ceiling renderer draws, in the same places) and the torso under the shoulders. The wall camera
never sees the walker (that is the premise of non-line-of-sight tracking: the walker is hidden from
it), so nothing of the walker comes between it and the light.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from calibration.boards import MarkerBoard
from calibration.room import RigidTransform
from nlos_core.errors import ConfigError
from rig.sim.ceiling import TORSO_RADIUS_M, Occlusion, layer_covers, person_layers, torso_blocks_segment
from rig.sim.render import board_texture
from rig.sim.walker import HeadMotion, Hold
from rig.sim.wall import WallConfig, wall_view

#: The LED stands this far in front of the relay wall.
LED_OFF_WALL_M = 0.03
#: Where in the wall camera's view the default LED is: fractions of the view's half width (left of the
#: centre) and half height (above it); inside the view with a margin.
_VIEW_U, _VIEW_V = -0.85, 0.8
#: A mark's pulses and this much before and after them: the frames the sync measures the pulse against.
MARK_PAD_S = 0.3
#: The walker keeps clear of the light's line of sight from this long before a mark's window.
CLEAR_AHEAD_S = 1.0
#: How far the walker's body reaches from the head board's origin, horizontally (shoulders' half width, with the
#: board's corners and a hand inside it), plus a little for the head's tilt.
BODY_REACH_M = 0.28


@dataclass(frozen=True)
class PulseLightConfig:
    """Where the pulse LED stands and, for tests, a mark at which the walker stands in front of it."""

    # [x, y, z] m in the room; None: on the relay wall, high in the wall camera's view (see the module's text).
    position_m: tuple[float, float, float] | None = None
    # "start" or "stop": the walker stands between the ceiling camera and the light during that mark (from a
    # little before its first pulse to a little after its last), so the ceiling sees that mark's pulses blocked
    # and `rig process` refuses the take. "none": the walk goes wherever the walker takes it.
    occlude_mark: Literal["none", "start", "stop"] = "none"


def default_position(wall: WallConfig, room_size_m: tuple[float, float]) -> np.ndarray:
    """-> (3,) m: the default LED position for this wall camera and room (see the module's text)."""
    centre, half_w, half_h = wall_view(wall, room_size_m)
    return centre + np.array([_VIEW_U * half_w, LED_OFF_WALL_M, _VIEW_V * half_h])


def led_position(cfg: PulseLightConfig, wall: WallConfig, room_size_m: tuple[float, float]) -> np.ndarray:
    """-> (3,) m: ``cfg.position_m``, or the default placement."""
    if cfg.position_m is None:
        return default_position(wall, room_size_m)
    return np.asarray(cfg.position_m, float)


def in_walking_area(xy_m: np.ndarray, room_size_m: tuple[float, float], margin_m: float) -> bool:
    """Whether the floor point ``xy_m`` (2,) lies in the walking area (the room less ``margin_m`` all round)."""
    W, D = room_size_m
    x, y = float(xy_m[0]), float(xy_m[1])
    return margin_m <= x <= W - margin_m and margin_m <= y <= D - margin_m


def board_extent_m(board: MarkerBoard) -> tuple[float, float, float, float]:
    """The printed head board's rectangle (u0, u1, v0, v1) m, as the ceiling renderer draws it."""
    return board_texture(board, px_per_m=200.0).extent_m


def view_blocked(T_room_from_board: RigidTransform, camera_m: np.ndarray, led_m: np.ndarray,
                 board_extent: tuple[float, float, float, float], hands_uv_m: tuple[tuple[float, ...], ...] = (),
                 grow_m: float = 0.0) -> bool:
    """Whether the walker with the head board at ``T_room_from_board`` is on the line from ``camera_m`` (3,) to
    ``led_m`` (3,): a layer the ceiling camera draws (grown by ``grow_m``) or the torso."""
    for layer in person_layers(board_extent, hands_uv_m):
        T_room_from_plane = T_room_from_board.compose(RigidTransform(np.eye(3), np.array([0.0, 0.0, layer[0]])))
        ends = T_room_from_plane.inverse().apply(np.stack([camera_m, led_m]))
        wa, wb = float(ends[0, 2]), float(ends[1, 2])
        if wa * wb > 0:
            continue  # both on the same side of the layer's plane
        s = wa / (wa - wb) if wa != wb else 0.0
        if bool(layer_covers(layer, ends[0, :2] + s * (ends[1, :2] - ends[0, :2]), grow_m)):
            return True
    return torso_blocks_segment(T_room_from_board.translation_m, camera_m, led_m, TORSO_RADIUS_M + grow_m)


def mark_windows_s(pulses_s: np.ndarray, per_mark: int, pad_s: float = MARK_PAD_S) -> list[tuple[float, float]]:
    """(P, 2) pulse [on, off] s, ``per_mark`` pulses a mark -> per mark (from, to) s, padded by ``pad_s``."""
    pulses = np.asarray(pulses_s, float).reshape(-1, per_mark, 2)
    return [(float(m[0, 0]) - pad_s, float(m[-1, 1]) + pad_s) for m in pulses]


def blocked_fraction(motion: HeadMotion, occlusions: Sequence[Occlusion], board: MarkerBoard, camera_m: np.ndarray,
                     led_m: np.ndarray, window_s: tuple[float, float], step_s: float = 0.01,
                     grow_m: float = 0.0) -> float:
    """The fraction of instants (every ``step_s``) in ``window_s`` at which the walker blocks the ceiling camera's
    view of the light."""
    extent = board_extent_m(board)
    ids = list(board.ids)
    times = np.arange(window_s[0], window_s[1] + 1e-9, step_s)
    # Only a walker near the floor under the reachable part of the line can block it: test those instants.
    strip = line_of_sight_strip(camera_m, led_m, motion.cfg.head_height_m + motion.cfg.bob_m + 0.1)
    if strip is None:
        return 0.0
    xy = motion.position_m(times)[:, :2]
    a, d = strip[0], strip[1] - strip[0]
    s = np.clip((xy - a) @ d / max(float(d @ d), 1e-12), 0.0, 1.0)
    near = np.linalg.norm(xy - (a + s[:, None] * d), axis=1) < BODY_REACH_M + 0.2 + grow_m
    hits = 0
    for t in times[near]:
        hands = tuple(tuple(board.centers_m[ids.index(o.marker_id)]) for o in occlusions if o.t0_s <= t < o.t1_s)
        hits += view_blocked(motion.T_room_from_board(float(t)), camera_m, led_m, extent, hands, grow_m)
    return hits / len(times)


def line_of_sight_strip(camera_m: np.ndarray, led_m: np.ndarray, top_m: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The floor under the part of the camera's line of sight to the light that a walker of height ``top_m`` can
    reach -> (a (2,), b (2,)) m, a segment from below the light to below where the line passes ``top_m``; None
    where the light is above the walkers."""
    cz, lz = float(camera_m[2]), float(led_m[2])
    if lz >= top_m or cz <= top_m:
        return None
    cross = led_m[:2] + (top_m - lz) / (cz - lz) * (camera_m[:2] - led_m[:2])
    return np.asarray(led_m[:2], float), np.asarray(cross, float)


def keep_clear_strips(camera_m: np.ndarray, led_m: np.ndarray, top_m: float, marks_s: Sequence[tuple[float, float]],
                      clearance_m: float) -> tuple[tuple[float, float, np.ndarray, np.ndarray, float], ...]:
    """The walker's keep-clear strips (``walker.head_motion``'s ``keep_clear``): one per mark, from
    ``CLEAR_AHEAD_S`` before its window to its end, ``BODY_REACH_M + clearance_m`` round the line of sight."""
    strip = line_of_sight_strip(camera_m, led_m, top_m)
    if strip is None:
        return ()
    return tuple((t0 - CLEAR_AHEAD_S, t1, strip[0], strip[1], BODY_REACH_M + clearance_m) for t0, t1 in marks_s)


def stand_in_front(camera_m: np.ndarray, led_m: np.ndarray, head_height_m: float,
                   room_size_m: tuple[float, float]) -> np.ndarray:
    """-> (2,) m: where a walker stands to put the head board on the ceiling camera's line of sight to the light.

    Refuses (ConfigError naming ``pulse_light.occlude_mark``) a light that no walker in the room can hide.
    """
    key = "pulse_light.occlude_mark"
    cz, lz = float(camera_m[2]), float(led_m[2])
    if not lz < head_height_m < cz:
        raise ConfigError("simulator settings", key, f"the light at {lz:.2f} m is not below the head board "
                          f"({head_height_m:.2f} m): no walker can stand between it and the ceiling camera")
    xy = led_m[:2] + (head_height_m - lz) / (cz - lz) * (camera_m[:2] - led_m[:2])
    W, D = room_size_m
    r = TORSO_RADIUS_M
    if not (r <= xy[0] <= W - r and r <= xy[1] <= D - r):
        raise ConfigError("simulator settings", key, f"the spot in front of the light, {np.round(xy, 2).tolist()} m, "
                          f"is outside the {W} x {D} m room")
    return np.asarray(xy, float)


def hold_for_mark(spot_xy_m: np.ndarray, window_s: tuple[float, float], mark: str) -> Hold:
    """The walker stands at the spot through the mark's window: from the start of the take for the start mark,
    to its end for the stop mark (so that the walk there and away stays at a walking pace)."""
    t0, t1 = (-np.inf, window_s[1]) if mark == "start" else (window_s[0], np.inf)
    return Hold((float(spot_xy_m[0]), float(spot_xy_m[1])), t0, t1)
