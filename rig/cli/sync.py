"""``rig sync``: align a take's wall and ceiling videos from the light pulses both saw (sync JSON + plot)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_sync(args: argparse.Namespace) -> int:
    from nlos_core.errors import ConfigError
    from rig.sync.run import run_sync, with_overrides
    from rig.sync.signals import SignalSource

    common = {"max_drift_ppm": args.max_drift_ppm, "progress": not args.quiet, "plot": not args.no_plot}
    wall_video = Path(args.wall)
    if wall_video.is_dir():
        if args.ceiling is not None or args.out is not None:
            raise ConfigError("rig sync", "CEILING/--out", f"{wall_video} is a session folder: its session.yaml names "
                                                           "the videos; the results go to processed/<take>/sync.json")
        return _sync_session(wall_video, args)
    if args.ceiling is None or args.out is None:
        raise ConfigError("rig sync", "CEILING/--out", "give WALL CEILING --out SYNC.json, or a session folder")
    wall = with_overrides(SignalSource(wall_video), args.wall_roi, args.wall_shutter, args.wall_readout,
                          args.wall_timestamps)
    ceiling = with_overrides(SignalSource(Path(args.ceiling)), args.ceiling_roi, args.ceiling_shutter,
                             args.ceiling_readout, args.ceiling_timestamps)
    run = run_sync(wall, ceiling, Path(args.out), pulse_s=_pulse_s(args.pulse_s), **common)
    print(run.format())
    return 0


def _sync_session(session: Path, args: argparse.Namespace) -> int:
    import json

    from rig.pipeline import sync_session

    outcomes = sync_session(session, takes=args.take, progress=not args.quiet, plot=not args.no_plot,
                            max_drift_ppm=args.max_drift_ppm, work=Path(args.work) if args.work else None)
    for o in outcomes:
        assert o.paths is not None
        path = o.paths.sync_json
        data = json.loads(path.read_text(encoding="utf-8"))
        fit = data["ceiling_frame_of_wall_frame"]
        what = "; ".join(o.notes) if o.notes else "up to date (inputs and settings unchanged)"
        print(f"{o.take}: {what}")
        if data.get("pulse_s_measured") is not None:
            print(f"  pulse length measured {data['pulse_s_measured']:.3f} s "
                  f"(±{data.get('pulse_s_measured_uncertainty') or 0.0:.4f})")
        for warning in data.get("warnings", []):
            print(f"  warning: {warning}")
        for cam in ("wall", "ceiling"):
            onsets = ", ".join(f"{f:.3f}" for f in data[cam]["pulse_onsets"])
            print(f"  {cam:8s} {data[cam]['fps']:g} fps, {data[cam]['frames']} frames, pulses at frames {onsets}")
        residuals = ", ".join(f"{r:+.4f}" for r in fit.get("residuals_frames", []))
        print(f"  ceiling_frame = {fit['scale']:.6f} * wall_frame + {fit['offset']:.4f} (residuals {residuals} "
              f"frames); {path}")
    return 0


def _pulse_s(text: str) -> float | None:
    from nlos_core.errors import ConfigError

    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value > 0:
        raise ConfigError("rig sync", "--pulse-s", f"expected seconds > 0 or 'auto', got {text!r}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sync", help="align a take's wall and ceiling videos from the light pulses (sync JSON + plot)",
        description="Finds the light pulses in both videos to a fraction of a frame, pairs them and fits "
                    "ceiling_frame = scale * wall_frame + offset; the pulse length is measured (pulse_s_measured). "
                    "Writes "
                    "SYNC.json and SYNC_sync.png (the plot also when refused). Given a "
                    "session folder, syncs every take (or --take) with the session's camera settings into "
                    "SESSION/processed/<take>/sync.json. A missing pulse, an extra flash or frames dropped "
                    "between the pulses stop it with a message saying which stream and pulse.")
    p.add_argument("wall", help="wall video, or a session folder")
    p.add_argument("ceiling", nargs="?", help="ceiling video")
    p.add_argument("--out", help="sync JSON to write")
    p.add_argument("--take", action="append", help="with a session folder: only this take (repeatable)")
    for cam in ("wall", "ceiling"):
        p.add_argument(f"--{cam}-roi", nargs=4, type=int, metavar=("X", "Y", "W", "H"),
                       help=f"where the pulse light is seen in the {cam} video (default: found automatically)")
        p.add_argument(f"--{cam}-timestamps", help=f"the {cam} video's per-frame timestamps CSV (finds dropped frames)")
        p.add_argument(f"--{cam}-shutter", type=float,
                       help=f"{cam} exposure time over frame period (default 1: exposed the whole frame)")
        p.add_argument(f"--{cam}-readout", type=float, help=f"{cam} rolling-shutter readout over frame period")
    p.add_argument("--pulse-s", default="auto",
                   help="the pulse light's pulse length in seconds, checked against the length measured from the "
                        "pulses (a warning names both when they differ; the measurement wins), or 'auto' (default): "
                        "measured only")
    p.add_argument("--max-drift-ppm", type=float, default=1000.0,
                   help="how far the two clocks may disagree about time (default 1000 ppm)")
    p.add_argument("--work", help="with a session folder: put the results in WORK/<session>/<take>/ instead of "
                                  "SESSION/processed/<take>/ (for a read-only session)")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_sync)
