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
    RUN/checkpoints/epoch_NNNN.pt   after epoch NNNN (1-based); the newest 3 are kept (run.keep_checkpoints)
    RUN/interrupted.pt              where Ctrl-C or SIGTERM stopped it, mid-epoch (last.pt stays the resume point)

Safe defaults: ``data.workers`` min(4, CPUs - 1); an empty val or test split is a warning naming the split
sizes; ``--resume --epochs N`` (more than the run's) extends a run, finished or not, with a new cosine from the
current learning rate (``optim.lr`` given anew on that command, or the run's ``optim.lr`` where the schedule has
reached ``min_lr``) over the added epochs, which does not equal a run planned that long from the start. Ctrl-C
(SIGINT) or SIGTERM (a cluster's pre-emption) ends the step under way, saves RUN/interrupted.pt, writes
metrics.csv and metrics.png and raises :class:`TrainingInterrupted` (exit 130 or 143); a second Ctrl-C stops
at once.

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
import signal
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
from model.config import (
    TrainConfig,
    config_differences,
    default_workers,
    load_config,
    read_config_file,
    write_config,
)
from model.data import ClipWindows, clips_folder, load_route, splits
from model.errors import ModelInputError, TrainingInterrupted

log = logging.getLogger(__name__)

# Settings that may change when a run is resumed (they do not change what is computed).
RESUMABLE_CHANGES = frozenset({"data.workers", "run.device", "run.val_batch_size", "run.keep_checkpoints"})
CSV_NAME, CONFIG_NAME, LAST, BEST = "metrics.csv", "config.yaml", "last.pt", "best.pt"
INTERRUPTED = "interrupted.pt"
LOSS_UNITS = "route units²"  # positions are fractions of the room (x / W, y / D): the loss is an MSE of those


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


def _build(config: TrainConfig, ckpt: Mapping[str, Any] | None = None) -> nn.Module:
    """-> the config's model; when resuming, the checkpoint's (its saved options win, and an option it lacks
    means the behaviour it was trained with: :func:`model.registry.saved_options`)."""
    from model import build_model
    from model.registry import saved_options

    name, options = config.model.name, dict(config.model.options)
    if ckpt is not None and isinstance(ckpt.get("model"), Mapping) and ckpt["model"].get("name") == name:
        options = saved_options(name, {**options, **dict(ckpt["model"].get("options") or {})})
    try:
        return build_model(name, **options)
    except (ValueError, TypeError) as exc:
        raise ModelInputError(f"model: {name!r} with options {options}: {exc}") from None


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
    """metrics.png: training loss and validation RMS_x per epoch (empty axes before the first epoch ends)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    epochs = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    axes[0].plot(epochs, [r["train_loss"] for r in rows], marker=".", label="train loss")
    if rows:
        axes[0].set_yscale("log")
    axes[0].set_xlabel("epoch")
    axes[0].set_title(f"training loss (MSE x + alpha_v MSE v, {LOSS_UNITS})")
    if not rows:
        axes[0].text(0.5, 0.5, "no epoch completed", ha="center", va="center", transform=axes[0].transAxes)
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


def train(config: TrainConfig, dataset: Path, out: Path, *, resume: bool = False, progress: bool = True,
          until_epoch: int | None = None, wait_s: float = 0.0) -> TrainResult:
    """Train ``config.model`` on the clips of ``dataset`` into the run folder ``out`` -> :class:`TrainResult`.

    ``resume=True`` continues the run in ``out`` from RUN/last.pt at the next epoch (model, optimizer,
    scheduler, epoch, step, best and generator states restored). ``until_epoch`` stops after that many
    completed epochs of the ``optim.epochs`` schedule (a job with a time limit; resume later). ``wait_s``: how
    long to wait for a ``rig process`` writing ``dataset`` to end before refusing (it is opened under its lock).
    Under torchrun (WORLD_SIZE > 1) every rank calls this; only rank 0 writes.
    """
    dataset, out = Path(dataset), Path(out)
    d = _dist_env()
    own_group = False
    if d.world > 1 and not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() and config.run.device != "cpu" else "gloo"
        dist.init_process_group(backend)
        own_group = True
    try:
        return _train(config, dataset, out, resume, progress, d, until_epoch, wait_s)
    finally:
        if own_group:
            dist.destroy_process_group()


def _train(config: TrainConfig, dataset: Path, out: Path, resume: bool, progress: bool, d: _Dist,
           until_epoch: int | None, wait_s: float = 0.0) -> TrainResult:
    """The run: set up (or resume), then per epoch train, validate when due, record and save."""
    with _Signals() as signals:
        run, done = _setup(config, dataset, out, resume, d, wait_s)
        stop = config.optim.epochs if until_epoch is None else min(config.optim.epochs, int(until_epoch))
        try:
            for epoch in range(done.epoch, stop):
                signals.check(d, epoch, 0)
                row = _run_epoch(run, done, epoch, progress, signals)
                improved = _record(run, done, row)
                _report(run, row, progress)
                if d.main:
                    _save(run, done, improved)
                if d.world > 1:
                    dist.barrier()
        except _Stop as where:
            raise _interrupted(run, done, where) from None
        finally:
            _stop_workers(run.loader)
    if d.main:
        _plot_history(out / "metrics.png", done.history)
    return TrainResult(out, done.epoch, done.step, done.best, done.metrics, done.history)


class _Stop(Exception):  # noqa: N818  (control flow, never seen by a caller)
    """Raised inside the loop once every rank has seen SIGINT or SIGTERM: the signal, the epoch and its steps."""

    def __init__(self, signum: int, epoch: int, steps: int) -> None:
        super().__init__(signum, epoch, steps)
        self.signum, self.epoch, self.steps = signum, epoch, steps


class _Signals:
    """SIGINT and SIGTERM set a flag that the loop checks after every optimizer step (so a step is never cut in
    half, nor a checkpoint); a second SIGINT raises KeyboardInterrupt at once. Installed in the main thread only
    (elsewhere signals cannot be caught) and restored on exit."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _Signals:
        import threading

        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum == signal.SIGINT and signum == signal.SIGINT:
            raise KeyboardInterrupt  # the second Ctrl-C: no more waiting for the step
        self.signum = signum
        log.warning("%s: finishing the current step, then saving (Ctrl-C again to stop at once)",
                    signal.Signals(signum).name)

    def check(self, d: _Dist, epoch: int, steps: int) -> None:
        """Raise :class:`_Stop` when a signal came (to this rank or, under torchrun, any rank: all stop together)."""
        signum = self.signum or 0
        if d.world > 1:
            flag = torch.tensor([signum], dtype=torch.int64)
            if dist.get_backend() == "nccl":
                flag = flag.cuda()
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            signum = int(flag.item())
        if signum:
            raise _Stop(signum, epoch, steps)


def _interrupted(run: _Run, done: _Progress, where: _Stop) -> TrainingInterrupted:
    """Rank 0 saves RUN/interrupted.pt, metrics.csv and metrics.png -> the error that says so (exit 128 + signal)."""
    name, out = signal.Signals(where.signum).name, run.out
    if run.d.main:
        where_info = {"signal": name, "epoch": where.epoch + 1, "steps_into_epoch": where.steps}
        save_checkpoint(out / INTERRUPTED, model=run.net, optimizer=run.optimizer, scheduler=run.scheduler,
                        epoch=done.epoch, step=done.step, config=run.config.to_dict(), metrics=done.metrics,
                        best=done.best, dataset=run.dataset_info, extra={"interrupted": where_info})
        _write_history(out / CSV_NAME, done.history)
        _plot_history(out / "metrics.png", done.history)
    resume = (f"{out / LAST} (epoch {done.epoch}) is the resume point: --resume" if (out / LAST).is_file()
              else "no epoch was completed, so there is nothing to resume")
    return TrainingInterrupted(f"interrupted by {name} in epoch {where.epoch + 1} after {where.steps} step(s): saved "
                               f"{out / INTERRUPTED}, {out / CSV_NAME} and {out / 'metrics.png'}; {resume}",
                               where.signum)


# ---------------------------------------------------------------- set-up

@dataclass(frozen=True)
class _Run:
    """What one run trains with; built once by :func:`_setup` (a resumed run builds the same)."""

    config: TrainConfig
    out: Path
    d: _Dist
    device: torch.device
    net: nn.Module
    """The model itself: what checkpoints save."""
    model: nn.Module
    """What the steps call: ``net``, or ``net`` in DistributedDataParallel."""
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    train_ds: ClipWindows
    val_ds: ClipWindows | None
    sampler: DistributedSampler
    loader: DataLoader
    warmup: int
    amp: bool
    dataset_info: dict[str, Any]
    """The dataset's path, subset and splits, saved in every checkpoint (a resume checks them)."""
    best_metric: str
    """The metrics row's key that picks best.pt (the training loss when there is no validation split)."""


@dataclass
class _Progress:
    """What a run has done: completed epochs, optimizer steps, the best epoch, the last metrics, their history."""

    epoch: int
    step: int
    best: dict[str, Any]
    metrics: dict[str, float] = field(default_factory=dict)
    history: list[dict[str, float]] = field(default_factory=list)


def _setup(config: TrainConfig, dataset: Path, out: Path, resume: bool, d: _Dist, wait_s: float = 0.0
           ) -> tuple[_Run, _Progress]:
    """Run folder, model, optimizer, data loader and, when resuming, their saved states -> the run, its progress.

    The order matters for repeatability: the seed before the model (its initial weights), the saved generator
    states last (nothing after them draws before the first epoch).
    """
    _check_folders(dataset, out, resume)
    device = _device(config, d)
    dc, oc = config.data, config.optim
    _seed_all(config.run.seed)
    split = splits(dataset, Path(dc.split_file) if dc.split_file else None, dc.subset, wait_s=wait_s)
    _check_splits(dataset, split)
    ckpt = _checkpoint_to_resume(config, dataset, out, split) if resume else None
    net = _build(config, ckpt)
    warmup = model_warmup(net)
    train_ds, val_ds = _datasets(config, dataset, split, warmup, wait_s)
    if ckpt is None and config.model.backbone_weights:
        n = _load_backbones(net, Path(config.model.backbone_weights))
        log.info("loaded %s into %d ResNet encoders", config.model.backbone_weights, n)
    net.to(device)
    optimizer = torch.optim.AdamW(net.parameters(), lr=oc.lr, weight_decay=oc.weight_decay)
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=oc.epochs, eta_min=oc.min_lr)
    best_metric = "val_rms_x" if val_ds is not None else "train_loss"
    done = _Progress(0, 0, {"metric": best_metric, "value": math.inf, "epoch": 0})
    if ckpt is not None:
        done = _restore(ckpt, net, optimizer, scheduler, done.best, out / CSV_NAME)
        scheduler = _extend(config, ckpt, optimizer, scheduler, done.epoch, out)
        if done.epoch >= oc.epochs:
            log.warning("%s: all %d epochs are done already (--epochs N with N > %d extends the run)", out,
                        oc.epochs, oc.epochs)
    model: nn.Module = net
    if d.world > 1:
        model = nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    sampler, loader = _loader(train_ds, config, d, device)
    run = _Run(config, out, d, device, net, model, optimizer, scheduler, train_ds, val_ds, sampler, loader, warmup,
               amp=config.run.amp and device.type == "cuda",
               dataset_info={"path": str(dataset.resolve()), "subset": dc.subset, "splits": split},
               best_metric=best_metric)
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "checkpoints").mkdir(exist_ok=True)
        write_config(config, out / CONFIG_NAME)
    if ckpt is not None:
        set_rng_state(ckpt["rng"])
    return run, done


def _check_splits(dataset: Path, split: Mapping[str, list[str]]) -> None:
    """ModelInputError without training clips; a warning with the split sizes for an empty val or test split."""
    sizes = ", ".join(f"{name} {len(ids)}" for name, ids in split.items())
    if not split["train"]:
        raise ModelInputError(f"{dataset}: the train split has no clips ({sizes} clips)")
    consequence = {"val": "no validation metrics, and best.pt follows the training loss",
                   "test": "`rig evaluate` will refuse to score it (pass --split val or train to score those)"}
    for name, what in consequence.items():
        if not split.get(name):
            log.warning("%s: the %s split has no clips (%s clips): %s", dataset, name, sizes, what)


def _check_folders(dataset: Path, out: Path, resume: bool) -> None:
    """ModelInputError unless ``dataset`` exists and ``out`` holds a run exactly when resuming."""
    if not dataset.is_dir():
        raise ModelInputError(f"{dataset}: dataset folder not found")
    if resume and not (out / LAST).is_file():
        raise ModelInputError(f"{out}: nothing to resume (no {LAST})")
    if not resume and (out / LAST).is_file():
        raise ModelInputError(f"{out}: holds a run already ({LAST}); pass --resume to continue it or choose a new "
                              "folder")


def _datasets(config: TrainConfig, dataset: Path, split: Mapping[str, list[str]], warmup: int,
              wait_s: float = 0.0) -> tuple[ClipWindows, ClipWindows | None]:
    """-> random training windows of the train clips, whole validation clips (None without a val split)."""
    dc, seed = config.data, config.run.seed
    if dc.window < warmup + 2:
        raise ModelInputError(f"data.window: {dc.window} frames leave fewer than 2 to track after the model's "
                              f"{warmup} warm-up frames")
    train_ds = ClipWindows(dataset, clip_ids=split["train"], window=dc.window, image_size=dc.image_size,
                           seed=seed, random=True, subset=dc.subset, video_file=dc.video_file,
                           windows_per_clip=dc.windows_per_clip, wait_s=wait_s)
    if not split["val"]:
        return train_ds, None  # _check_splits warned
    clips_dir = clips_folder(dataset, dc.subset)
    val_window = dc.val_window or min(load_route(clips_dir / c)[0].shape[0] for c in split["val"])
    if val_window < warmup + 2:
        raise ModelInputError(f"data.val_window: {val_window} frames leave fewer than 2 to track after "
                              f"{warmup} warm-up frames")
    val_ds = ClipWindows(dataset, clip_ids=split["val"], window=val_window, image_size=dc.image_size,
                         seed=seed, random=False, subset=dc.subset, video_file=dc.video_file, wait_s=wait_s)
    return train_ds, val_ds


def _checkpoint_to_resume(config: TrainConfig, dataset: Path, out: Path, split: Mapping[str, list[str]]
                          ) -> dict[str, Any]:
    """-> RUN/last.pt; ModelInputError when the run was started with other settings or other splits.

    ``optim.epochs`` may grow (an extension: see :func:`_extend`), and ``optim.lr`` change with it (where the
    added epochs' cosine starts); nothing else that changes what is computed.
    """
    ckpt = read_checkpoint(out / LAST)
    saved = read_config_file(out / CONFIG_NAME) if (out / CONFIG_NAME).is_file() else None
    if saved is not None:
        changed = [k for k in config_differences(saved, config) if k not in RESUMABLE_CHANGES]
        if "optim.epochs" in changed:
            if config.optim.epochs <= int(ckpt["epoch"]):
                raise ModelInputError(f"{out / LAST}: optim.epochs {config.optim.epochs} is not more than the "
                                      f"{ckpt['epoch']} epochs done: to extend the run pass --epochs N with N > "
                                      f"{ckpt['epoch']}")
            changed = [k for k in changed if k not in ("optim.epochs", "optim.lr")]
        if changed:
            raise ModelInputError(f"{out / CONFIG_NAME}: the run was started with other settings ({', '.join(changed)}"
                                  f"); resume with the same settings or train into a new folder")
    if ckpt.get("dataset", {}).get("splits", split) != split:
        raise ModelInputError(f"{dataset}: its train/val/test clips differ from those the run in {out} was "
                              "trained on (checkpoint 'dataset.splits'); resume on the same dataset")
    return ckpt


def _extend(config: TrainConfig, ckpt: Mapping[str, Any], optimizer: torch.optim.Optimizer, scheduler: Any,
            epoch: int, out: Path) -> Any:
    """The restored scheduler, or, where ``optim.epochs`` differs from the checkpoint's, a new cosine over the
    epochs from ``epoch`` to ``optim.epochs``: from ``optim.lr`` where it was given anew, else from the current
    learning rate, else (a schedule that has reached ``min_lr``, e.g. a finished run) from ``optim.lr``.

    The new schedule's state is saved with every later checkpoint, so resuming the extended run rebuilds it.
    """
    oc = config.optim
    saved = (ckpt.get("config") or {}).get("optim") or {}
    old_epochs, old_lr = int(saved.get("epochs", oc.epochs)), float(saved.get("lr", oc.lr))
    if old_epochs == oc.epochs:
        return scheduler
    if oc.epochs <= epoch:  # RUN/config.yaml missing, so _checkpoint_to_resume could not say so
        raise ModelInputError(f"{out / LAST}: optim.epochs {oc.epochs} is not more than the {epoch} epochs done")
    current = float(optimizer.param_groups[0]["lr"])
    if oc.lr != old_lr:
        start, why = oc.lr, "optim.lr given"
    elif current > oc.min_lr:
        start, why = current, "the current learning rate"
    else:
        start, why = oc.lr, f"optim.lr: the schedule had reached min_lr {oc.min_lr:g}"
    for group in optimizer.param_groups:
        group["lr"] = group["initial_lr"] = start
    log.warning("%s: extending the run from %d to %d epochs: a new cosine from lr %.3g (%s) to %g over the %d "
                "added epochs", out, old_epochs, oc.epochs, start, why, oc.min_lr, oc.epochs - epoch)
    return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=oc.epochs - epoch, eta_min=oc.min_lr)


def _restore(ckpt: Mapping[str, Any], net: nn.Module, optimizer: torch.optim.Optimizer, scheduler: Any,
             best: dict[str, Any], history_csv: Path) -> _Progress:
    """Load a checkpoint's model, optimizer and scheduler states -> its progress (``best`` if it has none)."""
    net.load_state_dict(ckpt["state_dict"], strict=True)
    optimizer.load_state_dict(ckpt["optimizer"])
    scheduler.load_state_dict(ckpt["scheduler"])
    epoch = int(ckpt["epoch"])
    return _Progress(epoch, int(ckpt["step"]), dict(ckpt.get("best") or best), dict(ckpt.get("metrics") or {}),
                     _read_history(history_csv, epoch))


def _stop_workers(loader: DataLoader) -> None:
    """Shut the loader's persistent workers down now. Left to garbage collection, an interrupted run's workers
    (kept alive by its traceback's reference cycles) would still be there when the interpreter exits, where
    multiprocessing stops them with SIGTERM, which they ignore (:func:`_ignore_stop_signals`)."""
    iterator = getattr(loader, "_iterator", None)  # torch keeps persistent workers' iterator here
    shutdown = getattr(iterator, "_shutdown_workers", None)
    if callable(shutdown):
        shutdown()
    loader._iterator = None


def _ignore_stop_signals(worker_id: int) -> None:
    """In each data loader worker: leave SIGINT and SIGTERM to the training process. A terminal's Ctrl-C and a
    cluster's SIGTERM reach the whole process group; a worker they killed would make the loader raise in the
    middle of the step instead of the trainer saving where it was (the trainer shuts its workers down itself)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


def _loader(train_ds: ClipWindows, config: TrainConfig, d: _Dist, device: torch.device
            ) -> tuple[DistributedSampler, DataLoader]:
    """-> the sampler sharding each epoch's shuffled clips over the ranks, and this rank's loader."""
    oc, dc = config.optim, config.data
    per_rank = max(1, oc.batch_size // d.world)
    if oc.batch_size % d.world:
        log.warning("optim.batch_size %d is not a multiple of %d processes: %d clips per process",
                    oc.batch_size, d.world, per_rank)
    sampler: DistributedSampler = DistributedSampler(train_ds, num_replicas=d.world, rank=d.rank, shuffle=True,
                                                     seed=config.run.seed)
    workers = dc.workers if dc.workers is not None else default_workers()
    loader = DataLoader(train_ds, batch_size=per_rank, sampler=_EpochKeys(sampler), num_workers=workers,
                        persistent_workers=workers > 0, pin_memory=device.type == "cuda", drop_last=False,
                        worker_init_fn=_ignore_stop_signals if workers > 0 else None)
    return sampler, loader


# ---------------------------------------------------------------- one epoch

def _run_epoch(run: _Run, done: _Progress, epoch: int, progress: bool, signals: _Signals) -> dict[str, float]:
    """Train epoch ``epoch`` (0-based), validate when due -> its metrics row (the columns of metrics.csv)."""
    t0 = time.perf_counter()
    row = _train_epoch(run, done, epoch, progress, signals)
    number, rc = epoch + 1, run.config.run
    if run.val_ds is not None and (number % rc.val_every == 0 or number == run.config.optim.epochs):
        row.update(_validate_epoch(run, run.val_ds))
    row["seconds"] = time.perf_counter() - t0
    return row


def _train_epoch(run: _Run, done: _Progress, epoch: int, progress: bool, signals: _Signals) -> dict[str, float]:
    """One pass over the training windows (``done.step`` counts the steps) -> epoch, step, losses and lr."""
    from tqdm import tqdm

    oc, d = run.config.optim, run.d
    run.sampler.set_epoch(epoch)
    run.train_ds.set_epoch(epoch)
    run.model.train()
    lr = float(run.optimizer.param_groups[0]["lr"])
    sums = torch.zeros(4, dtype=torch.float64)  # loss, loss_x, loss_v (each times batch), samples
    bar = tqdm(run.loader, desc=f"epoch {epoch + 1}/{oc.epochs}", unit="batch", leave=False,
               disable=not (progress and d.main), dynamic_ncols=True)
    steps = 0
    try:
        for frames, route in bar:
            values = _step(run, frames.to(run.device, non_blocking=True), route.to(run.device, non_blocking=True))
            done.step += 1
            steps += 1
            b = frames.shape[0]
            sums += torch.cat([values * b, torch.tensor([b], dtype=torch.float64)])
            bar.set_postfix_str(f"loss {values[0].item():.4g} {LOSS_UNITS}")
            signals.check(d, epoch, steps)
    finally:
        bar.close()
    if d.world > 1:
        reduced = sums.to(run.device)  # nccl reduces CUDA tensors only
        dist.all_reduce(reduced)
        sums = reduced.cpu()
    run.scheduler.step()
    samples = max(float(sums[3].item()), 1.0)
    return {"epoch": epoch + 1, "step": done.step, "train_loss": sums[0].item() / samples,
            "train_loss_x": sums[1].item() / samples, "train_loss_v": sums[2].item() / samples, "lr": lr}


def _step(run: _Run, frames: Tensor, route: Tensor) -> Tensor:
    """(B, T, 3, H, W) frames, (B, T, 2) route -> (3,) float64 CPU loss, loss_x, loss_v after one optimizer step."""
    oc = run.config.optim
    with torch.autocast(run.device.type, dtype=torch.bfloat16, enabled=run.amp):
        pred = predict(run.model, frames, route)
    loss, loss_x, loss_v = tracking_loss(pred.float(), route[:, run.warmup:], oc.alpha_v)
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if oc.grad_clip is not None:
        nn.utils.clip_grad_norm_(run.model.parameters(), oc.grad_clip)
    run.optimizer.step()
    return torch.stack([loss, loss_x, loss_v]).detach().double().cpu()  # one device sync per step


def _validate_epoch(run: _Run, val_ds: ClipWindows) -> dict[str, float]:
    """-> the validation metrics as metrics.csv names them (``val_rms_x``, ..., ``val_clips``)."""
    if run.d.world > 1:  # every rank validates (and rank 0 saves) rank 0's BatchNorm statistics
        for buf in run.net.buffers():
            dist.broadcast(buf, 0)
    val = validate(run.model, val_ds, run.device, run.config.run.val_batch_size, run.d, run.amp)
    return {f"val_{k}" if k != "clips" else "val_clips": v for k, v in val.items()}


# ---------------------------------------------------------------- record and save

def _record(run: _Run, done: _Progress, row: dict[str, float]) -> bool:
    """Add an epoch's row to the progress -> whether it is the best so far (lowest ``run.best_metric``)."""
    done.epoch = int(row["epoch"])
    done.history.append(row)
    done.metrics = dict(row)
    value = row.get(run.best_metric, math.nan)
    improved = math.isfinite(value) and value < done.best["value"]
    if improved:
        done.best = {"metric": run.best_metric, "value": float(value), "epoch": done.epoch}
    return improved


def _report(run: _Run, row: Mapping[str, float], progress: bool) -> None:
    """One line per epoch: to the log, and to the terminal under the progress bar."""
    from tqdm import tqdm

    line = "epoch {}/{}: train loss {:.4g} {}{}, lr {:.3g}, {:.0f} s".format(
        int(row["epoch"]), run.config.optim.epochs, row["train_loss"], LOSS_UNITS,
        f", val rms_x {row['val_rms_x']:.4g} m (mean per clip)" if "val_rms_x" in row else "", row["lr"],
        row["seconds"])
    if progress and run.d.main:
        tqdm.write(line)  # one line per epoch stays on the terminal; the bar of the epoch goes
    log.info("%s", line)


def _save(run: _Run, done: _Progress, improved: bool) -> None:
    """Rank 0 after an epoch: metrics.csv, the epoch's checkpoint, last.pt, and best.pt when ``improved``."""
    out, rc = run.out, run.config.run
    _write_history(out / CSV_NAME, done.history)
    state: dict[str, Any] = {
        "model": run.net, "optimizer": run.optimizer, "scheduler": run.scheduler, "epoch": done.epoch,
        "step": done.step, "config": run.config.to_dict(), "metrics": done.metrics, "best": done.best,
        "dataset": run.dataset_info, "rng": rng_state()}
    # One file written per epoch, the others linked to it; last.pt, the resume point, moves last.
    written = out / "checkpoints" / f"epoch_{done.epoch:04d}.pt"
    if done.epoch % rc.checkpoint_every == 0 or done.epoch == run.config.optim.epochs:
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


def _whole_number(text: str, option: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ModelInputError(f"{option}: expected a whole number >= 1 or 'all', got {text!r}") from None


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """Defaults < --config file (or, when resuming without one, RUN/config.yaml) < --set < the options given."""
    given = {"model.name": args.model, "optim.epochs": args.epochs, "optim.batch_size": args.batch_size,
             "optim.lr": args.lr, "data.window": args.window, "data.image_size": args.image_size,
             "model.options.warmup": args.warmup, "data.workers": args.workers, "run.seed": args.seed,
             "run.device": args.device, "model.backbone_weights": args.backbone_weights,
             "data.split_file": args.split_file}
    overrides: dict[str, Any] = {k: v for k, v in given.items() if v is not None}
    keep = getattr(args, "keep_checkpoints", None)
    if keep is not None:
        overrides["run.keep_checkpoints"] = None if keep == "all" else _whole_number(keep, "--keep-checkpoints")
    path = Path(args.config) if args.config else None
    if path is None and args.resume and (Path(args.out) / CONFIG_NAME).is_file():
        path = Path(args.out) / CONFIG_NAME
    return load_config(path, overrides, assignments=args.set or [])


def summary(result: TrainResult) -> str:
    """A few lines for the terminal: epochs, steps, best and last metrics, where the checkpoints are."""
    lines = [f"{result.epochs} epochs, {result.step} steps; run in {result.out}"]
    if result.best.get("epoch"):
        unit = "m" if str(result.best["metric"]).startswith("val_rms") else LOSS_UNITS
        lines.append(f"best {result.best['metric']} = {result.best['value']:.5g} {unit} after epoch "
                     f"{result.best['epoch']} ({result.best_checkpoint})")
    m = result.metrics
    if m:
        lines.append("last epoch: train loss {:.5g} {}{}".format(
            m.get("train_loss", math.nan), LOSS_UNITS, f", val rms_x {m['val_rms_x']:.5g} m" if "val_rms_x" in m
            else ""))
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
        result = train(config, Path(args.dataset), Path(args.out), resume=args.resume, progress=not args.quiet,
                       wait_s=args.wait)
    except TrainingInterrupted as exc:
        print(f"model.train: {exc}", file=sys.stderr)
        return exc.exit_code
    except ModelInputError as exc:
        print(f"model.train: error: {exc}", file=sys.stderr)
        return 2
    if rank == 0:
        print(summary(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
