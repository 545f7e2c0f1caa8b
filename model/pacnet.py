"""PAC-Net (paper Sec. 4, supplement Sec. 2): propagate with difference frames, calibrate with raw frames.

Per frame T: ``h~ = P-GRU(ResNet_P(I_T - I_{T-1}), h)`` (propagate; skipped at the very first frame,
which has no predecessor), then ``h = C-GRU(ResNet_C(I_T), h~)`` (calibrate), and the position is
``decoder(h)`` with the decoder 128 -> 64 -> ReLU -> 2 (then a Sigmoid by default). A Warm-up PAC-Cell runs
over the first W frames from a zero state; its final state starts the Tracking PAC-Cell, whose outputs alone
are returned (and supervised). The difference between the last warm-up frame and the first tracking frame goes
through the Warm-up PAC-Cell's P-Cell by default, as in the authors' code (``warmup_routing``; the conventions
the paper leaves open are options: :mod:`model.conventions`).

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

from model.conventions import check_choice, decoder, init_linears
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

    def run(self, frames: Tensor, h: Tensor, previous: Tensor | None, lookahead: bool = False
            ) -> tuple[Tensor, Tensor]:
        """(B, T, 3, H, W) frames, (B, hidden) state, (B, 3, H, W) frame before them or None
        -> (B, T, hidden) state after each frame, (B, hidden) final state. Encoders run on all frames at once.

        ``lookahead``: the last of ``frames`` is not this cell's: only its difference with the one before goes
        through this cell's P-Cell, after the last calibration (the authors' warm-up routing), and it is encoded
        with this cell's other difference frames (the same BatchNorm batch as theirs); T counts the others.
        """
        B = frames.shape[0]
        own = frames[:, :-1] if lookahead else frames
        T = own.shape[1]
        diffs = difference_frames(frames, previous)
        first = frames.shape[1] - diffs.shape[1]  # the first frame with a difference (1 at a clip's very first frame)
        if self.training:
            check_encoder_batch(self.c_encoder, own.flatten(0, 1), f"PAC-Net's {self.name} C-encoder",
                                f"batch {B} x {T} frames")
            if diffs.shape[1]:
                check_encoder_batch(self.p_encoder, diffs.flatten(0, 1), f"PAC-Net's {self.name} P-encoder",
                                    f"batch {B} x {diffs.shape[1]} difference frames")
        c_feat = self.c_encoder(own.flatten(0, 1)).view(B, T, -1)
        p_feat = self.p_encoder(diffs.flatten(0, 1)).view(B, diffs.shape[1], -1) if diffs.shape[1] else None
        states = []
        for t in range(T):
            if t >= first and p_feat is not None:
                h = self.p_gru(p_feat[:, t - first], h)
            h = self.c_gru(c_feat[:, t], h)
            states.append(h)
        if lookahead and p_feat is not None:
            h = self.p_gru(p_feat[:, -1], h)
        return torch.stack(states, dim=1), h

    def propagate(self, diff: Tensor, h: Tensor) -> Tensor:
        """(B, 3, H, W) one difference frame, (B, hidden) state -> the state after this cell's P-Cell."""
        return self.p_gru(self.p_encoder(diff), h)


@dataclass(frozen=True)
class PACNetConfig:
    """PAC-Net's shape (saved with every checkpoint)."""

    hidden: int = 128
    warmup: int = 32
    backbone: str = "resnet18"
    backbone_width: int = 64
    """Channels of the encoders' stem and first stage (64: torchvision's ResNet, whose weights can load)."""
    decoder_activation: str = "sigmoid"
    """The decoder's output: ``sigmoid`` (the authors' code), ``tanh`` or ``none`` (model.conventions)."""
    linear_init: str = "normal"
    """``normal``: encoders' fc and decoder linears from N(0, 0.01), as the authors' code; ``torch``: PyTorch's."""
    warmup_routing: str = "warmup"
    """Which P-Cell takes ``I_W - I_{W-1}``: ``warmup`` (the authors' code) or ``tracking``."""

    def __post_init__(self) -> None:
        for key in ("decoder_activation", "linear_init", "warmup_routing"):
            check_choice(key, getattr(self, key))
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
        self.decoder = decoder(c.hidden, c.decoder_activation)
        cells = [cell for cell in (self.warmup_cell, self.tracking_cell) if cell is not None]
        init_linears([m for cell in cells for m in (cell.p_encoder.fc, cell.c_encoder.fc)] + [self.decoder],
                     c.linear_init)

    def forward_chunk(self, frames: Tensor, state: TrackState) -> tuple[Tensor, TrackState]:
        """(B, k, 3, H, W) frames, state -> (B, k', 2) positions of the chunk's tracking-stage frames, new state.

        Each stage's rows go through its own PAC-Cell; the clip's very first frame has no difference frame. The
        tracking stage's first difference frame (with the last warm-up frame) goes through the Warm-up PAC-Cell's
        P-Cell (``warmup_routing="warmup"``, encoded with the warm-up differences when both are in the chunk) or
        the Tracking PAC-Cell's (``"tracking"``).
        """
        B, k = frames.shape[:2]
        h = state.hidden if state.hidden is not None else frames.new_zeros(B, self.config.hidden)
        previous = state.previous
        positions = no_positions(frames)
        route_last = self.warmup_cell is not None and self.config.warmup_routing == "warmup"
        handed_over = False  # the first tracking frame's difference went through the warm-up cell already
        for a, b, warming in stages(state.frames_seen, k, self.warmup):
            if warming:
                assert self.warmup_cell is not None
                handed_over = route_last and b < k  # row b is then the first tracking frame
                _, h = self.warmup_cell.run(frames[:, a:b + 1] if handed_over else frames[:, a:b], h, previous,
                                            lookahead=handed_over)
            else:
                if route_last and not handed_over and previous is not None \
                        and state.frames_seen + a == self.warmup:  # the warm-up ended with the previous chunk
                    assert self.warmup_cell is not None
                    h = self.warmup_cell.propagate(frames[:, a] - previous, h)
                    handed_over = True
                states, h = self.tracking_cell.run(frames[:, a:b], h, None if handed_over else previous)
                positions = self.decoder(states)
            previous = frames[:, b - 1]
        # The state outlives the chunk, whose frames a caller may overwrite (the live tracker's buffer).
        return positions, replace(state, frames_seen=state.frames_seen + k, hidden=h,
                                  previous=frames[:, -1].clone())


class OnlinePACNet(OnlineModel):
    """One frame in, one position out (None during the warm-up stage): :meth:`PACNet.forward_chunk`, chunks of 1."""

    def __init__(self, net: PACNet) -> None:
        super().__init__(net)
