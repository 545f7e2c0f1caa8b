"""The supplement's random walker and the head-board motion on top of it.

A walker steps ``step_hz`` times a second: the direction changes by ``v <- v + tau * dv`` with
a random ``dv`` (turning rate ``tau`` = 0.15), each step is U(0.03, 0.04) m long, and the walk
is kept inside the room with a margin by turning away from the walls. The steps are joined by a
cubic spline so that cameras at any rate can sample the same continuous motion.
"""

from __future__ import annotations

import math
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
    # A person's bound on the walk's horizontal acceleration, m/s^2 (null: the supplement's walker, unchanged).
    # When set, the lateral (turning) and the along-path acceleration each stay within it, built up over
    # RAMP_S; to turn away from a wall or a keep-clear strip the walker brakes (to the pace where the bound
    # turns it at TURN_MAX_RAD_S) and turns early enough to stay inside the margin box and out of the strips
    # (_walk_bounded). Without it the heading jitter (turning_rate per
    # step, whatever the pace) and the one-step reflection at the walls give a 2.3x "runner" up to 170 degrees
    # of turn within a frame and over 100 m/s^2, which nobody runs (benchmarks/walker_motion.py).
    # What people do: a walker's comfortable turn is about 1-2 m/s^2; a sprinter on a 400 m track's bend
    # (about 9 m/s on a 36.5 m radius) 2.2 m/s^2; sharp cuts in field sports reach 5-10 m/s^2, about the
    # shoe's grip (0.5-1 g). The benchmarks' brisk and running walkers use 4 m/s^2: a firm jogger's turn (at
    # 2 m/s a 1 m radius, 115 deg/s), within the grip with room to spare. Left then, at 1.6x and 2.3x: at most
    # about 7 degrees of heading per 30 fps frame (217 deg/s, braked to turn away from a wall) and 6 m/s^2 in
    # all; at 1x (0.87 m/s, where the bound allows 260 deg/s) 9.5 degrees per frame.
    max_accel_m_s2: float | None = field(default=None, metadata=positive("a number > 0 (m/s^2) or null"))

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
            cfg: WalkerConfig, keep_clear: tuple[KeepClear, ...] = (), trace: list[str] | None = None
            ) -> np.ndarray:
    """-> (n_steps, 2) float m: positions of the walker in the room's floor plane, one per step.

    While a ``keep_clear`` strip is active the walker turns away from it as from a wall (and walks straight out
    of it if it stands inside); the random draws are the same with or without, so the walk only differs where
    it would have entered a strip. With ``cfg.max_accel_m_s2`` the walk is a person's (``_walk_bounded``).
    ``trace``: filled with one word per step saying what set its direction (``jitter``, ``clear``: a keep-clear
    strip, ``wall``: the margin box; with the bound: an escape step while a strip is in force or not, and
    ``stop``: no escape was left, the walker brakes and turns out of the strip or towards the middle, or a step
    cut short at the margin box, the last resort).
    """
    W, D = room_size_m
    m = cfg.margin_m
    if 2 * m >= W or 2 * m >= D:
        raise ValueError(f"room {W} x {D} m leaves no space inside a margin of {m} m")
    lo, hi = np.array([m, m]), np.array([W - m, D - m])
    p = lo + rng.random(2) * (hi - lo)
    angle = rng.uniform(0, 2 * np.pi)
    v = np.array([np.cos(angle), np.sin(angle)])
    if cfg.max_accel_m_s2 is not None:
        return _walk_bounded(rng, p, v, lo, hi, n_steps, cfg, cfg.max_accel_m_s2, keep_clear, trace)
    out = np.empty((n_steps, 2))
    for i in range(n_steps):
        out[i] = p
        v = v + cfg.turning_rate * rng.normal(size=2)
        free = v
        v = _steer_clear(p, v, [k for k in keep_clear if k.i0 <= i <= k.i1], cfg.step_max_m * cfg.speed_factor)
        cleared = v
        v = _steer_inside(p, v, lo, hi, cfg.step_max_m * cfg.speed_factor)
        if trace is not None:
            trace.append("wall" if abs(_signed_angle(cleared, v)) > 1e-9 or np.linalg.norm(v) < 1e-6
                         else "clear" if abs(_signed_angle(free, cleared)) > 1e-9 else "jitter")
        v = v / np.linalg.norm(v)
        p = p + v * rng.uniform(cfg.step_min_m, cfg.step_max_m) * cfg.speed_factor
    return out


#: The bounded walker's turn while it brakes to turn away from a wall or strip, rad/s: a person turns round in
#: about a second. It sets the pace the walker brakes to (``a`` / this: 1.27 m/s at 4 m/s^2); a walker already
#: slower turns by the bound alone (``a`` / pace).
TURN_MAX_RAD_S = np.pi
#: How far (m) inside the margin box the bounded walker's escape turns keep, for the steps' discreteness.
ESCAPE_SLACK_M = 0.01
#: The time (s) the bounded walker takes to build up its full acceleration from none, sideways or along the
#: path: about a running stride. (Without it a clipped jitter of random sign would reverse the turn every
#: step, which no body does, and the spline through such a zigzag triples its acceleration.)
RAMP_S = 0.25


@dataclass
class _State:
    """The bounded walker after a step: position (2,) m, heading rad, pace m/s, lateral and along-path
    acceleration m/s^2 (lateral > 0: turning left)."""

    p: np.ndarray
    heading: float
    speed: float
    lat: float
    lon: float


def _advance(s: _State, lat: float, lon: float, dt: float, floor_m_s: float) -> _State:
    """One step of ``dt`` s with the accelerations ``lat``, ``lon`` m/s^2, the pace kept >= ``floor_m_s``."""
    speed = s.speed + lon * dt
    if speed < floor_m_s:  # braking ends at the floor
        speed, lon = floor_m_s, 0.0
    heading = s.heading + lat * dt / speed
    return _State(s.p + speed * dt * np.array([math.cos(heading), math.sin(heading)]), heading, speed, lat, lon)


def _toward(x: float, target: float, limit: float) -> float:
    """-> ``x`` moved towards ``target`` by at most ``limit`` (``target`` itself, exactly, once within reach)."""
    return target if abs(target - x) <= limit else x + math.copysign(limit, target - x)


def _walk_bounded(rng: np.random.Generator, p: np.ndarray, v: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  n_steps: int, cfg: WalkerConfig, accel_m_s2: float, keep_clear: tuple[KeepClear, ...],
                  trace: list[str] | None) -> np.ndarray:
    """``walk_2d`` with a person's acceleration bound: -> (n_steps, 2) m.

    The draws are the supplement's, in its order (the jitter, then the step length; whatever a take draws after
    the walk is unchanged), only their use differs. A free step's lateral acceleration moves towards what the
    jitter's turn would take, its along-path acceleration towards what the drawn step length would take,
    each within ``a`` and changing by at most ``a / RAMP_S`` per second. The step is taken only if the walker
    can still escape afterwards: brake to ``a / TURN_MAX_RAD_S`` (or keep its pace) while turning to one side
    at the full ``a``, the accelerations ramped the same way, then circle at that pace, all inside the margin
    box and out of the keep-clear strips. Otherwise the walker takes the first step of the gentlest escape
    from where it is; that escape's rest is an escape from the next step, so the walker never runs out of
    escapes once it has one (the supplement's steering, which reflects the direction within a step, is not
    used). Strips count from the time it takes to brake and turn away (about 2.5 s) before they start, so
    that the walker is out of a strip when it starts.
    """
    dt = 1.0 / cfg.step_hz
    a = accel_m_s2
    jerk = a / RAMP_S * dt  # the most an acceleration changes in a step, m/s^2
    v_full = cfg.step_max_m * cfg.speed_factor / dt
    levels = (a / TURN_MAX_RAD_S,)
    # Steps to get out of a strip's way from the full pace: the ramps, braking, half a turn at the braking pace.
    ahead = int(np.ceil((4 * RAMP_S + v_full / a + np.pi / TURN_MAX_RAD_S) / dt))
    box = (lo + ESCAPE_SLACK_M, hi - ESCAPE_SLACK_M)
    state = _State(p, float(np.arctan2(v[1], v[0])), 0.5 * (cfg.step_min_m + cfg.step_max_m) * cfg.speed_factor / dt,
                   0.0, 0.0)
    floor = 0.05 * v_full  # the slowest pace (a walker stopped at the margin starts again from it)
    out = np.empty((n_steps, 2))
    for i in range(n_steps):
        out[i] = state.p
        u = np.array([math.cos(state.heading), math.sin(state.heading)])
        w = u + cfg.turning_rate * rng.normal(size=2)
        drawn = rng.uniform(cfg.step_min_m, cfg.step_max_m) * cfg.speed_factor / dt  # the drawn pace, m/s
        strips = [k for k in keep_clear if k.i0 - ahead <= i <= k.i1]
        lat = _toward(state.lat, min(max(_signed_angle(u, w) * state.speed / dt, -a), a), jerk)
        lon = _toward(state.lon, min(max((drawn - state.speed) / dt, -a), a), jerk)
        nxt = _advance(state, lat, lon, dt, floor)
        word = "jitter"
        if _escape(nxt, a, jerk, dt, levels, floor, box, strips) is None:
            escape = _escape(state, a, jerk, dt, levels, floor, box, strips)
            if escape is None:  # none (at a start): out of a strip at the braking pace, else brake hard
                # turning towards the middle: slow, the walker soon has an escape again (a tight circle).
                inside = [k.away(state.p) for k in strips if k.away(state.p)[0] < k.radius_m]
                goal = _signed_angle(u, inside[0][1] if inside else (lo + hi) / 2 - state.p)
                target = (levels[-1] - state.speed) / dt if inside else -a
                nxt = _advance(state, _toward(state.lat, math.copysign(a, goal), jerk),
                               _toward(state.lon, min(max(target, -a), a), jerk), dt, floor)
                word = "stop"
            else:
                nxt = _escape_step(state, *escape, a, jerk, dt, floor)
                word = "clear" if strips else "wall"
        room = _room_ahead(state.p, nxt.p - state.p, lo, hi)
        if room < 1.0:  # the last resort: never past the margin (the walker stops at it; clipped for rounding)
            nxt = _State(np.clip(state.p + room * (nxt.p - state.p), lo, hi), nxt.heading, max(room * nxt.speed, floor),
                         0.0, 0.0)
            word = "stop"
        if trace is not None:
            trace.append(word)
        state = nxt
    return out


def _escape_step(s: _State, side: float, level: float | None, a: float, jerk: float, dt: float,
                 floor_m_s: float) -> _State:
    """The first step of the escape (``side``, ``level``) from ``s``: turn to ``side`` at ``a`` and brake to
    ``level`` m/s (None: neither brake nor speed up), the accelerations ramped by ``jerk`` per step."""
    braking = level is not None and s.speed > level
    return _advance(s, _toward(s.lat, side * a, jerk), _toward(s.lon, -a if braking else 0.0, jerk), dt,
                    level if braking and level is not None else floor_m_s)


def _escape(s: _State, a: float, jerk: float, dt: float, levels: tuple[float, ...], floor_m_s: float,
            box: tuple[np.ndarray, np.ndarray], strips: list[KeepClear]) -> tuple[float, float | None] | None:
    """-> (side +1 left / -1 right, pace m/s or None: the pace kept) of the gentlest escape from ``s`` that stays
    in ``box`` and out of ``strips``, or None when there is none.

    An escape (``_escape_step`` each step): the lateral acceleration ramps to ``a`` to one side, the along-path
    one to braking until the pace is down to the level (or to none), then a full circle at that pace is walked.
    The same escape from its next step is its rest, so an escape's first step keeps an escape.
    """
    level: float | None
    for level in (None, *[v for v in levels if v < s.speed]):
        for side in (1.0, -1.0):
            # _escape_step in plain floats (the same arithmetic, faster), leaving the box ends the escape early.
            lat, lon, speed, heading = s.lat, s.lon, s.speed, s.heading
            x, y = float(s.p[0]), float(s.p[1])
            xs, ys = [x], [y]  # where the escape starts, too: the step that led there is checked here
            inside = box[0][0] <= x <= box[1][0] and box[0][1] <= y <= box[1][1]
            for _ in range(1000):
                if not inside or (abs(lat - side * a) < 1e-9 and lon == 0.0
                                  and (level is None or speed <= level + 1e-9)):
                    break
                braking = level is not None and speed > level
                lat, lon = _toward(lat, side * a, jerk), _toward(lon, -a if braking else 0.0, jerk)
                floor = level if braking and level is not None else floor_m_s
                speed = speed + lon * dt
                if speed < floor:
                    speed, lon = floor, 0.0
                heading = heading + lat * dt / speed
                x, y = x + speed * dt * math.cos(heading), y + speed * dt * math.sin(heading)
                xs.append(x)
                ys.append(y)
                inside = box[0][0] <= x <= box[1][0] and box[0][1] <= y <= box[1][1]
            if not inside:
                continue
            xy = np.column_stack([xs, ys])
            t = _State(np.array([x, y]), heading, speed, lat, lon)
            # The circle's steps are a regular polygon's sides: its corners lie on a circle of this radius.
            turn = a * dt / t.speed
            radius = t.speed * dt / (2 * math.sin(turn / 2)) if turn < np.pi / 2 else 2 * t.speed * dt
            toward = t.heading + side * (np.pi / 2 + turn / 2) if turn < np.pi / 2 else t.heading
            centre = t.p + (radius if turn < np.pi / 2 else 0.0) * np.array([math.cos(toward), math.sin(toward)])
            if np.any(centre - radius < box[0]) or np.any(centre + radius > box[1]):
                continue
            if any(np.any(_distance_to_segment(xy, k.a_m, k.b_m) < k.radius_m)
                   or _distance_to_segment(centre[None], k.a_m, k.b_m)[0] < k.radius_m + radius for k in strips):
                continue
            return side, level
    return None


def _distance_to_segment(xy: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 2) m, segment ``a`` -> ``b`` (2,) m -> (N,) m: each point's distance from the segment."""
    d = b - a
    s = np.clip((xy - a) @ d / max(float(d @ d), 1e-12), 0.0, 1.0)
    return np.asarray(np.linalg.norm(xy - (a + s[:, None] * d), axis=1))


def _signed_angle(u: np.ndarray, w: np.ndarray) -> float:
    """-> the angle rad in (-pi, pi] that turns the direction ``u`` (2,) to ``w`` (2,), counter-clockwise > 0."""
    return float(np.arctan2(u[0] * w[1] - u[1] * w[0], u @ w))


def _room_ahead(p: np.ndarray, u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """-> how many times ``u`` (2,) m the walker at ``p`` (2,) m can go before it leaves the box ``lo``-``hi``."""
    room = np.inf
    for axis in range(2):
        if u[axis] > 1e-12:
            room = min(room, (hi[axis] - p[axis]) / u[axis])
        elif u[axis] < -1e-12:
            room = min(room, (lo[axis] - p[axis]) / u[axis])
    return max(float(room), 0.0)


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
