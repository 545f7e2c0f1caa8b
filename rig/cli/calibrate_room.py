"""``rig calibrate room``: the ceiling camera's pose in the room from a floor board or measured floor points."""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rig.calibrate.room import WalkingArea

_EPILOG = textwrap.dedent("""\
    reference (exactly one):
      --board FLOOR_BOARD.yaml --board-pose POSE.yaml   board pose file with a board_to_room block
                                                        (p_room = rotation @ p_board + translation_m)
      --board FLOOR_BOARD.yaml --board-at X Y YAW_DEG   board origin at room (X, Y) on the floor, face up,
                                                        its u axis turned YAW_DEG from room x towards y
      --points POINTS.csv|.yaml                         measured floor points, at least 4 (6+ spread
                                                        over the image recommended), no 3 on a line

    points file, CSV: a header row, then one row per point ('#' comments; z_m and name optional):
        name,x_m,y_m,u_px,v_px
        door corner,0.00,0.00,112.4,80.1
    points file, YAML:
        points:
          - {name: door corner, x_m: 0.0, y_m: 0.0, u_px: 112.4, v_px: 80.1}
          - [1.50, 1.25, 401.0, 298.7]      # [x_m, y_m, u_px, v_px]

    several sources (a joint solve): --placement IMAGE POSE.yaml [BOARD.yaml], repeated, for a board moved
    over the floor (or several boards, or a larger one), each pose measured with a tape; --points may join
    them, and IMAGE_OR_VIDEO with --board-pose/--board-at counts as one more placement (with --placement
    only: without it, the single-source rules above hold). One bundle solves the
    camera pose with every placement's pose as an unknown held near its pose file (--placement-sigma); a
    placement whose pose file disagrees with the others (leave-one-out chi-square, 6 dof, p < 0.001) is
    rejected and named (3 placements or more are needed to tell which). room.yaml then adds sources,
    residuals, camera_to_room_covariance, expected_head_error_mm and next_placement: where one more placement
    would lower the predicted head-height error most. Every run (one source too) reports these; a joint run
    also writes ROOM_error_map.png (unless --no-plot): the expected head-height error over the room.

    A video source: corners are averaged over up to 30 frames spread over it (camera and board still).
    Writes ROOM.yaml and, unless --no-plot, ROOM_check.png beside it: detected corners (green),
    reprojected ones (red), the room outline and a 0.5 m floor grid drawn through the estimated pose.

    set-up check: with --session SESSION (or when ROOM.yaml is SESSION/calibration/room.yaml), or with
    --head-board, it warns where the walking area at head height is not all in view or the head board's
    markers there are smaller than the detector finds; the check image draws the walking area at floor
    (white) and head height (green: measurable, red: not). --walking-area and --head-height override the
    session's walking_area_m and subjects' head heights.
    """)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "room", help="ceiling camera pose in the room (room.yaml) from a floor board or measured floor points",
        description="Estimate the ceiling camera's pose in the room frame and write room.yaml (camera_to_room).",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="IMAGE_OR_VIDEO", nargs="?",
                   help="ceiling camera image (.png, .jpg, ...) or video (optional with --placement)")
    p.add_argument("--intrinsics", required=True, metavar="CAMERA_INFO.yaml",
                   help="the ceiling camera's intrinsics (ROS camera_info YAML), for this resolution")
    p.add_argument("--board", metavar="FLOOR_BOARD.yaml", help="the floor reference board (board YAML)")
    pose = p.add_mutually_exclusive_group()
    pose.add_argument("--board-pose", metavar="POSE.yaml", help="the board's room pose (board_to_room block)")
    pose.add_argument("--board-at", nargs=3, type=float, metavar=("X", "Y", "YAW_DEG"),
                      help="the board's room pose inline: origin at room (X, Y) m on the floor, yaw in degrees")
    p.add_argument("--points", metavar="POINTS.csv", help="measured floor points instead of a board (see below)")
    p.add_argument("--placement", action="append", nargs="+", default=[], metavar="IMAGE POSE.yaml [BOARD.yaml]",
                   help="one floor-board placement: its ceiling image (or video) and tape-measured pose file "
                        "(board_to_room), optionally its own board file (default --board); repeat for each "
                        "placement: all are solved jointly (see below)")
    p.add_argument("--placement-sigma", nargs=2, type=float, metavar=("MM", "DEG"), default=(2.0, 0.3),
                   help="a placement's tape-measure error: x, y in mm and the yaw in degrees (default 2 0.3)")
    p.add_argument("--points-sigma", type=float, metavar="MM", default=2.0,
                   help="a measured floor point's error in the joint solve, mm (default 2)")
    p.add_argument("--refine-intrinsics", action="store_true",
                   help="joint solve: also refine fx, fy, cx, cy and the distortion, with priors from the intrinsics "
                        "(their intrinsics_covariance if the camera_info has one); needs --intrinsics-out")
    p.add_argument("--intrinsics-out", metavar="CAMERA_INFO.yaml",
                   help="with --refine-intrinsics: where to write the refined intrinsics (use them for tracking)")
    p.add_argument("--room-size", required=True, nargs=2, type=float, metavar=("W", "D"),
                   help="room extent in x (along the relay wall) and y, metres")
    p.add_argument("--out", required=True, metavar="ROOM.yaml", help="room.yaml to write")
    p.add_argument("--no-plot", action="store_true", help="do not write the <out stem>_check.png overlay")
    p.add_argument("--session", metavar="SESSION",
                   help="take the walking area, head heights and head board of this session for the set-up check "
                        "(default: the session whose calibration/ holds ROOM.yaml, if any)")
    p.add_argument("--head-board", metavar="HEAD_BOARD.yaml", help="the head board for the set-up check")
    p.add_argument("--walking-area", nargs=4, type=float, metavar=("X0", "Y0", "X1", "Y1"),
                   help="where people walk, room metres (default: the session's walking_area_m, else the room "
                        "less 0.4 m)")
    p.add_argument("--head-height", type=float, metavar="M",
                   help="the head board's height above the floor, m (default: the session's subjects', else 1.7)")
    p.set_defaults(func=cmd_calibrate_room)


def cmd_calibrate_room(args: argparse.Namespace) -> int:
    from nlos_core.errors import UserError
    from rig.calibrate.room import board_pose_at, calibrate_room

    board_pose = board_pose_at(*args.board_at) if args.board_at is not None else None
    walking = _walking_area(args)
    # Several sources only with --placement: a board pose with --points alone stays refused, as before.
    joint = bool(args.placement)
    if args.refine_intrinsics and not joint:
        raise UserError("--refine-intrinsics needs the joint solve: give the sources as --placement IMAGE POSE.yaml")
    if joint:
        return _cmd_joint(args, board_pose, walking)
    if args.source is None:
        raise UserError("no ceiling image given: IMAGE_OR_VIDEO (with --board and a pose, or --points) or "
                        "--placement IMAGE POSE.yaml")
    report = calibrate_room(
        Path(args.source), Path(args.intrinsics),
        board_path=Path(args.board) if args.board else None,
        board_pose_path=Path(args.board_pose) if args.board_pose else None,
        board_pose=board_pose,
        points_path=Path(args.points) if args.points else None,
        room_size_m=(args.room_size[0], args.room_size[1]),
        out_path=Path(args.out), plot=not args.no_plot, walking_area=walking)
    pose = report.pose
    x, y, z = pose.T_room_from_cam.translation_m
    used = (f"{pose.markers_used} markers, {pose.points_used} corners" if report.method == "board"
            else f"{pose.points_used} measured points")
    if report.frames_used > 1:
        used += f", averaged over {report.frames_used} frames"
    print(f"wrote {report.out_path} ({report.method}: {used})")
    print(f"  residual     {pose.residual_rms_px:.3f} px RMS, {pose.residual_max_px:.3f} px max")
    print(f"  camera       x {x:.3f} m, y {y:.3f} m in the room, {z:.3f} m above the floor")
    print(f"  tilt         {pose.tilt_deg:.2f} deg from straight down")
    if report.check_path is not None:
        print(f"  check image  {report.check_path}")
    for w in pose.warnings:
        print(f"  warning: {w}")
    for cov in report.coverage:
        marker = "none in view" if cov.marker_side_px is None else f"{cov.marker_side_px:.1f} px"
        print(f"  walking area {[round(v, 3) for v in cov.area_m]} m at head height {cov.head_height_m:g} m: "
              f"{cov.fraction_in_view:.0%} in view, smallest marker {marker} (the detector needs "
              f"{cov.limit.side_px:.1f} px)")
    for w in report.setup_warnings:
        print(f"  warning: {w}")
    if walking is None:
        print("  (no set-up check: give --session SESSION or --head-board FILE to check the walking area's view)")
    return 0


def _cmd_joint(args: argparse.Namespace, board_pose: object, walking: WalkingArea | None) -> int:
    """The joint solve over every --placement (and IMAGE_OR_VIDEO with its pose, and --points)."""
    import math

    from calibration.room import RigidTransform
    from calibration.room_joint import JointConfig
    from nlos_core.errors import UserError
    from rig.calibrate.room_joint import Placement, calibrate_room_joint

    mm, deg = args.placement_sigma
    for name, v in (("--placement-sigma MM", mm), ("--placement-sigma DEG", deg),
                    ("--points-sigma", args.points_sigma)):
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"{name} must be a positive number, got {v:g}")
    placements = []
    for items in args.placement:
        if len(items) not in (2, 3):
            raise UserError(f"--placement takes IMAGE POSE.yaml [BOARD.yaml], got {len(items)} value(s): {items}")
        board = Path(items[2]) if len(items) == 3 else Path(args.board) if args.board else None
        if board is None:
            raise UserError(f"--placement {items[0]}: no board file: give --board FLOOR_BOARD.yaml or a third value")
        placements.append(Placement(Path(items[0]), Path(items[1]), board))
    if args.source is not None and (args.board_pose or board_pose is not None):
        if not args.board:
            raise UserError("IMAGE_OR_VIDEO with a board pose needs --board FLOOR_BOARD.yaml")
        pose: Path | RigidTransform = Path(args.board_pose) if args.board_pose else board_pose  # type: ignore[assignment]
        placements.insert(0, Placement(Path(args.source), pose, Path(args.board)))
    cfg = JointConfig(sigma_m=mm / 1000.0, sigma_deg=deg, points_sigma_m=args.points_sigma / 1000.0,
                      refine_intrinsics=args.refine_intrinsics)
    report = calibrate_room_joint(
        placements, Path(args.intrinsics), points_path=Path(args.points) if args.points else None,
        room_size_m=(args.room_size[0], args.room_size[1]), out_path=Path(args.out), plot=not args.no_plot,
        config=cfg, intrinsics_out=Path(args.intrinsics_out) if args.intrinsics_out else None, walking_area=walking)
    res = report.result
    x, y, z = res.T_room_from_cam.translation_m
    used = [s for s in res.sources if s.used]
    print(f"wrote {report.out_path} (joint: {sum(s.kind == 'placement' for s in used)} placement(s)"
          f"{', measured points' if any(s.kind == 'points' for s in used) else ''}, "
          f"{sum(s.points for s in used)} points)")
    print(f"  residual     {res.residual_rms_px:.3f} px RMS, {res.residual_max_px:.3f} px max "
          f"(pixel noise {res.pixel_sigma_px:.3f} px)")
    print(f"  camera       x {x:.3f} m, y {y:.3f} m in the room, {z:.3f} m above the floor")
    sx, sy, sz = res.position_std_mm
    print(f"  uncertainty  camera centre +-{sx:.1f}, {sy:.1f}, {sz:.1f} mm; expected head-height error "
          f"{report.expected_rms_mm:.2f} mm RMS, {report.expected_max_mm:.2f} mm max over the walking area")
    for s in res.sources:
        dev = ("" if s.deviation_mm is None else
               f", {s.deviation_mm:.1f} mm / {s.deviation_deg:.2f} deg from its pose file" if s.kind == "placement"
               else f", points moved {s.deviation_mm:.1f} mm RMS")
        state = "used" if s.used else "REJECTED"
        print(f"  {state:8s}     {s.name}: {s.points} points, {s.rms_px:.3f} px RMS{dev}")
        if not s.used:
            print(f"               {s.reason}")
    if report.intrinsics_out is not None:
        print(f"  intrinsics   refined, written to {report.intrinsics_out} (track with these)")
    if report.suggestion is not None:
        g = report.suggestion
        print(f"  next         one more placement at x {g.x_m:.2f}, y {g.y_m:.2f} m would bring the expected error to "
              f"{g.rms_mm:.2f} mm RMS, {g.max_mm:.2f} mm max")
    if report.check_path is not None:
        print(f"  check image  {report.check_path}")
    error_map = report.out_path.with_name(f"{report.out_path.stem}_error_map.png")
    if not args.no_plot and error_map.is_file():
        print(f"  error map    {error_map} (expected head-height error over the room)")
    for w in res.warnings:
        print(f"  warning: {w}")
    for w in report.setup_warnings:
        print(f"  warning: {w}")
    return 0


def _walking_area(args: argparse.Namespace) -> WalkingArea | None:
    """The set-up check's inputs from --session (or the session holding --out) and the overrides; None: none."""
    import math

    from nlos_core.errors import UserError
    from rig.calibrate.room import WalkingArea
    from rig.session.manifest import MANIFEST_NAME

    if args.head_height is not None and not (math.isfinite(args.head_height) and 0.3 <= args.head_height <= 2.5):
        raise UserError(f"--head-height must be the head board's height above the floor, 0.3..2.5 m, "
                        f"got {args.head_height:g}")
    if args.walking_area is not None and not all(math.isfinite(v) for v in args.walking_area):
        raise UserError(f"--walking-area must be four finite numbers X0 Y0 X1 Y1 in metres, got {args.walking_area}")
    session = Path(args.session) if args.session else None
    if session is None:
        guess = Path(args.out).resolve().parent.parent / MANIFEST_NAME
        session = guess if Path(args.out).resolve().parent.name == "calibration" and guess.is_file() else None
    walking = WalkingArea.from_session(session) if session is not None else None
    if walking is None and args.head_board is None:
        return None
    board = Path(args.head_board) if args.head_board else walking.head_board if walking else Path()
    area = tuple(args.walking_area) if args.walking_area else (walking.area_m if walking else None)
    heights = ((args.head_height,) if args.head_height is not None
               else walking.head_heights_m if walking else WalkingArea(board).head_heights_m)
    return WalkingArea(board, area, heights, walking.source if walking else "the options")
