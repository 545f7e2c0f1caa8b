"""The supplement's random walker and the head-board motion on top of it.

A walker steps ``step_hz`` times a second: the direction changes by ``v <- v + tau * dv`` with
a random ``dv`` (turning rate ``tau`` = 0.15), each step is U(0.03, 0.04) m long, and the walk
is kept inside the room with a margin by turning away from the walls. The steps are joined by a
cubic spline so that cameras at any rate can sample the same continuous motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.interpolate import CubicSpline

from calibration.room import RigidTransform, rotation_from_rpy
from nlos_core.config import check, non_negative, positive
from rig.session.manifest import WALKING_MARGIN_M


@dataclass(frozen=True)
class WalkerConfig:
    """The supplement's walker (Sec. 1.2) plus the head's height, bob and tilt."""

    turning_rate: float = field(default=0.15, metadata=non_negative())
    step_min_m: float = field(default=0.03, metadata=positive())
    step_max_m: float = field(default=0.04, metadata=positive())
    step_hz: float = field(default=25.0, metadata=positive())
    # The walking area session.yaml defaults to is the room less the same margin (rig check measures it).
    margin_m: float = field(default=WALKING_MARGIN_M, metadata=non_negative())
    # While the pulses fire (and from a second before), the walker keeps this far beyond reach of the ceiling
    # camera's line of sight to the pulse light, as lab staff ask: nobody in front of the light at a mark.
    # null: no such care (the walk may take the walker in front of the light).
    light_clearance_m: float | None = field(default=0.1, metadata=non_negative())
    head_height_m: float = field(default=1.75, metadata=positive())
    bob_m: float = field(default=0.015, metadata=non_negative())
    gait_hz: float = field(default=1.8, metadata=positive())
    tilt_max_rad: float = field(default=0.08, metadata=check(lambda v: 0 <= v < 0.5, "an angle in [0, 0.5) rad"))
    board_yaw_offset_rad: float = 0.0
    # The subject's pace: every step this many times the supplement's length (1.6: a brisk walk, 2.3: running).
    speed_factor: float = field(default=1.0, metadata=check(lambda v: 0 < v <= 5, "a factor in (0, 5]"))

    def __post_init__(self) -> None:
        if self.step_max_m < self.step_min_m:
            raise ValueError(f"step_max_m ({self.step_max_m}) must be >= step_min_m ({self.step_min_m})")


@dataclass(frozen=True)
class KeepClear:
    """A strip of floor the walker keeps out of from step ``i0`` to ``i1``: the points within ``radius_m`` of the
    segment ``a_m`` -> ``b_m`` (2,) m (e.g. under the ceiling camera's line of sight to the pulse light)."""

    i0: int
    i1: int
    a_m: np.ndarray
    b_m: np.ndarray
    radius_m: float

    def away(self, p: np.ndarray) -> tuple[float, np.ndarray]:
        """-> (distance m of ``p`` (2,) from the segment, unit direction (2,) from the segment to ``p``)."""
        d = self.b_m - self.a_m
        s = float(np.clip((p - self.a_m) @ d / max(float(d @ d), 1e-12), 0.0, 1.0))
        off = p - (self.a_m + s * d)
        dist = float(np.linalg.norm(off))
        if dist < 1e-9:  # on the axis: step off it sideways
            off = np.array([-d[1], d[0]])
            dist = 0.0
        return dist, off / max(float(np.linalg.norm(off)), 1e-12)


def walk_2d(rng: np.random.Generator, room_size_m: tuple[float, float], n_steps: int,
            cfg: WalkerConfig, keep_clear: tuple[KeepClear, ...] = ()) -> np.ndarray:
    """-> (n_steps, 2) float m: positions of the walker in the room's floor plane, one per step.

    While a ``keep_clear`` strip is active the walker turns away from it as from a wall (and walks straight out
    of it if it stands inside); the random draws are the same with or without, so the walk only differs where
    it would have entered a strip.
    """
    W, D = room_size_m
    m = cfg.margin_m
    if 2 * m >= W or 2 * m >= D:
        raise ValueError(f"room {W} x {D} m leaves no space inside a margin of {m} m")
    lo, hi = np.array([m, m]), np.array([W - m, D - m])
    p = lo + rng.random(2) * (hi - lo)
    angle = rng.uniform(0, 2 * np.pi)
    v = np.array([np.cos(angle), np.sin(angle)])
    out = np.empty((n_steps, 2))
    for i in range(n_steps):
        out[i] = p
        v = v + cfg.turning_rate * rng.normal(size=2)
        v = _steer_clear(p, v, [k for k in keep_clear if k.i0 <= i <= k.i1], cfg.step_max_m * cfg.speed_factor)
        v = _steer_inside(p, v, lo, hi, cfg.step_max_m * cfg.speed_factor)
        v = v / np.linalg.norm(v)
        p = p + v * rng.uniform(cfg.step_min_m, cfg.step_max_m) * cfg.speed_factor
    return out


def _steer_clear(p: np.ndarray, v: np.ndarray, strips: list[KeepClear], step_m: float) -> np.ndarray:
    """Turn the direction away from any active strip that the next steps would enter (straight out if inside)."""
    look = 6 * step_m
    v = v / np.linalg.norm(v)
    for k in strips:
        dist, out = k.away(p)
        if dist < k.radius_m:
            return out  # inside: the shortest way out
        ahead, _ = k.away(p + v * look)
        if ahead < k.radius_m and v @ out < 0:
            v = v - 1.5 * (v @ out) * out  # reflect the part heading in, and a little more
    return v


def _steer_inside(p: np.ndarray, v: np.ndarray, lo: np.ndarray, hi: np.ndarray, step_m: float) -> np.ndarray:
    """Turn the direction away from any wall of the margin box that the next steps would cross."""
    look = 6 * step_m
    v = v / np.linalg.norm(v)
    for axis in range(2):
        if p[axis] + v[axis] * look < lo[axis] and v[axis] < 0:
            v[axis] = abs(v[axis]) * 0.5
        elif p[axis] + v[axis] * look > hi[axis] and v[axis] > 0:
            v[axis] = -abs(v[axis]) * 0.5
    if np.linalg.norm(v) < 1e-6:
        v = (lo + hi) / 2 - p
    return v


@dataclass(frozen=True)
class Hold:
    """The walker stands at ``xy_m`` from ``t0_s`` to ``t1_s`` (either may be infinite), walking there and away
    over ``blend_s`` on either side (a smooth step between the walk and the spot)."""

    xy_m: tuple[float, float]
    t0_s: float
    t1_s: float
    blend_s: float = 3.0

    def weight(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) s -> (weight of the spot (N,) in [0, 1], its time derivative (N,) 1/s)."""
        t = np.asarray(t_s, float)
        # x runs 0 -> 1 over the blend before t0, is 1 while held, 1 -> 0 over the blend after t1.
        before = (t - (self.t0_s - self.blend_s)) / self.blend_s
        after = 1.0 - (t - self.t1_s) / self.blend_s
        x = np.clip(np.minimum(before, after), 0.0, 1.0)
        dx = np.where((before < after) & (before > 0) & (before < 1), 1.0 / self.blend_s,
                      np.where((after <= before) & (after > 0) & (after < 1), -1.0 / self.blend_s, 0.0))
        return x * x * (3 - 2 * x), 6 * x * (1 - x) * dx


class BoardMotion(Protocol):
    """What the ceiling renderer needs of a motion: the head board's pose at any instant."""

    def T_room_from_board(self, t_s: float) -> RigidTransform: ...


@dataclass(frozen=True)
class HeadMotion:
    """Continuous motion of the head board: position, yaw and tilt as functions of time (s).

    With a ``hold`` the walker leaves the walk to stand at one spot for a while (the heading still follows the
    walk: a person standing looks about).
    """

    spline_xy: CubicSpline
    t0_s: float
    t1_s: float
    cfg: WalkerConfig
    phase: float
    hold: Hold | None = None

    def _xy(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) s (clipped) -> (floor position (N, 2) m, velocity (N, 2) m/s)."""
        xy, v = np.asarray(self.spline_xy(t)), np.asarray(self.spline_xy(t, 1))
        if self.hold is None:
            return xy, v
        w, dw = self.hold.weight(t)
        spot = np.asarray(self.hold.xy_m, float)
        return xy + w[:, None] * (spot - xy), (1 - w)[:, None] * v + dw[:, None] * (spot - xy)

    def position_m(self, t_s: np.ndarray) -> np.ndarray:
        """(N,) s -> (N, 3) m: board origin in the room frame."""
        t = np.clip(np.asarray(t_s, float), self.t0_s, self.t1_s)
        xy, _ = self._xy(t)
        bob = self.cfg.bob_m * np.sin(2 * np.pi * 2 * self.cfg.gait_hz * t + self.phase)
        return np.column_stack([xy, self.cfg.head_height_m + bob])

    def velocity_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """(N,) s -> (N, 2) m/s: floor-plane velocity."""
        t = np.clip(np.asarray(t_s, float), self.t0_s, self.t1_s)
        return self._xy(t)[1]

    def yaw_rad(self, t_s: np.ndarray) -> np.ndarray:
        """(N,) s -> (N,) rad: heading of the walk plus the board's mounting offset."""
        t = np.clip(np.asarray(t_s, float), self.t0_s, self.t1_s)
        v = np.asarray(self.spline_xy(t, 1))
        return np.arctan2(v[:, 1], v[:, 0]) + self.cfg.board_yaw_offset_rad

    def tilt_rad(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) s -> (roll (N,), pitch (N,)) rad: the head's sway with the gait."""
        t = np.asarray(t_s, float)
        a = self.cfg.tilt_max_rad
        w = 2 * np.pi * self.cfg.gait_hz
        roll = 0.6 * a * np.sin(w * t + self.phase) + 0.4 * a * np.sin(0.31 * w * t + 2 * self.phase)
        pitch = 0.5 * a * np.sin(2 * w * t + 0.5 + self.phase) + 0.3 * a * np.sin(0.17 * w * t)
        return roll, pitch

    def T_room_from_board(self, t_s: float) -> RigidTransform:
        """The head board's pose at time ``t_s``: board u, v in the horizontal plane, w up."""
        t = np.array([t_s])
        roll, pitch = self.tilt_rad(t)
        R = rotation_from_rpy(float(roll[0]), float(pitch[0]), float(self.yaw_rad(t)[0]))
        return RigidTransform(R, self.position_m(t)[0])


def head_motion(rng: np.random.Generator, room_size_m: tuple[float, float], t0_s: float, t1_s: float,
                cfg: WalkerConfig, keep_clear: tuple[tuple[float, float, np.ndarray, np.ndarray, float], ...] = ()
                ) -> HeadMotion:
    """A random walk covering ``[t0_s, t1_s]`` as continuous head-board motion.

    ``keep_clear``: (from s, to s, a (2,) m, b (2,) m, radius m) strips of floor the walk keeps out of then.
    """
    n = int(np.ceil((t1_s - t0_s) * cfg.step_hz)) + 2
    strips = tuple(KeepClear(int(np.floor((f - t0_s) * cfg.step_hz)), int(np.ceil((t - t0_s) * cfg.step_hz)),
                             np.asarray(a, float), np.asarray(b, float), r) for f, t, a, b, r in keep_clear)
    xy = walk_2d(rng, room_size_m, n, cfg, strips)
    t = t0_s + np.arange(n) / cfg.step_hz
    return HeadMotion(CubicSpline(t, xy), t0_s, float(t[-1]), cfg, float(rng.uniform(0, 2 * np.pi)))
