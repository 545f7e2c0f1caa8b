"""PAC-Net (paper Sec. 4, supplement Sec. 2): propagate with difference frames, calibrate with raw frames.

Per frame T: ``h~ = P-GRU(ResNet_P(I_T - I_{T-1}), h)`` (propagate; skipped at the very first frame,
which has no predecessor), then ``h = C-GRU(ResNet_C(I_T), h~)`` (calibrate), and the position is
``decoder(h)`` with the decoder 128 -> 64 -> ReLU -> 2. A Warm-up PAC-Cell runs over the first W frames
from a zero state; its final state starts the Tracking PAC-Cell, whose outputs alone are returned
(and supervised).

One function, :meth:`PACNet.forward_chunk`, runs the recurrence over a chunk of frames from a
:class:`model.tracking.TrackState`: :meth:`PACNet.forward` is one chunk over the whole clip (training,
evaluation), :class:`OnlinePACNet` chunks of one frame (live tracking). Each chunk's frames go through the
encoders at once, then the GRU cells step through them. Axis order: (batch, time, channel, y, x); positions
(batch, time, 2).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
from torch import Tensor, nn

from model.errors import ModelInputError
from model.resnet import ResNet, check_width, resnet18, resnet34, resnet50
from model.tracking import OnlineModel, TrackingModel, TrackState, difference_frames, no_positions, stages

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
        diffs = difference_frames(frames, previous)
        first = T - diffs.shape[1]  # the first frame with a difference (1 at a clip's very first frame)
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
            if t >= first and p_feat is not None:
                h = self.p_gru(p_feat[:, t - first], h)
            h = self.c_gru(c_feat[:, t], h)
            states.append(h)
        return torch.stack(states, dim=1), h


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

    def forward_chunk(self, frames: Tensor, state: TrackState) -> tuple[Tensor, TrackState]:
        """(B, k, 3, H, W) frames, state -> (B, k', 2) positions of the chunk's tracking-stage frames, new state.

        Each stage's rows go through its own PAC-Cell; the tracking stage's first difference frame is with the
        last warm-up frame, and the clip's very first frame has none.
        """
        B = frames.shape[0]
        h = state.hidden if state.hidden is not None else frames.new_zeros(B, self.config.hidden)
        previous = state.previous
        positions = no_positions(frames)
        for a, b, warming in stages(state.frames_seen, frames.shape[1], self.warmup):
            cell = self.warmup_cell if warming else self.tracking_cell
            assert cell is not None
            states, h = cell.run(frames[:, a:b], h, previous)
            previous = frames[:, b - 1]
            if not warming:
                positions = self.decoder(states)
        # The state outlives the chunk, whose frames a caller may overwrite (the live tracker's buffer).
        return positions, replace(state, frames_seen=state.frames_seen + frames.shape[1], hidden=h,
                                  previous=frames[:, -1].clone())


class OnlinePACNet(OnlineModel):
    """One frame in, one position out (None during the warm-up stage): :meth:`PACNet.forward_chunk`, chunks of 1."""

    def __init__(self, net: PACNet) -> None:
        super().__init__(net)
