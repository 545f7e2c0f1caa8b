"""Ground-truth tracking: the head board's room position in every frame of a ceiling video.

Per frame: find the board's markers (first in a window round the last pose, the whole frame when
that misses any), locate each marker's corners on its edges, solve the board pose from all corners
at once, and map the board origin into the room. The paper's policy is the default: a position is
taken only when every marker of the board is seen; ``min_markers`` accepts fewer, and each row says
which rule produced it. Decoding runs in a background thread so that it overlaps detection.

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

from calibration.boards import MarkerBoard, load_board
from calibration.camera import CameraIntrinsics, load_camera_info
from calibration.detect import DetectorConfig, MarkerDetections, MarkerDetector
from calibration.headpose import board_bbox_px, estimate_board_pose, yaw_roll_pitch
from calibration.room import RigidTransform, RoomCalibration, load_room
from nlos_core.config import check, non_negative, positive, to_plain
from nlos_core.errors import ConfigError, MediaError
from rig.groundtruth.io import REASONS, RULES, SEARCHES, TrackResult, csv_text, partial_path, write_track_h5
from rig.media.video import decoded_frames, probe_video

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


class BoardTracker:
    """Measures the board frame by frame; keeps the last pose to seed the next frame's search and pose."""

    def __init__(self, board: MarkerBoard, cam: CameraIntrinsics, room: RoomCalibration,
                 config: TrackConfig | None = None) -> None:
        self.board, self.cam, self.room = board, cam, room
        self.config = config or TrackConfig()
        if self.config.min_markers > len(board.ids):
            raise ConfigError("track config", "min_markers",
                              f"the board has {len(board.ids)} markers, cannot require {self.config.min_markers}")
        self.need = self.config.min_markers or len(board.ids)
        self.detector = MarkerDetector(board, self.config.detector(), K=cam.K, dist=cam.dist)
        self._last: tuple[int, RigidTransform] | None = None
        self._frame = -1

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

    def measure(self, image: np.ndarray) -> FrameMeasurement:
        """(H, W) gray or (H, W, 3) BGR uint8 frame -> this frame's measurement (frames in video order)."""
        self._frame += 1
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        prior = self._prior()
        found, search = self._detect(gray, prior)
        assert found.refined is not None
        used = found.refined
        empty = FrameMeasurement(found, used, None, None, np.nan, np.nan, np.nan, False, "", "", search)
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
        self._last = (self._frame, pose.T_cam_from_board)
        return replace(m, valid=True, rule="all" if pose.markers == len(self.board.ids) else "partial")


def record(track: TrackResult, i: int, m: FrameMeasurement) -> None:
    """Store frame ``i``'s measurement into ``track``'s arrays."""
    index = {int(v): k for k, v in enumerate(track.ids.tolist())}
    for j, marker_id in enumerate(m.detections.ids.tolist()):
        k = index[int(marker_id)]
        track.detected[i, k] = True
        track.corners_px[i, k] = m.detections.corners_px[j]
    track.markers[i] = int(m.used.sum()) if m.T_cam_from_board is not None else 0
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
                 desc: str = "track", also: Callable[[np.ndarray], None] | None = None) -> TrackResult:
    """Measure every frame of an iterator -> results for the frames it held (at most ``n_frames`` expected).

    ``also(frame)`` is called with every decoded frame: other work on the same video shares this decode.
    """
    track = TrackResult.empty(n_frames, tracker.board.ids)
    i = 0
    with tqdm(total=n_frames, unit="frame", desc=desc, disable=not progress, leave=False) as bar:
        for frame in frames:
            if i >= len(track):  # the header under-counted: grow
                track = _grow(track, len(track) + 256)
            record(track, i, tracker.measure(frame))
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


def check_inputs(video: Path, cam: CameraIntrinsics, intrinsics_path: Path) -> int:
    """Video and intrinsics agree on the image size -> the frame count the video's header gives."""
    info = probe_video(video)
    if (info.width, info.height) != (cam.width_px, cam.height_px):
        raise ConfigError(intrinsics_path, "image_width/image_height",
                          f"the intrinsics are for {cam.width_px}x{cam.height_px} images but {video} is "
                          f"{info.width}x{info.height}: calibrate this camera at this resolution")
    return info.frames


def run_track(video: Path, intrinsics_path: Path, room_path: Path, board_path: Path, out_csv: Path, *,
              config: TrackConfig | None = None, progress: bool = False, plot: bool = True,
              allow_truncated: bool = False, also: Callable[[np.ndarray], None] | None = None) -> TrackSummary:
    """Track the head board through ``video`` and write the track CSV, its HDF5 detail file and a plot.

    A video that ends before the frame count its header gives is truncated: an error (nothing is
    written) unless ``allow_truncated``, when the frames it holds are tracked and the shortfall is
    recorded in the detail file. ``also(frame)`` sees every decoded frame (see :func:`track_frames`).
    """
    config = config or TrackConfig()
    video, out_csv = Path(video), Path(out_csv)
    cam = load_camera_info(intrinsics_path)
    room = load_room(room_path)
    board = load_board(board_path)
    expected = check_inputs(video, cam, intrinsics_path)
    tracker = BoardTracker(board, cam, room, config)
    t0 = time.perf_counter()
    track = track_frames(decoded_frames(video, buffer=16), tracker, expected, progress=progress, desc=video.name,
                         also=also)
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
    reproj = track.reproj_px[track.valid]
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
