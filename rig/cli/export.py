"""``rig export DATASET --for authors-code OUT``: the dataset's clips as the authors' code trains on them correctly."""

from __future__ import annotations

import argparse
from pathlib import Path


def _splits(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in ("train", "val", "test")]
    if not names or bad:
        raise argparse.ArgumentTypeError(f"expected splits among train,val,test separated by commas, got {text!r}")
    return names


def cmd_export(args: argparse.Namespace) -> int:
    from rig.package.export import export_for_authors

    summary = export_for_authors(Path(args.dataset), Path(args.out), dtype=args.dtype, splits=args.splits,
                                 wait_s=args.wait)
    print(summary.format())
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="write a copy of a dataset for another trainer (--for authors-code: AgainstEntropy/NLOS-Track)",
        description="--for authors-code: OUT/real_shot/NNNN/ with video_128.npy as int16 (or float32) and route.mat "
                    "linked to the dataset's (hard links; copies across filesystems), OUT/real-shot a link to it, "
                    "and OUT/export.json. The authors' PAC-Net and P-Net subtract frames in the stored dtype, so "
                    "our uint8 clips give wrapped differences; signed ones do not. DATASET is not changed; OUT must "
                    "be new or empty and outside DATASET.")
    p.add_argument("dataset", help="dataset folder written by rig process")
    p.add_argument("--for", dest="target", required=True, choices=("authors-code",),
                   help="the code that will read OUT (authors-code: the official PAC-Net code)")
    p.add_argument("out", help="new (or empty) folder to write, outside DATASET")
    p.add_argument("--dtype", default="int16", choices=("int16", "float32"),
                   help="video dtype (default int16: exact differences, half the size of float32)")
    p.add_argument("--splits", type=_splits, metavar="SPLITS",
                   help="only clips of these of our splits, e.g. train,val (their trainer draws its own 80/20 "
                        "split from every clip it finds; default: all)")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="wait up to SECONDS for a rig process run writing DATASET to end (default: refuse at once)")
    p.set_defaults(func=cmd_export)
