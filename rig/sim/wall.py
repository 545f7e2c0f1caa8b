"""The wall camera: a blank relay wall lit by the hidden room, changed faintly by the person.

Irradiance on the wall is computed on a coarse grid of wall points (it varies smoothly) and
interpolated to the image. Three physical paths depend on where the person stands:

- direct light from the ceiling lights (area lights, sampled), softly shadowed by the body;
- light bounced off the floor, partly blocked by the body (and dimmed where the body shadows it);
- light reflected by the body itself (a diffuse cylinder in the subject's outfit colour).

The person-dependent part is around a percent of the signal, well under the sensor noise of a
single pixel, as in the paper. The pulse LED stands on the wall in view (see ``rig.sim.led``) and
adds a spot and a glow over the wall in proportion to each row's exposure with the light on. The
walker is hidden from this camera (the premise of non-line-of-sight imaging), so nothing of the
walker comes between it and the LED.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform
from nlos_core.config import check, non_negative, positive
from rig.sim.ceiling import sensor_readout
from rig.sim.render import RayCaster, look_at

_WALL_NORMAL = np.array([0.0, 1.0, 0.0])  # the relay wall (y = 0) faces into the room


@dataclass(frozen=True)
class WallConfig:
    """The wall camera and the light in the hidden room."""

    width_px: int = field(default=320, metadata=positive())
    height_px: int = field(default=240, metadata=positive())
    fps: float = field(default=25.0, metadata=positive())
    codec: Literal["FFV1", "MJPG", "mp4v", "RAW"] = "FFV1"
    region_width_m: float = field(default=1.6, metadata=positive())
    region_bottom_m: float = field(default=0.2, metadata=non_negative())
    camera_distance_m: float = field(default=2.2, metadata=positive())
    mean_level_dn: float = field(default=120.0, metadata=check(lambda v: 10 <= v <= 230, "a level in 10..230 DN"))
    noise_sigma: float = field(default=2.0, metadata=non_negative())
    flicker_amplitude: float = field(default=0.0, metadata=check(lambda v: 0 <= v < 0.2, "a fraction in [0, 0.2)"))
    flicker_hz: float = field(default=0.35, metadata=positive())
    rolling_shutter_readout: float = field(default=0.0, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))
    timestamps: bool = False
    drop_prob: float = field(default=0.0, metadata=check(lambda v: 0 <= v < 0.5, "a probability in [0, 0.5)"))
    lights: int = field(default=3, metadata=check(lambda v: 1 <= v <= 6, "1..6 ceiling lights"))
    grid_px: int = field(default=10, metadata=check(lambda v: 2 <= v <= 64, "2..64 pixels between grid points"))
    # Light inter-reflected by the room's other walls and ceiling, relative to the direct light on the
    # wall; the person changes it little. Real rooms have much of it, which keeps shadows soft.
    ambient_ratio: float = field(default=2.0, metadata=non_negative())
    signal_gain: float = field(default=1.0, metadata=non_negative())


@dataclass(frozen=True)
class Person:
    """The walker as a diffuse vertical cylinder standing at ``xy_m``."""

    xy_m: np.ndarray
    height_m: float
    radius_m: float = 0.2
    albedo_bgr: tuple[float, float, float] = (0.3, 0.3, 0.3)


@dataclass(frozen=True)
class Lights:
    """Ceiling area lights as point samples: positions (L, 3) m, intensities (L, 3) BGR (W/sr, relative)."""

    positions_m: np.ndarray
    intensity_bgr: np.ndarray


def ceiling_lights(rng: np.random.Generator, room_size_m: tuple[float, float], ceiling_m: float,
                   count: int, samples: int = 4) -> Lights:
    """``count`` square area lights (0.6 m) on the ceiling, spread over the room, sampled."""
    W, D = room_size_m
    pos, inten = [], []
    for i in range(count):
        centre = np.array([W * (i + 0.5) / count + rng.uniform(-0.2, 0.2), D * rng.uniform(0.25, 0.75),
                           ceiling_m - 0.02])
        warm = rng.uniform(0.85, 1.0)
        for j in range(samples):
            offset = (np.array([(j % 2) - 0.5, (j // 2) - 0.5, 0.0]) * 0.6 if samples > 1 else np.zeros(3))
            pos.append(centre + offset)
            inten.append(np.array([warm, 0.5 * (1 + warm), 1.0]) / samples)
    return Lights(np.array(pos), np.array(inten))


def wall_view(cfg: WallConfig, room_size_m: tuple[float, float]) -> tuple[np.ndarray, float, float]:
    """The patch of relay wall the wall camera sees -> (centre (3,) m, half width m, half height m)."""
    W, _ = room_size_m
    half_height = cfg.region_width_m * cfg.height_px / cfg.width_px / 2
    return np.array([W / 2, 0.0, cfg.region_bottom_m + half_height]), cfg.region_width_m / 2, half_height


def wall_camera(cfg: WallConfig, room_size_m: tuple[float, float]) -> tuple[CameraIntrinsics, RigidTransform]:
    """The wall camera framing :func:`wall_view` from ``camera_distance_m`` -> (intrinsics, T_room_from_cam)."""
    centre, _, _ = wall_view(cfg, room_size_m)
    f = cfg.width_px * cfg.camera_distance_m / cfg.region_width_m
    K = np.array([[f, 0, cfg.width_px / 2 - 0.5], [0, f, cfg.height_px / 2 - 0.5], [0, 0, 1.0]])
    cam = CameraIntrinsics(cfg.width_px, cfg.height_px, K, np.zeros(5), "wall")
    cam_pos = centre + np.array([0.15, cfg.camera_distance_m, 0.05])
    return cam, look_at(cam_pos, centre, np.array([0.0, 0.0, 1.0]))


def _segment_blocked(a_m: np.ndarray, b_m: np.ndarray, person: Person, soft_m: float = 0.05) -> np.ndarray:
    """How much the body blocks each segment a -> b: (..., 3) m, (..., 3) m -> (...,) in [0, 1]."""
    d = b_m - a_m
    c = person.xy_m
    dxy = d[..., :2]
    denom = np.maximum(np.sum(dxy * dxy, axis=-1), 1e-12)
    s = np.clip(np.sum((c - a_m[..., :2]) * dxy, axis=-1) / denom, 0.0, 1.0)
    closest = a_m[..., :2] + s[..., None] * dxy
    dist = np.linalg.norm(closest - c, axis=-1)
    z = a_m[..., 2] + s * d[..., 2]
    within = (z > 0.0) & (z < person.height_m)
    return np.clip((person.radius_m + soft_m - dist) / (2 * soft_m), 0.0, 1.0) * within


def _direct(points_m: np.ndarray, normals: np.ndarray, lights: Lights, person: Person | None) -> np.ndarray:
    """Irradiance from the lights on surfaces: (N, 3) points, (N, 3) normals -> (N, 3) BGR."""
    to_light = lights.positions_m[None, :, :] - points_m[:, None, :]
    r2 = np.sum(to_light**2, axis=-1)
    r = np.sqrt(r2)
    cos_surface = np.clip(np.sum(to_light * normals[:, None, :], axis=-1) / r, 0.0, None)
    cos_light = np.clip(to_light[..., 2] / r, 0.0, None)  # lights face down
    g = cos_surface * cos_light / r2
    if person is not None:
        g = g * (1.0 - _segment_blocked(points_m[:, None, :], lights.positions_m[None, :, :], person))
    return g @ lights.intensity_bgr


@dataclass
class WallRenderer:
    """Renders wall frames; the empty room's light and the LED glow are computed once."""

    cfg: WallConfig
    room_size_m: tuple[float, float]
    ceiling_m: float
    lights: Lights
    rng: np.random.Generator
    led_room_m: np.ndarray
    floor_albedo: float = 0.35
    cam: CameraIntrinsics = field(init=False)
    T_room_from_cam: RigidTransform = field(init=False)
    led_px: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        cfg = self.cfg
        self.cam, self.T_room_from_cam = wall_camera(cfg, self.room_size_m)
        self.led_px = self.cam.project(self.T_room_from_cam.inverse().apply(self.led_room_m[None]))[0]
        self._setup_grid()
        self._setup_floor()
        self._empty = self._irradiance(None)
        empty = self._empty + cfg.ambient_ratio * float(np.mean(self._empty))
        self.gain = cfg.mean_level_dn / float(np.mean(empty) * 0.8)
        self.albedo = self._albedo()
        self.glow = self._led_glow(empty)

    def _setup_grid(self) -> None:
        """Wall points seen at the centres of a coarse pixel grid that cv2.resize maps onto the image."""
        cfg = self.cfg
        gw, gh = -(-cfg.width_px // cfg.grid_px), -(-cfg.height_px // cfg.grid_px)
        sx, sy = gw / cfg.width_px, gh / cfg.height_px
        K = self.cam.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        coarse = RayCaster(CameraIntrinsics(gw, gh, K, np.zeros(5)), supersample=1, grid_step=1)
        T_cam_from_wall = self.T_room_from_cam.inverse().compose(_T_room_from_wall())
        uv, _ = coarse.plane_uv(T_cam_from_wall)
        self.grid_shape = (gh, gw)
        self.points_m = np.column_stack([uv[..., 0].ravel(), np.zeros(gh * gw), uv[..., 1].ravel()]).astype(float)
        self.normals = np.tile(_WALL_NORMAL, (len(self.points_m), 1))

    def _setup_floor(self) -> None:
        W, D = self.room_size_m
        xs, ys = np.arange(0.25, W, 0.5), np.arange(0.25, D, 0.5)
        fx, fy = np.meshgrid(xs, ys)
        self.floor_m = np.column_stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)])
        self.floor_area_m2 = 0.25

    def _irradiance(self, person: Person | None) -> np.ndarray:
        """(N, 3) BGR irradiance at the wall grid points with ``person`` in the room (or empty)."""
        E = _direct(self.points_m, self.normals, self.lights, person)
        up = np.tile([0.0, 0.0, 1.0], (len(self.floor_m), 1))
        floor_radiance = self.floor_albedo / np.pi * _direct(self.floor_m, up, self.lights, person)
        E += _transfer(self.floor_m, up, floor_radiance * self.floor_area_m2, self.points_m, self.normals, person)
        if person is not None:
            pts, nrm, area = _body_patches(person)
            body_radiance = np.asarray(person.albedo_bgr) / np.pi * _direct(pts, nrm, self.lights, None)
            E += _transfer(pts, nrm, body_radiance * area[:, None], self.points_m, self.normals, None)
        return E

    def _albedo(self) -> np.ndarray:
        """(H, W, 1) float32 paint albedo: slow blotches and fine grain, fixed for the session."""
        h, w = self.cfg.height_px, self.cfg.width_px
        blurred = np.asarray(cv2.GaussianBlur(self.rng.normal(0, 1, (h, w)).astype(np.float32), (0, 0), w / 12))
        slow = blurred / max(float(np.std(blurred)), 1e-6)
        grain = self.rng.normal(0, 1, (h, w)).astype(np.float32)
        return (0.8 * (1 + 0.015 * slow + 0.004 * grain))[..., None]

    def _upsample(self, grid_values: np.ndarray) -> np.ndarray:
        gh, gw = self.grid_shape
        img = grid_values.reshape(gh, gw, 3).astype(np.float32)
        return cv2.resize(img, (self.cfg.width_px, self.cfg.height_px), interpolation=cv2.INTER_CUBIC)

    def _led_glow(self, empty: np.ndarray) -> np.ndarray:
        """(H, W, 3) DN added with the LED fully on: its spot plus its light over the wall and room."""
        to_led = self.led_room_m[None, :] - self.points_m
        r2 = np.sum(to_led**2, axis=-1)
        cos_wall = np.clip(to_led[:, 1] / np.sqrt(r2), 0.02, None)
        led = (0.002 * float(np.mean(empty)) * cos_wall / r2)[:, None] + 0.04 * empty  # spill + room bounce
        glow = self.gain * self.albedo * self._upsample(led)
        yy, xx = np.mgrid[0:self.cfg.height_px, 0:self.cfg.width_px]
        d2 = (xx - self.led_px[0]) ** 2 + (yy - self.led_px[1]) ** 2
        # Bright but below saturation, so that brightness stays proportional to the time lit.
        spot = 110.0 * np.exp(-d2 / (2 * (0.008 * self.cfg.width_px + 1.0) ** 2))
        return (glow + spot[..., None]).astype(np.float32)

    def signal(self, person: Person | None) -> np.ndarray:
        """(H, W, 3) float32 DN: the noiseless wall image with ``person`` in the room, LED off.

        ``signal_gain`` scales the person's effect (1 = physical), for studies of faint signals.
        """
        E = self._irradiance(person)
        if person is not None and self.cfg.signal_gain != 1.0:
            E = self._empty + self.cfg.signal_gain * (E - self._empty)
        E = E + self.cfg.ambient_ratio * float(np.mean(self._empty))
        return self.gain * self.albedo * self._upsample(E)

    def render(self, person: Person | None, t_mid_s: float, led_fraction: np.ndarray) -> np.ndarray:
        """One frame -> (H, W, 3) uint8 BGR; ``led_fraction`` (H,) per row, flicker at ``t_mid_s``."""
        img = self.signal(person)
        if self.cfg.flicker_amplitude > 0:
            img *= np.float32(1.0 + self.cfg.flicker_amplitude * np.sin(2 * np.pi * self.cfg.flicker_hz * t_mid_s))
        if np.any(led_fraction > 0):
            img += self.glow * led_fraction[:, None, None].astype(np.float32)
        return sensor_readout(img, self.cfg.noise_sigma, self.rng)


def _T_room_from_wall() -> RigidTransform:
    """Wall plane axes: u = room x, v = room z (up), w = u x v = -y (out of the room)."""
    return RigidTransform(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]), np.zeros(3))


def _transfer(src_m: np.ndarray, src_normals: np.ndarray, radiant_bgr: np.ndarray, dst_m: np.ndarray,
              dst_normals: np.ndarray, person: Person | None) -> np.ndarray:
    """Irradiance at (N, 3) dst from (M, 3) diffuse patches with radiance*area (M, 3) -> (N, 3) BGR."""
    d = src_m[None, :, :] - dst_m[:, None, :]
    r2 = np.maximum(np.sum(d**2, axis=-1), 1e-4)
    r = np.sqrt(r2)
    cos_dst = np.clip(np.sum(d * dst_normals[:, None, :], axis=-1) / r, 0.0, None)
    cos_src = np.clip(-np.sum(d * src_normals[None, :, :], axis=-1) / r, 0.0, None)
    g = cos_dst * cos_src / r2
    if person is not None:
        g = g * (1.0 - _segment_blocked(dst_m[:, None, :], src_m[None, :, :], person))
    return g @ radiant_bgr


def _body_patches(person: Person, around: int = 8, up: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The cylinder's side as patches -> (points (P, 3) m, outward normals (P, 3), areas (P,) m^2)."""
    theta = (np.arange(around) + 0.5) * 2 * np.pi / around
    z = (np.arange(up) + 0.5) * person.height_m / up
    tt, zz = np.meshgrid(theta, z)
    normals = np.column_stack([np.cos(tt.ravel()), np.sin(tt.ravel()), np.zeros(tt.size)])
    points = np.column_stack([person.xy_m[0] + person.radius_m * normals[:, 0],
                              person.xy_m[1] + person.radius_m * normals[:, 1], zz.ravel()])
    area = np.full(len(points), 2 * np.pi * person.radius_m / around * person.height_m / up)
    return points, normals, area
