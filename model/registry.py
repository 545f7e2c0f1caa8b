"""Build any of the paper's models by name, and get its online (frame-by-frame) form.

``build_model(name, **options)`` for ``pacnet``, ``cnet``, ``pnet``, ``cnn``. Every model it returns has
``model_name``, ``model_options`` (JSON-able; ``build_model(m.model_name, **m.model_options)`` rebuilds it, as
a checkpoint loader does), ``warmup`` (leading frames not predicted), ``needs_start`` (P-Net wants the true
position at the first predicted frame) and ``forward(frames (B, T, 3, H, W), start_xy (B, 2) | None)
-> (B, T - warmup, 2)``, one chunk over the clip of ``forward_chunk(frames (B, k, 3, H, W), state)
-> ((B, k', 2), state)`` (:mod:`model.tracking`). ``online(net)`` wraps it in the matching one-frame-at-a-time
tracker (chunks of one frame).
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from pathlib import Path
from typing import Protocol

from torch import Tensor, nn

from model.ablations import CNet, CNNBaseline, OnlineCNet, OnlineCNN, OnlinePNet, PNet
from model.conventions import check_choice, is_convention, with_legacy_options
from model.pacnet import OnlinePACNet, PACNet, PACNetConfig
from model.resnet import ResNet, load_backbone_weights
from model.tracking import OnlineModel, TrackingModel

MODEL_NAMES = ("pacnet", "cnet", "pnet", "cnn")
"""The names :func:`build_model` knows, in Table 2's order: ours, then the ablations and the baseline."""

_CLASSES: dict[str, type] = {"pacnet": PACNetConfig, "cnet": CNet, "pnet": PNet, "cnn": CNNBaseline}
_INT_OPTIONS = ("hidden", "warmup", "layers", "backbone_width")


class OnlineTracker(Protocol):
    """One frame in, one position out, state kept between calls."""

    def reset(self, start_xy: Tensor | None = None) -> None: ...

    def step(self, frame: Tensor) -> Tensor | None: ...


def model_option_defaults(name: str) -> dict[str, object]:
    """Model name -> its options and their defaults, e.g. ``{"hidden": 128, "warmup": 32, ...}``."""
    if name not in _CLASSES:
        raise ValueError(f"unknown model {name!r} (expected one of {', '.join(MODEL_NAMES)})")
    params = inspect.signature(_CLASSES[name]).parameters
    return {k: p.default for k, p in params.items()}


def build_model(name: str, **options: object) -> TrackingModel:
    """Model name and options (hidden, warmup, backbone, backbone_width, layers, decoder_activation, linear_init,
    warmup_routing; see each model) -> the untrained model. ``backbone_width`` (default 64, torchvision's ResNet)
    sets the encoders' channels: width, 2w, 4w, 8w. The conventions' defaults follow the authors' code where the
    paper is silent (:mod:`model.conventions`)."""
    allowed = model_option_defaults(name)
    for key, value in options.items():
        if key not in allowed:
            raise ValueError(f"model {name!r} has no option {key!r} (options: {', '.join(allowed)})")
        if is_convention(key):
            try:
                check_choice(key, value)
            except ValueError as exc:
                raise ValueError(f"model {name!r} option {exc}") from None
        if key in _INT_OPTIONS and (isinstance(value, bool) or not isinstance(value, int)):
            raise ValueError(f"model {name!r} option {key!r} must be an integer, got {value!r}")
        if key == "backbone" and not isinstance(value, str):
            raise ValueError(f"model {name!r} option 'backbone' must be a name such as 'resnet18', got {value!r}")
    if name == "pacnet":
        return PACNet(PACNetConfig(**options))  # type: ignore[arg-type]
    net: TrackingModel = _CLASSES[name](**options)
    return net


def saved_options(name: str, options: Mapping[str, object]) -> dict[str, object]:
    """A checkpoint's saved model options -> the options that rebuild the model it was trained as: a convention
    key the checkpoint lacks (written before the key existed) takes the behaviour of that time
    (:data:`model.conventions.LEGACY_OPTIONS`), not today's default."""
    return with_legacy_options(options, model_option_defaults(name))


def online(net: nn.Module) -> OnlineTracker:
    """A built model -> its online form (``reset(start_xy=None)``, ``step(frame (B, 3, H, W)) -> (B, 2) | None``)."""
    if isinstance(net, PACNet):
        return OnlinePACNet(net)
    if isinstance(net, CNet):
        return OnlineCNet(net)
    if isinstance(net, PNet):
        return OnlinePNet(net)
    if isinstance(net, CNNBaseline):
        return OnlineCNN(net)
    if isinstance(net, TrackingModel):
        return OnlineModel(net)
    raise ValueError(f"no online form for {type(net).__name__} (expected one of the models of build_model)")


def backbones(net: nn.Module) -> list[ResNet]:
    """A built model -> its ResNet encoders (e.g. four for PAC-Net with a warm-up stage)."""
    return [m for m in net.modules() if isinstance(m, ResNet)]


def load_pretrained_backbones(net: nn.Module, path: Path) -> int:
    """Load a torchvision ResNet state dict file (ImageNet weights) into every encoder of ``net``; -> how many.

    All but the last linear layer are loaded, names and shapes checked strictly (ValueError naming the file when
    the file is for another ResNet than the model's backbone).
    """
    encoders = backbones(net)
    for encoder in encoders:
        load_backbone_weights(encoder, path)
    return len(encoders)
