"""``rig record``: record a take from both cameras; ``rig import``: bring in videos recorded elsewhere."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

_CHECKS = ("rate", "write", "disk", "board", "pulse")


def _config(args: argparse.Namespace) -> Any:
    """The defaults < ``--set KEY=VALUE`` < the explicit options given -> a checked RecordConfig."""
    from nlos_core.config import apply_overrides, load_dataclass, parse_assignments, to_plain
    from rig.record.config import RecordConfig

    overrides = parse_assignments(args.set or [], "--set")
    for key in ("lead_s", "trail_s", "stall_timeout_s", "disk_reserve_mb", "queue_frames", "queue_memory_mb",
                "replay"):
        value = getattr(args, key)
        if value is not None:
            overrides[key] = value
    source = "rig record --set"
    return load_dataclass(RecordConfig, apply_overrides(to_plain(RecordConfig()), overrides, source), source)


def cmd_record(args: argparse.Namespace) -> int:
    from nlos_core.errors import ConfigError
    from rig.record.recorder import record_take

    if args.recover is not None:
        if args.take is not None and args.take != args.recover:
            raise ConfigError("rig record", "--recover", "give either --take NAME or --recover NAME")
        from rig.record.recover import recover_take
        from rig.record.status import format_summary

        manifest = recover_take(Path(args.session), args.recover)
        print(format_summary(manifest))
        return 0
    if args.take is None:
        raise ConfigError("rig record", "--take", "expected --take NAME (the take's folder name under raw/)")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("rig record", "--duration", f"expected seconds > 0, got {args.duration}")
    preview = None
    if args.preview:  # the live page, fed by the grab threads through taps that never block them
        from rig.preview.tap import RecordingPreview

        preview = RecordingPreview(Path(args.session), port=args.preview_port).start()
    try:
        result = record_take(Path(args.session), args.take, duration_s=args.duration, config=_config(args),
                             pulses=not args.no_pulses, skip=frozenset(args.skip_check or ()),
                             skip_preflight=args.skip_preflight, overwrite=args.overwrite, subject=args.subject,
                             outfit=args.outfit, notes=args.notes or "", status_out=sys.stderr, echo=sys.stdout,
                             frame_tap=None if preview is None else preview.offer)
    finally:
        if preview is not None:
            preview.stop()
    if result.ok:
        print(f"take {args.take} recorded in {result.folder}; check it with `rig check {args.session}`")
        return 0
    error = result.manifest.get("error") or result.state
    print(f"rig record: error: take {args.take} {result.state}: {error}. What was written is kept in "
          f"{result.folder}; `rig record {args.session} --recover {args.take}` registers it", file=sys.stderr)
    return 1


def cmd_import(args: argparse.Namespace) -> int:
    from rig.record.importer import Mode, format_import, import_take

    mode: Mode = "move" if args.move else "link" if args.link else "copy"

    def path(value: str | None) -> Path | None:
        return None if value is None else Path(value)

    manifest = import_take(Path(args.session), args.take, Path(args.wall), path(args.ceiling),
                           wall_timestamps=path(args.wall_timestamps), ceiling_timestamps=path(args.ceiling_timestamps),
                           mode=mode, overwrite=args.overwrite, subject=args.subject, outfit=args.outfit,
                           notes=args.notes or "")
    print(format_import(manifest))
    return 0


def _take_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--subject", help="who carries the head board in this take (default: the session's)")
    p.add_argument("--outfit", help="what they wear in this take (default: the session's)")
    p.add_argument("--notes", help="free text stored with the take in session.yaml")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing take of this name (its files are deleted): never done otherwise")


def register(sub: Any) -> None:
    p = sub.add_parser("record", help="record a take from both cameras, with start and stop pulses",
                       description="Record both cameras into SESSION/raw/TAKE/ (videos, timestamps, take.json, "
                                   "summary), firing the pulse light's start and stop marks, and register the take "
                                   "in session.yaml. Ctrl-C stops cleanly (fires the stop mark and finalizes).")
    p.add_argument("session", help="session folder (with session.yaml)")
    p.add_argument("--take", help="take name: letters, digits, '_', '-', '.'")
    p.add_argument("--duration", type=float, metavar="S", help="seconds to record (default: until Ctrl-C)")
    p.add_argument("--recover", metavar="TAKE", help="make an interrupted or failed take whole and register it")
    p.add_argument("--no-pulses", action="store_true", help="fire no pulses (mark the take by hand)")
    p.add_argument("--preview", action="store_true",
                   help="serve the live page (as rig preview) of the frames the recorder grabs; prints its URL")
    p.add_argument("--preview-port", type=int, default=0, metavar="PORT",
                   help="with --preview: TCP port on 127.0.0.1 (default 0: any free one)")
    p.add_argument("--skip-preflight", action="store_true", help="record without any check first")
    p.add_argument("--skip-check", action="append", choices=_CHECKS, metavar="CHECK",
                   help=f"skip one preflight check ({', '.join(_CHECKS)}); may repeat")
    p.add_argument("--replay", choices=("realtime", "fast"),
                   help="cameras whose source is a video file: replay at its own rate (default) or as fast as it "
                        "decodes")
    p.add_argument("--lead-s", type=float, help="seconds between both cameras recording and the start mark (1.0)")
    p.add_argument("--trail-s", type=float, help="seconds recorded after the stop mark (1.0)")
    p.add_argument("--stall-timeout-s", type=float, help="stop when a camera delivers nothing this long (2.0)")
    p.add_argument("--disk-reserve-mb", type=float, help="stop before free disk space falls below this (2048)")
    p.add_argument("--queue-frames", type=int,
                   help="frames buffered per camera between grab and write (default: sized by --queue-memory-mb)")
    p.add_argument("--queue-memory-mb", type=float, metavar="MB",
                   help="memory both frame queues may hold, shared so each rides out the same seconds of writer "
                        "stall (default: min(25%% of RAM, 4096); the take summary says how many seconds)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any recorder setting (see rig.record.config.RecordConfig), e.g. --set fsync_every_s=0.5")
    _take_args(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("import", help="bring videos recorded elsewhere into a session as a take",
                       description="Check that each video decodes to its end at a constant frame rate and matches "
                                   "the manifest's camera, then copy (or move, or hard-link) it into "
                                   "SESSION/raw/TAKE/ and register the take.")
    p.add_argument("session", help="session folder (with session.yaml)")
    p.add_argument("--take", required=True, help="take name: letters, digits, '_', '-', '.'")
    p.add_argument("--wall", required=True, metavar="FILE", help="the wall camera's video")
    p.add_argument("--ceiling", metavar="FILE",
                   help="the ceiling camera's video (omit to replace only the wall video of an existing take)")
    p.add_argument("--wall-timestamps", metavar="CSV", help="per-frame timestamps of the wall video, if any")
    p.add_argument("--ceiling-timestamps", metavar="CSV", help="per-frame timestamps of the ceiling video, if any")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--copy", action="store_true", help="copy the files (default)")
    how.add_argument("--move", action="store_true", help="move the files")
    how.add_argument("--link", action="store_true", help="hard-link the files (same disk only)")
    _take_args(p)
    p.set_defaults(func=cmd_import)
