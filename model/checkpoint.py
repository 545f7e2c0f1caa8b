"""Checkpoints of training runs: one format for resuming, evaluating and live tracking.

A checkpoint is a ``torch.save``-d dict (loadable with ``weights_only=True``)::

    format      "nlos-rig-checkpoint/1"
    model       {name, options}: rebuilt with model.build_model(name, **options)
    state_dict  the model's weights (the inner module's for a DistributedDataParallel model)
    optimizer, scheduler   their state dicts (resume)
    epoch       completed epochs; step: optimizer steps so far
    config      the TrainConfig as plain data
    metrics     the last validation metrics (mean per clip) and the epoch's training loss
    best        {metric, value, epoch}
    dataset     {path, splits: {train: [ids], val: [...], test: [...]}}
    software    {torch, python, nlos-rig}
    rng         {python, numpy, torch, cuda}: generator states at the end of the epoch
    interrupted {signal, epoch, steps_into_epoch}: only in RUN/interrupted.pt (a run stopped by a signal)
"""

from __future__ import annotations

import logging
import os
import platform
import random
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.errors import ModelFileNotFoundError, ModelInputError
from nlos_core.atomic import atomic_path
from nlos_core.version import package_version

log = logging.getLogger(__name__)

FORMAT = "nlos-rig-checkpoint/1"


def _software() -> dict[str, str]:
    return {"nlos-rig": package_version(), "torch": str(torch.__version__), "python": platform.python_version()}


def rng_state() -> dict[str, Any]:
    """The python, numpy (global), torch and CUDA generator states as plain data and tensors."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "python": random.getstate(),
        "numpy": [kind, [int(k) for k in keys], int(pos), int(has_gauss), float(cached)],
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what :func:`rng_state` captured (CUDA states only where the same GPUs are present)."""
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside DistributedDataParallel / DataParallel, else ``model``."""
    return model.module if isinstance(model, (nn.parallel.DistributedDataParallel, nn.DataParallel)) else model


def model_identity(model: nn.Module, config: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """-> {name, options} for build_model: the model's ``model_name``/``model_options``, else the config's."""
    inner = unwrap(model)
    name = getattr(inner, "model_name", None)
    options = getattr(inner, "model_options", None)
    cfg_model = (config or {}).get("model", {})
    if name is None:
        name = cfg_model.get("name")
    if options is None:
        options = cfg_model.get("options", {})
    if name is None:
        raise ValueError("the model has no model_name and the config names no model: cannot save a rebuildable "
                         "checkpoint")
    return {"name": str(name), "options": dict(options)}


def save_checkpoint(path: Path, *, model: nn.Module, optimizer: torch.optim.Optimizer | None,
                    scheduler: Any, epoch: int, step: int, config: Mapping[str, Any],
                    metrics: Mapping[str, Any], best: Mapping[str, Any],
                    dataset: Mapping[str, Any] | None = None, rng: Mapping[str, Any] | None = None,
                    extra: Mapping[str, Any] | None = None) -> Path:
    """Write a checkpoint to ``path`` atomically and durably (MediaError naming it on a full disk) -> ``path``.

    ``rng`` defaults to the generators' current states; ``extra`` adds keys (e.g. ``interrupted``: where a signal
    stopped the run) that readers may ignore.
    """
    path = Path(path)
    ckpt = {
        "format": FORMAT,
        "model": model_identity(model, config),
        "state_dict": unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "scheduler": scheduler.state_dict() if scheduler is not None else None,
        "epoch": int(epoch),
        "step": int(step),
        "config": dict(config),
        "metrics": dict(metrics),
        "best": dict(best),
        "dataset": dict(dataset) if dataset is not None else {},
        "software": _software(),
        "rng": dict(rng) if rng is not None else rng_state(),
    }
    for key, value in (extra or {}).items():
        ckpt.setdefault(key, value)
    with atomic_path(path) as tmp:
        torch.save(ckpt, tmp)
    return path


def place_copy(source: Path, path: Path) -> Path:
    """Put the checkpoint ``source`` also at ``path`` (a hard link where possible, else a copy; atomic)."""
    import shutil

    source, path = Path(source), Path(path)
    with atomic_path(path) as tmp:
        # A partial file a killed run left may be a link to another checkpoint: never copy into it.
        tmp.unlink(missing_ok=True)
        try:
            os.link(source, tmp)
        except OSError:
            shutil.copyfile(source, tmp)
    return path


def read_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Checkpoint file -> its dict, format checked (ModelInputError / ModelFileNotFoundError otherwise)."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors for files that are not checkpoints
        raise ModelInputError(f"{path}: not a checkpoint of this project ({type(exc).__name__}: {exc})") from None
    if not isinstance(ckpt, dict) or "format" not in ckpt:
        raise ModelInputError(f"{path}: not a checkpoint of this project (no 'format' key; a bare state dict?)")
    fmt = ckpt["format"]
    if not isinstance(fmt, str) or not fmt.startswith("nlos-rig-checkpoint/"):
        raise ModelInputError(f"{path}: format {fmt!r} is not an nlos-rig checkpoint")
    if fmt != FORMAT:
        raise ModelInputError(f"{path}: checkpoint format {fmt!r} is not supported (this version reads {FORMAT!r})")
    for key in ("model", "state_dict", "epoch", "step", "config"):
        if key not in ckpt:
            raise ModelInputError(f"{path}: key {key!r} is missing from the checkpoint")
    _check_types(path, ckpt)
    return ckpt


def _check_types(path: Path, ckpt: Mapping[str, Any]) -> None:
    """Every part readers use is of the type :func:`save_checkpoint` writes (ModelInputError naming it otherwise)."""
    for key in ("model", "state_dict", "config"):
        if not isinstance(ckpt[key], Mapping):
            raise ModelInputError(f"{path}: key {key!r}: expected a mapping, got {type(ckpt[key]).__name__}")
    for key in ("metrics", "best", "dataset"):
        if ckpt.get(key) is not None and not isinstance(ckpt[key], Mapping):
            raise ModelInputError(f"{path}: key {key!r}: expected a mapping, got {type(ckpt[key]).__name__}")
    for key in ("epoch", "step"):
        if isinstance(ckpt[key], bool) or not isinstance(ckpt[key], int):
            raise ModelInputError(f"{path}: key {key!r}: expected a whole number, got {type(ckpt[key]).__name__}")
    for section in ("data", "model", "optim", "run"):  # the TrainConfig's sections, read by evaluate and live
        value = ckpt["config"].get(section)
        if value is not None and not isinstance(value, Mapping):
            raise ModelInputError(f"{path}: key 'config.{section}': expected a mapping, got {type(value).__name__}")
    bad = [k for k, v in ckpt["state_dict"].items() if not isinstance(k, str) or not isinstance(v, torch.Tensor)]
    if bad:
        raise ModelInputError(f"{path}: key 'state_dict': expected tensors by parameter name, got {bad[0]!r}")


def load_model(path: Path, map_location: str | torch.device = "cpu") -> tuple[nn.Module, dict[str, Any]]:
    """Checkpoint file -> (model rebuilt with build_model and its weights loaded strictly, the checkpoint dict).

    The model is built with the checkpoint's saved options; a convention option it lacks (decoder_activation,
    linear_init, warmup_routing: a checkpoint written before they existed) is set to the behaviour it was
    trained with (no output activation, tracking-cell routing), not to today's defaults.

    The model is returned in eval mode on ``map_location``.
    """
    from model import build_model
    from model.registry import saved_options

    ckpt = read_checkpoint(path, map_location)
    spec = ckpt["model"]
    if not isinstance(spec, dict) or "name" not in spec:
        raise ModelInputError(f"{path}: key 'model': expected {{name, options}}, got {spec!r}")
    try:
        # The saved options win over today's defaults; keys added since it was written mean its old behaviour.
        net = build_model(spec["name"], **saved_options(spec["name"], dict(spec.get("options") or {})))
    except (ValueError, TypeError) as exc:
        raise ModelInputError(f"{path}: model {spec['name']!r} with options {spec.get('options')} cannot be built "
                              f"by this version: {exc}") from None
    try:
        net.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as exc:
        raise ModelInputError(f"{path}: weights do not fit model {spec['name']!r}: {exc}") from None
    net.to(map_location)
    net.eval()
    return net, ckpt
