"""``rig verify DATASET``: every clip file against the manifest's checksums; extras, missing clips, the last run."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_verify(args: argparse.Namespace) -> int:
    from rig.package.dataset import load_manifest, verify

    dataset = Path(args.dataset)
    problems = verify(dataset, wait_s=args.wait)
    manifest = load_manifest(dataset) or {"clips": []}
    for p in problems:
        print(p)
    n = len(manifest["clips"])
    print(f"{dataset}: {n} clip(s), " + (f"{len(problems)} problem(s)" if problems else "every file verifies"))
    return 1 if problems else 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="check a dataset's clip files against its manifest's SHA-256 checksums",
                       description="Every clip file against the manifest's SHA-256 (every byte); clip folders or "
                                   "files in real-shot/ the manifest does not list; a real_shot that is not "
                                   "an alias of real-shot/ (a link, or a copy equal to the manifest); other "
                                   "entries in DATASET; missing clips; an empty "
                                   "dataset; the last rig process run unfinished (killed, interrupted) or partial "
                                   "(takes failed). Exit 1 on any of these; 75 while a rig process run writes it.")
    p.add_argument("dataset", help="dataset folder written by rig process")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a rig process run writing DATASET to end (default: refuse at once)")
    p.set_defaults(func=cmd_verify)
