"""``rig process``: sessions -> dataset (tracking, sync, cleaning, packaging; a quick-look page per take)."""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Callable
from pathlib import Path


def _frames(hint: str = "") -> Callable[[str], int]:
    """An argparse type: a whole number of frames >= 1; ``hint`` is added to the message for anything else."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number of frames >= 1, got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"expected a whole number of frames >= 1, got {value}{hint}")
        return value

    return parse


def _workers(text: str) -> int:
    """An argparse type: a number of worker processes >= 1."""
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number of worker processes >= 1, got {text!r}")
    return int(text)


def cmd_process(args: argparse.Namespace) -> int:
    from nlos_core.config import load_dataclass
    from rig.package.take import PackageConfig
    from rig.pipeline import process
    from rig.session.layout import check_output_folders

    if args.scheduler or args.local_workers:  # a missing cluster extra: refused before anything is written
        from rig.pipeline.cluster import require_distributed

        require_distributed("--scheduler" if args.scheduler else "--local-workers")
    # A file, or a read-only folder, where the results go: refused before hours of tracking.
    check_output_folders({"--out": Path(args.out), **({"--work": Path(args.work)} if args.work else {})})
    options: dict[str, object] = {k: v for k, v in (("clip_frames", args.clip_frames), ("stride", args.stride))
                                  if v is not None}
    clean: dict[str, object] = {}
    if args.max_fill is not None:
        clean["max_fill"] = args.max_fill
    if args.fill is not None:
        clean["fill"] = args.fill
    if clean:
        options["clean"] = clean
    if args.high_precision:
        options["high_precision"] = True
    if args.sampling is not None:
        options["sampling"] = args.sampling
    if (args.scheduler or args.local_workers) and args.jobs != 1:
        from nlos_core.errors import UserError

        raise UserError("--jobs is for one machine without Dask: give --local-workers N or --scheduler, not both")
    config = load_dataclass(PackageConfig, options, "rig process options")
    from rig.groundtruth.track import TrackConfig

    track_options: dict[str, object] = {} if args.min_markers is None else {"min_markers": args.min_markers}
    if args.no_model_tracking:
        track_options["model_tracking"] = False
    track = load_dataclass(TrackConfig, track_options, "rig process options")
    summary = process([Path(s) for s in args.sessions], Path(args.out), config=config, force=args.force,
                      jobs=args.jobs, progress=not args.quiet, report=not args.no_report, track_config=track,
                      skip=args.skip or (), work=Path(args.work) if args.work else None, verify=args.verify,
                      wait_s=args.wait, command=shlex.join(["rig", "process", *args.sessions, "--out", args.out]),
                      alias=args.alias, scheduler=args.scheduler, local_workers=args.local_workers or 0)
    print(summary.format())
    print(f"dataset in {args.out} (manifest.json, card README.md; quick-look pages in {Path(args.out) / 'reports'})")
    if summary.failed:
        print(f"rig process: {len(summary.failed)} take(s) failed (see the table above)", file=sys.stderr)
        return 1
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "process", help="turn sessions into a dataset: track, sync, clean, package (NLOS-Track layout)",
        description="For every take: tracks the head board and syncs the streams (reusing a result only when "
                    "its inputs' content, settings and code are those it was made from), fills short gaps of the "
                    "trajectory, samples it at every wall frame between the start and stop marks and writes clips "
                    "to OUT/real-shot/NNNN/{video_128.npy, route.mat} (OUT/real_shot: an alias, the name the "
                    "authors' loader opens) with OUT/manifest.json, the card OUT/README.md and a quick-look page "
                    "per take in OUT/reports/. Re-running resumes.")
    p.add_argument("sessions", nargs="+", help="session folder(s)")
    p.add_argument("--out", required=True, help="dataset folder")
    p.add_argument("--clip-frames", type=_frames(), help="wall frames per clip (default 250)")
    p.add_argument("--stride", type=_frames(" (omit --stride for clips that follow one another)"),
                   help="frames between clip starts, >= 1 (default: the clip length)")
    p.add_argument("--max-fill", type=int, help="fill runs of at most this many minus one missing frames (default 10)")
    p.add_argument("--min-markers", type=int,
                   help="tracking: accept a position from this many markers (default: all, the paper's rule)")
    p.add_argument("--no-model-tracking", action="store_true",
                   help="tracking: detection only, no model fit of the board where detection fails")
    p.add_argument("--high-precision", action="store_true",
                   help="also write video_128_f16.npy, the area average before rounding to 8 bits")
    p.add_argument("--fill", choices=("linear", "cubic"),
                   help="gap filling: the paper's straight line (linear, the default) or the cubic through the two "
                        "measured frames on each side of the gap")
    p.add_argument("--sampling", choices=("akima", "linear"),
                   help="the route between measured ceiling frames: a spline through them (akima, the default) or "
                        "straight lines (linear); gap-filled frames are linear either way")
    p.add_argument("--force", action="store_true", help="start afresh a dataset made with other settings")
    p.add_argument("--jobs", type=int, default=1, help="worker processes for tracking and sync of several sessions")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run every take as a task on the Dask cluster whose scheduler is at ADDRESS (e.g. "
                            "tcp://head:8786; needs the cluster extra, sessions and OUT on a file system every "
                            "worker mounts at the same path); this process writes the dataset")
    where.add_argument("--local-workers", type=_workers, metavar="N",
                       help="the same on a Dask LocalCluster of N worker processes on this machine")
    p.add_argument("--skip", action="append", metavar="SESSION/TAKE",
                   help="leave this take out (repeatable; or `exclude: reason` on the take in session.yaml)")
    p.add_argument("--work", help="per-take results in WORK/<session>/<take>/ instead of SESSION/processed/ "
                                  "(default for a read-only session: OUT/.work/<session>/)")
    p.add_argument("--verify", action="store_true",
                   help="re-hash every byte of the clips a rerun keeps (default: their sizes are checked) and "
                        "package again any take whose clips differ")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for another run writing OUT to end (default: refuse at once, exit 75)")
    p.add_argument("--alias", choices=("link", "copy"),
                   help="OUT/real_shot, the name the authors' loader opens: a relative link to real-shot/ (default "
                        "for a new dataset), or a copy of the clips where the filesystem has no links (default: "
                        "what the dataset has)")
    p.add_argument("--no-report", action="store_true", help="skip the quick-look pages")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_process)
