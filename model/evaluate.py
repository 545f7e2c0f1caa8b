"""Evaluating a checkpoint on a dataset split: the paper's metrics (Table 2) and trajectory plots (Fig. 6).

Every clip of the split is run whole through the model's offline ``forward`` (no random windows); only the
tracking stage (frames ``warmup..T``) is scored, P-Net getting the true position at its first predicted frame.
Metrics are computed per clip (:func:`model.metrics.clip_metrics`, in metres with the clip's ``map_size``) and
averaged over clips, so they do not depend on the batch size.

``evaluate(checkpoint, dataset) -> EvaluationResult``; ``write_outputs(result, out_dir)`` writes
``metrics.csv`` (one row per clip and a mean row), ``metrics.json`` (the same with the evaluation settings),
``table.txt`` (Table 2's layout), ``predictions.npz`` and ``trajectories_NN.png`` (a few clips per figure).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.errors import ModelFileNotFoundError, ModelInputError
from model.metrics import METRIC_KEYS, aggregate, clip_metrics, format_table
from nlos_core.atomic import atomic_path, atomic_write

log = logging.getLogger(__name__)

CHECKPOINT_IN_RUN = "best.pt"
"""The checkpoint a RUN folder stands for."""

CLIPS_PER_FIGURE = 6
MAX_FIGURES = 8

_DISPLAY = {"pacnet": "PAC-Net", "cnet": "C-Net", "pnet": "P-Net", "cnn": "ResNet-50 (CNN)"}


def model_label(name: str, options: Mapping[str, Any], warmup: int) -> str:
    """Model name, options, warm-up frames -> its row name in Table 2 (e.g. ``PAC-Net + Warm-up``)."""
    label = _DISPLAY.get(name, name)
    if name == "cnn":
        backbone = str(options.get("backbone", "resnet50"))
        label = f"{backbone.replace('resnet', 'ResNet-')} (CNN)"
    if warmup > 0 and name in ("pacnet", "cnet"):
        label += " + Warm-up"
    return label


def resolve_checkpoint(path: Path) -> Path:
    """A checkpoint file, or a RUN folder meaning RUN/best.pt (RUN/last.pt when there is no best.pt)."""
    path = Path(path)
    if path.is_dir():
        for name in (CHECKPOINT_IN_RUN, "last.pt"):
            if (path / name).is_file():
                return path / name
        raise ModelFileNotFoundError(f"{path}: a run folder without {CHECKPOINT_IN_RUN} or last.pt")
    if not path.exists():
        raise ModelFileNotFoundError(f"{path}: checkpoint not found")
    return path


@dataclass(frozen=True)
class ClipResult:
    """One clip's tracking stage: (T - warmup, 2) predicted and true positions in route units, its metrics."""

    clip_id: str
    pred: np.ndarray
    true: np.ndarray
    warmup_true: np.ndarray  # (warmup, 2) true positions during the warm-up (plotted dashed)
    map_size_m: np.ndarray  # (2,) [W, D]
    metrics: dict[str, float]


@dataclass(frozen=True)
class EvaluationResult:
    """Per-clip results and their mean; ``settings`` says what was evaluated and how (saved with the outputs)."""

    clips: list[ClipResult]
    mean: dict[str, float]
    model_name: str
    model_options: dict[str, Any]
    warmup: int
    split: str
    settings: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def label(self) -> str:
        return model_label(self.model_name, self.model_options, self.warmup)

    def table(self) -> str:
        """Table 2's layout (one row: this model), with the units of the metrics."""
        units = ("metres (RMS_x m, RMS_v m/frame, Area m^2/frame, DTW m/frame, PCM /frame), mean of "
                 f"{len(self.clips)} {self.split} clip(s)")
        return format_table({self.label: self.mean}) + "\n" + units


def _select_split(ids: Mapping[str, list[str]], split: str, dataset: Path | str = "the dataset"
                  ) -> tuple[str, list[str], list[str]]:
    """-> (split, its clip ids, notes); ModelInputError naming the split sizes when it has no clips (scoring
    another split instead would report validation or training clips as test results)."""
    if split not in ids:
        raise ModelInputError(f"split: expected one of {', '.join(ids)}, got {split!r}")
    if ids[split]:
        return split, list(ids[split]), []
    sizes = ", ".join(f"{name} {len(clips)}" for name, clips in ids.items())
    others = [name for name in ("val", "train", "test") if ids.get(name)]
    hint = (f"; pass --split {' or --split '.join(others)} to score "
            f"{'that' if len(others) == 1 else 'one of those'} instead" if others else "")
    raise ModelInputError(f"{dataset}: the {split} split has no clips ({sizes} clips){hint}")


def _data_settings(ckpt: Mapping[str, Any]) -> dict[str, Any]:
    data = (ckpt.get("config") or {}).get("data") or {}
    return {"image_size": data.get("image_size"), "subset": data.get("subset") or "real-shot",
            "video_file": data.get("video_file") or "video_128.npy"}


def parse_device(device: str | torch.device) -> torch.device:
    """``cpu``, ``cuda``, ``cuda:N``, ... -> torch.device; ModelInputError for a bad name or a missing GPU."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ModelInputError(f"device: expected cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ModelInputError(f"device: {device!r} asked for, but this torch has no usable CUDA GPU")
    return dev


def predict_clips(net: nn.Module, frames: torch.Tensor, route: torch.Tensor) -> torch.Tensor:
    """(B, T, 3, H, W) frames in [0, 1], (B, T, 2) true route -> (B, T - warmup, 2) predicted positions.

    P-Net (``needs_start``) gets the true position at its first predicted frame, ``route[:, warmup]``.
    """
    warmup = int(getattr(net, "warmup", 0))
    start = route[:, warmup] if getattr(net, "needs_start", False) else None
    out: torch.Tensor = net(frames, start)
    return out


def evaluate(checkpoint: Path, dataset: Path, *, split: str = "test", batch_size: int = 1,
             device: str | torch.device = "cpu", split_file: Path | None = None,
             progress: bool = False, wait_s: float = 0.0) -> EvaluationResult:
    """Checkpoint (file or RUN folder) and dataset folder -> per-clip metrics and predictions of ``split``.

    Clips of equal length are batched ``batch_size`` at a time (only a speed setting: the metrics are per clip).
    A split without clips is refused (ModelInputError with the split sizes): it does not fall back to another.
    ``wait_s``: how long to wait for a ``rig process`` writing ``dataset`` to end before refusing.
    """
    from model.checkpoint import load_model
    from model.data import clips_folder, load_clip, splits, to_frames

    if isinstance(batch_size, bool) or int(batch_size) < 1:
        raise ModelInputError(f"batch_size: expected an integer >= 1, got {batch_size!r}")
    ckpt_path = resolve_checkpoint(Path(checkpoint))
    dataset = Path(dataset)
    if not dataset.is_dir():
        raise ModelFileNotFoundError(f"{dataset}: dataset folder not found")
    dev = parse_device(device)
    net, ckpt = load_model(ckpt_path, map_location=dev)
    data = _data_settings(ckpt)
    used, clip_ids, notes = _select_split(splits(dataset, split_file, data["subset"], wait_s=wait_s), split,
                                          split_file if split_file is not None else dataset)
    trained = set(((ckpt.get("dataset") or {}).get("splits") or {}).get("train") or [])
    same_data = str((ckpt.get("dataset") or {}).get("path", "")) in (str(dataset), str(dataset.resolve()))
    if used != "train" and same_data and trained & set(clip_ids):
        notes.append(f"{len(trained & set(clip_ids))} of the {used} clips were training clips of this checkpoint")
    warmup = int(getattr(net, "warmup", 0))
    name = str(getattr(net, "model_name", (ckpt.get("model") or {}).get("name", type(net).__name__)))
    options = dict(getattr(net, "model_options", None) or (ckpt.get("model") or {}).get("options") or {})

    clips = {}
    for cid in clip_ids:
        folder = clips_folder(dataset, data["subset"]) / cid
        clip = load_clip(folder, data["video_file"], mmap=True)
        if clip.frames < warmup + 2:
            raise ModelInputError(f"{folder}: {clip.frames} frames, too few for {warmup} "
                                  "warm-up frames and a tracking stage of at least 2")
        clips[cid] = clip
    # Batches of clips of one length, in clip order (whole clips, no windows).
    by_length: dict[int, list[str]] = {}
    for cid in clip_ids:
        by_length.setdefault(clips[cid].frames, []).append(cid)
    batches = [ids[i:i + batch_size] for ids in by_length.values() for i in range(0, len(ids), batch_size)]
    preds: dict[str, np.ndarray] = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(clip_ids), desc="evaluate", unit="clip")
    with torch.inference_mode():
        for ids in batches:
            frames = torch.stack([to_frames(clips[c].video, data["image_size"]) for c in ids]).to(dev)
            route = torch.stack([torch.from_numpy(clips[c].route) for c in ids]).to(dev)
            out = predict_clips(net, frames, route).float().cpu().numpy()
            if not np.isfinite(out).all():
                raise ModelInputError(_not_finite(ckpt_path, net, ids, dataset / data["subset"]))
            for c, p in zip(ids, out, strict=True):
                preds[c] = p
            if bar is not None:
                bar.update(len(ids))
    if bar is not None:
        bar.close()
    results = []
    for cid in clip_ids:
        clip = clips[cid]
        true = clip.route[warmup:].astype(np.float64)
        pred = preds[cid].astype(np.float64)
        if pred.shape != true.shape:
            raise RuntimeError(f"clip {cid}: the model returned {pred.shape} positions for {true.shape} true ones")
        results.append(ClipResult(cid, pred, true, clip.route[:warmup].astype(np.float64),
                                  np.asarray(clip.map_size, dtype=np.float64), clip_metrics(pred, true, clip.map_size)))
    mean = aggregate([r.metrics for r in results])
    settings = {"checkpoint": str(ckpt_path), "dataset": str(dataset), "split_asked": split, "split": used,
                "batch_size": int(batch_size), "device": str(dev), "clips": clip_ids,
                "epoch": ckpt.get("epoch"), "step": ckpt.get("step"), "model": {"name": name, "options": options},
                "warmup": warmup, **{f"data.{k}": v for k, v in data.items()}}
    for note in notes:
        log.warning("%s", note)
    return EvaluationResult(results, mean, name, options, warmup, used, settings, notes)


def _not_finite(ckpt_path: Path, net: nn.Module, ids: Sequence[str], clips: Path) -> str:
    """-> why evaluation stops where the model returned NaN or inf: its weights (a diverged run) or the clips."""
    weights = sum(int((~torch.isfinite(t)).sum()) for t in net.state_dict().values() if t.is_floating_point())
    what = ", ".join(ids)
    if weights:
        return (f"{ckpt_path}: the model's outputs are not finite (NaN or inf) on clip {what}: {weights} of its "
                "weights are NaN or inf (a diverged training run? evaluate an earlier checkpoint); nothing written")
    return (f"{ckpt_path}: the model's outputs are not finite (NaN or inf) on clip {what} of {clips} (its weights "
            "are finite: check the clip's video_128.npy and route.mat); nothing written")


# -- outputs ---------------------------------------------------------------------------------------------------


def metrics_csv(result: EvaluationResult) -> str:
    """-> CSV text: ``clip,frames,rms_x,rms_v,area,dtw,pcm`` per clip, then a ``mean`` row (metres)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["clip", "frames", *METRIC_KEYS])
    for r in result.clips:
        w.writerow([r.clip_id, len(r.true), *(repr(float(r.metrics[k])) for k in METRIC_KEYS)])
    w.writerow(["mean", sum(len(r.true) for r in result.clips), *(repr(float(result.mean[k])) for k in METRIC_KEYS)])
    return buf.getvalue()


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def metrics_json(result: EvaluationResult) -> dict[str, Any]:
    """-> the JSON document: model, settings, notes, mean and per-clip metrics (NaN as null)."""
    return _json_safe({
        "model": result.label, "model_name": result.model_name, "model_options": result.model_options,
        "warmup": result.warmup, "split": result.split, "units": "metres (positions scaled by each clip's map_size)",
        "mean": result.mean, "clips": [{"clip": r.clip_id, "frames": len(r.true), **r.metrics} for r in result.clips],
        "settings": result.settings, "notes": result.notes})


def plot_trajectories(result: EvaluationResult, path: Path, clips: Sequence[ClipResult]) -> None:
    """Fig. 6 style: one square panel per clip, axes the room in metres, true (greens) and predicted (reds)
    coloured by frame, the warm-up course dashed grey, the start of the tracking stage marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    n = len(clips)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.8 * rows), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, r in zip(axes.flat, clips, strict=False):
        W, D = (float(v) for v in r.map_size_m)
        for curve, cmap, label in ((r.true, "Greens", "true"), (r.pred, "Reds", "predicted")):
            xy = curve * r.map_size_m
            seg = np.stack([xy[:-1], xy[1:]], axis=1)
            lc = LineCollection(list(seg), cmap=cmap, linewidths=2.0, label=label)
            lc.set_array(np.linspace(0.35, 1.0, len(seg)))
            lc.set_clim(0.0, 1.0)
            ax.add_collection(lc)
        if len(r.warmup_true):
            wu = np.concatenate([r.warmup_true, r.true[:1]]) * r.map_size_m
            ax.plot(wu[:, 0], wu[:, 1], "--", color="0.6", lw=1.0, label="warm-up (true)")
        s = r.true[0] * r.map_size_m
        ax.plot(*s, marker="*", ms=12, color="black", ls="none", label="start")
        ps = r.pred[0] * r.map_size_m
        ax.plot(*ps, marker="o", ms=5, mfc="none", color="darkred", ls="none")
        # The room (the paper's square panels); widened where a prediction leaves it, the room outlined.
        ax.add_patch(plt.Rectangle((0, 0), W, D, fill=False, ec="0.3", lw=0.8))
        pts = np.concatenate([r.true, r.pred]) * r.map_size_m
        lo = np.minimum(pts.min(axis=0), 0.0)
        hi = np.maximum(pts.max(axis=0), [W, D])
        pad = 0.03 * (hi - lo)
        ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
        ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"clip {r.clip_id}: RMS_x {100 * r.metrics['rms_x']:.1f} cm", fontsize=9)
    handles = [plt.Line2D([], [], color="green", lw=2), plt.Line2D([], [], color="red", lw=2),
               plt.Line2D([], [], color="0.6", ls="--"), plt.Line2D([], [], marker="*", color="black", ls="none")]
    fig.legend(handles, ["true (light to dark: time)", "predicted", "warm-up (true)", "start of tracking"],
               loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"{result.label}, {result.split} split: predicted vs true trajectories", fontsize=10)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)


def write_outputs(result: EvaluationResult, out_dir: Path) -> dict[str, Path]:
    """Write metrics.csv, metrics.json, table.txt, predictions.npz and trajectories_NN.png -> {name: path}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict[str, Path] = {}
    paths["csv"] = out / "metrics.csv"
    atomic_write(paths["csv"], metrics_csv(result))
    paths["json"] = out / "metrics.json"
    atomic_write(paths["json"], json.dumps(metrics_json(result), indent=2) + "\n")
    paths["table"] = out / "table.txt"
    atomic_write(paths["table"], result.table() + "\n")
    paths["predictions"] = out / "predictions.npz"
    arrays: dict[str, Any] = {}
    for r in result.clips:
        arrays[f"pred_{r.clip_id}"] = r.pred
        arrays[f"true_{r.clip_id}"] = r.true
        arrays[f"map_size_{r.clip_id}"] = r.map_size_m
    with atomic_path(paths["predictions"]) as tmp:  # the partial name keeps .npz, which np.savez would add
        np.savez(tmp, **arrays)
    groups = [result.clips[i:i + CLIPS_PER_FIGURE] for i in range(0, len(result.clips), CLIPS_PER_FIGURE)]
    if len(groups) > MAX_FIGURES:
        log.warning("plotting the first %d of %d clips (%d figures of %d)", MAX_FIGURES * CLIPS_PER_FIGURE,
                    len(result.clips), MAX_FIGURES, CLIPS_PER_FIGURE)
    for i, group in enumerate(groups[:MAX_FIGURES]):
        p = out / f"trajectories_{i:02d}.png"
        plot_trajectories(result, p, group)
        paths[f"plot_{i:02d}"] = p
    return paths
