"""``rig evaluate RUN/CHECKPOINT DATASET``: the paper's metrics (Table 2) and trajectory plots (Fig. 6) of a split."""

from __future__ import annotations

import argparse
from pathlib import Path


def default_out(checkpoint: Path, split: str) -> Path:
    """Where results go without --out: RUN/eval-<split>/ (a RUN folder) or beside the checkpoint file."""
    checkpoint = Path(checkpoint)
    base = checkpoint if checkpoint.is_dir() else checkpoint.parent
    stem = "" if checkpoint.is_dir() else f"-{checkpoint.stem}"
    return base / f"eval{stem}-{split}"


def cmd_evaluate(args: argparse.Namespace) -> int:
    from model.evaluate import evaluate, write_outputs

    result = evaluate(Path(args.checkpoint), Path(args.dataset), split=args.split, batch_size=args.batch_size,
                      device=args.device, split_file=Path(args.split_file) if args.split_file else None,
                      progress=not args.quiet, wait_s=args.wait)
    out = Path(args.out) if args.out else default_out(Path(args.checkpoint), result.split)
    paths = write_outputs(result, out)
    for note in result.notes:
        print(f"note: {note}")
    print(result.table())
    plots = [str(p) for k, p in paths.items() if k.startswith("plot_")]
    print(f"wrote {paths['csv']}, {paths['json']}, {paths['table']} and {len(plots)} plot(s) in {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "evaluate", help="score a checkpoint on a dataset split: Table 2 metrics (CSV/JSON) and trajectory plots",
        description="Runs every clip of the split whole through the model (offline form), scores the tracking "
                    "stage only (RMS_x, RMS_v, Area, DTW, PCM per clip in metres, then the mean over clips) and "
                    "writes OUT/metrics.csv, OUT/metrics.json, OUT/table.txt, OUT/predictions.npz and "
                    "OUT/trajectories_NN.png.")
    p.add_argument("checkpoint", help="checkpoint file, or a run folder of `rig train` (meaning RUN/best.pt)")
    p.add_argument("dataset", help="dataset folder (manifest.json and real-shot/NNNN/ clips)")
    p.add_argument("--split", default="test", choices=("train", "val", "test"),
                   help="which split to score (default test; an empty split is refused, with the split sizes)")
    p.add_argument("--split-file", help="JSON/YAML {train: [...], val: [...], test: [...]} instead of the manifest's")
    p.add_argument("--out", help="output folder (default: RUN/eval-SPLIT, or beside the checkpoint file)")
    p.add_argument("--batch-size", type=int, default=1, help="clips per forward pass (speed only; default 1)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="when a `rig process` is writing the dataset, wait up to SECONDS for it to end (default: "
                        "refuse at once)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_evaluate)
