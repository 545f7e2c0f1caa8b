"""``rig simulate``: write a complete session folder, plus its ground truth in ``truth/``.

Layout written (the same as a real session's)::

    OUT/session.yaml
    OUT/calibration/{head_board,floor_board,charuco_board}.yaml, ceiling_camera_info.yaml, room.yaml,
                    floor_board.png, floor_board_pose.yaml, charuco.<ext>,
                    floor_placements/placementNN.png, placementNN_pose.yaml (tape-measured poses)
    OUT/raw/<take>/wall.<ext>, ceiling.<ext>, *_timestamps.csv
    OUT/truth/sim_config.yaml, room.yaml, ceiling_camera_info.yaml, charuco_poses.json, floor_placements.yaml,
              <take>/...

Everything is written into ``OUT.partial/`` and renamed at the end, so an interrupted run never
leaves a folder that looks complete.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from calibration.boards import MarkerBoard, save_board, save_charuco, square_board
from calibration.camera import CameraIntrinsics, save_camera_info
from calibration.room import RigidTransform, RoomCalibration, rotation_from_rpy, save_room, save_transform
from nlos_core.atomic import atomic_path, atomic_write, replace_folder
from nlos_core.config import to_plain, write_yaml
from nlos_core.errors import MediaError, UserError
from rig.media.timestamps import FrameTimestamps, save_timestamps
from rig.media.video import VideoWriter, codec_extension
from rig.session.init import default_charuco, default_floor_board
from rig.session.manifest import MANIFEST_NAME, NAME_PATTERN, NAME_RULE, WALKING_MARGIN_M
from rig.sim import led, timing
from rig.sim.calib_scenes import charuco_poses, render_floor_board_image, write_charuco_video
from rig.sim.ceiling import (
    CeilingRenderer,
    Occlusion,
    fit_ceiling_camera,
    floor_texture,
    hidden_markers,
    plan_occlusions,
)
from rig.sim.config import SimConfig
from rig.sim.truth import save_take_truth
from rig.sim.walker import HeadMotion, head_motion
from rig.sim.wall import Person, WallRenderer, ceiling_lights

log = logging.getLogger(__name__)

CHARUCO = default_charuco()
_OUTFIT_ALBEDO = {"dark-jacket": (0.08, 0.07, 0.07), "white-shirt": (0.75, 0.75, 0.72),
                  "red-sweater": (0.10, 0.12, 0.55), "blue-coat": (0.45, 0.20, 0.10)}


@dataclass(frozen=True)
class SimResult:
    """What :func:`simulate_session` wrote."""

    folder: Path
    takes: tuple[str, ...]
    wall_frames: tuple[int, ...]
    ceiling_frames: tuple[int, ...]


@dataclass
class _Scene:
    """The fixed geometry of a simulated session."""

    cfg: SimConfig
    geometry: SceneGeometry
    head_board: MarkerBoard
    ceiling_cam: CameraIntrinsics
    T_room_from_ceiling: RigidTransform
    ceiling: CeilingRenderer
    wall: WallRenderer


def simulate_session(out_dir: Path, cfg: SimConfig, *, overwrite: bool = False, progress: bool = False) -> SimResult:
    """Write a simulated session to ``out_dir`` (refuses to replace one unless ``overwrite``)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
        raise UserError(f"{out_dir} already exists and is not empty (pass --overwrite to replace it)")
    name = cfg.name or out_dir.name or out_dir.resolve().name
    if not NAME_PATTERN.match(name):  # refused now, as `rig init` does, not by every later command
        raise UserError(f"{out_dir}: the folder's name {name!r} cannot name a session (expected {NAME_RULE}): "
                        "choose another folder or set `name` (--set name=...)")
    tmp = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)  # what a killed earlier run left
    try:
        tmp.mkdir(parents=True)
        result = _simulate_into(tmp, cfg, name, progress)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        replace_folder(tmp, out_dir)
    except BaseException:
        # An error or Ctrl-C leaves neither a half session nor the temporary folder (a SIGKILL leaves the latter).
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("simulated session written to %s", out_dir)
    return SimResult(out_dir, *result)


def simulate_calibration(out_dir: Path, cfg: SimConfig) -> Path:
    """Only a session's calibration inputs and truth (calibration/, truth/; no takes, no session.yaml) -> out_dir.

    The same files, from the same generators, as :func:`simulate_session` writes there: for benchmarks of the
    calibration alone.
    """
    out_dir = Path(out_dir)
    scene_rng, calib_rng, _ = take_rngs(cfg)
    scene = _build_scene(cfg, scene_rng)
    _write_calibration(out_dir, scene, calib_rng, False)
    write_yaml(out_dir / "truth" / "sim_config.yaml", cfg, header="Simulator configuration that wrote this.")
    return out_dir


def _simulate_into(tmp: Path, cfg: SimConfig, name: str, progress: bool
                   ) -> tuple[tuple[str, ...], tuple[int, ...], tuple[int, ...]]:
    """Write the whole session ``name`` into the folder ``tmp`` -> (take names, wall frames, ceiling frames)."""
    scene_rng, calib_rng, take_rng = take_rngs(cfg)
    scene = _build_scene(cfg, scene_rng)
    calib = _write_calibration(tmp, scene, calib_rng, progress)
    takes, wall_n, ceil_n = [], [], []
    for i in range(cfg.takes):
        take = f"take{i + 1:02d}"
        entry, nw, nc = _write_take(tmp, take, scene, take_rng[i], progress)
        takes.append(entry)
        wall_n.append(nw)
        ceil_n.append(nc)
    _write_manifest(tmp, scene, name, calib, takes)
    write_yaml(tmp / "truth" / "sim_config.yaml", cfg, header="Simulator configuration that wrote this session.")
    return tuple(t["name"] for t in takes), tuple(wall_n), tuple(ceil_n)


def _build_scene(cfg: SimConfig, rng: np.random.Generator) -> _Scene:
    geometry = scene_geometry(cfg)
    board, cam, T_room_from_cam, led_m = (geometry.head_board, geometry.ceiling_cam, geometry.T_room_from_ceiling,
                                          geometry.led_m)
    lights = ceiling_lights(rng, cfg.room_size_m, cfg.ceiling.mount_height_m + 0.05, cfg.wall.lights)
    wall = WallRenderer(cfg.wall, cfg.room_size_m, cfg.ceiling.mount_height_m + 0.05, lights, rng, led_m)
    ceiling = CeilingRenderer(cfg.ceiling, cam, T_room_from_cam, board, led_m, rng)
    ceiling.set_floor(floor_texture(rng, cfg.room_size_m))
    for name, px, size in (("ceiling", ceiling.led_px, cam.size), ("wall", wall.led_px, wall.cam.size)):
        if not (4 <= px[0] < size[0] - 4 and 4 <= px[1] < size[1] - 4):
            raise UserError(f"the pulse light at {led_m.round(2).tolist()} m is outside the {name} camera's view "
                            f"(pixel {px.round(1).tolist()}): change pulse_light.position_m, the room size or "
                            "the camera")
    return _Scene(cfg, geometry, board, cam, T_room_from_cam, ceiling, wall)


def _roi(px: np.ndarray, size: tuple[int, int], half: int) -> list[int]:
    x0, y0 = max(0, int(px[0]) - half), max(0, int(px[1]) - half)
    return [x0, y0, min(size[0] - x0, 2 * half + 1), min(size[1] - y0, 2 * half + 1)]


def _write_calibration(root: Path, scene: _Scene, rng: np.random.Generator, progress: bool) -> dict[str, str]:
    """Boards, intrinsics, room.yaml, the floor-board image and the ChArUco video -> manifest entries."""
    cal, truth = root / "calibration", root / "truth"
    cfg = scene.cfg
    save_board(cal / "head_board.yaml", scene.head_board)
    floor_board = default_floor_board()
    save_board(cal / "floor_board.yaml", floor_board)
    save_charuco(cal / "charuco_board.yaml", CHARUCO)
    room = RoomCalibration(cfg.room_size_m, scene.T_room_from_ceiling, {"notes": "simulator ground truth"})
    for folder in (cal, truth):
        save_camera_info(folder / "ceiling_camera_info.yaml", scene.ceiling_cam)
        save_room(folder / "room.yaml", room)
    entries = {"ceiling_intrinsics": "calibration/ceiling_camera_info.yaml", "room": "calibration/room.yaml"}

    # The floor board laid near the middle of the room, its pose measured with a tape.
    W, D = cfg.room_size_m
    T_room_from_floor_board = RigidTransform(rotation_from_rpy(0.0, 0.0, float(rng.uniform(-0.4, 0.4))),
                                             np.array([W / 2 + rng.uniform(-0.3, 0.3), D / 2 + rng.uniform(-0.3, 0.3),
                                                       0.0]))
    save_transform(cal / "floor_board_pose.yaml", "board_to_room", T_room_from_floor_board,
                   {"notes": "p_room = rotation @ p_board + translation_m; board u, v on the floor, w up"})
    T_cam_from_board = scene.ceiling.T_cam_from_room.compose(T_room_from_floor_board)
    image = render_floor_board_image(scene.ceiling.caster, scene.ceiling.background, floor_board, T_cam_from_board,
                                     rng, noise_sigma=cfg.ceiling.noise_sigma)
    _write_png(cal / "floor_board.png", image)
    entries.update(floor_image="calibration/floor_board.png", floor_board_pose="calibration/floor_board_pose.yaml")

    if cfg.charuco_frames > 0:
        poses = charuco_poses(rng, scene.ceiling_cam, CHARUCO, cfg.charuco_frames)
        name = "charuco" + codec_extension(cfg.ceiling.codec)
        write_charuco_video(cal / name, scene.ceiling.caster, CHARUCO, poses, rng, codec=cfg.ceiling.codec,
                            noise_sigma=cfg.ceiling.noise_sigma)
        atomic_write(truth / "charuco_poses.json", json.dumps(
            {"T_cam_from_board": [p.matrix().tolist() for p in poses]}, indent=1) + "\n")
        entries["charuco_video"] = f"calibration/{name}"
    _write_floor_placements(root, scene, floor_board)
    return entries


def floor_placement_rng(cfg: SimConfig) -> np.random.Generator:
    """The floor placements' own generator: drawing them changes nothing else a seed writes."""
    return np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(1000,)))


def plan_floor_placements(cfg: SimConfig, cam: CameraIntrinsics, T_room_from_cam: RigidTransform,
                          board: MarkerBoard, rng: np.random.Generator, margin_px: float = 12.0
                          ) -> list[RigidTransform]:
    """-> ``cfg.floor_placements.count`` true board poses T_room_from_board spread over the walking area.

    A grid of about square cells over the room less WALKING_MARGIN_M, one placement per cell (jittered by a
    fifth of a cell, yaw within +-23 deg), each pulled towards the camera's footprint until the whole board (and
    its paper margin) is at least ``margin_px`` inside the image.
    """
    from calibration.room_pose import project_room_points

    n = cfg.floor_placements.count
    W, D = cfg.room_size_m
    x0, y0, x1, y1 = WALKING_MARGIN_M, WALKING_MARGIN_M, W - WALKING_MARGIN_M, D - WALKING_MARGIN_M
    cols = max(1, int(np.ceil(np.sqrt(n * (x1 - x0) / (y1 - y0)))))
    rows = max(1, int(np.ceil(n / cols)))
    cells = [(c, r) for r in range(rows) for c in range(cols)][:n]
    u0, u1, v0, v1 = board.extent_m(0.03)
    outline = np.array([[u0, v0, 0.0], [u1, v0, 0.0], [u1, v1, 0.0], [u0, v1, 0.0]])
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    poses = []
    heights = cfg.floor_placements.heights_m
    for k, (c, r) in enumerate(cells):
        z = float(heights[k % len(heights)])
        cw, ch = (x1 - x0) / cols, (y1 - y0) / rows
        target = np.array([x0 + (c + 0.5 + rng.uniform(-0.2, 0.2)) * cw, y0 + (r + 0.5 + rng.uniform(-0.2, 0.2)) * ch])
        yaw = float(rng.uniform(-0.4, 0.4))
        for pull in np.linspace(0.0, 1.0, 21):
            xy = target + pull * (centre - target)
            T = RigidTransform(rotation_from_rpy(0.0, 0.0, yaw), np.array([xy[0], xy[1], z]))
            px = project_room_points(cam, T_room_from_cam, T.apply(outline))
            if (np.all(np.isfinite(px)) and np.all(px >= margin_px) and np.all(px[:, 0] <= cam.width_px - 1 - margin_px)
                    and np.all(px[:, 1] <= cam.height_px - 1 - margin_px)):
                poses.append(T)
                break
        else:
            raise UserError(f"cannot place the floor board wholly in the ceiling camera's view near room "
                            f"{target.round(2).tolist()} m: fewer floor_placements or a wider camera")
    return poses


def tape_measured(T_room_from_board: RigidTransform, rng: np.random.Generator, sigma_m: float,
                  sigma_deg: float) -> RigidTransform:
    """A board pose as a tape measures it: x, y off by N(0, sigma_m), the yaw by N(0, sigma_deg); still level.

    A board above the floor (on a table or stand) also has its measured height off by N(0, sigma_m / 2).
    """
    yaw = float(np.arctan2(T_room_from_board.rotation[1, 0], T_room_from_board.rotation[0, 0]))
    t = T_room_from_board.translation_m
    dx, dy, dyaw = rng.normal(0.0, sigma_m), rng.normal(0.0, sigma_m), np.radians(rng.normal(0.0, sigma_deg))
    dz = rng.normal(0.0, sigma_m / 2) if t[2] > 0 else 0.0
    return RigidTransform(rotation_from_rpy(0.0, 0.0, yaw + dyaw), np.array([t[0] + dx, t[1] + dy, t[2] + dz]))


def uneven_floor(T_room_from_board: RigidTransform, rng: np.random.Generator, flatness_sigma_m: float,
                 tilt_sigma_deg: float) -> RigidTransform:
    """A level board pose -> where it really lies on a floor that is not quite flat: tilted about room x and y
    by N(0, tilt_sigma_deg) each (about its own origin), a board on the floor (z < 5 cm) raised by
    N(0, flatness_sigma_m); a stand's height error is the tape's (:func:`tape_measured`)."""
    tilt = np.radians(rng.normal(0.0, tilt_sigma_deg, 2))
    on_floor = T_room_from_board.translation_m[2] < 0.05
    dz = rng.normal(0.0, flatness_sigma_m) if on_floor else 0.0
    return RigidTransform(rotation_from_rpy(float(tilt[0]), float(tilt[1]), 0.0) @ T_room_from_board.rotation,
                          T_room_from_board.translation_m + np.array([0.0, 0.0, dz]))


def _write_floor_placements(root: Path, scene: _Scene, board: MarkerBoard) -> None:
    """calibration/floor_placements/placementNN.png + _pose.yaml (tape-measured) and truth/floor_placements.yaml."""
    fp = scene.cfg.floor_placements
    if fp.count == 0:
        return
    rng = floor_placement_rng(scene.cfg)
    # The floor's unevenness from a generator of its own: with it off or on, the tape's draws are the same.
    floor_rng = np.random.default_rng(np.random.SeedSequence(scene.cfg.seed, spawn_key=(1001,)))
    poses = plan_floor_placements(scene.cfg, scene.ceiling_cam, scene.T_room_from_ceiling, board, rng)
    folder = root / "calibration" / "floor_placements"
    truth: list[dict[str, Any]] = []
    for k, T_level in enumerate(poses, 1):
        stem = f"placement{k:02d}"
        measured = tape_measured(T_level, rng, fp.sigma_m, fp.sigma_deg)
        T = (uneven_floor(T_level, floor_rng, fp.flatness_sigma_m, fp.tilt_sigma_deg)
             if fp.flatness_sigma_m or fp.tilt_sigma_deg else T_level)
        save_transform(folder / f"{stem}_pose.yaml", "board_to_room", measured,
                       {"notes": f"tape-measured (simulated: sigma {fp.sigma_m * 1000:g} mm on x and y, "
                                 f"{fp.sigma_deg:g} deg on the yaw); p_room = rotation @ p_board + translation_m"})
        image = render_floor_board_image(scene.ceiling.caster, scene.ceiling.background, board,
                                         scene.ceiling.T_cam_from_room.compose(T), rng,
                                         noise_sigma=scene.cfg.ceiling.noise_sigma)
        _write_png(folder / f"{stem}.png", image)
        truth.append({"image": f"calibration/floor_placements/{stem}.png",
                      "pose": f"calibration/floor_placements/{stem}_pose.yaml",
                      "board_to_room": {"rotation": T.rotation.tolist(), "translation_m": T.translation_m.tolist()},
                      "measured_board_to_room": {"rotation": measured.rotation.tolist(),
                                                 "translation_m": measured.translation_m.tolist()}})
    write_yaml(root / "truth" / "floor_placements.yaml",
               {"sigma_m": fp.sigma_m, "sigma_deg": fp.sigma_deg, "flatness_sigma_m": fp.flatness_sigma_m,
                "tilt_sigma_deg": fp.tilt_sigma_deg, "placements": truth},
               header="True floor-board placements (board_to_room) and what the pose files say (measured_...).")


def _write_png(path: Path, image: np.ndarray) -> None:
    """Write an image as PNG atomically; OpenCV reports a failed write only by returning False."""
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), image):
            raise MediaError(f"{path}: cannot write the image")


def _clock(rng: np.random.Generator, fps: float, start_s: float, end_s: float, max_ppm: float,
           readout: float) -> timing.StreamClock:
    drift = float(rng.uniform(-max_ppm, max_ppm))
    probe = timing.StreamClock(fps, start_s, drift, 0, readout)
    n = int(np.floor((end_s - start_s) / probe.period_s))
    return timing.StreamClock(fps, start_s, drift, n, readout)


@dataclass(frozen=True)
class TakePlan:
    """What happens in a take, before anything is rendered: when the light fires, the clocks, the walk."""

    pulses_s: np.ndarray  # (P, 2) [on, off] s, pulses_per_mark per mark, start mark first
    wall_clock: timing.StreamClock
    ceiling_clock: timing.StreamClock
    motion: HeadMotion
    occlusions: tuple[Occlusion, ...]  # hands over a marker
    marks_s: list[tuple[float, float]]  # per mark: its pulses, padded by led.MARK_PAD_S
    light_blocked: list[float]  # per mark: the fraction of it with the walker in the ceiling's view of the light


@dataclass(frozen=True)
class SceneGeometry:
    """Where the ceiling camera and the pulse light are (no rendering needed to know)."""

    head_board: MarkerBoard
    ceiling_cam: CameraIntrinsics
    T_room_from_ceiling: RigidTransform
    led_m: np.ndarray  # (3,) m


def scene_geometry(cfg: SimConfig) -> SceneGeometry:
    """The head board, the ceiling camera fitted to the room and the light's position for ``cfg``."""
    hb = cfg.head_board
    board = square_board(hb.dictionary, hb.marker_length_m, hb.spacing_m)
    radius = float(np.abs(board.corners_board_m()[..., :2]).max() * np.sqrt(2))
    try:
        cam, T_room_from_cam = fit_ceiling_camera(cfg.ceiling, cfg.room_size_m, cfg.walker.head_height_m,
                                                  cfg.walker.margin_m, radius)
    except ValueError as exc:
        raise UserError(f"simulator settings: ceiling: {exc}") from None
    return SceneGeometry(board, cam, T_room_from_cam, led.led_position(cfg.pulse_light, cfg.wall, cfg.room_size_m))


def take_rngs(cfg: SimConfig) -> tuple[np.random.Generator, np.random.Generator, list[np.random.Generator]]:
    """-> (the scene's generator, the calibration's, one per take): the seeds every run of ``cfg`` uses."""
    seeds = np.random.SeedSequence(cfg.seed).spawn(2 + cfg.takes)
    return (np.random.default_rng(seeds[0]), np.random.default_rng(seeds[1]),
            [np.random.default_rng(s) for s in seeds[2:]])


def plan_take(cfg: SimConfig, geometry: SceneGeometry, rng: np.random.Generator) -> TakePlan:
    """Draw a take's timing and walk from ``rng`` (the first draws of the take's generator, in this order)."""
    tc = cfg.timing
    starts = rng.uniform(0.0, tc.start_spread_s, 2)
    starts -= starts.min()
    # Jitter so that onsets fall at arbitrary sub-frame phases, as a hand on the button would.
    on1 = float(starts.max() + tc.lead_in_s + rng.uniform(0.0, 0.2))
    on2 = on1 + tc.walk_s + float(rng.uniform(0.0, 0.04))
    # A mark is one pulse, or a short train of pulses train_gap_s apart.
    step = tc.pulse_s + tc.train_gap_s
    pulses = np.array([[on + i * step, on + i * step + tc.pulse_s] for on in (on1, on2)
                       for i in range(tc.pulses_per_mark)])
    end = float(pulses[-1, 1]) + tc.tail_s
    wall_clock = _clock(rng, cfg.wall.fps, float(starts[0]), end + rng.uniform(0, 0.3), tc.max_drift_ppm,
                        cfg.wall.rolling_shutter_readout)
    ceil_clock = _clock(rng, cfg.ceiling.fps, float(starts[1]), end + rng.uniform(0, 0.3), tc.max_drift_ppm,
                        cfg.ceiling.rolling_shutter_readout)
    marks = led.mark_windows_s(pulses, tc.pulses_per_mark)
    camera_m = geometry.T_room_from_ceiling.translation_m
    forced = cfg.pulse_light.occlude_mark
    clear: tuple[tuple[float, float, np.ndarray, np.ndarray, float], ...] = ()
    if cfg.walker.light_clearance_m is not None:
        # The lab's rule: nobody in front of the light at a mark (but at the mark a test forces).
        kept = [w for w, m in zip(marks, ("start", "stop"), strict=True) if m != forced]
        top_m = cfg.walker.head_height_m + 0.05 + cfg.walker.bob_m
        clear = led.keep_clear_strips(camera_m, geometry.led_m, top_m, kept, cfg.walker.light_clearance_m)
    motion = head_motion(rng, cfg.room_size_m, 0.0, end + 0.5, cfg.walker, clear)
    occlusions = plan_occlusions(rng, geometry.head_board, 0.0, end, cfg.ceiling.occlusions_per_min)
    if forced != "none":
        spot = led.stand_in_front(camera_m, geometry.led_m, cfg.walker.head_height_m, cfg.room_size_m)
        window = marks[0 if forced == "start" else 1]
        motion = dataclasses.replace(motion, hold=led.hold_for_mark(spot, window, forced))
    blocked = [led.blocked_fraction(motion, occlusions, geometry.head_board, camera_m, geometry.led_m, w)
               for w in marks]
    return TakePlan(pulses, wall_clock, ceil_clock, motion, occlusions, marks, blocked)


def _write_take(root: Path, name: str, scene: _Scene, rng: np.random.Generator, progress: bool
                ) -> tuple[dict[str, Any], int, int]:
    cfg = scene.cfg
    tc = cfg.timing
    plan = plan_take(cfg, scene.geometry, rng)
    pulses, wall_clock, ceil_clock = plan.pulses_s, plan.wall_clock, plan.ceiling_clock
    motion, occlusions, blocked = plan.motion, plan.occlusions, plan.light_blocked
    if any(blocked):
        log.info("%s: the walker blocks the ceiling camera's view of the light during the %s", name,
                 " and ".join(m for m, b in zip(("start mark", "stop mark"), blocked, strict=True) if b))
    outfit = str(rng.choice(list(cfg.outfits)))
    r, g, b = (float(v) for v in rng.uniform(0.1, 0.7, 3))
    albedo = _OUTFIT_ALBEDO.get(outfit, (r, g, b))
    person_height = cfg.walker.head_height_m + 0.05
    raw = root / "raw" / name
    wall_drops = timing.choose_drops(rng, wall_clock.n_frames, cfg.wall.drop_prob)
    ceil_drops = timing.choose_drops(rng, ceil_clock.n_frames, cfg.ceiling.drop_prob, cfg.ceiling.drop_frames)

    wall_path = raw / f"wall{codec_extension(cfg.wall.codec)}"
    wall_rows: list[tuple[Any, ...]] = []
    wall_sensor = np.flatnonzero(~wall_drops)
    rows_w = np.arange(cfg.wall.height_px)
    with VideoWriter(wall_path, cfg.wall.codec, cfg.wall.fps, scene.wall.cam.size, threaded=True) as writer:
        for j, k in enumerate(tqdm(wall_sensor, desc=f"{name} wall", unit="frame", disable=not progress)):
            t_mid = float(wall_clock.mid_exposure_s(np.array([k]))[0])
            p = motion.position_m(np.array([t_mid]))[0]
            person = Person(p[:2], person_height, albedo_bgr=albedo)
            frac = timing.exposure_fraction(wall_clock, int(k), pulses, rows_w, cfg.wall.height_px)
            writer.write(scene.wall.render(person, t_mid, frac))
            wall_rows.append((j, float(t_mid), float(p[0]), float(p[1]), float(p[2])))

    ceil_path = raw / f"ceiling{codec_extension(cfg.ceiling.codec)}"
    ceil_rows: list[tuple[Any, ...]] = []
    ceil_sensor = np.flatnonzero(~ceil_drops)
    rows_c = np.arange(cfg.ceiling.height_px)
    cam = scene.ceiling_cam
    with VideoWriter(ceil_path, cfg.ceiling.codec, cfg.ceiling.fps, cam.size, threaded=True) as writer:
        for j, k in enumerate(tqdm(ceil_sensor, desc=f"{name} ceiling", unit="frame", disable=not progress)):
            t_open, t_close = timing.exposure_window_s(ceil_clock, int(k), cfg.ceiling.shutter)
            t_mid = 0.5 * (t_open + t_close)
            active = tuple(o for o in occlusions if o.t0_s < t_close and o.t1_s > t_open)
            frac = timing.exposure_fraction(ceil_clock, int(k), pulses, rows_c, cfg.ceiling.height_px,
                                            cfg.ceiling.shutter)
            writer.write(scene.ceiling.render(motion, t_open, t_close, active, frac))
            ceil_rows.append(_ceiling_truth_row(j, int(k), t_mid, motion, scene, active))

    entry: dict[str, Any] = {"name": name, "wall": str(wall_path.relative_to(root)),
                             "ceiling": str(ceil_path.relative_to(root)), "outfit": outfit}
    host_offset = float(rng.uniform(1e3, 1e5))
    for stream, clock, sensor, enabled, dev in (("wall", wall_clock, wall_sensor, cfg.wall.timestamps, False),
                                                 ("ceiling", ceil_clock, ceil_sensor, cfg.ceiling.timestamps, True)):
        if not enabled:
            continue
        before, after = timing.host_timestamps_ns(rng, clock, sensor, host_offset, tc.host_latency_s)
        device = timing.device_timestamps_ns(clock, sensor, float(rng.uniform(0, 1e4))) if dev else None
        path = raw / f"{stream}_timestamps.csv"
        save_timestamps(path, FrameTimestamps(np.arange(len(sensor)), sensor, before, after, device))
        entry[f"{stream}_timestamps"] = str(path.relative_to(root))

    scale, offset = timing.frame_map(wall_clock, ceil_clock)
    info = {
        "take": name,
        "pulses_s": pulses.tolist(),
        "wall": _stream_truth(wall_clock, pulses, wall_drops, 1.0, len(wall_sensor)),
        "ceiling": _stream_truth(ceil_clock, pulses, ceil_drops, cfg.ceiling.shutter, len(ceil_sensor)),
        "ceiling_frame_of_wall_frame": {"scale": scale, "offset": offset,
                                        "notes": "ceiling sensor frames (= video frames before the first drop)"},
        "host_clock_offset_s": host_offset,
        "occlusions": [{"marker_id": o.marker_id, "t0_s": o.t0_s, "t1_s": o.t1_s} for o in occlusions],
        "outfit": outfit, "outfit_albedo_bgr": list(albedo),
        "person": {"height_m": person_height, "radius_m": 0.2},
        "pulse_light_m": scene.geometry.led_m.tolist(),
        # Per mark (start, stop): the fraction of the mark's pulses, padded by MARK_PAD_S, during which the walker
        # was on the ceiling camera's line of sight to the light.
        "light_blocked_fraction": blocked,
    }
    save_take_truth(root / "truth" / name, info, ceil_rows, wall_rows)
    return entry, len(wall_sensor), len(ceil_sensor)


def _stream_truth(clock: timing.StreamClock, pulses: np.ndarray, drops: np.ndarray, shutter: float,
                  video_frames: int) -> dict[str, Any]:
    onsets = clock.frame_coord(pulses[:, 0])
    ends = clock.frame_coord(pulses[:, 1])
    dropped = np.flatnonzero(drops)

    def to_video(f: np.ndarray) -> list[float]:
        return [float(v - np.count_nonzero(dropped < np.floor(v))) for v in f]

    return {"fps": clock.fps, "drift_ppm": clock.drift_ppm, "period_s": clock.period_s, "start_s": clock.start_s,
            "sensor_frames": clock.n_frames, "frames": video_frames, "shutter": shutter,
            "rolling_shutter_readout": clock.readout,
            "pulse_onsets": onsets.tolist(), "pulse_ends": ends.tolist(),
            "pulse_onsets_video": to_video(onsets), "pulse_ends_video": to_video(ends),
            "dropped_sensor_frames": dropped.tolist()}


def _ceiling_truth_row(j: int, k: int, t_mid: float, motion: HeadMotion, scene: _Scene,
                       active: tuple[Occlusion, ...]) -> tuple[Any, ...]:
    T_room_from_board = motion.T_room_from_board(t_mid)
    roll, pitch = motion.tilt_rad(np.array([t_mid]))
    yaw = float(motion.yaw_rad(np.array([t_mid]))[0])
    T_cam_from_board = scene.ceiling.T_cam_from_room.compose(T_room_from_board)
    corners = scene.ceiling_cam.project(T_cam_from_board.apply(scene.head_board.corners_board_m().reshape(-1, 3)))
    w, h = scene.ceiling_cam.size
    in_view = int(np.all((corners[:, 0] >= 0) & (corners[:, 0] <= w - 1) & (corners[:, 1] >= 0)
                         & (corners[:, 1] <= h - 1)))
    hidden = hidden_markers(scene.ceiling_cam, scene.head_board, T_cam_from_board, active)
    p = T_room_from_board.translation_m
    return (j, k, t_mid, float(p[0]), float(p[1]), float(p[2]), yaw, float(roll[0]), float(pitch[0]), in_view,
            ";".join(str(i) for i in sorted(hidden)))


def _write_manifest(root: Path, scene: _Scene, name: str, calib: dict[str, str], takes: list[dict[str, Any]]
                    ) -> None:
    cfg = scene.cfg
    wall_cam, ceil_cam = scene.wall.cam, scene.ceiling_cam

    def camera(device: int, c: Any, shutter: float, size: tuple[int, int], roi: list[int]) -> dict[str, Any]:
        settings = {"auto_exposure": False, "exposure_ms": round(1000 / c.fps * shutter, 3), "gain": 0.0,
                    "white_balance_k": 4500.0, "autofocus": False}
        return {"source": device, "fps": c.fps, "resolution": list(size), "codec": c.codec, "settings": settings,
                "pulse_roi_px": roi, "rolling_shutter_readout": c.rolling_shutter_readout}

    wall_entry = camera(0, cfg.wall, 1.0, wall_cam.size,
                        _roi(scene.wall.led_px, wall_cam.size, max(6, cfg.wall.width_px // 16)))
    side = min(wall_cam.size)
    wall_entry["crop"] = {"square_px": [(wall_cam.size[0] - side) // 2, (wall_cam.size[1] - side) // 2, side]}
    manifest = {
        "format_version": 1,
        "name": name,
        "room_size_m": list(cfg.room_size_m),
        "subject": cfg.subject,
        **({"subjects": {cfg.subject: {"head_height_m": cfg.walker.head_height_m}}} if cfg.subject else {}),
        **({} if cfg.walker.margin_m == WALKING_MARGIN_M else {"walking_area_m": _walking_area(cfg)}),
        "notes": f"simulated by rig simulate (seed {cfg.seed}); ground truth in truth/",
        "cameras": {"wall": wall_entry,
                    "ceiling": camera(1, cfg.ceiling, cfg.ceiling.shutter, ceil_cam.size,
                                      _roi(scene.ceiling.led_px, ceil_cam.size, max(8, cfg.ceiling.width_px // 32)))},
        "boards": {"head": "calibration/head_board.yaml", "floor": "calibration/floor_board.yaml",
                   "charuco": "calibration/charuco_board.yaml"},
        "calibration": calib,
        "pulse_light": {"port": "/dev/ttyACM0", "baud": 115200, "pulse_s": cfg.timing.pulse_s,
                        "gap_s": cfg.timing.train_gap_s, "pulses": cfg.timing.pulses_per_mark},
        "takes": takes,
    }
    write_yaml(root / MANIFEST_NAME, to_plain(manifest),
               header="Session manifest written by `rig simulate`. Paths are relative to this folder.")


def _walking_area(cfg: SimConfig) -> list[float]:
    """Where the simulated walker walks: the room less its margin, ``[x0, y0, x1, y1]`` m."""
    (W, D), m = cfg.room_size_m, cfg.walker.margin_m
    return [m, m, W - m, D - m]
