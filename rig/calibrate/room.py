"""Room calibration (``rig calibrate room``): the ceiling camera's pose in the room -> room.yaml.

Two references, each seen in one ceiling image or video:

- a **floor board** (board YAML) laid flat, face up, at a known room pose: ``board_pose_path`` (a YAML
  file with a ``board_to_room: {rotation, translation_m}`` block, ``p_room = R p_board + t``) or an
  inline :class:`~calibration.room.RigidTransform` (the CLI's ``--board-at X Y YAW_DEG``: board origin
  at room (x, y) on the floor, board u axis turned ``YAW_DEG`` from room x towards room y);
- **measured floor points**: room x, y (tape-measured) and the pixel where each is seen, a CSV or
  YAML file (below), at least 4 points, no 3 on a line; 6+ spread over the image recommended.

Points file, CSV (``.csv`` or ``.txt``): a header row naming the columns, then one row per point;
``#`` starts a comment, blank lines are skipped; ``z_m`` (default 0, on the floor) and ``name`` are
optional columns::

    name,x_m,y_m,u_px,v_px
    door corner,0.00,0.00,112.4,80.1
    tape A,1.50,1.25,401.0,298.7

Points file, YAML (``.yaml`` or ``.yml``)::

    points:
      - {name: door corner, x_m: 0.0, y_m: 0.0, u_px: 112.4, v_px: 80.1}
      - [1.50, 1.25, 401.0, 298.7]        # or a bare [x_m, y_m, u_px, v_px]

A video source: markers are detected in up to ``max_video_frames`` frames spread over it and the
corners of the frames where the most markers are found (all of them, normally) are averaged per
corner, which beats down sensor noise; the camera and board must not move. Nothing is written
unless the calibration succeeds; then room.yaml (contract keys plus ``residual_px``,
``residual_max_px``, ``points_used``, ``markers_used``, ``method``, ``source``, ``intrinsics``,
``calibrated_at`` and more) and, with ``plot``, ``<out stem>_check.png`` beside it.

Set-up check (:class:`WalkingArea`, with the head board): whether the walking area at head height is all
in the new pose's view and the head board's markers there large enough for the detector
(:func:`calibration.coverage.walking_area_coverage`); each shortfall is a warning, and the check image
draws the walking area at floor and head height, green where the board is measurable, red where not.
"""

from __future__ import annotations

import csv
import io
import itertools
import logging
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.boards import MarkerBoard, load_board
from calibration.camera import CameraIntrinsics, load_camera_info
from calibration.coverage import (
    Coverage,
    board_in_view,
    board_radius_m,
    in_image,
    marker_side_px,
    walking_area_coverage,
)
from calibration.detect import DetectorConfig, MarkerDetections, MarkerDetector, board_object_points, to_gray
from calibration.room import RigidTransform, RoomCalibration, load_transform, rotation_from_rpy, save_room
from calibration.room_joint import (
    BoardView,
    JointResult,
    JointRoomError,
    PointsView,
    predict_room_position_std_mm,
    solve_room_joint,
    suggest_next_placement,
)
from calibration.room_pose import (
    RoomPoseConfig,
    RoomPoseError,
    RoomPoseResult,
    pose_from_board,
    pose_from_floor_points,
    project_room_points,
)
from nlos_core.atomic import atomic_write
from nlos_core.config import describe, read_yaml_mapping
from nlos_core.errors import FormatError, MediaError, UserError
from rig.groundtruth.track import TrackConfig
from rig.media.video import iter_frames, probe_video
from rig.session.manifest import DEFAULT_HEAD_HEIGHT_M, default_walking_area_m, load_session

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm"})
POINT_COLUMNS = ("x_m", "y_m", "u_px", "v_px")

# Dictionaries tried when the board's markers are not found, to tell the user what is in view
# (the _1000 sets contain the smaller ones of the same bit size with the same ids).
_SURVEY_DICTIONARIES = ("DICT_4X4_1000", "DICT_5X5_1000", "DICT_6X6_1000", "DICT_7X7_1000",
                        "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11")


@dataclass(frozen=True)
class WalkingArea:
    """Where people walk and how high their head boards are, for the set-up check.

    Attributes:
        area_m: ``(x0, y0, x1, y1)`` room m; None: the room less ``WALKING_MARGIN_M``.
        head_heights_m: the subjects' head-board heights (the highest decides the view, the lowest the markers).
        head_board: the head board YAML.
        source: where these came from, for messages (a session.yaml or the options).
    """

    head_board: Path
    area_m: tuple[float, float, float, float] | None = None
    head_heights_m: tuple[float, ...] = (DEFAULT_HEAD_HEIGHT_M,)
    source: str = "the options"

    @staticmethod
    def from_session(session: Path) -> WalkingArea:
        """A session folder (or its session.yaml) -> its walking_area_m, subjects' head heights and head board."""
        sess = load_session(session, require_files=False)
        return WalkingArea(sess.path(sess.boards.head), sess.walking_area(),
                           tuple(sorted(set(sess.head_heights_m().values()))), str(sess.manifest))


@dataclass(frozen=True)
class RoomCalibReport:
    """What :func:`calibrate_room` did.

    Attributes:
        room: what was written to room.yaml.
        pose: the pose estimate with its residuals and warnings.
        method: ``board`` or ``points``.
        out_path: the room.yaml written.
        check_path: the overlay PNG written, or None without ``plot``.
        frames_used: frames whose detections were averaged (1 for an image).
        coverage: the set-up check at the highest and the lowest head (one where they agree); empty without
            a :class:`WalkingArea`.
        setup_warnings: the set-up check's findings, one line each.
    """

    room: RoomCalibration
    pose: RoomPoseResult
    method: str
    out_path: Path
    check_path: Path | None
    frames_used: int
    coverage: tuple[Coverage, ...] = ()
    setup_warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class FloorPoints:
    """Measured floor points: (N, 3) room m, (N, 2) px, (N,) names."""

    points_room_m: np.ndarray
    points_px: np.ndarray
    names: tuple[str, ...]


def board_pose_at(x_m: float, y_m: float, yaw_deg: float) -> RigidTransform:
    """T_room_from_board of a board lying face up with its origin at room (x, y, 0), turned ``yaw_deg`` about z."""
    for name, v in (("x_m", x_m), ("y_m", y_m), ("yaw_deg", yaw_deg)):
        if not math.isfinite(v):
            raise UserError(f"the board position {name} must be a finite number, got {v}")
    return RigidTransform(rotation_from_rpy(0.0, 0.0, math.radians(yaw_deg)), np.array([x_m, y_m, 0.0]))


def calibrate_room(source: Path, intrinsics_path: Path, *, board_path: Path | None = None,
                   board_pose_path: Path | None = None, board_pose: RigidTransform | None = None,
                   points_path: Path | None = None, room_size_m: tuple[float, float], out_path: Path,
                   plot: bool = True, detector_config: DetectorConfig | None = None,
                   pose_config: RoomPoseConfig | None = None, max_video_frames: int = 30,
                   walking_area: WalkingArea | None = None) -> RoomCalibReport:
    """Ceiling image or video + intrinsics + (floor board and its pose | measured points) -> room.yaml.

    Exactly one reference: ``board_path`` with exactly one of ``board_pose_path`` / ``board_pose``
    (T_room_from_board), or ``points_path``. Raises UserError (or FormatError for a malformed file) for
    every user mistake: unreadable source, image size not that of the intrinsics, board not found,
    too few or degenerate points, an ambiguous pose. Nothing is written then. ``walking_area`` adds the
    set-up check (warnings only).
    """
    source, intrinsics_path, out_path = Path(source), Path(intrinsics_path), Path(out_path)
    W, D = _check_room_size(room_size_m)
    if points_path is not None and (board_path is not None or board_pose_path is not None or board_pose is not None):
        raise UserError("give either a floor board (--board with --board-pose or --board-at) or measured points "
                       "(--points), not both")
    if points_path is None:
        if board_path is None:
            raise UserError("no reference given: a floor board (--board with --board-pose or --board-at) or "
                           "measured floor points (--points)")
        if (board_pose_path is None) == (board_pose is None):
            raise UserError("the floor board needs its pose in the room: exactly one of --board-pose FILE or "
                           "--board-at X Y YAW_DEG")
    if max_video_frames < 1:
        raise ValueError(f"max_video_frames must be >= 1, got {max_video_frames}")
    cam = load_camera_info(intrinsics_path)
    head_board = None if walking_area is None else load_board(walking_area.head_board)
    extra: dict[str, Any] = {}

    if points_path is not None:
        points = load_floor_points(Path(points_path))
        image, frames_used = _first_image(source, cam, intrinsics_path)
        try:
            pose = pose_from_floor_points(cam, points.points_room_m, points.points_px, room_size_m=(W, D),
                                          config=pose_config)
        except RoomPoseError as exc:
            raise UserError(f"{points_path}: {exc}") from None
        method = "points"
        observed_px, model_room_m = points.points_px, points.points_room_m
        joint_view: BoardView | PointsView = PointsView(str(points_path), model_room_m, observed_px)
        extra["points"] = str(points_path)
    else:
        assert board_path is not None
        board = load_board(Path(board_path))
        if board_pose_path is not None:
            T_room_from_board = load_transform(Path(board_pose_path), "board_to_room")
            pose_desc: Any = str(board_pose_path)
        else:
            assert board_pose is not None
            T_room_from_board = board_pose
            pose_desc = {"rotation": T_room_from_board.rotation.tolist(),
                         "translation_m": T_room_from_board.translation_m.tolist()}
        detector = MarkerDetector(board, detector_config)
        image, detections, frames_used = _detect(source, cam, intrinsics_path, detector, max_video_frames)
        if len(detections) == 0:
            raise UserError(_not_found_message(source, Path(board_path), board, image))
        try:
            pose = pose_from_board(cam, board, detections, T_room_from_board, room_size_m=(W, D),
                                   config=pose_config)
        except RoomPoseError as exc:
            raise UserError(f"{source}: {exc}") from None
        method = "board"
        observed_px = detections.corners_px.reshape(-1, 2)
        model_room_m = T_room_from_board.apply(board_object_points(board, detections.ids).reshape(-1, 3))
        joint_view = BoardView(str(source), board_object_points(board, detections.ids).reshape(-1, 3), observed_px,
                               T_room_from_board)
        extra.update(board=str(board_path), board_pose=pose_desc)

    for w in pose.warnings:
        log.warning("%s", w)
    C = pose.T_room_from_cam.translation_m
    extra = {
        "residual_px": round(pose.residual_rms_px, 4),
        "residual_max_px": round(pose.residual_max_px, 4),
        "points_used": pose.points_used,
        "markers_used": pose.markers_used,
        "method": method,
        "source": str(source),
        "intrinsics": str(intrinsics_path),
        "calibrated_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        **extra,
        "frames_used": frames_used,
        "ambiguity_ratio": None if math.isinf(pose.ambiguity_ratio) else round(pose.ambiguity_ratio, 3),
        "camera_position_m": [round(float(v), 4) for v in C],
        "camera_tilt_deg": round(pose.tilt_deg, 3),
        "warnings": list(pose.warnings),
    }
    extra.update(_single_source_extras(cam, pose, joint_view, source, Path(points_path) if points_path else None,
                                       Path(board_path) if board_path else None, board_pose_path, intrinsics_path,
                                       (W, D), walking_area))
    coverage: tuple[Coverage, ...] = ()
    setup_warnings: list[str] = []
    if walking_area is not None and head_board is not None:
        coverage, setup_warnings = _setup_check(cam, pose.T_room_from_cam, (W, D), walking_area, head_board)
        for w in setup_warnings:
            log.warning("%s", w)
        extra["setup_check"] = setup_check_record(coverage, setup_warnings)
    room = RoomCalibration((W, D), pose.T_room_from_cam, extra)

    png: bytes | None = None
    check_path: Path | None = None
    if plot:
        overlay = draw_check_image(image, cam, pose, (W, D), observed_px, model_room_m, method)
        if coverage and head_board is not None:
            draw_walking_area(overlay, image.shape[1], cam, pose.T_room_from_cam, coverage, head_board)
        ok, buf = cv2.imencode(".png", overlay)
        if not ok:
            raise MediaError("cannot encode the check image as PNG")
        png = buf.tobytes()
        check_path = out_path.with_name(f"{out_path.stem}_check.png")
    save_room(out_path, room)
    if png is not None and check_path is not None:
        atomic_write(check_path, png)
    log.info("room calibration written to %s (%s, residual %.3f px)", out_path, method, pose.residual_rms_px)
    return RoomCalibReport(room, pose, method, out_path, check_path, frames_used, coverage, tuple(setup_warnings))


#: Grid step of the candidate placements and of the head-height points the error is predicted at, m.
GRID_STEP_M = 0.25


def joint_extras(result: JointResult, head_pts: np.ndarray, head_height_m: float, room_size_m: tuple[float, float],
                 board: MarkerBoard | None) -> dict[str, Any]:
    """-> room.yaml's ``residuals``, ``camera_to_room_covariance`` (given the intrinsics),
    ``camera_to_room_intrinsics_sensitivity`` (6 x 9: d pose / d fx fy cx cy k1 k2 p1 p2 k3, how the solved pose
    follows an intrinsics error), ``expected_head_error_mm``, ``next_placement``."""
    std = predict_room_position_std_mm(result.covariance, result.cam, result.T_room_from_cam, head_pts)
    ok = np.isfinite(std)
    rms = float(np.sqrt(np.mean(std[ok] ** 2))) if np.any(ok) else float("nan")
    worst = float(np.max(std[ok])) if np.any(ok) else float("nan")
    per_source = []
    for s in result.sources:
        row: dict[str, Any] = {"name": s.name, "kind": s.kind, "used": s.used, "points": s.points,
                               "rms_px": _r(s.rms_px, 4)}
        if s.deviation_mm is not None:
            row["deviation_from_measured_mm"] = _r(s.deviation_mm, 2)
        if s.deviation_deg is not None:
            row["deviation_from_measured_deg"] = _r(s.deviation_deg, 3)
        if s.chi2 is not None:
            row["leave_one_out_chi2"] = _r(s.chi2, 2)
        if s.reason:
            row["rejected_because"] = s.reason
        per_source.append(row)
    out: dict[str, Any] = {
        "residuals": {"pixel_sigma_px": _r(result.pixel_sigma_px, 4), "rms_px": _r(result.residual_rms_px, 4),
                      "max_px": _r(result.residual_max_px, 4), "per_source": per_source},
        "camera_to_room_covariance": [[float(v) for v in row] for row in result.covariance],
        **({} if result.intrinsics_sensitivity is None else {"camera_to_room_intrinsics_sensitivity": [
            [float(f"{v:.6g}") for v in row] for row in result.intrinsics_sensitivity]}),
        "expected_head_error_mm": {"rms": _r(rms, 3), "max": _r(worst, 3), "head_height_m": head_height_m,
                                   "note": "from camera_to_room_covariance alone, over the walking area"},
    }
    if board is not None:
        W, D = room_size_m
        # Candidates whose board (with its paper) lies wholly inside the room.
        u0, u1, v0, v1 = board.extent_m(0.03)
        r = float(np.hypot(max(abs(u0), abs(u1)), max(abs(v0), abs(v1))))
        xs, ys = _grid(r, W - r, edges=True), _grid(r, D - r, edges=True)
        candidates = np.array([[x, y, 0.0] for x in xs for y in ys])
        obj = board_object_points(board, board.ids).reshape(-1, 3)
        sug = suggest_next_placement(result, obj, candidates, head_pts)
        if sug is not None:
            out["next_placement"] = {"x_m": round(sug.x_m, 3), "y_m": round(sug.y_m, 3),
                                     "expected_rms_mm": _r(sug.rms_mm, 3), "expected_max_mm": _r(sug.max_mm, 3)}
    return out


def head_points(room_size_m: tuple[float, float], walking_area: Any = None) -> tuple[np.ndarray, float]:
    """-> ((P, 3) room points over the walking area at head height, GRID_STEP_M apart; the head height used)."""
    area = getattr(walking_area, "area_m", None) or default_walking_area_m(room_size_m)
    heights = getattr(walking_area, "head_heights_m", None) or (DEFAULT_HEAD_HEIGHT_M,)
    h = float(max(heights))
    x0, y0, x1, y1 = area
    return np.array([[x, y, h] for x in _grid(x0, x1, edges=True) for y in _grid(y0, y1, edges=True)]), h


def _grid(lo: float, hi: float, edges: bool = False) -> np.ndarray:
    n = max(1, math.floor((hi - lo) / GRID_STEP_M + 1e-9))
    if edges:
        return np.linspace(lo, hi, n + 1)
    return lo + GRID_STEP_M * (np.arange(n) + 0.5) * (hi - lo) / (n * GRID_STEP_M)


def _r(v: float | None, nd: int) -> float | None:
    return None if v is None or not math.isfinite(v) else round(float(v), nd)



def _single_source_extras(cam: CameraIntrinsics, pose: RoomPoseResult, view: BoardView | PointsView, source: Path,
                          points_path: Path | None, board_path: Path | None, board_pose_path: Path | None,
                          intrinsics_path: Path, room_size_m: tuple[float, float],
                          walking_area: WalkingArea | None) -> dict[str, Any]:
    """room.yaml's ``sources``, ``residuals``, ``camera_to_room_covariance``, ``expected_head_error_mm`` and
    ``next_placement`` for one source, from the joint bundle linearized there (the pose written is unchanged).

    A board's pose prior is the default tape-measure one (2 mm, 0.3 deg): one placement, so nothing to test it
    against.
    """
    from nlos_core.digest import file_digest

    method = "points" if isinstance(view, PointsView) else "board"
    name = view.name
    try:
        if isinstance(view, PointsView):
            result = solve_room_joint(cam, [], [view], T_initial=pose.T_room_from_cam)
            board = None
        else:
            result = solve_room_joint(cam, [view], T_initial=pose.T_room_from_cam)
            board = load_board(board_path) if board_path is not None else None
    except (JointRoomError, np.linalg.LinAlgError, ValueError) as exc:
        log.warning("no covariance for the room pose (%s)", exc)
        return {}
    head_pts, head_h = head_points(room_size_m, walking_area)
    sources: dict[str, Any] = {"intrinsics": {"file": str(intrinsics_path), "digest": file_digest(intrinsics_path)}}
    if method == "points" and points_path is not None:
        sources["points"] = [{"file": str(points_path), "digest": file_digest(points_path)}]
    else:
        row: dict[str, Any] = {"image": str(source), "image_digest": file_digest(source), "board": str(board_path),
                               "used": True}
        if board_pose_path is not None:
            row.update(pose=str(board_pose_path), pose_digest=file_digest(Path(board_pose_path)))
        sources.update(placements=[row], placements_used=[name], placements_rejected=[])
    return {"sources": sources, **joint_extras(result, head_pts, head_h, room_size_m, board)}


def setup_check_record(coverage: tuple[Coverage, ...], warnings: list[str]) -> dict[str, Any]:
    """The set-up check as room.yaml keeps it (``setup_check``): per head height checked, the share of the walking
    area in view and the smallest marker against the detector's minimum; and the warnings given."""
    return {
        "walking_area_m": [round(float(v), 4) for v in coverage[0].area_m] if coverage else None,
        "heights": [{"head_height_m": round(c.head_height_m, 3), "fraction_in_view": round(c.fraction_in_view, 4),
                     "smallest_marker_px": None if c.marker_side_px is None else round(c.marker_side_px, 2),
                     "detector_min_marker_px": round(c.limit.side_px, 2),
                     "fraction_measurable": round(c.fraction_measurable, 4)} for c in coverage],
        "warnings": list(warnings),
    }


def _setup_check(cam: CameraIntrinsics, T_room_from_cam: RigidTransform, room_size_m: tuple[float, float],
                 walking: WalkingArea, board: MarkerBoard) -> tuple[tuple[Coverage, ...], list[str]]:
    """-> (coverage at the highest head and, where lower, at the lowest; the warnings to give)."""
    W, D = room_size_m
    area = walking.area_m if walking.area_m is not None else default_walking_area_m((W, D))
    x0, y0, x1, y1 = area
    if not (0 <= x0 < x1 <= W and 0 <= y0 < y1 <= D):
        raise UserError(f"the walking area {list(area)} (from {walking.source}) is not a rectangle inside the "
                        f"{W:g} x {D:g} m room (0 <= x0 < x1 <= {W:g}, 0 <= y0 < y1 <= {D:g})")
    detector = TrackConfig().detector()
    high, low = max(walking.head_heights_m), min(walking.head_heights_m)
    top = walking_area_coverage(cam, T_room_from_cam, area, high, board, detector)
    bottom = top if low == high else walking_area_coverage(cam, T_room_from_cam, area, low, board, detector)
    warnings = []
    if not top.fully_in_view:
        warnings.append(top.problems()[0])
    if bottom.marker_side_px is not None and not bottom.markers_large_enough:
        warnings.append(bottom.problems()[-1])
    return ((top,) if bottom is top else (top, bottom)), warnings


# ---------------------------------------------------------------------------------------------
# Inputs


def _check_room_size(room_size_m: tuple[float, float]) -> tuple[float, float]:
    try:
        W, D = (float(v) for v in room_size_m)
    except (TypeError, ValueError):
        raise UserError(f"the room size must be two numbers W D in metres, got {room_size_m!r}") from None
    if not (math.isfinite(W) and math.isfinite(D) and W > 0 and D > 0):
        raise UserError(f"the room size W D must be positive metres, got {W} {D}")
    return W, D


def _is_image(path: Path) -> bool:
    return path.suffix.lower() in IMAGE_SUFFIXES


def _read_image(path: Path) -> np.ndarray:
    if not path.is_file():
        raise MediaError(f"{path}: image file does not exist")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise MediaError(f"{path}: cannot be read as an image (unknown format or a damaged file)")
    return np.asarray(image)


def _check_size(source: Path, width_px: int, height_px: int, cam: CameraIntrinsics, intrinsics_path: Path) -> None:
    if (width_px, height_px) != cam.size:
        raise UserError(f"{source} is {width_px}x{height_px} px but the intrinsics {intrinsics_path} are for "
                       f"{cam.width_px}x{cam.height_px} px: use the camera_info calibrated for this camera at "
                       f"this resolution")


def _first_image(source: Path, cam: CameraIntrinsics, intrinsics_path: Path) -> tuple[np.ndarray, int]:
    """The source image (or a video's first frame), its size checked against the intrinsics."""
    if _is_image(source):
        image = _read_image(source)
    else:
        info = probe_video(source)
        _check_size(source, info.width, info.height, cam, intrinsics_path)
        frames = [f for _, f in iter_frames(source, 0, 1)]
        if not frames:
            raise MediaError(f"{source}: video holds no frames")
        image = frames[0]
    _check_size(source, image.shape[1], image.shape[0], cam, intrinsics_path)
    return image, 1


def _detect(source: Path, cam: CameraIntrinsics, intrinsics_path: Path, detector: MarkerDetector,
            max_frames: int) -> tuple[np.ndarray, MarkerDetections, int]:
    """-> (image to draw on, detections, frames used); a video's corners averaged over its best frames."""
    if _is_image(source):
        image = _read_image(source)
        _check_size(source, image.shape[1], image.shape[0], cam, intrinsics_path)
        return image, detector.detect(image), 1
    info = probe_video(source)
    _check_size(source, info.width, info.height, cam, intrinsics_path)
    stride = max(1, info.frames // max_frames)
    per_frame: list[tuple[int, MarkerDetections]] = []
    first: np.ndarray | None = None
    for index, frame in iter_frames(source):
        if index % stride or len(per_frame) >= max_frames:
            continue
        if first is None:
            first = frame
        per_frame.append((index, detector.detect(frame)))
    if first is None:
        raise MediaError(f"{source}: video holds no frames")
    _check_size(source, first.shape[1], first.shape[0], cam, intrinsics_path)
    most = max(len(d) for _, d in per_frame)
    if most == 0:
        return first, MarkerDetections.empty(), 0
    # The frames seeing the most markers; of those, the id set seen most often (a flickering extra
    # detection must not decide).
    sets = [tuple(d.ids.tolist()) for _, d in per_frame if len(d) == most]
    ids = max(set(sets), key=sets.count)
    chosen = [(i, d) for i, d in per_frame if tuple(d.ids.tolist()) == ids]
    stack = np.stack([d.corners_px for _, d in chosen])
    spread_px = float(np.max(np.linalg.norm(stack - np.median(stack, axis=0), axis=-1)))
    if spread_px > 1.5:
        log.warning("%s: marker corners move up to %.1f px between frames: did the camera or the board move?",
                    source, spread_px)
    log.info("%s: %d of %d sampled frames see markers %s; their corners are averaged", source, len(chosen),
             len(per_frame), list(ids))
    best_frame = next(f for i, f in iter_frames(source, chosen[0][0], chosen[0][0] + 1))
    return best_frame, MarkerDetections(np.array(ids), stack.mean(axis=0)), len(chosen)


def _not_found_message(source: Path, board_path: Path, board: MarkerBoard, image: np.ndarray) -> str:
    ids = board.ids.tolist()
    head = (f"{source}: the floor board was not found: none of its {len(ids)} markers ({board.dictionary} ids "
            f"{ids}, from {board_path}) were detected")
    seen = survey_markers(image)
    if not seen:
        return (f"{head}, and no ArUco marker of any common dictionary is in view. Is the board inside the "
                f"image, lit, in focus and large enough (each marker at least about 15 px across)?")
    family = board.dictionary.split("_")[1] if board.dictionary.count("_") >= 2 else board.dictionary
    parts = [f"{name} ids {found}" for name, found in seen.items()]
    same_family = {name: found for name, found in seen.items() if family in name}
    if any(set(found) & set(ids) for found in same_family.values()):
        hint = ("the board's own markers are there but the rig's detector rejects them: too small, blurred or "
                "cut by the image edge?")
    elif same_family:
        hint = "is it the right board file (other ids)?"
    else:
        hint = "wrong dictionary in the board file?"
    return f"{head}. Markers in view: {'; '.join(parts)}: {hint}"


def survey_markers(image: np.ndarray) -> dict[str, list[int]]:
    """(H, W[, 3]) uint8 image -> {dictionary name: ids seen} over a few common ArUco dictionaries."""
    gray = to_gray(image)
    out: dict[str, list[int]] = {}
    for name in _SURVEY_DICTIONARIES:
        code = getattr(cv2.aruco, name, None)
        if not isinstance(code, int):
            continue
        detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(code), cv2.aruco.DetectorParameters())
        _, ids, _ = detector.detectMarkers(gray)
        if ids is not None and len(ids):
            out[name] = sorted({int(i) for i in np.ravel(ids)})
    return out


def load_floor_points(path: Path) -> FloorPoints:
    """Read a measured floor-points file (CSV or YAML, see the module docstring)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        rows = _points_from_yaml(path)
    elif suffix in (".csv", ".txt"):
        rows = _points_from_csv(path)
    else:
        raise FormatError(path, "", f"expected a .csv or .yaml points file, got {suffix or 'no extension'!r}")
    if not rows:
        raise FormatError(path, "", "holds no points (expected rows of x_m, y_m, u_px, v_px)")
    names = tuple(r[0] for r in rows)
    arr = np.array([r[1] for r in rows], dtype=np.float64)
    return FloorPoints(arr[:, [0, 1, 4]], arr[:, 2:4], names)


def _points_from_csv(path: Path) -> list[tuple[str, list[float]]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FormatError(path, "", "file does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FormatError(path, "", f"cannot be read ({exc})") from exc
    lines = [(n, line) for n, line in enumerate(text.splitlines(), 1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise FormatError(path, "", "holds no header row (expected name?,x_m,y_m,u_px,v_px)")
    header_no, header_line = lines[0]
    header = [h.strip() for h in next(csv.reader(io.StringIO(header_line)))]
    missing = [c for c in POINT_COLUMNS if c not in header]
    if missing:
        raise FormatError(path, f"line {header_no}",
                          f"the header must name the columns x_m, y_m, u_px, v_px (optional z_m, name); "
                          f"missing {', '.join(missing)} in {header}")
    rows = []
    for n, line in lines[1:]:
        cells = [c.strip() for c in next(csv.reader(io.StringIO(line)))]
        if len(cells) != len(header):
            raise FormatError(path, f"line {n}", f"expected {len(header)} values ({', '.join(header)}), "
                              f"got {len(cells)}")
        row = dict(zip(header, cells, strict=True))
        values = []
        for col in (*POINT_COLUMNS, "z_m"):
            cell = row.get(col, "0")
            try:
                v = float(cell)
            except ValueError:
                raise FormatError(path, f"line {n}", f"{col} must be a number, got {cell!r}") from None
            if not math.isfinite(v):
                raise FormatError(path, f"line {n}", f"{col} must be finite, got {cell!r}")
            values.append(v)
        rows.append((row.get("name", f"line {n}"), values))
    return rows


def _points_from_yaml(path: Path) -> list[tuple[str, list[float]]]:
    data = read_yaml_mapping(path)
    items = data.get("points")
    if not isinstance(items, list):
        raise FormatError(path, "points", f"expected a list of points, got {describe(items)}")
    rows = []
    for i, item in enumerate(items):
        key = f"points[{i}]"
        if isinstance(item, list):
            if len(item) != 4:
                raise FormatError(path, key, f"expected [x_m, y_m, u_px, v_px], got {describe(item)}")
            raw: dict[str, Any] = dict(zip(POINT_COLUMNS, item, strict=True))
        elif isinstance(item, dict):
            raw = item
            unknown = sorted(set(raw) - {*POINT_COLUMNS, "z_m", "name"})
            if unknown:
                raise FormatError(path, f"{key}.{unknown[0]}", "unknown key (expected x_m, y_m, u_px, v_px, "
                                  "z_m, name)")
        else:
            raise FormatError(path, key, f"expected {{x_m, y_m, u_px, v_px}} or a list of 4, got {describe(item)}")
        values = []
        for col in (*POINT_COLUMNS, "z_m"):
            if col not in raw and col != "z_m":
                raise FormatError(path, f"{key}.{col}", "required key is missing")
            v = raw.get(col, 0.0)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise FormatError(path, f"{key}.{col}", f"expected a number, got {describe(v)}")
            values.append(float(v))
        rows.append((str(raw.get("name", key)), values))
    return rows


# ---------------------------------------------------------------------------------------------
# Check image


def draw_check_image(image: np.ndarray, cam: CameraIntrinsics, pose: RoomPoseResult, room_size_m: tuple[float, float],
                     observed_px: np.ndarray, model_room_m: np.ndarray, method: str) -> np.ndarray:
    """The source image with (N, 2) observed points (green rings), the (N, 3) room points they belong to
    reprojected through the pose (red crosses), the room's floor outline (yellow) and a 0.5 m grid (cyan).

    -> (H*s, W*s, 3) uint8 BGR, upscaled s = 2 for images under 1280 px wide so small markers stay visible.
    """
    scale = 2 if image.shape[1] < 1280 else 1
    canvas = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if scale > 1:
        canvas = cv2.resize(canvas, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    # Dim the photo a little so the drawing stands out.
    canvas = cv2.addWeighted(canvas, 0.75, np.zeros_like(canvas), 0.0, 0.0)
    T = pose.T_room_from_cam
    W, D = room_size_m
    shift = 4  # cv2 drawing with 1/16 px precision

    def to_canvas(px: np.ndarray) -> np.ndarray:
        # Pixel centres: pixel i covers [i - 0.5, i + 0.5) and maps to scale * (i + 0.5) - 0.5.
        return np.rint(((px + 0.5) * scale - 0.5) * (1 << shift)).astype(np.int32)

    h, w = image.shape[:2]

    def polyline(points_room_m: np.ndarray, colour: tuple[int, int, int], thickness: int) -> None:
        px = project_room_points(cam, T, points_room_m)
        # Outside the image the distortion model may fold back: keep the runs inside it only.
        ok = (px[:, 0] > -0.5) & (px[:, 0] < w - 0.5) & (px[:, 1] > -0.5) & (px[:, 1] < h - 0.5)
        runs = np.split(np.arange(len(px)), np.flatnonzero(np.diff(ok.astype(np.int8)) != 0) + 1)
        for run in runs:
            if len(run) >= 2 and ok[run[0]]:
                cv2.polylines(canvas, [to_canvas(px[run])], False, colour, thickness, cv2.LINE_AA, shift)

    def line(a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
        n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / 0.02) + 1)
        return np.column_stack([np.linspace(a[0], b[0], n), np.linspace(a[1], b[1], n), np.zeros(n)])

    for x in np.arange(0.5, W - 1e-9, 0.5):
        polyline(line((x, 0.0), (x, D)), (200, 200, 0), 1)
    for y in np.arange(0.5, D - 1e-9, 0.5):
        polyline(line((0.0, y), (W, y)), (200, 200, 0), 1)
    for a, b in (((0.0, 0.0), (W, 0.0)), ((W, 0.0), (W, D)), ((W, D), (0.0, D)), ((0.0, D), (0.0, 0.0))):
        polyline(line(a, b), (0, 220, 255), 2)
    # Room axes at the origin: x red, y green (short arrows on the floor).
    origin_px = project_room_points(cam, T, np.array([[0.0, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.4, 0.0]]))
    if np.all(np.isfinite(origin_px)):
        o, ax, ay = to_canvas(origin_px)
        cv2.arrowedLine(canvas, tuple(o.tolist()), tuple(ax.tolist()), (60, 60, 255), 2, cv2.LINE_AA, shift)
        cv2.arrowedLine(canvas, tuple(o.tolist()), tuple(ay.tolist()), (60, 255, 60), 2, cv2.LINE_AA, shift)

    reproj_px = project_room_points(cam, T, model_room_m)
    r = 4 * scale
    for p in to_canvas(observed_px):
        cv2.circle(canvas, tuple(p.tolist()), r << shift, (0, 255, 0), 1, cv2.LINE_AA, shift)
    for p in to_canvas(reproj_px[np.all(np.isfinite(reproj_px), axis=1)]):
        x, y = p.tolist()
        d = (r - 1) << shift
        cv2.line(canvas, (x - d, y), (x + d, y), (0, 0, 255), 1, cv2.LINE_AA, shift)
        cv2.line(canvas, (x, y - d), (x, y + d), (0, 0, 255), 1, cv2.LINE_AA, shift)

    C = T.translation_m
    lines = [f"{method}: {pose.points_used} points, residual {pose.residual_rms_px:.2f} px RMS, "
             f"{pose.residual_max_px:.2f} max",
             f"camera x {C[0]:.3f} y {C[1]:.3f} m, height {C[2]:.3f} m, tilt {pose.tilt_deg:.1f} deg",
             "green: observed  red: reprojected  yellow: room outline  cyan: 0.5 m grid"]
    font, size = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    width = max(cv2.getTextSize(text, font, size, 1)[0][0] for text in lines)
    cv2.rectangle(canvas, (0, 0), (width + 16, 20 * len(lines) + 10), (0, 0, 0), cv2.FILLED)
    for k, text in enumerate(lines):
        cv2.putText(canvas, text, (8, 20 + 20 * k), font, size, (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


def draw_walking_area(canvas: np.ndarray, image_width_px: int, cam: CameraIntrinsics, T_room_from_cam: RigidTransform,
                      coverage: tuple[Coverage, ...], board: MarkerBoard) -> None:
    """Draw onto the check image (in place) the walking area's outline on the floor (thin, white) and at each
    checked head height (thick): green where a head board there is in view with markers large enough, red
    where not; and one line of text per head height at the bottom."""
    scale = canvas.shape[1] // image_width_px
    shift = 4
    h_img = canvas.shape[0] // scale
    radius = board_radius_m(board)
    border = float(TrackConfig().detector().parameters().minDistanceToBorder)

    def outline(area: tuple[float, float, float, float], z_m: float) -> np.ndarray:
        x0, y0, x1, y1 = area
        corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
        pts = []
        for (ax, ay), (bx, by) in itertools.pairwise(corners):
            n = max(2, int(math.hypot(bx - ax, by - ay) / 0.02))
            t = np.linspace(0.0, 1.0, n, endpoint=False)
            pts.append(np.column_stack([ax + t * (bx - ax), ay + t * (by - ay), np.full(n, z_m)]))
        pts.append(np.array([[x0, y0, z_m]]))
        return np.concatenate(pts)

    def to_canvas(px: np.ndarray) -> np.ndarray:
        return np.rint(((px + 0.5) * scale - 0.5) * (1 << shift)).astype(np.int32)

    def segments(points_m: np.ndarray, good: np.ndarray, thickness: int, colours: tuple[Any, Any]) -> None:
        px = project_room_points(cam, T_room_from_cam, points_m)
        seen = in_image(px, (image_width_px, h_img))
        for k in range(len(px) - 1):
            if seen[k] and seen[k + 1]:
                colour = colours[0] if good[k] and good[k + 1] else colours[1]
                a, b = to_canvas(px[k:k + 2])
                cv2.line(canvas, tuple(a.tolist()), tuple(b.tolist()), colour, thickness, cv2.LINE_AA, shift)

    area = coverage[0].area_m
    floor = outline(area, 0.0)
    segments(floor, np.ones(len(floor), bool), 1, ((255, 255, 255), (255, 255, 255)))
    texts = []
    for cov in coverage:
        head = outline(area, cov.head_height_m)
        in_view = board_in_view(cam, T_room_from_cam, head, radius, border)
        big = marker_side_px(cam, T_room_from_cam, head, board.marker_length_m) >= cov.limit.side_px
        segments(head, in_view & big, 3, ((0, 200, 0), (0, 0, 255)))
        marker = "-" if cov.marker_side_px is None else f"{cov.marker_side_px:.1f}"
        texts.append(f"walking area at {cov.head_height_m:g} m: {cov.fraction_in_view:.0%} in view, smallest marker "
                     f"{marker} px (detector needs {cov.limit.side_px:.1f}); green ok, red not measurable")
    font, size = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    width = max(cv2.getTextSize(t, font, size, 1)[0][0] for t in texts)
    top = canvas.shape[0] - 20 * len(texts) - 10
    cv2.rectangle(canvas, (0, top), (width + 16, canvas.shape[0]), (0, 0, 0), cv2.FILLED)
    for k, text in enumerate(texts):
        cv2.putText(canvas, text, (8, top + 20 + 20 * k), font, size, (255, 255, 255), 1, cv2.LINE_AA)


__all__ = ["GRID_STEP_M", "FloorPoints", "RoomCalibReport", "WalkingArea", "board_pose_at", "calibrate_room",
           "draw_check_image", "draw_walking_area", "head_points", "joint_extras", "load_floor_points",
           "survey_markers"]
