"""``rig track``: the head board's room position in every frame of a ceiling video (track CSV + HDF5)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_track(args: argparse.Namespace) -> int:
    from rig.configio import load_dataclass
    from rig.track import TrackConfig, run_track

    options = {"min_markers": args.min_markers, "max_reproj_px": args.max_reproj_px}
    if args.no_roi:
        options["roi"] = False
    config = load_dataclass(TrackConfig, {k: v for k, v in options.items() if v is not None}, "rig track options")
    summary = run_track(Path(args.video), Path(args.intrinsics), Path(args.room), Path(args.board), Path(args.out),
                        config=config, progress=not args.quiet, plot=not args.no_plot,
                        allow_truncated=args.allow_truncated)
    print(summary.format())
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "track", help="measure the head board's room position in every frame of a ceiling video",
        description="Writes TRACK.csv (one row per frame: frame,x_m,y_m,z_m,valid,markers,reproj_px,...), "
                    "TRACK.h5 beside it (per-frame marker corners, board poses, inputs and settings) and "
                    "TRACK_track.png (the path and, per frame, what was measured).")
    p.add_argument("video", help="ceiling video")
    p.add_argument("--intrinsics", required=True, help="ceiling camera_info YAML (rig calibrate intrinsics)")
    p.add_argument("--room", required=True, help="room.yaml (rig calibrate room)")
    p.add_argument("--board", required=True, help="head board YAML")
    p.add_argument("--out", required=True, help="track CSV to write")
    p.add_argument("--min-markers", type=int,
                   help="accept a position from this many markers (default: all of the board's, the paper's rule); "
                        "each row's rule column says which rule produced it")
    p.add_argument("--max-reproj-px", type=float, help="reject poses with a larger RMS reprojection error (default 1)")
    p.add_argument("--no-roi", action="store_true", help="search every whole frame (slower; for checking)")
    p.add_argument("--allow-truncated", action="store_true",
                   help="track a video that ends before its header's frame count, instead of refusing")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_track)
