"""Training configuration: the paper's recipe as defaults, one YAML file, command-line overrides on top.

Precedence, lowest first: the defaults below < the YAML file (``--config``) < ``--set KEY=VALUE`` (any
dotted key, e.g. ``--set optim.lr=1e-3``) < options given on the command line (an option left out never
overrides the file). Unknown keys are rejected with the file and dotted key
named. The final configuration is saved as RUN/config.yaml and inside every checkpoint.

YAML layout (every key optional)::

    data:  {window: 128, image_size: null, workers: null, subset: real-shot, video_file: video_128.npy,
            split_file: null, val_window: null, windows_per_clip: 1}
    model: {name: pacnet, options: {warmup: 32}, backbone_weights: null}
    optim: {epochs: 70, batch_size: 32, lr: 3.0e-4, weight_decay: 2.0e-3, alpha_v: 500.0, min_lr: 0.0,
            grad_clip: null}
    run:   {seed: 0, device: auto, val_every: 1, checkpoint_every: 1, keep_checkpoints: 3,
            val_batch_size: 8, amp: false}
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from model.errors import ModelConfigError, ModelFileNotFoundError
from nlos_core import config as core
from nlos_core.config import check, non_negative, positive
from nlos_core.cpus import usable_cpus
from nlos_core.errors import FormatError


def default_workers(processes_on_node: int | None = None) -> int:
    """-> data loader workers per training process: min(4, CPUs / processes on this node - 1), at least 0.

    CPUs are those this process may run on (its affinity, e.g. a cluster job's allocation); processes on the node
    come from torchrun's LOCAL_WORLD_SIZE unless given.
    """
    cpus = usable_cpus()
    if processes_on_node is None:
        processes_on_node = int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1)
    return max(0, min(4, cpus // max(1, processes_on_node) - 1))


def _is_device(device: str) -> bool:
    return device in ("auto", "cpu", "cuda") or (device.startswith("cuda:") and device[5:].isdigit())


def _at_least(n: int, null: bool = False) -> dict[str, Any]:
    """Field metadata: an integer >= n (``null`` too where the field may be left unset)."""
    return check(lambda v: v >= n, f"an integer >= {n}" + (" or null" if null else ""))


@dataclass(frozen=True)
class DataConfig:
    """What the trainer reads.

    Attributes:
        window: T', frames per training sample, warm-up frames included (a random window of each clip per
            step, supplement Sec. 2.2; 128 as in the authors' configuration).
        image_size: resize frames to this many pixels square (area averaging); None keeps the stored 128.
        workers: DataLoader worker processes per training process; None: :func:`default_workers` (min(4, CPUs - 1),
            so that a 2-core laptop gets 1 and torch does not warn of more workers than cores).
        subset: the folder of clips inside the dataset (``real-shot``; the public download also has ``render``).
        video_file: the clip file name (``video_128.npy``).
        split_file: JSON/YAML file ``{train: [ids], val: [...], test: [...]}`` (ids or ``"0000-0099"`` ranges);
            None: the splits of DATASET/manifest.json, else contiguous folder ranges (see model.data.splits).
        val_window: frames of each validation clip, from its first frame; None: the shortest validation clip.
        windows_per_clip: random windows drawn from each training clip per epoch (1 in the paper).
    """

    window: int = field(default=128, metadata=_at_least(2))
    image_size: int | None = field(default=None, metadata=_at_least(8, null=True))
    workers: int | None = field(default=None, metadata=_at_least(0, null=True))
    subset: str = "real-shot"
    video_file: str = "video_128.npy"
    split_file: str | None = None
    val_window: int | None = field(default=None, metadata=_at_least(2, null=True))
    windows_per_clip: int = field(default=1, metadata=_at_least(1))


@dataclass(frozen=True)
class ModelConfig:
    """Which network: ``model.build_model(name, **options)``; optional ImageNet weights for its ResNets."""

    name: str = "pacnet"
    options: dict[str, Any] = field(default_factory=dict)
    backbone_weights: str | None = None


@dataclass(frozen=True)
class OptimConfig:
    """The paper's recipe (supplement Sec. 2.2): AdamW, cosine annealing per epoch, loss x + alpha_v * v."""

    epochs: int = field(default=70, metadata=_at_least(1))
    batch_size: int = field(default=32, metadata=_at_least(1))
    lr: float = field(default=3e-4, metadata=positive())
    weight_decay: float = field(default=2e-3, metadata=non_negative())
    alpha_v: float = field(default=500.0, metadata=non_negative())
    min_lr: float = field(default=0.0, metadata=non_negative())
    grad_clip: float | None = field(default=None, metadata=positive("a number > 0 or null"))

    def __post_init__(self) -> None:
        # A check across two fields: the loader reports the ValueError under the section's key (optim).
        if self.min_lr > self.lr:
            raise ValueError(f"min_lr: expected a number in [0, lr = {self.lr:g}], got {self.min_lr:g}")


@dataclass(frozen=True)
class RunConfig:
    """Seed, device and bookkeeping.

    Attributes:
        seed: seeds the initial weights, the shuffling and the windows (same run, same numbers).
        device: ``auto`` (CUDA if available), ``cpu``, ``cuda`` or ``cuda:N`` (under torchrun: each rank's GPU).
        val_every: validate every N epochs (and after the last).
        checkpoint_every: write RUN/checkpoints/epoch_NNNN.pt every N epochs (RUN/last.pt is written every epoch).
        keep_checkpoints: keep only the newest K epoch files (best.pt and last.pt are kept apart from them);
            None keeps all (each is the size of the model and its optimizer state: 545 MB for PAC-Net).
        val_batch_size: clips per validation batch.
        amp: bfloat16 autocast on CUDA (ignored on CPU).
    """

    seed: int = 0
    device: str = field(default="auto", metadata=check(_is_device, "auto, cpu, cuda or cuda:N"))
    val_every: int = field(default=1, metadata=_at_least(1))
    checkpoint_every: int = field(default=1, metadata=_at_least(1))
    keep_checkpoints: int | None = field(default=3, metadata=_at_least(1, null=True))
    val_batch_size: int = field(default=8, metadata=_at_least(1))
    amp: bool = False


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (saved as RUN/config.yaml and in every checkpoint)."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)

    def to_dict(self) -> dict[str, Any]:
        """-> plain, JSON- and YAML-able data (the inverse of :func:`config_from_dict`)."""
        return dataclasses.asdict(self)


def _model_error(exc: FormatError) -> ModelConfigError:
    """The shared loader's error as the model package's (the same file, dotted key and problem)."""
    return ModelConfigError(exc.source, exc.key, exc.problem)


def config_from_dict(data: Any, source: str | Path = "configuration") -> TrainConfig:
    """Plain data (missing keys take the defaults) -> TrainConfig; a bad or unknown key raises
    :class:`ModelConfigError` (a ModelInputError) naming ``source`` and the dotted key.

    ``model.options`` is a free mapping of names to values: the model checks it when it is built.
    """
    try:
        return core.load_dataclass(TrainConfig, {} if data is None else data, source)
    except FormatError as exc:
        raise _model_error(exc) from None


def read_config_file(path: Path) -> TrainConfig:
    """A YAML config file -> TrainConfig (defaults for what it leaves out; an empty file is all defaults)."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileNotFoundError(f"{path}: config file not found")
    try:
        data = core.read_yaml(path)  # not read_yaml_mapping: a file of comments only (None) means the defaults
    except FormatError as exc:
        raise _model_error(exc) from None
    return config_from_dict(data, path)


def apply_overrides(config: TrainConfig, overrides: Mapping[str, Any],
                    source: str = "command line") -> TrainConfig:
    """``{"optim.lr": 1e-3, "model.options.warmup": 8, ...}`` -> a new config with those values.

    Keys are dotted paths of existing fields (anything under ``model.options`` is free, the model checks it);
    an unknown one raises ModelConfigError naming ``source`` and the key.
    """
    try:
        data = core.apply_overrides(config.to_dict(), overrides, source)
    except FormatError as exc:
        raise _model_error(exc) from None
    return config_from_dict(data, source)


def parse_set(assignments: Sequence[str]) -> dict[str, Any]:
    """``["optim.lr=1e-3", "model.options.warmup=8"]`` (``--set KEY=VALUE``) -> ``{"optim.lr": 0.001, ...}``."""
    try:
        return core.parse_assignments(assignments, "--set")
    except FormatError as exc:
        raise _model_error(exc) from None


def load_config(path: Path | None = None, overrides: Mapping[str, Any] | None = None, *,
                assignments: Sequence[str] = ()) -> TrainConfig:
    """Defaults < YAML file ``path`` < ``assignments`` (``--set KEY=VALUE``) < ``overrides`` (dotted keys,
    only the options actually given)."""
    config = read_config_file(path) if path is not None else TrainConfig()
    if assignments:
        config = apply_overrides(config, parse_set(assignments), "--set")
    return apply_overrides(config, overrides) if overrides else config


def write_config(config: TrainConfig, path: Path) -> None:
    """Save ``config`` as YAML, atomically and durably (MediaError naming the file where it cannot be)."""
    core.write_yaml(Path(path), config)


def config_differences(a: TrainConfig, b: TrainConfig) -> list[str]:
    """Dotted keys whose values differ between two configs (``model.options`` compared key by key)."""
    return core.differing_keys(a, b)
