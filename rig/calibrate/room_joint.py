"""``rig calibrate room`` from several sources at once: floor-board placements and measured floor points.

Each **placement** is one ceiling image (or still video) of a floor board lying at a tape-measured place,
with its pose file (``board_to_room``) and its board YAML (a larger or multi-board target is just another
board file). Measured floor points (``--points``) may join them. All go into one bundle
(:func:`calibration.room_joint.solve_room_joint`): the camera pose, each placement's true pose (with a prior at
its pose file, sigma 2 mm and 0.3 deg by default) and optionally the intrinsics. A placement whose pose file
disagrees with the others is rejected and named.

room.yaml keeps the contract's keys and adds ``sources`` (every file that went in, with its digest; the
placements used and rejected), ``residuals`` (per source: RMS px, and a placement's deviation from its pose
file), ``camera_to_room_covariance`` (6x6: rotation vector rad, translation m), ``expected_head_error_mm``
(the pose's predicted position error at head height over the walking area) and ``next_placement`` (where one
more board would lower that most).

:func:`rig.calibrate.room.joint_extras` gives the same keys for the single-source invocation too (whose pose is
unchanged).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.boards import MarkerBoard, load_board
from calibration.budget import intrinsics_covariance_of
from calibration.camera import CameraIntrinsics, load_camera_info, save_camera_info
from calibration.coverage import Coverage
from calibration.detect import DetectorConfig, MarkerDetector, board_object_points
from calibration.room import RigidTransform, RoomCalibration, load_transform, save_room
from calibration.room_joint import (
    INTRINSICS_NAMES,
    BoardView,
    JointConfig,
    JointResult,
    JointRoomError,
    PlacementSuggestion,
    PointsView,
    predict_room_position_std_mm,
)
from calibration.room_pose import camera_tilt_deg
from nlos_core.atomic import atomic_write
from nlos_core.digest import file_digest
from nlos_core.errors import MediaError, UserError
from rig.session.manifest import default_walking_area_m

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Placement:
    """One floor-board placement: the ceiling image (or video), the board's pose (file or inline) and board file."""

    image: Path
    pose: Path | RigidTransform
    board: Path

    @property
    def name(self) -> str:
        return str(self.image)


@dataclass(frozen=True)
class JointRoomReport:
    """What :func:`calibrate_room_joint` did.

    Attributes:
        room: what was written to room.yaml.
        result: the joint solution (pose, covariance, per-source reports).
        out_path: the room.yaml written; check_path: the overlay PNG (None without ``plot``).
        intrinsics_out: the refined camera_info written (None without refinement).
        expected_rms_mm, expected_max_mm: predicted head-height position error over the walking area, mm.
        suggestion: where one more placement helps most (None when no candidate is in view).
        coverage, setup_warnings: the set-up check, as :class:`rig.calibrate.room.RoomCalibReport`'s.
    """

    room: RoomCalibration
    result: JointResult
    out_path: Path
    check_path: Path | None
    intrinsics_out: Path | None
    expected_rms_mm: float
    expected_max_mm: float
    suggestion: PlacementSuggestion | None
    coverage: tuple[Coverage, ...] = ()
    setup_warnings: tuple[str, ...] = ()


def calibrate_room_joint(placements: list[Placement], intrinsics_path: Path, *, points_path: Path | None = None,
                         room_size_m: tuple[float, float], out_path: Path, plot: bool = True,
                         config: JointConfig | None = None, intrinsics_out: Path | None = None,
                         detector_config: DetectorConfig | None = None, max_video_frames: int = 30,
                         walking_area: Any = None) -> JointRoomReport:
    """Placements (+ measured points) + intrinsics -> room.yaml from one bundle over all of them.

    ``walking_area``: a :class:`rig.calibrate.room.WalkingArea` (the set-up check, and where the error is
    predicted; default the room less the walking margin at 1.7 m). With ``config.refine_intrinsics`` the
    refined intrinsics are written to ``intrinsics_out`` (required then). Raises UserError (FormatError for a
    malformed file) for every user mistake; nothing is written then.
    """
    from rig.calibrate.room import (
        _check_room_size,
        _detect,
        _not_found_message,
        _setup_check,
        head_points,
        joint_extras,
        load_floor_points,
        setup_check_record,
    )

    cfg = config or JointConfig()
    out_path, intrinsics_path = Path(out_path), Path(intrinsics_path)
    W, D = _check_room_size(room_size_m)
    if not placements and points_path is None:
        raise UserError("no source given: --placement IMAGE POSE.yaml (repeatable) and/or --points FILE")
    if cfg.refine_intrinsics and intrinsics_out is None:
        raise UserError("--refine-intrinsics needs --intrinsics-out FILE: the room pose then belongs to the refined "
                        "intrinsics, which the tracker must use too")
    if intrinsics_out is not None and Path(intrinsics_out).resolve() == intrinsics_path.resolve():
        raise UserError(f"--intrinsics-out {intrinsics_out} is the input intrinsics file: name a new file")
    cam = load_camera_info(intrinsics_path)
    intr_cov = intrinsics_covariance(cam, intrinsics_path) if cfg.refine_intrinsics else None
    boards: dict[Path, MarkerBoard] = {}
    views: list[BoardView] = []
    images: list[np.ndarray] = []
    pose_desc: list[Any] = []
    for p in placements:
        if p.board not in boards:
            boards[p.board] = load_board(p.board)
        board = boards[p.board]
        T_room_from_board = load_transform(p.pose, "board_to_room") if isinstance(p.pose, Path) else p.pose
        pose_desc.append(str(p.pose) if isinstance(p.pose, Path)
                         else {"rotation": p.pose.rotation.tolist(), "translation_m": p.pose.translation_m.tolist()})
        image, det, _ = _detect(p.image, cam, intrinsics_path, MarkerDetector(board, detector_config), max_video_frames)
        if len(det) == 0:
            raise UserError(_not_found_message(p.image, p.board, board, image))
        views.append(BoardView(p.name, board_object_points(board, det.ids).reshape(-1, 3),
                               det.corners_px.reshape(-1, 2), T_room_from_board))
        images.append(image)
    points = []
    if points_path is not None:
        fp = load_floor_points(Path(points_path))
        points.append(PointsView(str(points_path), fp.points_room_m, fp.points_px))
    try:
        result = _solve(cam, views, points, cfg, intr_cov)
    except JointRoomError as exc:
        raise UserError(f"the room calibration from {len(views)} placement(s)"
                        f"{' and ' + str(points_path) if points_path else ''} failed: {exc}") from None
    for w in result.warnings:
        log.warning("%s", w)

    head_pts, head_h = head_points((W, D), walking_area)
    board_for_suggestion = next(iter(boards.values()), None)
    extras = joint_extras(result, head_pts, head_h, (W, D), board_for_suggestion)
    sources: dict[str, Any] = {
        "intrinsics": {"file": str(intrinsics_path), "digest": file_digest(intrinsics_path)},
        "placements": [_placement_source(p, desc, s.used) for p, desc, s in
                       zip(placements, pose_desc, result.sources, strict=False)],
        "placements_used": [s.name for s in result.sources if s.kind == "placement" and s.used],
        "placements_rejected": list(result.rejected),
    }
    if points_path is not None:
        sources["points"] = [{"file": str(points_path), "digest": file_digest(Path(points_path))}]
    T = result.T_room_from_cam
    n_used = sum(s.points for s in result.sources if s.used)
    extra: dict[str, Any] = {
        "residual_px": round(result.residual_rms_px, 4),
        "residual_max_px": round(result.residual_max_px, 4),
        "points_used": n_used,
        "markers_used": sum(s.points // 4 for s in result.sources if s.used and s.kind == "placement"),
        "method": "joint",
        "source": placements[0].name if placements else str(points_path),
        "intrinsics": str(intrinsics_out if cfg.refine_intrinsics else intrinsics_path),
        "calibrated_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "camera_position_m": [round(float(v), 4) for v in T.translation_m],
        "camera_tilt_deg": round(camera_tilt_deg(T), 3),
        "warnings": list(result.warnings),
        "sources": sources,
        **extras,
    }
    coverage: tuple[Coverage, ...] = ()
    setup_warnings: list[str] = []
    if walking_area is not None:
        head_board = load_board(walking_area.head_board)
        coverage, setup_warnings = _setup_check(result.cam, T, (W, D), walking_area, head_board)
        for w in setup_warnings:
            log.warning("%s", w)
        extra["setup_check"] = setup_check_record(coverage, setup_warnings)
    room = RoomCalibration((W, D), T, extra)
    png = _check_png(result, views, images, (W, D)) if plot and images else None
    check_path = out_path.with_name(f"{out_path.stem}_check.png") if png is not None else None
    if cfg.refine_intrinsics and intrinsics_out is not None:
        refined = result.cam
        cov = result.intrinsics_covariance
        refined_extra = dict(refined.extra)
        refined_extra.pop("intrinsics_covariance", None)
        refined_extra["refined_by"] = f"rig calibrate room --refine-intrinsics ({out_path})"
        if cov is not None:
            refined_extra["intrinsics_covariance"] = {"names": list(INTRINSICS_NAMES), "matrix": cov.tolist()}
        save_camera_info(Path(intrinsics_out), CameraIntrinsics(refined.width_px, refined.height_px, refined.K,
                                                                refined.dist, refined.name, refined_extra))
    error_map = error_map_png(result, (W, D), walking_area, views, _suggestion_of(extras)) if plot else None
    save_room(out_path, room)
    if png is not None and check_path is not None:
        atomic_write(check_path, png)
    if error_map is not None:
        atomic_write(out_path.with_name(f"{out_path.stem}_error_map.png"), error_map)
    e = extras["expected_head_error_mm"]
    return JointRoomReport(room, result, out_path, check_path, Path(intrinsics_out) if cfg.refine_intrinsics and
                           intrinsics_out is not None else None, e["rms"], e["max"],
                           _suggestion_of(extras), coverage, tuple(setup_warnings))


def error_map_png(result: JointResult, room_size_m: tuple[float, float], walking_area: Any,
                  views: list[BoardView], suggestion: PlacementSuggestion | None) -> bytes:
    """-> a PNG map of the expected head-height position error over the room (from the pose covariance alone), with
    the walking area, the placements (green used, red rejected) and the suggested next placement (star)."""
    import io

    from matplotlib.figure import Figure

    from rig.calibrate.room import head_points

    W, D = room_size_m
    _, h = head_points(room_size_m, walking_area)
    xs, ys = np.linspace(0.0, W, 61), np.linspace(0.0, D, int(61 * D / W) + 1)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, h)])
    std = predict_room_position_std_mm(result.covariance, result.cam, result.T_room_from_cam, pts).reshape(gx.shape)
    fig = Figure(figsize=(7, 7 * D / W + 0.8), dpi=100, layout="constrained")
    ax = fig.subplots()
    mesh = ax.pcolormesh(gx, gy, std, shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label=f"expected position error at {h:g} m (mm, 1 sigma)")
    area = getattr(walking_area, "area_m", None) or default_walking_area_m(room_size_m)
    x0, y0, x1, y1 = area
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="white", linewidth=1.5, label="walking area")
    problem = result._problem
    for k, (v, s) in enumerate(zip(views, result.sources, strict=False)):
        T = problem.board_pose(problem.final_x, k) if problem is not None and s.used else v.T_room_from_board
        ax.plot(*T.translation_m[:2], marker="s", markersize=9, color="lime" if s.used else "red",
                markeredgecolor="black", linestyle="none", label=None)
    if suggestion is not None:
        ax.plot(suggestion.x_m, suggestion.y_m, marker="*", markersize=16, color="orange", markeredgecolor="black",
                linestyle="none", label=f"next placement ({suggestion.rms_mm:.2f} mm RMS)")
    ax.set_xlim(0, W)
    ax.set_ylim(0, D)
    ax.set_aspect("equal")
    ax.set_xlabel("room x (m, along the relay wall)")
    ax.set_ylabel("room y (m)")
    ax.set_title("room pose: expected head-height error (squares: placements, green used, red rejected)",
                 fontsize=9)
    ax.legend(loc="upper right", fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def _solve(cam: CameraIntrinsics, views: list[BoardView], points: list[PointsView], cfg: JointConfig,
           intr_cov: np.ndarray | None) -> JointResult:
    from calibration.room_joint import solve_room_joint

    return solve_room_joint(cam, views, points, config=cfg, intrinsics_covariance=intr_cov)


def _suggestion_of(extras: dict[str, Any]) -> PlacementSuggestion | None:
    n = extras.get("next_placement")
    if n is None:
        return None
    e = extras["expected_head_error_mm"]
    return PlacementSuggestion(n["x_m"], n["y_m"], 0.0, n["expected_rms_mm"], n["expected_max_mm"], e["rms"], e["max"])


def intrinsics_covariance(cam: CameraIntrinsics, path: Path) -> np.ndarray | None:
    """The camera_info's ``intrinsics_covariance`` ({names, matrix}) as (9, 9) over INTRINSICS_NAMES, or None.

    Names the file has not (a parameter held fixed) get a tiny variance: refinement keeps them too.
    """
    return intrinsics_covariance_of(cam.extra, path, missing_variance=1e-12)


def _placement_source(p: Placement, pose_desc: Any, used: bool) -> dict[str, Any]:
    row: dict[str, Any] = {"image": str(p.image), "image_digest": file_digest(p.image), "board": str(p.board),
                           "pose": pose_desc, "used": used}
    if isinstance(p.pose, Path):
        row["pose_digest"] = file_digest(p.pose)
    return row


def _check_png(result: JointResult, views: list[BoardView], images: list[np.ndarray],
               room_size_m: tuple[float, float]) -> bytes | None:
    """The check image of the first used placement, through the joint pose."""
    from calibration.room_pose import RoomPoseResult
    from rig.calibrate.room import draw_check_image

    k = next((i for i, s in enumerate(result.sources[:len(views)]) if s.used), 0)
    v = views[k]
    pose = RoomPoseResult(result.T_room_from_cam, result.residual_rms_px, result.residual_max_px,
                          sum(s.points for s in result.sources if s.used), 0, math.inf, result.warnings)
    est_board = result._problem.board_pose(result._problem.final_x, k) if result._problem else v.T_room_from_board
    overlay = draw_check_image(images[k], result.cam, pose, room_size_m, v.pixels_px,
                               est_board.apply(v.object_board_m), "joint")
    ok, buf = cv2.imencode(".png", overlay)
    if not ok:
        raise MediaError("cannot encode the check image as PNG")
    return bytes(buf.tobytes())


__all__ = ["JointRoomReport", "Placement", "calibrate_room_joint", "intrinsics_covariance"]
