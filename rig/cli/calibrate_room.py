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
    p.add_argument("source", metavar="IMAGE_OR_VIDEO", help="ceiling camera image (.png, .jpg, ...) or video")
    p.add_argument("--intrinsics", required=True, metavar="CAMERA_INFO.yaml",
                   help="the ceiling camera's intrinsics (ROS camera_info YAML), for this resolution")
    p.add_argument("--board", metavar="FLOOR_BOARD.yaml", help="the floor reference board (board YAML)")
    pose = p.add_mutually_exclusive_group()
    pose.add_argument("--board-pose", metavar="POSE.yaml", help="the board's room pose (board_to_room block)")
    pose.add_argument("--board-at", nargs=3, type=float, metavar=("X", "Y", "YAW_DEG"),
                      help="the board's room pose inline: origin at room (X, Y) m on the floor, yaw in degrees")
    p.add_argument("--points", metavar="POINTS.csv", help="measured floor points instead of a board (see below)")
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
    from rig.calibrate.room import board_pose_at, calibrate_room

    board_pose = board_pose_at(*args.board_at) if args.board_at is not None else None
    walking = _walking_area(args)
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
