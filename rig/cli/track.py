"""``rig track``: the head board's room position in every frame of a ceiling video (track CSV + HDF5)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rig.groundtruth.track import TrackConfig


def cmd_track(args: argparse.Namespace) -> int:
    from nlos_core.config import load_dataclass
    from nlos_core.errors import ConfigError
    from rig.groundtruth.track import TrackConfig, run_track

    options = {"min_markers": args.min_markers, "max_reproj_px": args.max_reproj_px,
               "exposure_ms": args.exposure_ms, "model_refine_blur_px": args.model_refine_blur_px}
    if args.no_roi:
        options["roi"] = False
    if args.no_model_tracking:
        options["model_tracking"] = False
    config = load_dataclass(TrackConfig, {k: v for k, v in options.items() if v is not None}, "rig track options")
    common = {"config": config, "progress": not args.quiet, "plot": not args.no_plot,
              "allow_truncated": args.allow_truncated}
    source = Path(args.video)
    if source.is_dir():
        given = [name for name in ("intrinsics", "room", "board", "out", "timestamps") if getattr(args, name)]
        if given:
            raise ConfigError("rig track", f"--{given[0]}", f"{source} is a session folder: its session.yaml names "
                                                            "the intrinsics, room and head board (drop the option)")
        return _track_session(source, args, config)
    needed = [name for name in ("intrinsics", "room", "board", "out") if not getattr(args, name)]
    if needed:
        raise ConfigError("rig track", f"--{needed[0]}", f"required when tracking one video ({source})")
    summary = run_track(source, Path(args.intrinsics), Path(args.room), Path(args.board), Path(args.out),
                        timestamps=Path(args.timestamps) if args.timestamps else None, **common)
    print(summary.format())
    return 0


def _track_session(source: Path, args: argparse.Namespace, config: TrackConfig) -> int:
    from rig.groundtruth.io import load_track_csv
    from rig.pipeline import track_session

    outcomes = track_session(source, takes=args.take, config=config, progress=not args.quiet,
                             plot=not args.no_plot, allow_truncated=args.allow_truncated,
                             work=Path(args.work) if args.work else None)
    for o in outcomes:
        assert o.paths is not None
        csv = o.paths.track_csv
        t = load_track_csv(csv)
        what = "; ".join(o.notes) if o.notes else "up to date (inputs and settings unchanged)"
        print(f"{o.take}: {what}: {len(t.frame)} frames, {int(t.valid.sum())} measured; {csv}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "track", help="measure the head board's room position in every frame of a ceiling video",
        description="Writes TRACK.csv (one row per frame: frame,x_m,y_m,z_m,valid,markers,reproj_px,...), "
                    "TRACK.h5 beside it (per-frame marker corners, board poses, inputs and settings) and "
                    "TRACK_track.png (the path and, per frame, what was measured). Given a session folder "
                    "instead of a video, tracks every take (or --take) with the session's calibration into "
                    "SESSION/processed/<take>/track.csv.")
    p.add_argument("video", help="ceiling video, or a session folder")
    p.add_argument("--intrinsics", help="ceiling camera_info YAML (rig calibrate intrinsics)")
    p.add_argument("--room", help="room.yaml (rig calibrate room)")
    p.add_argument("--board", help="head board YAML")
    p.add_argument("--out", help="track CSV to write")
    p.add_argument("--take", action="append", help="with a session folder: only this take (repeatable)")
    p.add_argument("--min-markers", type=int,
                   help="accept a position from this many markers (default: all of the board's, the paper's rule); "
                        "each row's rule column says which rule produced it")
    p.add_argument("--max-reproj-px", type=float, help="reject poses with a larger RMS reprojection error (default 1)")
    p.add_argument("--no-roi", action="store_true", help="search every whole frame (slower; for checking)")
    p.add_argument("--no-model-tracking", action="store_true",
                   help="detection only: no model fit where the markers cannot be detected (rule model)")
    p.add_argument("--exposure-ms", type=float,
                   help="the ceiling camera's shutter time, for the motion blur of the model fit (default: with a "
                        "session folder its session.yaml's cameras.ceiling.settings.exposure_ms, else half a frame)")
    p.add_argument("--model-refine-blur-px", type=float,
                   help="also fit the model on detected frames whose markers smear at least this far over the shutter "
                        "(px), taking its pose where it fits (rule model): detected corners err by millimetres under "
                        "strong blur; costs a fit per such frame (default 0: never)")
    p.add_argument("--timestamps",
                   help="with one video: its timestamps CSV (the recorder's VIDEO-STEM_timestamps.csv), whose camera "
                        "frame numbers let the model's motion span dropped frames (a session folder names its own)")
    p.add_argument("--allow-truncated", action="store_true",
                   help="track a video that ends before its header's frame count, instead of refusing")
    p.add_argument("--work", help="with a session folder: put the results in WORK/<session>/<take>/ instead of "
                                  "SESSION/processed/<take>/ (for a read-only session)")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_track)
