"""``rig calibrate intrinsics``: camera intrinsics from a ChArUco video or a folder of images."""

from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = """\
Calibrate the camera from a video (or a folder of png/jpg/bmp/tif images) of a hand-held ChArUco
board. Spread, sharp views are picked (not every frame), outlier views are rejected, and the result
is written as ROS camera_info YAML with the reprojection error, the frames used and rejected and
the image coverage, plus OUT_coverage.png beside it (corners over the image, per-view errors).

Exit status: 0 when the calibration was written -- quality problems (few views, high error, corners
only in the image centre) are printed as WARNING lines and stored under `warnings` in the file, so
check them before using the camera; 2 for a user error (unreadable video, bad board file, board
not found), nothing written then.
"""


def cmd_intrinsics(args: argparse.Namespace) -> int:
    from rig.calibrate.intrinsics import calibrate_intrinsics, format_report

    run = calibrate_intrinsics(Path(args.source), Path(args.board), Path(args.out), camera_name=args.name,
                               max_views=args.max_views, progress=not args.quiet, plot=not args.no_plot)
    report = format_report(run)
    if args.quiet:
        report = "\n".join(line for line in report.splitlines()
                           if line.startswith(("WARNING", "wrote", "RMS")))
    print(report)
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("intrinsics", help="camera intrinsics from a ChArUco video or image folder",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="VIDEO_OR_IMAGE_DIR", help="ChArUco video, or a folder of images")
    p.add_argument("--board", required=True, metavar="CHARUCO.yaml",
                   help="ChArUco board file (squares_x, squares_y, square_length_m, marker_length_m, dictionary)")
    p.add_argument("--out", required=True, metavar="CAMERA_INFO.yaml", help="camera_info YAML to write")
    p.add_argument("--name", default="ceiling", help="camera name stored in the file (default: ceiling)")
    p.add_argument("--max-views", type=_positive_int, default=40,
                   help="most views used for the calibration (default: 40)")
    p.add_argument("--no-plot", action="store_true", help="do not write OUT_coverage.png")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar; print only the RMS and warnings")
    p.set_defaults(func=cmd_intrinsics)
