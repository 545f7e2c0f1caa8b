"""``rig train DATASET --out RUN``: train PAC-Net (or an ablation) on packaged clips, one process.

For several GPUs or nodes run the same options through ``torchrun -m model.train --dataset DATASET``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def cmd_train(args: argparse.Namespace) -> int:
    from model.errors import TrainingInterrupted
    from model.train import config_from_args, summary, train

    config = config_from_args(args)
    try:
        result = train(config, Path(args.dataset), Path(args.out), resume=args.resume, progress=not args.quiet,
                       wait_s=args.wait)
    except TrainingInterrupted as exc:  # Ctrl-C or SIGTERM: saved where it was; exit 130 or 143
        print(f"rig train: {exc}", file=sys.stderr)
        return exc.exit_code
    print(summary(result))
    return 0


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The options of model.train.add_train_arguments, repeated here so that `rig` starts without torch
    (importing the model package imports torch); a test keeps the two lists equal."""
    p.add_argument("--out", required=True, help="run folder (config.yaml, metrics.csv, last.pt, best.pt, checkpoints/)")
    p.add_argument("--config", help="YAML file of training settings (sections data, model, optim, run)")
    p.add_argument("--model", help="pacnet, cnet, pnet or cnn (default: pacnet)")
    p.add_argument("--epochs", type=int, help="epochs (default 70)")
    p.add_argument("--batch-size", type=int, help="clips per optimizer step (default 32)")
    p.add_argument("--lr", type=float, help="peak learning rate of the cosine schedule (default 3e-4)")
    p.add_argument("--window", type=int, help="T': frames per training window, warm-up included (default 128)")
    p.add_argument("--image-size", type=int, help="resize frames to S x S pixels (default: as stored, 128)")
    p.add_argument("--warmup", type=int, help="warm-up frames W (model option; PAC-Net default 32)")
    p.add_argument("--workers", type=int, help="data loader worker processes (default min(4, CPUs - 1))")
    p.add_argument("--keep-checkpoints", metavar="N|all",
                   help="keep the newest N epoch checkpoints besides best.pt and last.pt (default 3; all: keep all)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--device", help="auto, cpu, cuda or cuda:N (default auto)")
    p.add_argument("--backbone-weights", help="torchvision ImageNet ResNet state dict for every encoder")
    p.add_argument("--split-file", help="JSON/YAML {train: [...], val: [...], test: [...]} of clip ids or ranges")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any setting by its dotted key, e.g. --set optim.lr=1e-3 --set model.options.warmup=8 "
                        "(over --config, under the options above)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out at its next epoch (with --epochs N beyond the run's: extend it, "
                        "a new cosine from the current learning rate over the added epochs)")
    p.add_argument("--wait", type=float, default=0.0, metavar="SECONDS",
                   help="when a `rig process` is writing the dataset, wait up to SECONDS for it to end (default: "
                        "refuse at once)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train PAC-Net on a dataset (the paper's recipe; last 3 checkpoints + best, last; --resume)",
        description="Trains on the train split of DATASET (manifest.json splits, per take), validates on its "
                    "val split every epoch (RMS_x, mean per clip) and writes RUN/config.yaml, RUN/metrics.csv, "
                    "RUN/last.pt, RUN/best.pt and RUN/checkpoints/epoch_NNNN.pt (the newest 3). Ctrl-C or SIGTERM: "
                    "saves RUN/interrupted.pt and metrics.png, exits 130 or 143. Settings: defaults < --config "
                    "FILE < --set KEY=VALUE < the options given. Several GPUs: torchrun --nproc_per_node N "
                    "-m model.train --dataset DATASET --out RUN ...")
    p.add_argument("dataset", help="dataset folder written by `rig process` (or the public NLOS-Track layout)")
    add_train_arguments(p)
    p.set_defaults(func=cmd_train)
