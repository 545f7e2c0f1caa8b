"""Ground-truth tracking: the head board's room position in every frame of a ceiling video.

Per frame: find the board's markers (first in a window round the last pose, the whole frame when
that misses any), locate each marker's corners on its edges, solve the board pose from all corners
at once, and map the board origin into the room. The paper's policy is the default: a position is
taken only when every marker of the board is seen; ``min_markers`` accepts fewer, and each row says
which rule produced it. Decoding runs in a background thread so that it overlaps detection.

Where detection fails (motion blur, defocus) shortly after a measured frame, the board's pose is
predicted from the last measured poses and fitted to the image by rendering the board, blurred along
its predicted motion over the shutter (calibration.board_model); such a row's rule is ``model``, and
it counts only when all of the board's markers lie inside the image and each fits (see
:class:`TrackConfig`). Detection re-seeds the model whenever it succeeds; a frame whose fit is poor
is not measured (reason ``model_fit``).

Outputs (written under ``.partial`` names and renamed only once complete): the track CSV, its HDF5
detail file and a plot of the trajectory and detection quality.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from tqdm import tqdm

from calibration.board_model import BoardAppearance, FitSettings, ModelFit, PixelRays, board_appearance, fit_board_pose
from calibration.boards import MarkerBoard, load_board
from calibration.camera import CameraIntrinsics, load_camera_info
from calibration.detect import DetectorConfig, MarkerDetections, MarkerDetector
from calibration.headpose import board_bbox_px, estimate_board_pose, yaw_roll_pitch
from calibration.room import RigidTransform, RoomCalibration, load_room, rotation_angle_deg
from nlos_core.config import check, non_negative, positive, to_plain
from nlos_core.errors import ConfigError, MediaError
from rig.groundtruth.io import REASONS, RULES, SEARCHES, TrackResult, csv_text, partial_path, write_track_h5
from rig.media.timestamps import camera_frame_numbers
from rig.media.video import compute_threads_beside_decode, decoded_frames, probe_video

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackConfig:
    """How ``rig track`` measures each frame.

    Attributes:
        min_markers: markers needed for a position; 0 means all of the board's (the paper's policy).
        max_reproj_px: a pose whose RMS reprojection error exceeds this is not taken (reason ``reproj``).
        edge_refine: locate corners on the markers' edges (else OpenCV's sub-pixel corners only).
        roi: search a window round the last pose first.
        roi_margin_m: how far round the board (in the board plane) that window reaches.
        prior_frames: the last pose seeds the next one for this many frames.
        refinement, adaptive_win_step: ArUco detector settings (see calibration.detect.DetectorConfig).
        model_tracking: where detection fails, fit the board's rendered model to the image (rule ``model``).
        exposure_ms: the ceiling camera's shutter time, for the motion blur's first guess (``rig track SESSION``
            takes it from session.yaml); None: half the frame period (the blur is fitted in any case).
        model_max_gap: fit only this many frames after the last pose known (measured, or seeded by a partial
            detection or a fit that failed on one marker only; the prediction goes stale).
        model_max_residual: a marker whose RMS residual over the fitted contrast exceeds this is not fitted
            (a hand over it, the board's edge): the frame is not measured.
        model_max_std_mm: the board origin's standard error (x-y, from the fit's normal equations) must stay
            below this.
        model_strict_residual, model_strict_std_mm: a fit whose worst marker residual exceeds the first must have an
            x-y standard error within the second.
        model_max_defocus_change_px: once three close fits (worst marker residual within ``model_strict_residual``)
            were accepted, a fit's defocus must lie this close to the median of the last five of them (the lens
            does not change; a fit that smears itself wider is misaligned).
        model_max_jump_m, model_max_turn_deg: the fitted pose must stay this close to the predicted one.
        model_refine_blur_px: a detected frame whose markers are predicted to smear this far (px, over the shutter)
            is also fitted by the model, from the detected pose; the fit's pose is taken (rule ``model``) when it
            passes the gates and lies within ``model_refine_max_jump_m`` of the detection (0, the default: never;
            a fit per blurred frame costs more CPU than the rest of the tracker on a normal take).
    """

    min_markers: int = field(default=0, metadata=non_negative())
    max_reproj_px: float = field(default=1.0, metadata=positive())
    edge_refine: bool = True
    roi: bool = True
    roi_margin_m: float = field(default=0.15, metadata=non_negative())
    prior_frames: int = field(default=3, metadata=non_negative())
    refinement: str = field(default="subpix", metadata=check(
        lambda v: v in ("none", "subpix", "contour", "apriltag"), "one of none, subpix, contour, apriltag"))
    adaptive_win_step: int = field(default=4, metadata=check(lambda v: v >= 1, "an integer >= 1"))
    model_tracking: bool = True
    exposure_ms: float | None = field(default=None, metadata=positive())
    model_max_gap: int = field(default=6, metadata=check(lambda v: v >= 1, "an integer >= 1"))
    model_max_residual: float = field(default=0.12, metadata=positive())
    model_max_std_mm: float = field(default=0.5, metadata=positive())
    model_strict_residual: float = field(default=0.05, metadata=positive())
    model_strict_std_mm: float = field(default=0.3, metadata=positive())
    model_max_defocus_change_px: float = field(default=0.35, metadata=positive())
    model_max_jump_m: float = field(default=0.03, metadata=positive())
    model_max_turn_deg: float = field(default=20.0, metadata=positive())
    model_refine_blur_px: float = field(default=0.0, metadata=non_negative())
    model_refine_max_jump_m: float = field(default=0.01, metadata=positive())

    def detector(self) -> DetectorConfig:
        return DetectorConfig(refinement=self.refinement, adaptive_win_step=self.adaptive_win_step,
                              edge_refine=self.edge_refine)


@dataclass(frozen=True)
class FrameMeasurement:
    """One frame's result (see TrackResult for the meaning of each field)."""

    detections: MarkerDetections
    used: np.ndarray  # (M,) bool: which detections went into the pose
    T_cam_from_board: RigidTransform | None
    position_room_m: np.ndarray | None
    yaw_rad: float
    reproj_px: float
    ambiguity: float
    valid: bool
    rule: str
    reason: str
    search: str
    fit: ModelFit | None = None


class BoardTracker:
    """Measures the board frame by frame; keeps the last pose to seed the next frame's search and pose."""

    def __init__(self, board: MarkerBoard, cam: CameraIntrinsics, room: RoomCalibration,
                 config: TrackConfig | None = None, frame_period_s: float = 1 / 30) -> None:
        self.board, self.cam, self.room = board, cam, room
        self.config = config or TrackConfig()
        if self.config.min_markers > len(board.ids):
            raise ConfigError("track config", "min_markers",
                              f"the board has {len(board.ids)} markers, cannot require {self.config.min_markers}")
        self.need = self.config.min_markers or len(board.ids)
        self.detector = MarkerDetector(board, self.config.detector(), K=cam.K, dist=cam.dist)
        self._last: tuple[int, RigidTransform] | None = None
        self._frame = -1
        # Poses of the last frames, (frame, pose), for the model's prediction of pose and motion: measured ones, and
        # seeds (a partial detection, a fit refused for one marker) that place the board but measure nothing.
        self._history: list[tuple[int, RigidTransform]] = []
        self._measured: set[int] = set()
        self._defocus_px = 0.5
        # The frame and blur (px over the shutter) of the last accepted model fit.
        self._fit_blur: tuple[int, np.ndarray] | None = None
        # The defocus of the last accepted fits: a lens's blur does not jump from frame to frame.
        self._defocus_seen: list[float] = []
        self._appearance: BoardAppearance | None = None  # the model's inputs, made at the first fit
        self._rays: PixelRays | None = None
        # The last frame where one marker alone did not fit (a hand over it): the next frame is screened first.
        self._covered_frame = -2
        exposure_s = (self.config.exposure_ms / 1000.0 if self.config.exposure_ms is not None
                      else 0.5 * frame_period_s)
        self._shutter_frames = min(exposure_s / frame_period_s, 1.0)

    def _board_appearance(self) -> BoardAppearance:
        if self._appearance is None:
            self._appearance = board_appearance(self.board)
        return self._appearance

    def _pixel_rays(self) -> PixelRays:
        if self._rays is None:
            self._rays = PixelRays(self.cam)
        return self._rays

    def _prior(self) -> RigidTransform | None:
        if self._last is None or self._frame - self._last[0] > self.config.prior_frames:
            return None
        return self._last[1]

    def _detect(self, gray: np.ndarray, prior: RigidTransform | None) -> tuple[MarkerDetections, str]:
        full_count = len(self.board.ids)
        if self.config.roi and prior is not None:
            roi = board_bbox_px(prior, self.board, self.cam, self.config.roi_margin_m)
            found = self.detector.detect(gray, roi)
            if len(found) == full_count:
                return found, "roi"
            wide = self.detector.detect(gray)
            return (wide if len(wide) > len(found) else found), "full"
        return self.detector.detect(gray), "full"

    def measure(self, image: np.ndarray, sensor_frame: int | None = None) -> FrameMeasurement:
        """(H, W) gray or (H, W, 3) BGR uint8 frame -> this frame's measurement (frames in video order).

        ``sensor_frame``: the camera's own number of this frame (the take's timestamps file), so that the motion
        predicted from the last poses spans the frames the camera dropped in between; None: the next frame.
        """
        self._frame = self._frame + 1 if sensor_frame is None else max(int(sensor_frame), self._frame + 1)
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        prior = self._prior()
        found, search = self._detect(gray, prior)
        assert found.refined is not None
        used = found.refined
        empty = FrameMeasurement(found, used, None, None, np.nan, np.nan, np.nan, False, "", "", search)
        m = self._detected(found, used, prior, empty)
        if m.valid or not self.config.model_tracking:
            if m.valid and self.config.model_tracking and m.rule == "all":
                m = self._refine(gray, m)
            if m.valid:
                self._remember(m.T_cam_from_board)
            return m
        seed = self._seed(found, used, prior, m)
        return self._model(gray, m, seed)

    def _refine(self, gray: np.ndarray, m: FrameMeasurement) -> FrameMeasurement:
        """A detected frame whose markers smear by ``model_refine_blur_px`` or more over the shutter (predicted from
        the last two measured poses, the board's turn included): the model fitted from the detected pose. Under
        such blur the detected corners err by millimetres where the fit does not; its pose replaces the detected
        one (rule ``model``) when it passes the model's gates and lies within ``model_refine_max_jump_m`` of the
        detection, else the detection stands."""
        c = self.config
        recent = [(k, T) for k, T in self._history if k in self._measured and self._frame - k <= 2]
        if c.model_refine_blur_px <= 0 or len(recent) < 2 or m.T_cam_from_board is None:
            return m
        T_det = m.T_cam_from_board
        _, T_before, T_after = predict_pose(recent, self._frame, self._shutter_frames, True)
        blur = board_motion_px(self.board, self.cam, T_before, T_after)
        spin = board_spin_rad(T_before, T_after)
        corners = m.detections.corners_px.reshape(-1, 2)
        arm_px = float(np.max(np.hypot(*(corners - corners.mean(axis=0)).T)))
        if float(np.hypot(*blur)) + abs(spin) * arm_px < c.model_refine_blur_px:
            return m
        fit = fit_board_pose(gray, self.cam, self.board, self._board_appearance(), T_det, blur, self._defocus_px,
                             FitSettings(), spin_pred_rad=spin, pixel_rays=self._pixel_rays())
        if fit.T_cam_from_board is None or not self._fit_ok(fit, T_det, 0, 1.0):
            return m
        T = fit.T_cam_from_board
        if float(np.linalg.norm(T.translation_m - T_det.translation_m)) > c.model_refine_max_jump_m:
            return m
        T_room_from_board = self.room.T_room_from_cam.compose(T)
        yaw, _, _ = yaw_roll_pitch(T_room_from_board.rotation)
        self._learn_defocus(fit)
        return replace(m, T_cam_from_board=T, position_room_m=T_room_from_board.translation_m, yaw_rad=yaw,
                       reproj_px=np.nan, ambiguity=np.nan, rule="model", fit=fit)

    def _seed(self, found: MarkerDetections, used: np.ndarray, prior: RigidTransform | None,
              m: FrameMeasurement) -> RigidTransform | None:
        """A pose from this frame's markers that is no measurement (too few markers, or a large error) but seeds the
        model: two or more markers whose corners agree with one pose."""
        if m.T_cam_from_board is not None and m.reproj_px <= 3.0 * self.config.max_reproj_px:
            return m.T_cam_from_board
        if used.sum() < 2 or m.T_cam_from_board is not None:
            return None
        pose = estimate_board_pose(found.select(used), self.board, self.cam, prior)
        if pose is None or pose.reproj_px > self.config.max_reproj_px:
            return None
        return pose.T_cam_from_board

    def _detected(self, found: MarkerDetections, used: np.ndarray, prior: RigidTransform | None,
                  empty: FrameMeasurement) -> FrameMeasurement:
        if len(found) == 0:
            return replace(empty, reason="no_markers")
        if used.sum() < self.need:
            # Markers whose edges cannot be located are usually partly covered: not trusted.
            return replace(empty, reason="too_few_markers")
        pose = estimate_board_pose(found.select(used), self.board, self.cam, prior)
        if pose is None:
            return replace(empty, reason="no_pose")
        T_room_from_board = self.room.T_room_from_cam.compose(pose.T_cam_from_board)
        yaw, _, _ = yaw_roll_pitch(T_room_from_board.rotation)
        m = replace(empty, T_cam_from_board=pose.T_cam_from_board, position_room_m=T_room_from_board.translation_m,
                     yaw_rad=yaw, reproj_px=pose.reproj_px, ambiguity=pose.ambiguity)
        if pose.reproj_px > self.config.max_reproj_px:
            return replace(m, reason="reproj")
        return replace(m, valid=True, rule="all" if pose.markers == len(self.board.ids) else "partial")

    def _remember(self, T: RigidTransform | None) -> None:
        assert T is not None
        self._last = (self._frame, T)
        kept = [(k, P) for k, P in self._history if k != self._frame]
        self._history = [*kept[-2:], (self._frame, T)]
        self._measured = {k for k in self._measured if k > self._frame - 8} | {self._frame}

    def _model(self, gray: np.ndarray, failed: FrameMeasurement, seed: RigidTransform | None) -> FrameMeasurement:
        """Detection failed: fit the rendered board at its predicted pose (only shortly after a measured frame or
        from this frame's partial detection)."""
        recent = [(k, T) for k, T in self._history if self._frame - k <= self.config.model_max_gap + 1]
        if seed is not None:
            # This frame's own markers place the board; the history still gives its motion (the blur).
            recent = [*recent, (self._frame, seed)]
            self._history = [*self._history[-2:], (self._frame, seed)]
        if not recent or self._frame - recent[-1][0] > self.config.model_max_gap:
            return failed
        rated = all(k in self._measured for k, _ in recent[-2:])
        T_pred, T_before, T_after = predict_pose(recent, self._frame, self._shutter_frames, rated)
        gap = self._frame - recent[-1][0]
        starts = [(T_pred, board_motion_px(self.board, self.cam, T_before, T_after), board_spin_rad(T_before, T_after))]
        if (len(recent) == 1 and gap > 0 and self._fit_blur is not None and self._fit_blur[0] == recent[-1][0]
                and float(np.hypot(*self._fit_blur[1])) >= 1.0):
            # One pose and no motion to go on (a run's start): standing still it misses a running board by a frame's
            # motion, ~70 mm. But that pose's fit saw the board smeared, and the smear is its image motion over the
            # shutter, up to the sign (a smear looks the same either way): both ways are tried.
            starts = [self._moved(T_pred, sign * self._fit_blur[1], gap) for sign in (1.0, -1.0)]
        # A stale prediction starts from a softer image (a wider basin); the fit sharpens it as it converges.
        start_defocus = max(self._defocus_px, min(0.5 + 0.5 * gap, 2.0))
        # A prediction that rests on seeds alone is looser: the fit is judged by the image, the gate only
        # catches a fit run away.
        on_seeds = not all(k in self._measured for k, _ in recent[-2:] if k != self._frame)
        fit, ok = None, False
        for T_start, blur, spin in starts:
            tried = fit_board_pose(gray, self.cam, self.board, self._board_appearance(), T_start, blur, start_defocus,
                                   FitSettings(), screen=seed is not None or self._covered_frame == self._frame - 1,
                                   spin_pred_rad=spin, pixel_rays=self._pixel_rays())
            passed = tried.T_cam_from_board is not None and self._fit_ok(tried, T_start, gap,
                                                                         3.0 if on_seeds else 1.0)
            if fit is None or (passed and (not ok or tried.residual < fit.residual)):
                fit, ok = tried, passed
        assert fit is not None
        refused = replace(failed, reason="model_fit", fit=fit)
        if not ok:
            if (seed is None and fit.T_cam_from_board is not None and fit.inside
                    and np.sum(fit.marker_residual <= 2.0 * self.config.model_max_residual) >= len(self.board.ids) - 1):
                # Most of the board fits (a hand over one marker): no measurement, but where the board is for the
                # next frame's prediction.
                self._history = [*self._history[-2:], (self._frame, fit.T_cam_from_board)]
                self._covered_frame = self._frame
            elif fit.T_cam_from_board is None and fit.inside and fit.evaluations == 1:
                # Screened: at the predicted pose one marker stands far above the rest, as under the hand a frame
                # ago. Refused after one rendering instead of a whole fit (the costliest part of tracking a normal
                # take, where a hand stays over the board for many frames).
                self._covered_frame = self._frame
            return refused
        T = fit.T_cam_from_board
        assert T is not None
        T_room_from_board = self.room.T_room_from_cam.compose(T)
        yaw, _, _ = yaw_roll_pitch(T_room_from_board.rotation)
        self._learn_defocus(fit)
        self._fit_blur = (self._frame, fit.blur_px)
        self._remember(T)
        return replace(failed, T_cam_from_board=T, position_room_m=T_room_from_board.translation_m, yaw_rad=yaw,
                       reproj_px=np.nan, ambiguity=np.nan, valid=True, rule="model", reason="", fit=fit)

    def _learn_defocus(self, fit: ModelFit) -> None:
        """An accepted fit's defocus: the next fit's start, and (from close fits only) the defocus gate's reference."""
        self._defocus_px = float(np.clip(fit.defocus_px, 0.3, 3.0))
        if float(np.max(fit.marker_residual)) <= self.config.model_strict_residual:
            # Two loose fits at a run's start (partial detections, residual 0.056-0.058) had put the reference at
            # 1.82 px where the lens gave 1.5, and the gate then refused the right fits that followed (1.42-1.45 px),
            # learning only from those it let through.
            self._defocus_seen = [*self._defocus_seen[-4:], float(fit.defocus_px)]

    def _moved(self, T: RigidTransform, blur_px: np.ndarray, frames: int
               ) -> tuple[RigidTransform, np.ndarray, float]:
        """A pose moved on by ``frames`` at the speed a blur of ``blur_px`` (2,) over the shutter gives -> (pose, its
        blur, no turn): the fit's start where one pose alone is known."""
        z = float(T.translation_m[2])
        per_shutter_m = np.array([blur_px[0] * z / self.cam.K[0, 0], blur_px[1] * z / self.cam.K[1, 1], 0.0])
        step_m = per_shutter_m * frames / max(self._shutter_frames, 1e-3)
        return RigidTransform(T.rotation, T.translation_m + step_m), np.asarray(blur_px, float), 0.0

    def _fit_ok(self, fit: ModelFit, T_pred: RigidTransform, gap: int, looser: float) -> bool:
        """All markers inside the image and each fitted; a well-conditioned pose close to the prediction."""
        j = self.judge_fit(fit, T_pred, gap, looser)
        log.debug("frame %d model fit: residual %s, std %.3f mm, jump %.1f mm, turn %.1f deg, cond %.2g, gap %d -> %s",
                  self._frame, np.round(fit.marker_residual, 3), j.std_mm, j.jump_mm, j.turn_deg, fit.condition, gap,
                  ",".join(j.failed) or "ok")
        return not j.failed

    def judge_fit(self, fit: ModelFit, T_pred: RigidTransform, gap: int, looser: float) -> FitJudgement:
        """A model fit (with a pose) against the gates, ``gap`` frames after the last pose, ``looser`` times the jump
        and turn allowed -> what the gates saw and the names of those it fails."""
        c = self.config
        assert fit.T_cam_from_board is not None
        R_room_from_cam = self.room.T_room_from_cam.rotation
        cov_room = R_room_from_cam @ fit.position_cov_m2 @ R_room_from_cam.T
        std_xy_mm = 1000.0 * float(np.sqrt(max(cov_room[0, 0] + cov_room[1, 1], 0.0)))
        jump_m = float(np.linalg.norm(fit.T_cam_from_board.translation_m - T_pred.translation_m))
        turn = rotation_angle_deg(fit.T_cam_from_board.rotation, T_pred.rotation)
        # A fit that leaves a residual well above the noise (the model not quite the image: a turn or a jerk during
        # the shutter) is trusted only where its position is tightly determined: the one running-frame fit off by
        # 4.8 mm left 0.083 with a standard error of 0.49 mm; every fit that left more than 0.05 and was right
        # had at most 0.3 mm (grid runs of 2026-12-22, seed 0, defocus 1.5 px and running).
        worst = float(np.max(fit.marker_residual))
        loose = worst > c.model_strict_residual
        # A fit that grows the defocus well past the last fits' smears the board over a misalignment (running,
        # seed 1, frame 53: 5.5 mm off at defocus 2.0 px where the lens gave 1.45).
        seen = float(np.median(self._defocus_seen)) if self._defocus_seen else float("nan")
        reach = max(1.0, gap / 2.0) * looser
        failed = [name for name, bad in (
            ("inside", not fit.inside),
            ("defocus_change", len(self._defocus_seen) >= 3
             and abs(fit.defocus_px - seen) > c.model_max_defocus_change_px),
            ("residual", not bool(np.all(fit.marker_residual <= c.model_max_residual))),
            ("std", std_xy_mm > c.model_max_std_mm),
            ("strict_std", loose and c.model_strict_std_mm < std_xy_mm <= c.model_max_std_mm),
            ("condition", not (np.isfinite(fit.condition) and fit.condition < 1e10)),
            ("jump", jump_m > c.model_max_jump_m * reach),
            ("turn", turn > c.model_max_turn_deg * reach)) if bad]
        return FitJudgement(worst, std_xy_mm, 1000.0 * jump_m, turn, float(fit.defocus_px), seen, tuple(failed))


@dataclass(frozen=True)
class FitJudgement:
    """What :meth:`BoardTracker.judge_fit` saw in one model fit (mm, degrees, px) and the gates it failed (none:
    accepted)."""

    residual_max: float
    std_mm: float
    jump_mm: float
    turn_deg: float
    defocus_px: float
    defocus_median_px: float
    failed: tuple[str, ...]


def predict_pose(history: list[tuple[int, RigidTransform]], frame: int, shutter_frames: float, spin: bool = True
                 ) -> tuple[RigidTransform, RigidTransform, RigidTransform]:
    """(frame, pose) pairs, oldest first -> the poses predicted at ``frame``'s mid-exposure and at its shutter's
    opening and closing (``shutter_frames`` apart): constant velocity from the last two, else the last pose
    standing still. ``spin`` False keeps the last rotation (a rate from rough poses would mislead)."""
    k1, T1 = history[-1]
    if len(history) < 2:
        return T1, T1, T1
    k0, T0 = history[-2]
    dk = max(k1 - k0, 1)
    v_t = (T1.translation_m - T0.translation_m) / dk
    w, _ = cv2.Rodrigues(T1.rotation @ T0.rotation.T)
    w = w.reshape(3) / dk if spin else np.zeros(3)

    def at(frames: float) -> RigidTransform:
        dR, _ = cv2.Rodrigues(w * frames)
        return RigidTransform(dR @ T1.rotation, T1.translation_m + v_t * frames)

    ahead = frame - k1
    return at(ahead), at(ahead - shutter_frames / 2), at(ahead + shutter_frames / 2)


def board_motion_px(board: MarkerBoard, cam: CameraIntrinsics, T_open: RigidTransform, T_close: RigidTransform
                    ) -> np.ndarray:
    """-> (2,) px: how far the board's centre moves in the image between two poses (the shutter's blur)."""
    centre = np.array([[*board.centers_m.mean(axis=0), 0.0]])
    return (cam.project(T_close.apply(centre)) - cam.project(T_open.apply(centre)))[0]


def board_spin_rad(T_open: RigidTransform, T_close: RigidTransform) -> float:
    """-> rad: how far the board turns about its own normal between two poses (the shutter's turn)."""
    w, _ = cv2.Rodrigues(T_open.rotation.T @ T_close.rotation)
    return float(w[2, 0])


def record(track: TrackResult, i: int, m: FrameMeasurement) -> None:
    """Store frame ``i``'s measurement into ``track``'s arrays."""
    index = {int(v): k for k, v in enumerate(track.ids.tolist())}
    for j, marker_id in enumerate(m.detections.ids.tolist()):
        k = index[int(marker_id)]
        track.detected[i, k] = True
        track.corners_px[i, k] = m.detections.corners_px[j]
    if m.rule == "model":
        track.markers[i] = len(track.ids)
    else:
        track.markers[i] = int(m.used.sum()) if m.T_cam_from_board is not None else 0
    if m.fit is not None and m.fit.T_cam_from_board is not None:
        track.fit_residual[i] = m.fit.residual
    track.search[i] = SEARCHES.index(m.search)
    track.reason[i] = REASONS.index(m.reason)
    track.rule[i] = RULES.index(m.rule)
    track.valid[i] = m.valid
    if m.T_cam_from_board is not None and m.position_room_m is not None:
        track.T_cam_from_board[i] = m.T_cam_from_board.matrix()
        track.position_room_m[i] = m.position_room_m
        track.reproj_px[i] = m.reproj_px
        track.ambiguity[i] = m.ambiguity
        track.yaw_rad[i] = m.yaw_rad


def track_frames(frames: Iterator[np.ndarray], tracker: BoardTracker, n_frames: int, *, progress: bool = False,
                 desc: str = "track", also: Callable[[np.ndarray], None] | None = None,
                 sensor_frames: np.ndarray | None = None) -> TrackResult:
    """Measure every frame of an iterator -> results for the frames it held (at most ``n_frames`` expected).

    ``also(frame)`` is called with every decoded frame: other work on the same video shares this decode.
    ``sensor_frames`` (F,) int: the camera's frame numbers of the video's frames (see :meth:`BoardTracker.measure`).
    """
    track = TrackResult.empty(n_frames, tracker.board.ids)
    i = 0
    with tqdm(total=n_frames, unit="frame", desc=desc, disable=not progress, leave=False) as bar:
        for frame in frames:
            if i >= len(track):  # the header under-counted: grow
                track = _grow(track, len(track) + 256)
            sensor = int(sensor_frames[i]) if sensor_frames is not None and i < len(sensor_frames) else None
            record(track, i, tracker.measure(frame, sensor))
            if also is not None:
                also(frame)
            i += 1
            bar.update(1)
    return track.truncate(i)


def _grow(track: TrackResult, n_frames: int) -> TrackResult:
    bigger = TrackResult.empty(n_frames, track.ids)
    for name in track.__dataclass_fields__:
        if name != "ids":
            getattr(bigger, name)[:len(track)] = getattr(track, name)
    return bigger


@dataclass(frozen=True)
class TrackSummary:
    """What ``rig track`` did: counts, rates and the files it wrote."""

    frames: int
    valid: int
    by_rule: dict[str, int]
    by_reason: dict[str, int]
    roi_frames: int
    median_reproj_px: float
    seconds: float
    csv_path: Path
    h5_path: Path
    plot_path: Path | None

    def format(self) -> str:
        share = 100.0 * self.valid / max(self.frames, 1)
        reasons = ", ".join(f"{k} {v}" for k, v in self.by_reason.items() if v) or "none"
        rules = ", ".join(f"{k} {v}" for k, v in self.by_rule.items() if v) or "none"
        lines = [f"{self.frames} frames, {self.valid} measured ({share:.1f} %): {rules}",
                 f"not measured: {reasons}",
                 f"median reprojection error {self.median_reproj_px:.3f} px; "
                 f"{self.roi_frames} frames found in the search window; "
                 f"{self.frames / max(self.seconds, 1e-9):.1f} frames/s",
                 f"wrote {self.csv_path} and {self.h5_path}" + (f" (plot {self.plot_path})" if self.plot_path else "")]
        return "\n".join(lines)


def detail_path(csv_path: Path) -> Path:
    """The HDF5 detail file beside a track CSV: ``track.csv`` -> ``track.h5``."""
    return csv_path.with_suffix(".h5")


def plot_path_for(csv_path: Path) -> Path:
    return csv_path.with_name(csv_path.stem + "_track.png")


def check_inputs(video: Path, cam: CameraIntrinsics, intrinsics_path: Path) -> tuple[int, float]:
    """Video and intrinsics agree on the image size -> (the frame count the video's header gives, its rate)."""
    info = probe_video(video)
    if (info.width, info.height) != (cam.width_px, cam.height_px):
        raise ConfigError(intrinsics_path, "image_width/image_height",
                          f"the intrinsics are for {cam.width_px}x{cam.height_px} images but {video} is "
                          f"{info.width}x{info.height}: calibrate this camera at this resolution")
    return info.frames, (info.fps if info.fps and np.isfinite(info.fps) and info.fps > 0 else 30.0)


def run_track(video: Path, intrinsics_path: Path, room_path: Path, board_path: Path, out_csv: Path, *,
              config: TrackConfig | None = None, progress: bool = False, plot: bool = True,
              allow_truncated: bool = False, also: Callable[[np.ndarray], None] | None = None,
              timestamps: Path | None = None) -> TrackSummary:
    """Track the head board through ``video`` and write the track CSV, its HDF5 detail file and a plot.

    A video that ends before the frame count its header gives is truncated: an error (nothing is
    written) unless ``allow_truncated``, when the frames it holds are tracked and the shortfall is
    recorded in the detail file. ``also(frame)`` sees every decoded frame; ``timestamps``, the video's timestamps
    file, gives the camera's frame numbers (see :func:`track_frames`), refused when it holds another count of
    frames than the video's header.
    """
    config = config or TrackConfig()
    video, out_csv = Path(video), Path(out_csv)
    cam = load_camera_info(intrinsics_path)
    room = load_room(room_path)
    board = load_board(board_path)
    expected, fps = check_inputs(video, cam, intrinsics_path)
    sensor_frames = camera_frame_numbers(Path(timestamps), video, expected) if timestamps is not None else None
    tracker = BoardTracker(board, cam, room, config, frame_period_s=1.0 / fps)
    t0 = time.perf_counter()
    with compute_threads_beside_decode():  # as in rig.pipeline.takes
        track = track_frames(decoded_frames(video, buffer=16), tracker, expected, progress=progress,
                             desc=video.name, also=also, sensor_frames=sensor_frames)
    seconds = time.perf_counter() - t0
    if len(track) == 0:
        raise MediaError(f"{video}: no frame could be decoded")
    if len(track) < expected and not allow_truncated:
        raise MediaError(f"{video}: truncated or damaged: its header says {expected} frames but only {len(track)} "
                         f"could be decoded (nothing written; --allow-truncated tracks the frames it holds)")
    summary = _summarize(track, seconds, out_csv, plot)
    attrs = {
        "video": str(video), "intrinsics": str(intrinsics_path), "room": str(room_path), "board": str(board_path),
        "config": json.dumps(to_plain(config)), "frames_expected": expected, "frames": len(track),
        "image_size_px": [cam.width_px, cam.height_px], "created_at": datetime.now(timezone.utc).isoformat(),
        "summary": json.dumps({"valid": summary.valid, "by_rule": summary.by_rule, "by_reason": summary.by_reason,
                               "median_reproj_px": summary.median_reproj_px}),
    }
    write_outputs(track, out_csv, attrs, room, plot)
    log.info("tracked %s: %d of %d frames measured", video, summary.valid, summary.frames)
    return summary


def _summarize(track: TrackResult, seconds: float, out_csv: Path, plot: bool) -> TrackSummary:
    by_rule = {r: int(np.sum(track.rule == i)) for i, r in enumerate(RULES) if r}
    by_reason = {r: int(np.sum(track.reason == i)) for i, r in enumerate(REASONS) if r}
    reproj = track.reproj_px[track.valid & np.isfinite(track.reproj_px)]
    return TrackSummary(len(track), int(track.valid.sum()), by_rule, by_reason,
                        int(np.sum(track.search == SEARCHES.index("roi"))),
                        float(np.median(reproj)) if len(reproj) else float("nan"), seconds,
                        out_csv, detail_path(out_csv), plot_path_for(out_csv) if plot else None)


def write_outputs(track: TrackResult, out_csv: Path, attrs: dict[str, Any], room: RoomCalibration,
                  plot: bool) -> None:
    """Write CSV, HDF5 and plot under partial names, then rename them; the CSV last, as it is the result."""
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    h5 = detail_path(out_csv)
    targets = [h5, out_csv]
    tmp = {p: partial_path(p) for p in targets}
    try:
        write_track_h5(tmp[h5], track, attrs)
        tmp[out_csv].write_text(csv_text(track), encoding="utf-8")
        if plot:
            from rig.groundtruth.plot import plot_track  # matplotlib only when asked for

            plot_track(track, room.room_size_m, plot_path_for(out_csv), title=Path(str(attrs["video"])).name)
        for p in targets:
            tmp[p].replace(p)
    except OSError as exc:
        raise MediaError(f"{out_csv}: cannot write the track ({exc.strerror or exc})") from None
    finally:
        for p in tmp.values():
            p.unlink(missing_ok=True)
