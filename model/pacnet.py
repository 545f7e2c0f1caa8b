"""PAC-Net (paper Sec. 4, supplement Sec. 2): propagate with difference frames, calibrate with raw frames.

Per frame T: ``h~ = P-GRU(ResNet_P(I_T - I_{T-1}), h)`` (propagate; skipped at the very first frame,
which has no predecessor), then ``h = C-GRU(ResNet_C(I_T), h~)`` (calibrate), and the position is
``decoder(h)`` with the decoder 128 -> 64 -> ReLU -> 2. A Warm-up PAC-Cell runs over the first W frames
from a zero state; its final state starts the Tracking PAC-Cell, whose outputs alone are returned
(and supervised).

Two forms of one function: :meth:`PACNet.forward` encodes all frames of a clip at once and then runs
the recurrence (training, evaluation); :class:`OnlinePACNet` takes one frame at a time and keeps the
state between calls (live tracking). Axis order: (batch, time, channel, y, x); positions (batch, time, 2).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from model.errors import ModelInputError
from model.resnet import ResNet, check_width, resnet18, resnet34, resnet50

_BACKBONES = {"resnet18": resnet18, "resnet34": resnet34, "resnet50": resnet50}


def backbone(name: str, features: int, width: int = 64) -> ResNet:
    """ResNet name, output features, base width (64: torchvision's) -> the encoder."""
    try:
        build = _BACKBONES[name]
    except KeyError:
        raise ValueError(f"unknown backbone {name!r} (expected one of {', '.join(_BACKBONES)})") from None
    return build(num_outputs=features, width=width)


def check_encoder_batch(encoder: ResNet, images: Tensor, where: str, count: str) -> None:
    """(N, 3, H, W) images about to enter ``encoder`` -> ModelInputError when, in training mode, its BatchNorms
    would see a single value per channel (one image whose last feature map is 1 x 1 px), which torch refuses.

    ``where`` names the encoder (e.g. "PAC-Net's Warm-up PAC-Cell P-encoder"), ``count`` where the N images
    come from (e.g. "batch 1 x 1 difference frames").
    """
    if not encoder.training:
        return
    rows, cols = encoder.last_feature_px(images.shape[-2], images.shape[-1])
    if images.shape[0] * rows * cols == 1:
        raise ModelInputError(
            f"{where} would get a single {images.shape[-2]} x {images.shape[-1]} px image in training mode "
            f"({count}), whose last feature map is 1 x 1 px: BatchNorm cannot normalise one value per channel "
            "by batch statistics. Use a batch of at least 2 clips, more frames per stage (e.g. warm-up W >= 3), "
            "images larger than 32 px, or the model in eval mode")


class PACCell(nn.Module):
    """A P-Cell (ResNet on the difference frame, GRU cell) and a C-Cell (ResNet on the raw frame, GRU cell)."""

    def __init__(self, hidden: int = 128, backbone_name: str = "resnet18", backbone_width: int = 64,
                 name: str = "PAC-Cell") -> None:
        super().__init__()
        self.name = name
        self.p_encoder = backbone(backbone_name, hidden, backbone_width)
        self.c_encoder = backbone(backbone_name, hidden, backbone_width)
        self.p_gru = nn.GRUCell(hidden, hidden)
        self.c_gru = nn.GRUCell(hidden, hidden)

    def run(self, frames: Tensor, h: Tensor, previous: Tensor | None) -> tuple[Tensor, Tensor]:
        """(B, T, 3, H, W) frames, (B, hidden) state, (B, 3, H, W) frame before them or None
        -> (B, T, hidden) state after each frame, (B, hidden) final state. Encoders run on all frames at once."""
        B, T = frames.shape[:2]
        before = frames[:, :-1] if previous is None else torch.cat([previous[:, None], frames[:, :-1]], dim=1)
        diffs = frames[:, 1:] - before if previous is None else frames - before
        if self.training:
            check_encoder_batch(self.c_encoder, frames.flatten(0, 1), f"PAC-Net's {self.name} C-encoder",
                                f"batch {B} x {T} frames")
            if diffs.shape[1]:
                check_encoder_batch(self.p_encoder, diffs.flatten(0, 1), f"PAC-Net's {self.name} P-encoder",
                                    f"batch {B} x {diffs.shape[1]} difference frames")
        c_feat = self.c_encoder(frames.flatten(0, 1)).view(B, T, -1)
        p_feat = self.p_encoder(diffs.flatten(0, 1)).view(B, diffs.shape[1], -1) if diffs.shape[1] else None
        states = []
        for t in range(T):
            k = t if previous is not None else t - 1  # index of this frame's difference, -1 for none
            if k >= 0 and p_feat is not None:
                h = self.p_gru(p_feat[:, k], h)
            h = self.c_gru(c_feat[:, t], h)
            states.append(h)
        return torch.stack(states, dim=1), h

    def step(self, frame: Tensor, h: Tensor, previous: Tensor | None) -> Tensor:
        """(B, 3, H, W) frame, (B, hidden) state, previous frame or None -> (B, hidden) new state."""
        if self.training:
            check_encoder_batch(self.c_encoder, frame, f"PAC-Net's {self.name} C-encoder",
                                f"batch {frame.shape[0]} x 1 frame")
        if previous is not None:
            h = self.p_gru(self.p_encoder(frame - previous), h)
        return self.c_gru(self.c_encoder(frame), h)


@dataclass(frozen=True)
class PACNetConfig:
    """PAC-Net's shape (saved with every checkpoint)."""

    hidden: int = 128
    warmup: int = 32
    backbone: str = "resnet18"
    backbone_width: int = 64
    """Channels of the encoders' stem and first stage (64: torchvision's ResNet, whose weights can load)."""

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.warmup < 0:
            raise ValueError(f"hidden must be >= 1 and warmup >= 0, got {self.hidden} and {self.warmup}")
        if self.backbone not in _BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r} (expected one of {', '.join(_BACKBONES)})")
        check_width(self.backbone_width)


class TrackingModel(nn.Module):
    """What every model of :func:`model.build_model` has (PAC-Net, C-Net, P-Net, the CNN baseline).

    ``forward(frames (B, T, 3, H, W) in [0, 1], start_xy (B, 2) | None) -> (B, T - warmup, 2)`` positions in
    route units; ``start_xy`` (the true position at frame ``warmup``) is used only where ``needs_start``.
    """

    model_name: str
    """The name build_model knows it by."""
    model_options: dict[str, Any]
    """JSON-able options: ``build_model(model_name, **model_options)`` rebuilds the same architecture."""
    warmup: int
    """Leading frames of a clip that are not predicted."""
    needs_start: bool
    """Whether forward needs ``start_xy``."""


class PACNet(TrackingModel):
    """(B, T, 3, H, W) frames in [0, 1] -> (B, T - warmup, 2) positions of the tracking stage."""

    model_name = "pacnet"
    needs_start = False

    def __init__(self, config: PACNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or PACNetConfig()
        c = self.config
        self.warmup = c.warmup
        self.model_options = asdict(c)
        self.warmup_cell = PACCell(c.hidden, c.backbone, c.backbone_width, "Warm-up PAC-Cell") if c.warmup > 0 \
            else None
        self.tracking_cell = PACCell(c.hidden, c.backbone, c.backbone_width, "Tracking PAC-Cell")
        self.decoder = nn.Sequential(nn.Linear(c.hidden, 64), nn.ReLU(inplace=True), nn.Linear(64, 2))

    def forward(self, frames: Tensor, start_xy: Tensor | None = None) -> Tensor:
        """``start_xy`` is accepted for a common interface with P-Net and ignored."""
        if frames.ndim != 5 or frames.shape[2] != 3:
            raise ValueError(f"expected frames (B, T, 3, H, W), got {tuple(frames.shape)}")
        W = self.config.warmup
        if frames.shape[1] <= W:
            raise ValueError(f"a clip of {frames.shape[1]} frames has no tracking stage after {W} warm-up frames")
        h = frames.new_zeros(frames.shape[0], self.config.hidden)
        previous = None
        if self.warmup_cell is not None:
            _, h = self.warmup_cell.run(frames[:, :W], h, None)
            previous = frames[:, W - 1]
        states, _ = self.tracking_cell.run(frames[:, W:], h, previous)
        return self.decoder(states)


class OnlinePACNet:
    """One frame in, one position out (None during the warm-up stage); the same function as PACNet.forward."""

    def __init__(self, net: PACNet) -> None:
        self.net = net
        self.reset()

    def reset(self, start_xy: Tensor | None = None) -> None:
        """Start a new clip (``start_xy`` is ignored: PAC-Net does not use it)."""
        self.h: Tensor | None = None
        self.previous: Tensor | None = None
        self.count = 0

    @torch.no_grad()
    def step(self, frame: Tensor) -> Tensor | None:
        """(B, 3, H, W) frame in [0, 1] -> (B, 2) position, or None while warming up."""
        if self.h is None:
            self.h = frame.new_zeros(frame.shape[0], self.net.config.hidden)
        W = self.net.config.warmup
        cell = self.net.warmup_cell if self.count < W else self.net.tracking_cell
        assert cell is not None
        # The first frame of each stage has no difference in the warm-up, and the tracking stage's first
        # difference is with the last warm-up frame.
        previous = self.previous if self.count > 0 else None
        self.h = cell.step(frame, self.h, previous)
        self.previous = frame
        self.count += 1
        return None if self.count <= W else self.net.decoder(self.h)

