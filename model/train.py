"""Training PAC-Net and its ablations on packaged clips: the paper's recipe, resumable, one or many GPUs.

``train(config, dataset, out)`` is the library call (``rig train`` and ``python -m model.train`` wrap it).
Recipe (supplement Sec. 2.2): AdamW (lr 3e-4, weight decay 2e-3), cosine annealing over 70 epochs stepped
once per epoch, batch 32, a random window of T' = 128 frames of each clip per step, and the loss
``MSE(x) + 500 MSE(v)`` on the tracking stage only (v: frame-to-frame differences of positions).

Run folder (written by rank 0 only)::

    RUN/config.yaml                 the final configuration
    RUN/metrics.csv                 one row per epoch: epoch, step, train loss, val metrics, lr, seconds
    RUN/metrics.png                 the curves
    RUN/last.pt                     the newest checkpoint (resume point)
    RUN/best.pt                     the lowest validation rms_x so far (training loss when there is no val split)
    RUN/checkpoints/epoch_NNNN.pt   after epoch NNNN (1-based)

Several processes: ``torchrun --nproc_per_node N -m model.train --dataset D --out RUN ...`` (also across
nodes). With WORLD_SIZE > 1 the model is wrapped in DistributedDataParallel (nccl on CUDA, gloo on CPU), a
DistributedSampler shards each epoch's shuffled clips (its epoch set every epoch), ``optim.batch_size`` is
the global batch (each rank takes batch_size / world), and validation clips are sharded by rank with the
per-clip metrics gathered before averaging, so the numbers equal a one-process run's.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import math
import os
import random
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader, DistributedSampler, Sampler

from model.checkpoint import place_copy, read_checkpoint, rng_state, save_checkpoint, set_rng_state, unwrap
from model.config import TrainConfig, config_differences, load_config, read_config_file, write_config
from model.data import ClipWindows, load_route, splits
from model.errors import ModelInputError

log = logging.getLogger(__name__)

# Settings that may change when a run is resumed (they do not change what is computed).
RESUMABLE_CHANGES = frozenset({"data.workers", "run.device", "run.val_batch_size", "run.keep_checkpoints"})
CSV_NAME, CONFIG_NAME, LAST, BEST = "metrics.csv", "config.yaml", "last.pt", "best.pt"


@dataclass(frozen=True)
class TrainResult:
    """What a run ended with: completed epochs, optimizer steps, the best checkpoint and the last metrics."""

    out: Path
    epochs: int
    step: int
    best: dict[str, Any]
    metrics: dict[str, float]
    history: list[dict[str, float]] = field(default_factory=list)

    @property
    def last_checkpoint(self) -> Path:
        return self.out / LAST

    @property
    def best_checkpoint(self) -> Path:
        return self.out / BEST


@dataclass(frozen=True)
class _Dist:
    world: int
    rank: int
    local_rank: int

    @property
    def main(self) -> bool:
        return self.rank == 0


class _EpochKeys(Sampler):
    """Wraps a DistributedSampler: yields (epoch, index) so that persistent workers see the epoch."""

    def __init__(self, sampler: DistributedSampler) -> None:
        self.sampler = sampler

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = int(self.sampler.epoch)
        return ((epoch, int(i)) for i in self.sampler)

    def __len__(self) -> int:
        return len(self.sampler)


def tracking_loss(pred: Tensor, true: Tensor, alpha_v: float) -> tuple[Tensor, Tensor, Tensor]:
    """(B, T, 2) predicted, (B, T, 2) true positions of the tracking stage -> (loss, loss_x, loss_v).

    ``loss = MSE(x) + alpha_v * MSE(v)`` with v the frame-to-frame differences (paper Sec. 4.1).
    """
    if pred.shape != true.shape:
        raise RuntimeError(f"model returned {tuple(pred.shape)} positions for {tuple(true.shape)} true ones")
    loss_x = nn.functional.mse_loss(pred, true)
    loss_v = nn.functional.mse_loss(pred[:, 1:] - pred[:, :-1], true[:, 1:] - true[:, :-1]) if pred.shape[1] > 1 \
        else pred.new_zeros(())
    return loss_x + alpha_v * loss_v, loss_x, loss_v


def model_warmup(model: nn.Module) -> int:
    """Leading frames a model does not predict (``model.warmup``, else its config's, else 0)."""
    inner = unwrap(model)
    w = getattr(inner, "warmup", None)
    if w is None:
        w = getattr(getattr(inner, "config", None), "warmup", 0)
    return int(w or 0)


def predict(model: nn.Module, frames: Tensor, route: Tensor | None = None) -> Tensor:
    """(B, T, 3, H, W) frames, (B, T, 2) route (for models with ``needs_start``) -> (B, T - warmup, 2)."""
    if getattr(unwrap(model), "needs_start", False):
        if route is None:
            raise ValueError("this model needs the true start position (route)")
        return model(frames, route[:, model_warmup(model)])
    return model(frames)


def _dist_env() -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return _Dist(world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")))


def _device(config: TrainConfig, d: _Dist) -> torch.device:
    name = config.run.device
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ModelInputError(f"run.device: {config.run.device!r} but this torch has no CUDA device")
        index = d.local_rank if name == "cuda" else int(name[5:])
        torch.cuda.set_device(index)
        return torch.device("cuda", index)
    return torch.device("cpu")


def _build(config: TrainConfig) -> nn.Module:
    from model import build_model

    try:
        return build_model(config.model.name, **config.model.options)
    except (ValueError, TypeError) as exc:
        raise ModelInputError(f"model: {config.model.name!r} with options {config.model.options}: {exc}") from None


def _load_backbones(net: nn.Module, path: Path) -> int:
    """ImageNet weights (torchvision ResNet state dict file) into every encoder of ``net`` -> how many."""
    from model.registry import load_pretrained_backbones

    if not Path(path).is_file():
        raise ModelInputError(f"{path}: backbone weights file not found (model.backbone_weights)")
    try:
        count = load_pretrained_backbones(net, Path(path))
    except ValueError as exc:
        raise ModelInputError(str(exc)) from None
    if not count:
        raise ModelInputError(f"model.backbone_weights: model {type(net).__name__} has no ResNet encoder")
    return count


def _seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _csv_columns() -> list[str]:
    from model.metrics import METRIC_KEYS

    return ["epoch", "step", "train_loss", "train_loss_x", "train_loss_v",
            *[f"val_{k}" for k in METRIC_KEYS], "val_clips", "lr", "seconds"]


def _read_history(path: Path, upto_epoch: int) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with path.open(newline="", encoding="utf-8") as f:
        rows = [{k: (float(v) if v not in ("", None) else math.nan) for k, v in r.items()} for r in csv.DictReader(f)]
    return [r for r in rows if r.get("epoch", math.inf) <= upto_epoch]


def _write_history(path: Path, rows: Sequence[Mapping[str, float]]) -> None:
    cols = _csv_columns()
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c, math.nan)
            cells.append("" if not math.isfinite(v) else (str(int(v)) if c in ("epoch", "step", "val_clips")
                                                          else f"{v:.6g}"))
        w.writerow(cells)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    tmp.replace(path)


def _plot_history(path: Path, rows: Sequence[Mapping[str, float]]) -> None:
    if not rows:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].plot(epochs, [r["train_loss"] for r in rows], marker=".", label="train loss")
    axes[0].set_yscale("log")
    axes[0].set_xlabel("epoch")
    axes[0].set_title("training loss (MSE x + alpha_v MSE v)")
    val = [(r["epoch"], r.get("val_rms_x", math.nan)) for r in rows if math.isfinite(r.get("val_rms_x", math.nan))]
    if val:
        axes[1].plot(*zip(*val, strict=True), marker=".", color="C1")
    axes[1].set_xlabel("epoch")
    axes[1].set_title("validation RMS_x (m, mean per clip)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".partial.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


@torch.no_grad()
def validate(model: nn.Module, dataset: ClipWindows, device: torch.device, batch_size: int, d: _Dist,
             amp: bool = False) -> dict[str, float]:
    """Per-clip metrics of the tracking stage over ``dataset`` (sharded by rank, gathered) -> their means."""
    from model.metrics import aggregate, clip_metrics

    net = unwrap(model)
    was_training = net.training
    net.eval()
    warmup = model_warmup(net)
    mine = list(range(d.rank, len(dataset), d.world))
    results: list[tuple[int, dict[str, float]]] = []
    for a in range(0, len(mine), batch_size):
        idx = mine[a:a + batch_size]
        items = [dataset[i] for i in idx]
        frames = torch.stack([f for f, _ in items]).to(device)
        route = torch.stack([r for _, r in items]).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp and device.type == "cuda"):
            pred = predict(net, frames, route)
        pred_np = pred.float().cpu().numpy()
        true_np = route[:, warmup:].cpu().numpy()
        for k, i in enumerate(idx):
            results.append((i, clip_metrics(pred_np[k], true_np[k], dataset.map_sizes[i])))
    if d.world > 1:
        gathered: list[Any] = [None] * d.world
        dist.all_gather_object(gathered, results)
        results = [r for part in gathered for r in part]
    net.train(was_training)
    by_clip = dict(results)  # one entry per clip, whatever the sharding
    out = aggregate([by_clip[i] for i in sorted(by_clip)])
    return out


def _resolve_resume(config: TrainConfig, out: Path) -> dict[str, Any]:
    ckpt = read_checkpoint(out / LAST)
    saved = read_config_file(out / CONFIG_NAME) if (out / CONFIG_NAME).is_file() else None
    if saved is not None:
        changed = [k for k in config_differences(saved, config) if k not in RESUMABLE_CHANGES]
        if changed:
            raise ModelInputError(f"{out / CONFIG_NAME}: the run was started with other settings ({', '.join(changed)}"
                                  f"); resume with the same settings or train into a new folder")
    return ckpt


def train(config: TrainConfig, dataset: Path, out: Path, *, resume: bool = False, progress: bool = True,
          until_epoch: int | None = None) -> TrainResult:
    """Train ``config.model`` on the clips of ``dataset`` into the run folder ``out`` -> :class:`TrainResult`.

    ``resume=True`` continues the run in ``out`` from RUN/last.pt at the next epoch (model, optimizer,
    scheduler, epoch, step, best and generator states restored). ``until_epoch`` stops after that many
    completed epochs of the ``optim.epochs`` schedule (a job with a time limit; resume later). Under torchrun
    (WORLD_SIZE > 1) every rank calls this; only rank 0 writes.
    """
    dataset, out = Path(dataset), Path(out)
    d = _dist_env()
    own_group = False
    if d.world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and config.run.device != "cpu" else "gloo"
        dist.init_process_group(backend)
        own_group = True
    try:
        return _train(config, dataset, out, resume, progress, d, until_epoch)
    finally:
        if own_group:
            dist.destroy_process_group()


def _train(config: TrainConfig, dataset: Path, out: Path, resume: bool, progress: bool, d: _Dist,
           until_epoch: int | None) -> TrainResult:
    from tqdm import tqdm

    if not dataset.is_dir():
        raise ModelInputError(f"{dataset}: dataset folder not found")
    if resume and not (out / LAST).is_file():
        raise ModelInputError(f"{out}: nothing to resume (no {LAST})")
    if not resume and (out / LAST).is_file():
        raise ModelInputError(f"{out}: holds a run already ({LAST}); pass --resume to continue it or choose a new "
                              "folder")
    device = _device(config, d)
    dc, oc, rc = config.data, config.optim, config.run
    _seed_all(rc.seed)
    split_file = Path(dc.split_file) if dc.split_file else None
    split = splits(dataset, split_file, dc.subset)
    if not split["train"]:
        raise ModelInputError(f"{dataset}: the train split has no clips")
    net = _build(config)
    warmup = model_warmup(net)
    if dc.window < warmup + 2:
        raise ModelInputError(f"data.window: {dc.window} frames leave fewer than 2 to track after the model's "
                              f"{warmup} warm-up frames")
    train_ds = ClipWindows(dataset, clip_ids=split["train"], window=dc.window, image_size=dc.image_size,
                           seed=rc.seed, random=True, subset=dc.subset, video_file=dc.video_file,
                           windows_per_clip=dc.windows_per_clip)
    val_ds: ClipWindows | None = None
    if split["val"]:
        val_window = dc.val_window or min(load_route(dataset / dc.subset / c)[0].shape[0] for c in split["val"])
        if val_window < warmup + 2:
            raise ModelInputError(f"data.val_window: {val_window} frames leave fewer than 2 to track after "
                                  f"{warmup} warm-up frames")
        val_ds = ClipWindows(dataset, clip_ids=split["val"], window=val_window, image_size=dc.image_size,
                             seed=rc.seed, random=False, subset=dc.subset, video_file=dc.video_file)
    else:
        log.warning("%s has no validation clips: best.pt follows the training loss", dataset)
    best_metric = "val_rms_x" if val_ds is not None else "train_loss"

    ckpt: dict[str, Any] | None = _resolve_resume(config, out) if resume else None
    if ckpt is not None and ckpt.get("dataset", {}).get("splits", split) != split:
        raise ModelInputError(f"{dataset}: its train/val/test clips differ from those the run in {out} was "
                              "trained on (checkpoint 'dataset.splits'); resume on the same dataset")
    if ckpt is None and config.model.backbone_weights:
        n = _load_backbones(net, Path(config.model.backbone_weights))
        log.info("loaded %s into %d ResNet encoders", config.model.backbone_weights, n)
    net.to(device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=oc.lr, weight_decay=oc.weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=oc.epochs, eta_min=oc.min_lr)
    start_epoch, step = 0, 0
    best: dict[str, Any] = {"metric": best_metric, "value": math.inf, "epoch": 0}
    last_metrics: dict[str, float] = {}
    if ckpt is not None:
        net.load_state_dict(ckpt["state_dict"], strict=True)
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch, step = int(ckpt["epoch"]), int(ckpt["step"])
        best = dict(ckpt.get("best") or best)
        last_metrics = dict(ckpt.get("metrics") or {})
        if start_epoch >= oc.epochs:
            log.warning("%s: all %d epochs are done already", out, oc.epochs)
    model: nn.Module = net
    if d.world > 1:
        model = nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)

    per_rank = max(1, oc.batch_size // d.world)
    if oc.batch_size % d.world:
        log.warning("optim.batch_size %d is not a multiple of %d processes: %d clips per process",
                    oc.batch_size, d.world, per_rank)
    sampler: DistributedSampler = DistributedSampler(train_ds, num_replicas=d.world, rank=d.rank, shuffle=True,
                                                     seed=rc.seed)
    loader = DataLoader(train_ds, batch_size=per_rank, sampler=_EpochKeys(sampler), num_workers=dc.workers,
                        persistent_workers=dc.workers > 0, pin_memory=device.type == "cuda", drop_last=False)
    amp = rc.amp and device.type == "cuda"
    dataset_info = {"path": str(dataset.resolve()), "subset": dc.subset, "splits": split}
    history = _read_history(out / CSV_NAME, start_epoch) if ckpt is not None else []
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "checkpoints").mkdir(exist_ok=True)
        write_config(config, out / CONFIG_NAME)
    if ckpt is not None:
        set_rng_state(ckpt["rng"])

    stop = oc.epochs if until_epoch is None else min(oc.epochs, int(until_epoch))
    for epoch in range(start_epoch, stop):
        t0 = time.perf_counter()
        sampler.set_epoch(epoch)
        train_ds.set_epoch(epoch)
        model.train()
        lr = float(optimizer.param_groups[0]["lr"])
        sums = torch.zeros(4, dtype=torch.float64)  # loss, loss_x, loss_v (each times batch), samples
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{oc.epochs}", unit="batch", leave=False,
                   disable=not (progress and d.main), dynamic_ncols=True)
        for frames, route in bar:
            frames = frames.to(device, non_blocking=True)
            route = route.to(device, non_blocking=True)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                pred = predict(model, frames, route)
            loss, loss_x, loss_v = tracking_loss(pred.float(), route[:, warmup:], oc.alpha_v)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if oc.grad_clip is not None:
                nn.utils.clip_grad_norm_(model.parameters(), oc.grad_clip)
            optimizer.step()
            step += 1
            b = frames.shape[0]
            values = torch.stack([loss, loss_x, loss_v]).detach().double().cpu()  # one device sync per step
            sums += torch.cat([values * b, torch.tensor([b], dtype=torch.float64)])
            bar.set_postfix(loss=f"{values[0].item():.4g}")
        bar.close()
        if d.world > 1:
            reduced = sums.to(device)  # nccl reduces CUDA tensors only
            dist.all_reduce(reduced)
            sums = reduced.cpu()
        scheduler.step()
        samples = max(float(sums[3].item()), 1.0)
        row: dict[str, float] = {"epoch": epoch + 1, "step": step, "train_loss": sums[0].item() / samples,
                                 "train_loss_x": sums[1].item() / samples, "train_loss_v": sums[2].item() / samples,
                                 "lr": lr}
        last_epoch = epoch + 1 == oc.epochs
        if val_ds is not None and ((epoch + 1) % rc.val_every == 0 or last_epoch):
            if d.world > 1:  # every rank validates (and rank 0 saves) rank 0's BatchNorm statistics
                for buf in net.buffers():
                    dist.broadcast(buf, 0)
            val = validate(model, val_ds, device, rc.val_batch_size, d, amp)
            row.update({f"val_{k}" if k != "clips" else "val_clips": v for k, v in val.items()})
        row["seconds"] = time.perf_counter() - t0
        history.append(row)
        last_metrics = dict(row)
        value = row.get(best_metric, math.nan)
        improved = math.isfinite(value) and value < best["value"]
        if improved:
            best = {"metric": best_metric, "value": float(value), "epoch": epoch + 1}
        line = "epoch {}/{}: train loss {:.4g}{}, {:.0f} s".format(
            epoch + 1, oc.epochs, row["train_loss"], f", val rms_x {row['val_rms_x']:.4g}" if "val_rms_x" in row
            else "", row["seconds"])
        if progress and d.main:
            tqdm.write(line)  # one line per epoch stays on the terminal; the bar of the epoch goes
        log.info("%s", line)
        if d.main:
            _write_history(out / CSV_NAME, history)
            state: dict[str, Any] = {
                "model": net, "optimizer": optimizer, "scheduler": scheduler, "epoch": epoch + 1, "step": step,
                "config": config.to_dict(), "metrics": last_metrics, "best": best, "dataset": dataset_info,
                "rng": rng_state()}
            # One file written per epoch, the others linked to it; last.pt, the resume point, moves last.
            written = out / "checkpoints" / f"epoch_{epoch + 1:04d}.pt"
            if (epoch + 1) % rc.checkpoint_every == 0 or last_epoch:
                save_checkpoint(written, **state)
            else:
                written = save_checkpoint(out / f"{LAST}.next", **state)
            if improved:
                place_copy(written, out / BEST)
            if written.parent == out:
                written.replace(out / LAST)
            else:
                place_copy(written, out / LAST)
                _prune(out / "checkpoints", rc.keep_checkpoints)
        if d.world > 1:
            dist.barrier()
    if d.main:
        _plot_history(out / "metrics.png", history)
    return TrainResult(out, max(start_epoch, stop), step, best, last_metrics, history)


def _prune(folder: Path, keep: int | None) -> None:
    if keep is None:
        return
    files = sorted(folder.glob("epoch_*.pt"))
    for f in files[:-keep]:
        f.unlink()


# ---------------------------------------------------------------- command line (rig train, python -m model.train)

def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The options ``rig train`` and ``python -m model.train`` share (all default to "not given")."""
    p.add_argument("--out", required=True, help="run folder (config.yaml, metrics.csv, last.pt, best.pt, checkpoints/)")
    p.add_argument("--config", help="YAML file of training settings (sections data, model, optim, run)")
    p.add_argument("--model", help="pacnet, cnet, pnet or cnn (default: pacnet)")
    p.add_argument("--epochs", type=int, help="epochs (default 70)")
    p.add_argument("--batch-size", type=int, help="clips per optimizer step over all processes (default 32)")
    p.add_argument("--lr", type=float, help="peak learning rate of the cosine schedule (default 3e-4)")
    p.add_argument("--window", type=int, help="T': frames per training window, warm-up included (default 128)")
    p.add_argument("--image-size", type=int, help="resize frames to S x S pixels (default: as stored, 128)")
    p.add_argument("--warmup", type=int, help="warm-up frames W (model option; PAC-Net default 32)")
    p.add_argument("--workers", type=int, help="data loader worker processes (default 4)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--device", help="auto, cpu, cuda or cuda:N (default auto)")
    p.add_argument("--backbone-weights", help="torchvision ImageNet ResNet state dict for every encoder")
    p.add_argument("--split-file", help="JSON/YAML {train: [...], val: [...], test: [...]} of clip ids or ranges")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="any setting by its dotted key, e.g. --set optim.lr=1e-3 --set model.options.warmup=8 "
                        "(over --config, under the options above)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out at its next epoch")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Defaults < --config file (or, when resuming without one, RUN/config.yaml) < --set < the options given."""
    given = {"model.name": args.model, "optim.epochs": args.epochs, "optim.batch_size": args.batch_size,
             "optim.lr": args.lr, "data.window": args.window, "data.image_size": args.image_size,
             "model.options.warmup": args.warmup, "data.workers": args.workers, "run.seed": args.seed,
             "run.device": args.device, "model.backbone_weights": args.backbone_weights,
             "data.split_file": args.split_file}
    overrides = {k: v for k, v in given.items() if v is not None}
    path = Path(args.config) if args.config else None
    if path is None and args.resume and (Path(args.out) / CONFIG_NAME).is_file():
        path = Path(args.out) / CONFIG_NAME
    return load_config(path, overrides, assignments=args.set or [])


def summary(result: TrainResult) -> str:
    """A few lines for the terminal: epochs, steps, best and last metrics, where the checkpoints are."""
    lines = [f"{result.epochs} epochs, {result.step} steps; run in {result.out}"]
    if result.best.get("epoch"):
        lines.append(f"best {result.best['metric']} = {result.best['value']:.5g} after epoch {result.best['epoch']}"
                     f" ({result.best_checkpoint})")
    m = result.metrics
    if m:
        lines.append("last epoch: train loss {:.5g}{}".format(
            m.get("train_loss", math.nan), f", val rms_x {m['val_rms_x']:.5g}" if "val_rms_x" in m else ""))
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m model.train --dataset D --out RUN ...`` (the torchrun entry point) -> exit code."""
    parser = argparse.ArgumentParser(prog="python -m model.train", description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", required=True, help="dataset folder (manifest.json, real-shot/NNNN/)")
    add_train_arguments(parser)
    args = parser.parse_args(argv)
    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                        format=f"%(levelname)s rank{rank} %(name)s: %(message)s")
    try:
        config = config_from_args(args)
        result = train(config, Path(args.dataset), Path(args.out), resume=args.resume, progress=not args.quiet)
    except ModelInputError as exc:
        print(f"model.train: error: {exc}", file=sys.stderr)
        return 2
    if rank == 0:
        print(summary(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
