"""``rig verify DATASET``: every clip file against the manifest's checksums, and the clips' shapes."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_verify(args: argparse.Namespace) -> int:
    from rig.package.dataset import load_manifest, verify

    dataset = Path(args.dataset)
    problems = verify(dataset)
    manifest = load_manifest(dataset) or {"clips": []}
    for p in problems:
        print(p)
    n = len(manifest["clips"])
    print(f"{dataset}: {n} clip(s), " + (f"{len(problems)} problem(s)" if problems else "every file verifies"))
    return 1 if problems else 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="check a dataset's clip files against its manifest's SHA-256 checksums")
    p.add_argument("dataset", help="dataset folder written by rig process")
    p.set_defaults(func=cmd_verify)
