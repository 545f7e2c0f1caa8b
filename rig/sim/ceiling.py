"""The ceiling camera: a distorted wide-angle camera looking down at the floor and the head board.

Each frame composites, over a pre-rendered floor: the walker's shoulders, the head board (four
ArUco markers) averaged over sub-exposure instants for motion blur, an occasional hand over one
marker, the pulse LED and its glow; then lens shading, sensor noise and 8-bit quantization.
The LED lies behind the walker as the camera sees it: where the walker is between them, its light
is hidden (a real failure: a person in front of the light during a mark).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np

from calibration.boards import MarkerBoard
from calibration.camera import CameraIntrinsics, radial_fold
from calibration.room import RigidTransform, rotation_from_rpy
from nlos_core.config import check, non_negative, positive
from rig.sim.render import RayCaster, Texture, board_texture, normalized_to_plane, sample_texture
from rig.sim.walker import BoardMotion


@dataclass(frozen=True)
class CeilingConfig:
    """The ceiling camera and what it sees."""

    width_px: int = field(default=960, metadata=positive())
    height_px: int = field(default=720, metadata=positive())
    fps: float = field(default=30.0, metadata=positive())
    codec: Literal["FFV1", "MJPG", "mp4v"] = "FFV1"
    mount_height_m: float = field(default=2.9, metadata=positive())
    distortion: tuple[float, float, float, float, float] = (-0.12, 0.015, 0.0008, -0.0006, 0.0)
    mount_tilt_rad: float = field(default=0.03, metadata=check(lambda v: abs(v) < 0.3, "an angle below 0.3 rad"))
    noise_sigma: float = field(default=1.5, metadata=non_negative())
    # Open for this fraction of the frame period, centred on mid-frame (k + 0.5 stays mid-exposure).
    shutter: float = field(default=0.35, metadata=check(lambda v: 0 < v <= 1, "a fraction of the period in (0, 1]"))
    motion_blur: bool = True
    # Motion blur by integrating the scene over this many instants spread across the shutter (every layer at its
    # own pose: rotation and perspective included); 0: the faster single line kernel of the board's mid motion.
    blur_instants: int = field(default=0, metadata=check(lambda v: v == 0 or 2 <= v <= 64, "0, or 2..64 instants"))
    # Defocus: a Gaussian point-spread function of this standard deviation (px) over the whole image, applied to
    # the light before the sensor (so noise and quantization stay sharp).
    defocus_sigma_px: float = field(default=0.0, metadata=check(lambda v: 0 <= v <= 10, "a sigma 0..10 px"))
    drop_prob: float = field(default=0.004, metadata=check(lambda v: 0 <= v < 0.5, "a probability in [0, 0.5)"))
    drop_frames: tuple[int, ...] = ()
    occlusions_per_min: float = field(default=4.0, metadata=non_negative())
    timestamps: bool = True
    supersample: int = field(default=2, metadata=positive())
    rolling_shutter_readout: float = field(default=0.0, metadata=check(lambda v: 0 <= v < 1, "a fraction in [0, 1)"))
    # Focal length in pixels. None: from the room, the largest that keeps the whole walking area (the room less
    # walker.margin_m) at head height, grown by the head board's radius, inside the middle 92 % of the image, for
    # any room and image size. A number: that lens, whatever the room (part of the room may then be out of view).
    focal_px: float | None = field(default=None, metadata=positive())


@dataclass(frozen=True)
class Occlusion:
    """A hand over marker ``marker_id`` from ``t0_s`` to ``t1_s``."""

    marker_id: int
    t0_s: float
    t1_s: float


def fit_ceiling_camera(cfg: CeilingConfig, room_size_m: tuple[float, float], head_height_m: float,
                       margin_m: float, board_radius_m: float) -> tuple[CameraIntrinsics, RigidTransform]:
    """A camera at the room's ceiling centre whose image just holds the walkable area at head height.

    -> (intrinsics, T_room_from_cam). The focal length is ``cfg.focal_px`` when set; otherwise the
    largest that keeps the walkable area (the room less ``margin_m``, grown by the board's radius) at
    head height inside 92% of the distorted image.
    """
    W, D = room_size_m
    cam_pos = np.array([W / 2, D / 2, cfg.mount_height_m])
    # Optical axis down (-z room); image x along room -x, image y along room +y: the image shows the
    # relay wall (y = 0) at the top.
    R = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    R = R @ rotation_from_rpy(cfg.mount_tilt_rad, -0.6 * cfg.mount_tilt_rad, 0.02)
    T_room_from_cam = RigidTransform(R, cam_pos)
    lo = margin_m - board_radius_m
    xs, ys = [lo, W - lo], [lo, D - lo]
    pts = np.array([[x, y, head_height_m + 0.05] for x in np.linspace(xs[0], xs[1], 5)
                    for y in np.linspace(ys[0], ys[1], 5)])
    cam_pts = T_room_from_cam.inverse().apply(pts)
    cx, cy = cfg.width_px / 2 - 0.5, cfg.height_px / 2 - 0.5
    dist = np.asarray(cfg.distortion, float)

    def fits(f: float) -> bool:
        K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        px = CameraIntrinsics(cfg.width_px, cfg.height_px, K, dist).project(cam_pts)
        return bool(np.all(np.abs(px[:, 0] - cx) < 0.46 * cfg.width_px)
                    and np.all(np.abs(px[:, 1] - cy) < 0.46 * cfg.height_px))

    if cfg.focal_px is not None:
        f = float(cfg.focal_px)
    else:
        f_lo, f_hi = 10.0, 10.0 * cfg.width_px
        if not fits(f_lo):
            raise ValueError("the walkable area does not fit any focal length: lower the distortion or raise the "
                             "camera")
        for _ in range(50):
            mid = 0.5 * (f_lo + f_hi)
            f_lo, f_hi = (mid, f_hi) if fits(mid) else (f_lo, mid)
        f = round(f_lo, 2)
    corner = np.hypot(cfg.width_px / 2, cfg.height_px / 2) / f
    if corner >= radial_fold(dist)[1]:
        raise ValueError(f"distortion {cfg.distortion} folds over inside the image (corner radius {corner:.2f}): "
                         "a real lens calibration is never like that; lower |k1|")
    K = np.array([[f, 0, cx], [0, f * 1.002, cy], [0, 0, 1.0]])
    cam = CameraIntrinsics(cfg.width_px, cfg.height_px, K, dist, "ceiling",
                           {"notes": "simulator ground truth"})
    return cam, T_room_from_cam


def floor_texture(rng: np.random.Generator, room_size_m: tuple[float, float], px_per_m: float = 200.0) -> Texture:
    """Tiled floor (0.5 m tiles, grout, per-tile tone, fine grain), BGR 0..255, covering the room."""
    W, D = room_size_m
    w, h = round(W * px_per_m), round(D * px_per_m)
    tile = 0.5
    xs = (np.arange(w) + 0.5) / px_per_m
    ys = D - (np.arange(h) + 0.5) / px_per_m
    ix, iy = np.floor(xs / tile).astype(int), np.floor(ys / tile).astype(int)
    tones = rng.uniform(0.85, 1.1, size=(iy.max() + 1, ix.max() + 1))
    img = 140.0 * tones[iy[:, None], ix[None, :]]
    grout = (np.abs(xs / tile - np.round(xs / tile))[None, :] < 0.012) | \
            (np.abs(ys / tile - np.round(ys / tile))[:, None] < 0.012)
    img = np.where(grout, 95.0, img)
    grain = cv2.GaussianBlur(rng.normal(0, 6, size=(h, w)).astype(np.float32), (0, 0), 1.5)
    img = (img + grain).astype(np.float32)
    bgr = np.stack([img * 0.92, img * 0.97, img], axis=-1).astype(np.float32)
    return Texture(bgr, (0.0, W, 0.0, D))


@dataclass
class CeilingRenderer:
    """Renders ceiling frames for one session's geometry (the floor is rendered once)."""

    cfg: CeilingConfig
    cam: CameraIntrinsics
    T_room_from_cam: RigidTransform
    board: MarkerBoard
    led_room_m: np.ndarray
    rng: np.random.Generator
    caster: RayCaster = field(init=False)
    background_ss: np.ndarray = field(init=False)
    background: np.ndarray = field(init=False)
    shading: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.caster = RayCaster(self.cam, self.cfg.supersample)
        self._tex = board_texture(self.board)
        self.T_cam_from_room = self.T_room_from_cam.inverse()

    def set_floor(self, tex: Texture) -> None:
        """Render the static floor (outside the room: the room's walls, a flat grey)."""
        T_cam_from_floor = self.T_cam_from_room  # floor plane z = 0 is the room's xy plane
        uv, hit = self.caster.plane_uv(T_cam_from_floor)
        colour, inside = sample_texture(tex, uv, hit)
        bg = colour * inside[..., None] + 105.0 * (1 - inside[..., None])
        r = np.linalg.norm(self.caster.norm_xy, axis=-1)
        # Lens shading of a wide-angle lens: milder than the cos^4 law, which such lenses correct for.
        self.shading_ss = (1.0 / (1.0 + 0.25 * r**2) ** 2).astype(np.float32)[..., None]
        self.background_ss = (bg * self.shading_ss).astype(np.float32)
        self.background = self.caster.downsample(self.background_ss)
        self.shading = self.caster.downsample(self.shading_ss)
        self.led_px = self.cam.project(self.T_cam_from_room.apply(self.led_room_m[None, :]))[0]

    def render(self, motion: BoardMotion, t_open_s: float, t_close_s: float, occluded: tuple[Occlusion, ...],
               led_fraction: np.ndarray) -> np.ndarray:
        """One frame whose shutter is open over ``[t_open_s, t_close_s)`` -> (H, W, 3) uint8 BGR.

        ``led_fraction`` (H,) is each row's fraction of exposure with the pulse light on.
        """
        frame = self.background.copy()
        t_mid = 0.5 * (t_open_s + t_close_s)
        poses = [self.T_cam_from_room.compose(motion.T_room_from_board(t)) for t in (t_open_s, t_mid, t_close_s)]
        instants = None
        if self.cfg.motion_blur and self.cfg.blur_instants >= 2:
            n = self.cfg.blur_instants
            ts = t_open_s + (np.arange(n) + 0.5) / n * (t_close_s - t_open_s)
            instants = [self.T_cam_from_room.compose(motion.T_room_from_board(float(t))) for t in ts]
        transmit = self._composite_person(frame, poses, occluded, instants)
        # The LED stands behind the walker as the camera sees it: what the drawn layers cover of its patch (motion
        # blur included) hides its light, and so does the torso under the shoulders (not drawn: seen from above
        # the shoulders hide it, but a ray to a light low on the wall can pass below them).
        T_room_from_board = motion.T_room_from_board(t_mid)
        torso = torso_blocks_segment(T_room_from_board.translation_m, self.T_room_from_cam.translation_m,
                                     self.led_room_m)
        self._add_led(frame, led_fraction, transmit, 0.0 if torso else 1.0)
        if self.cfg.defocus_sigma_px > 0:
            frame = cv2.GaussianBlur(frame, (0, 0), self.cfg.defocus_sigma_px, borderType=cv2.BORDER_REPLICATE)
        return self._sensor(frame)

    def _composite_person(self, frame: np.ndarray, poses: list[RigidTransform],
                          occluded: tuple[Occlusion, ...], instants: list[RigidTransform] | None = None
                          ) -> Seen | None:
        """Shoulders, board and hands at the mid-exposure pose, smeared along the image motion.

        Colour (premultiplied by coverage) and coverage are blurred with the same line kernel and
        then laid over the static floor: the exact motion blur of a translating opaque object. With
        ``instants`` (poses across the shutter) the composite is instead rendered at each and averaged:
        the light integrated over the exposure, rotation and perspective included.
        -> (the image window drawn, (h, w) float32 there: how much of what lies behind the person still
        shows, 1 = all), or None where the person was not drawn.
        """
        T_open, T_mid, T_close = poses
        hands = tuple(tuple(self.board.centers_m[list(self.board.ids).index(o.marker_id)]) for o in occluded)
        layers = person_layers(self._tex.extent_m, hands)
        windows = [self.caster.window(T.compose(_lift(lift)), ext) for T in (T_open, T_close)
                   for lift, ext, _ in layers]
        if any(w is None for w in windows):
            return None  # part of the person is outside the camera's view
        wins = [w for w in windows if w is not None]
        rows = slice(min(w[0].start for w in wins), max(w[0].stop for w in wins))
        cols = slice(min(w[1].start for w in wins), max(w[1].stop for w in wins))
        s = self.caster.s
        origin = np.zeros((1, 3))
        motion_px = (self.cam.project(T_close.apply(origin)) - self.cam.project(T_open.apply(origin)))[0] * s
        kernel = _line_kernel(motion_px) if self.cfg.motion_blur and instants is None else None
        shade = self.shading_ss[rows, cols]
        out = np.zeros((rows.stop - rows.start, cols.stop - cols.start, 3), np.float32)
        through = np.zeros(out.shape[:2], np.float32)
        for T_at in instants or [T_mid]:
            out_i = self.background_ss[rows, cols].copy()
            through_i = np.ones(out.shape[:2], np.float32)
            for lift, ext, kind in layers:
                uv, hit = self.caster.plane_uv(T_at.compose(_lift(lift)), rows, cols)
                if kind == "board":
                    colour, alpha = sample_texture(self._tex, uv, hit)
                else:
                    colour, alpha = _ellipse(uv, hit, ext, _SHOULDER_BGR if kind == "shoulders" else _HAND_BGR)
                premult = colour * (alpha[..., None] * shade)
                if kernel is not None:
                    premult = cv2.filter2D(premult, -1, kernel, borderType=cv2.BORDER_CONSTANT)
                    alpha = cv2.filter2D(alpha, -1, kernel, borderType=cv2.BORDER_CONSTANT)
                out_i *= 1.0 - alpha[..., None]
                out_i += premult
                through_i *= 1.0 - alpha
            out += out_i
            through += through_i
        n_instants = len(instants or [T_mid])
        out /= n_instants
        through /= n_instants
        window = (slice(rows.start // s, rows.stop // s), slice(cols.start // s, cols.stop // s))
        frame[window] = self.caster.downsample(out)
        return window, self.caster.downsample(through)

    def _add_led(self, frame: np.ndarray, led_fraction: np.ndarray, person: Seen | None, torso: float) -> None:
        """Add the LED's spot and glow (``led_fraction`` (H,) per row) as seen past the ``person``'s drawn layers
        and through ``torso`` (1: not in the way, 0: in the way)."""
        x, y = self.led_px
        h, w = frame.shape[:2]
        if not (0 <= x < w and 0 <= y < h):
            return
        r0, r1 = max(0, int(y) - 30), min(h, int(y) + 31)
        c0, c1 = max(0, int(x) - 30), min(w, int(x) + 31)
        yy, xx = np.mgrid[r0:r1, c0:c1]
        d2 = (xx - x) ** 2 + (yy - y) ** 2
        seen = np.full((r1 - r0, c1 - c0), torso, np.float32)
        if person is not None:
            (rows, cols), through = person
            a0, a1, b0, b1 = max(r0, rows.start), min(r1, rows.stop), max(c0, cols.start), min(c1, cols.stop)
            if a0 < a1 and b0 < b1:
                seen[a0 - r0:a1 - r0, b0 - c0:b1 - c0] *= through[a0 - rows.start:a1 - rows.start,
                                                                  b0 - cols.start:b1 - cols.start]
        # Below saturation over the floor, so that brightness stays proportional to the time lit.
        spot = 120.0 * np.exp(-d2 / (2 * 2.2**2)) + 25.0 * np.exp(-d2 / (2 * 12.0**2))
        lit = spot * led_fraction[r0:r1, None] * seen
        frame[r0:r1, c0:c1] += lit[..., None] * np.array([0.9, 0.95, 1.0], np.float32)
        # The dark housing of the LED is visible while it is off.
        dark = 18.0 * np.exp(-d2 / (2 * 3.0**2)) * (1 - led_fraction[r0:r1, None]) * seen
        frame[r0:r1, c0:c1] -= dark[..., None]

    def _sensor(self, frame: np.ndarray) -> np.ndarray:
        return sensor_readout(frame, self.cfg.noise_sigma, self.rng)


_SHOULDERS_EXTENT = (-0.24, 0.24, -0.15, 0.11)
#: Height of the shoulders' plane above the board's (it lies below: the head is between).
SHOULDERS_LIFT_M = -0.28
#: The torso under the shoulders, as a vertical cylinder no wider than the shoulders' ellipse is deep, so that
#: seen from above it hides behind them (it is not drawn).
TORSO_RADIUS_M = 0.12
_HAND_LIFT_M = 0.02
_SHOULDER_BGR = (38.0, 34.0, 42.0)
_HAND_BGR = (110.0, 135.0, 175.0)


#: What the person covers: (rows, cols) of the image window drawn, and the (h, w) fraction still seen there.
Seen = tuple[tuple[slice, slice], np.ndarray]

#: One layer of the walker as the ceiling camera sees it: (height above the board m, extent (u0, u1, v0, v1) m in
#: the board's axes, kind: "shoulders" and "hand" are ellipses filling the extent, "board" the printed rectangle).
Layer = tuple[float, tuple[float, float, float, float], str]


def person_layers(board_extent_m: tuple[float, float, float, float],
                  hands_uv_m: tuple[tuple[float, ...], ...] = ()) -> list[Layer]:
    """The opaque parts of the walker seen from above, bottom first: shoulders, board, a hand per ``hands_uv_m``."""
    layers: list[Layer] = [(SHOULDERS_LIFT_M, _SHOULDERS_EXTENT, "shoulders"), (0.0, board_extent_m, "board")]
    layers += [(_HAND_LIFT_M, _hand_extent(u, v), "hand") for u, v in hands_uv_m]
    return layers


def layer_covers(layer: Layer, uv_m: np.ndarray, grow_m: float = 0.0) -> np.ndarray:
    """(..., 2) m points in a layer's plane -> (...,) bool: inside the layer (its extent grown by ``grow_m``)."""
    _, (u0, u1, v0, v1), kind = layer
    grown = (u0 - grow_m, u1 + grow_m, v0 - grow_m, v1 + grow_m)
    if kind == "board":
        return (uv_m[..., 0] >= grown[0]) & (uv_m[..., 0] <= grown[1]) & (uv_m[..., 1] >= grown[2]) \
            & (uv_m[..., 1] <= grown[3])
    return _ellipse_radius2(uv_m, grown) < 1.0


def torso_blocks_segment(board_origin_m: np.ndarray, a_m: np.ndarray, b_m: np.ndarray,
                         radius_m: float = TORSO_RADIUS_M) -> bool:
    """Whether the torso (a vertical cylinder from the floor to the shoulders, under the board's origin (3,) m)
    crosses the straight segment ``a_m`` -> ``b_m`` (3,) m."""
    top_m = float(board_origin_m[2]) + SHOULDERS_LIFT_M
    a, d = np.asarray(a_m, float), np.asarray(b_m, float) - np.asarray(a_m, float)
    rel = a[:2] - np.asarray(board_origin_m[:2], float)
    # |rel + s d_xy|^2 <= r^2 for s in [0, 1]: the part of the segment inside the infinite cylinder.
    qa, qb, qc = float(d[:2] @ d[:2]), 2.0 * float(rel @ d[:2]), float(rel @ rel) - radius_m**2
    if qa < 1e-12:
        inside = (0.0, 1.0) if qc <= 0 else None
    else:
        disc = qb * qb - 4 * qa * qc
        if disc < 0:
            return False
        s0, s1 = (-qb - np.sqrt(disc)) / (2 * qa), (-qb + np.sqrt(disc)) / (2 * qa)
        inside = (max(0.0, s0), min(1.0, s1)) if max(0.0, s0) <= min(1.0, s1) else None
    if inside is None:
        return False
    z0, z1 = a[2] + inside[0] * d[2], a[2] + inside[1] * d[2]
    return bool(min(z0, z1) <= top_m and max(z0, z1) >= 0.0)


def _lift(w_m: float) -> RigidTransform:
    """A plane parallel to the board, ``w_m`` above it (towards the ceiling camera)."""
    return RigidTransform(np.eye(3), np.array([0.0, 0.0, w_m]))


def _line_kernel(motion_px: np.ndarray) -> np.ndarray | None:
    """A normalized (k, k) float32 kernel spreading light evenly along ``motion_px`` (centred), or None."""
    length = float(np.hypot(*motion_px))
    if length < 0.5:
        return None
    half = int(np.ceil(length / 2)) + 1
    kernel = np.zeros((2 * half + 1, 2 * half + 1), np.float32)
    for t in np.linspace(-0.5, 0.5, int(np.ceil(4 * length)) + 1):
        x, y = half + t * motion_px[0], half + t * motion_px[1]
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        kernel[y0, x0] += (1 - fx) * (1 - fy)
        kernel[y0, x0 + 1] += fx * (1 - fy)
        kernel[y0 + 1, x0] += (1 - fx) * fy
        kernel[y0 + 1, x0 + 1] += fx * fy
    return kernel / kernel.sum()


def _hand_extent(u: float, v: float) -> tuple[float, float, float, float]:
    return (u - 0.085, u + 0.085, v - 0.075, v + 0.075)


def hidden_markers(cam: CameraIntrinsics, board: MarkerBoard, T_cam_from_board: RigidTransform,
                   occluded: tuple[Occlusion, ...]) -> set[int]:
    """Ids of markers with at least one corner under a hand, as the camera sees it (ray-cast truth)."""
    hidden: set[int] = set()
    if not occluded:
        return hidden
    corners_cam = T_cam_from_board.apply(board.corners_board_m().reshape(-1, 3))
    uv = normalized_to_plane(corners_cam[:, :2] / corners_cam[:, 2:3], T_cam_from_board.compose(_lift(_HAND_LIFT_M)))
    for occ in occluded:
        u, v = board.centers_m[list(board.ids).index(occ.marker_id)]
        under = (_ellipse_radius2(uv, _hand_extent(u, v)) < 1.0).reshape(len(board.ids), 4).any(axis=1)
        hidden.update(int(i) for i in board.ids[under])
    return hidden


def _ellipse_radius2(uv: np.ndarray, extent_m: tuple[float, float, float, float]) -> np.ndarray:
    """(..., 2) m -> (...,): squared radius in the ellipse filling ``extent_m`` (< 1 inside)."""
    u0, u1, v0, v1 = extent_m
    return ((uv[..., 0] - (u0 + u1) / 2) / ((u1 - u0) / 2)) ** 2 + ((uv[..., 1] - (v0 + v1) / 2) / ((v1 - v0) / 2)) ** 2


def _ellipse(uv: np.ndarray, hit: np.ndarray, extent_m: tuple[float, float, float, float],
             bgr: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A flat-coloured ellipse filling ``extent_m`` -> (colour (h, w, 3), alpha (h, w)), soft-edged."""
    d = _ellipse_radius2(uv, extent_m)
    alpha = np.clip((1.0 - d) * 8.0, 0.0, 1.0) * hit
    colour = np.empty((*uv.shape[:2], 3), np.float32)
    colour[...] = bgr
    return colour, alpha.astype(np.float32)


def sensor_readout(irradiance: np.ndarray, read_sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) float32 signal in DN -> (H, W, 3) uint8 with read and shot noise, rounded and clipped.

    Noise comes from OpenCV's generator seeded from ``rng``, so frames stay reproducible.
    """
    noise = np.empty(irradiance.shape, np.float32)
    cv2.setRNGSeed(int(rng.integers(2**31 - 1)))
    cv2.randn(noise, 0.0, 1.0)  # type: ignore[call-overload]  # OpenCV stubs want arrays for scalars
    # Shot noise: variance grows with the signal (about 100 electrons per DN at this gain).
    sigma = np.sqrt(np.float32(read_sigma**2) + np.float32(0.01) * np.clip(irradiance, 0, None))
    return np.clip(irradiance + sigma * noise + 0.5, 0, 255).astype(np.uint8)


def plan_occlusions(rng: np.random.Generator, board: MarkerBoard, t0_s: float, t1_s: float,
                    per_min: float) -> tuple[Occlusion, ...]:
    """Random hand-over-marker events: Poisson in time, 0.2-0.8 s each, one random marker."""
    out: list[Occlusion] = []
    t = t0_s
    if per_min <= 0:
        return ()
    while True:
        t += rng.exponential(60.0 / per_min)
        if t >= t1_s:
            return tuple(out)
        length = rng.uniform(0.2, 0.8)
        out.append(Occlusion(int(rng.choice(board.ids)), t, min(t + length, t1_s)))
        t += length
