"""Rendered ceiling scenes for the tracker's hard cases, the board's true pose known in every frame.

A scripted run: the head board runs back and forth across a small ceiling image (a Lissajous path, fastest
in the middle), a hand lies over one marker for a while, and at the end the board runs straight out of the
view. Frames come from the simulator's ceiling renderer (the same as `rig simulate`), its motion blur
integrated over instants across the shutter and its defocus a Gaussian over the whole image, so the test
does not fit the tracker's own blur model (a line kernel) to itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.boards import MarkerBoard, square_board
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform, RoomCalibration, rotation_from_rpy
from rig.sim.ceiling import CeilingConfig, CeilingRenderer, Occlusion, fit_ceiling_camera, floor_texture, hidden_markers

ROOM_M = (3.0, 2.5)
HEAD_M = 1.75


@dataclass(frozen=True)
class ScriptedRun:
    """Back and forth across the view (x amplitude ``amp_m``, ``peak_m_s`` in the middle), starting at a turn, then
    straight out of the view from ``exit_s`` (a crossing of the middle, at full speed)."""

    centre_m: tuple[float, float]
    amp_m: float
    peak_m_s: float
    exit_s: float
    yaw0_rad: float = 0.4

    @property
    def w_rad_s(self) -> float:
        return self.peak_m_s / self.amp_m

    def position_m(self, t: float) -> np.ndarray:
        w = self.w_rad_s
        phase = w * min(t, self.exit_s) - np.pi / 2
        x = self.amp_m * np.sin(phase)
        if t > self.exit_s:  # straight on, speeding up (6 m/s^2) so that even a walker leaves the view
            dt = t - self.exit_s
            x += np.sign(np.cos(phase)) * (self.peak_m_s * abs(np.cos(phase)) * dt + 3.0 * dt * dt)
        y = 0.03 * np.sin(2 * phase)
        bob = 0.01 * np.sin(2 * np.pi * 3.0 * t)
        return np.array([self.centre_m[0] + x, self.centre_m[1] + y, HEAD_M + bob])

    def T_room_from_board(self, t_s: float) -> RigidTransform:
        roll = 0.04 * np.sin(2 * np.pi * 1.5 * t_s)
        pitch = 0.03 * np.sin(2 * np.pi * 3.0 * t_s + 0.5)
        yaw = self.yaw0_rad + 0.15 * np.sin(2 * np.pi * 0.7 * t_s)
        return RigidTransform(rotation_from_rpy(roll, pitch, yaw), self.position_m(t_s))


@dataclass(frozen=True)
class Scene:
    """Rendered frames (N, H, W) uint8 grey and their truth."""

    frames: np.ndarray
    xy_m: np.ndarray  # (N, 2) true board origin at mid-exposure
    covered: np.ndarray  # (N,) bool: a hand over a marker
    in_view: np.ndarray  # (N,) bool: every marker corner inside the image
    board: MarkerBoard
    cam: CameraIntrinsics
    room: RoomCalibration
    exposure_ms: float
    fps: float


def render_scene(speed_factor: float, defocus_px: float, *, frames: int = 48, seed: int = 0, fps: float = 30.0,
                 shutter: float = 1 / 3) -> Scene:
    """A run at ``speed_factor`` x a 1 m/s walk (2.3: running, about 10 px of motion blur here)."""
    rng = np.random.default_rng(seed)
    board = square_board("DICT_4X4_50", 0.08, 0.2)
    cfg = CeilingConfig(width_px=480, height_px=192, fps=fps, noise_sigma=2.0, shutter=shutter, supersample=1,
                        blur_instants=8, defocus_sigma_px=defocus_px, focal_px=440.0, mount_tilt_rad=0.0)
    cam, T_room_from_cam = fit_ceiling_camera(cfg, ROOM_M, HEAD_M, 0.5, 0.2)
    renderer = CeilingRenderer(cfg, cam, T_room_from_cam, board, np.array([1.5, 0.0, 1.0]), rng)
    renderer.set_floor(floor_texture(rng, ROOM_M))
    period = 1.0 / fps
    peak = speed_factor * 1.0
    # Out of the view at full speed 12 frames before the end: w exit_s - pi/2 = k pi, the amplitude at most 0.36 m.
    exit_s = (frames - 12) * period
    k = max(1, int(np.ceil((exit_s * peak / 0.36 - np.pi / 2) / np.pi)))
    w = (k * np.pi + np.pi / 2) / exit_s
    run = ScriptedRun((1.5, 1.25), peak / w, peak, exit_s)
    t_hand = (0.30 * frames * period, 0.42 * frames * period)
    hand = (Occlusion(int(board.ids[1]), *t_hand),)
    out = np.empty((frames, cam.height_px, cam.width_px), np.uint8)
    xy = np.empty((frames, 2))
    covered = np.zeros(frames, bool)
    in_view = np.zeros(frames, bool)
    T_cam_from_room = T_room_from_cam.inverse()
    no_light = np.zeros(cam.height_px)
    for k in range(frames):
        t_mid = (k + 0.5) * period
        t_open, t_close = t_mid - 0.5 * shutter * period, t_mid + 0.5 * shutter * period
        active = tuple(o for o in hand if o.t0_s < t_close and o.t1_s > t_open)
        img = renderer.render(run, t_open, t_close, active, no_light)
        out[k] = img[..., 1]
        T = T_cam_from_room.compose(run.T_room_from_board(t_mid))
        xy[k] = run.position_m(t_mid)[:2]
        covered[k] = bool(hidden_markers(cam, board, T, active))
        px = cam.project(T.apply(board.corners_board_m().reshape(-1, 3)))
        in_view[k] = bool(np.all((px >= 0) & (px <= np.array([cam.width_px - 1, cam.height_px - 1]))))
    room = RoomCalibration(ROOM_M, T_room_from_cam, {})
    return Scene(out, xy, covered, in_view, board, cam, room, 1000.0 * shutter * period, fps)
