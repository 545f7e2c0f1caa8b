"""The ablations and the baseline of the paper's Table 2 (Sec. 5.3), in offline and online forms.

- C-Net: PAC-Net without its P-Cell. Raw frames -> ResNet-34 -> 128 features -> two-layer GRU (hidden 128)
  -> decoder 128 -> 64 -> ReLU -> 2. With ``warmup = W > 0`` a separate warm-up ResNet-34 and two-layer GRU run
  over the first W frames from a zero state and their final hidden state (both layers) starts the tracking GRU
  ("C-Net + Warm-up"); only frames W.. are decoded.
- P-Net: PAC-Net without its C-Cell. Difference frames ``I_t - I_{t-1}`` -> ResNet-34 -> two-layer GRU -> the
  decoder, whose output is the displacement (velocity) from frame t-1 to t. Positions are accumulated from the
  true initial position ``start_xy`` (the position at the first predicted frame), as the paper does to evaluate
  motion information alone; so P-Net needs no warm-up stage (``warmup = 0``, the first output is ``start_xy``).
  With ``warmup = W > 0`` the difference frames of the first W frames still pass through the same GRU (no
  separate warm-up cell) and accumulation starts at frame W, which lets it be scored on the same frames as a
  warmed-up model.
- CNN baseline: each raw frame alone -> ResNet-50 -> 128 features -> the decoder; no recurrence, ``warmup = 0``.

Every model also takes ``decoder_activation`` (``sigmoid``, ``tanh`` or ``none``; default Sigmoid, P-Net's Tanh on
its velocities) and ``linear_init`` (``normal``: N(0, 0.01) for the encoders' fc and the decoder's linears, the
default; ``torch``): the authors' code's conventions where the paper is silent (:mod:`model.conventions`).
Every model takes ``backbone`` (the ResNet) and ``backbone_width`` (its stem and first-stage channels; 64, the
default, is torchvision's ResNet, narrower ones such as 8 train on a CPU but cannot load ImageNet weights).
Every model: ``forward(frames (B, T, 3, H, W) in [0, 1], start_xy (B, 2) | None) -> (B, T - warmup, 2)``
positions in route units, and attributes ``model_name``, ``model_options``, ``warmup``, ``needs_start``.
Each implements its recurrence once, in ``forward_chunk(frames (B, k, 3, H, W), state) -> (positions, state)``
(:mod:`model.tracking`): ``forward`` is one chunk over the clip, the ``Online*`` classes chunks of one frame.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import torch
from torch import Tensor, nn

from model.conventions import check_choice, decoder, init_linears
from model.pacnet import backbone as make_backbone
from model.pacnet import check_encoder_batch
from model.resnet import ResNet
from model.tracking import (
    OnlineModel,
    TrackingModel,
    TrackState,
    check_frames,
    check_start,
    difference_frames,
    no_positions,
    stages,
)

__all__ = ["CNNBaseline", "CNet", "OnlineCNN", "OnlineCNet", "OnlinePNet", "PNet", "check_frames", "check_start",
           "decoder"]


def _check_options(hidden: int, warmup: int, layers: int, decoder_activation: str = "none",
                   linear_init: str = "torch") -> None:
    check_choice("decoder_activation", decoder_activation)
    check_choice("linear_init", linear_init)
    if hidden < 1 or warmup < 0 or layers < 1:
        raise ValueError(f"hidden and layers must be >= 1 and warmup >= 0, got hidden={hidden}, "
                         f"warmup={warmup}, layers={layers}")


def _encode(encoder: ResNet, frames: Tensor, where: str, kind: str = "frames") -> Tensor:
    """(B, T, 3, H, W) -> (B, T, features), all frames through the encoder at once.

    In training mode a single image with a 1 x 1 last feature map raises ModelInputError (BatchNorm refuses it).
    """
    B, T = frames.shape[:2]
    images = frames.flatten(0, 1)
    check_encoder_batch(encoder, images, where, f"batch {B} x {T} {kind}")
    return encoder(images).view(B, T, -1)


class CNet(TrackingModel):
    """(B, T, 3, H, W) raw frames -> (B, T - warmup, 2) positions; a recurrent net without difference frames."""

    model_name = "cnet"
    needs_start = False

    def __init__(self, hidden: int = 128, warmup: int = 32, backbone: str = "resnet34", layers: int = 2,
                 backbone_width: int = 64, decoder_activation: str = "sigmoid", linear_init: str = "normal") -> None:
        super().__init__()
        _check_options(hidden, warmup, layers, decoder_activation, linear_init)
        self.hidden, self.warmup, self.layers = hidden, warmup, layers
        self.model_options: dict[str, Any] = {"hidden": hidden, "warmup": warmup, "backbone": backbone,
                                              "layers": layers, "backbone_width": backbone_width,
                                              "decoder_activation": decoder_activation, "linear_init": linear_init}
        self.warmup_encoder = make_backbone(backbone, hidden, backbone_width) if warmup > 0 else None
        self.warmup_gru = nn.GRU(hidden, hidden, num_layers=layers, batch_first=True) if warmup > 0 else None
        self.encoder = make_backbone(backbone, hidden, backbone_width)
        self.gru = nn.GRU(hidden, hidden, num_layers=layers, batch_first=True)
        self.decoder = decoder(hidden, decoder_activation)
        fcs = [e.fc for e in (self.warmup_encoder, self.encoder) if e is not None]
        init_linears([*fcs, self.decoder], linear_init)

    def forward_chunk(self, frames: Tensor, state: TrackState) -> tuple[Tensor, TrackState]:
        """(B, k, 3, H, W) frames, state -> (B, k', 2) positions of the chunk's tracking-stage frames, new state.

        The warm-up rows go through the warm-up encoder and GRU, whose state (both layers) starts the tracking GRU.
        """
        h = state.hidden
        positions = no_positions(frames)
        for a, b, warming in stages(state.frames_seen, frames.shape[1], self.warmup):
            encoder = self.warmup_encoder if warming else self.encoder
            gru = self.warmup_gru if warming else self.gru
            assert encoder is not None and gru is not None
            where = "C-Net's warm-up encoder" if warming else "C-Net's encoder"
            out, h = gru(_encode(encoder, frames[:, a:b], where), h)
            if not warming:
                positions = self.decoder(out)
        return positions, replace(state, frames_seen=state.frames_seen + frames.shape[1], hidden=h)


class PNet(TrackingModel):
    """(B, T, 3, H, W) frames, (B, 2) true start -> (B, T - warmup, 2) positions accumulated from velocities."""

    model_name = "pnet"
    needs_start = True

    def __init__(self, hidden: int = 128, warmup: int = 0, backbone: str = "resnet34", layers: int = 2,
                 backbone_width: int = 64, decoder_activation: str = "tanh", linear_init: str = "normal") -> None:
        super().__init__()
        _check_options(hidden, warmup, layers, decoder_activation, linear_init)
        self.hidden, self.warmup, self.layers = hidden, warmup, layers
        self.model_options: dict[str, Any] = {"hidden": hidden, "warmup": warmup, "backbone": backbone,
                                              "layers": layers, "backbone_width": backbone_width,
                                              "decoder_activation": decoder_activation, "linear_init": linear_init}
        self.encoder = make_backbone(backbone, hidden, backbone_width)
        self.gru = nn.GRU(hidden, hidden, num_layers=layers, batch_first=True)
        self.decoder = decoder(hidden, decoder_activation)
        init_linears([self.encoder.fc, self.decoder], linear_init)

    def initial_state(self, batch: int, start_xy: Tensor | None = None) -> TrackState:
        """Batch size, (B, 2) true position at frame ``warmup`` (required) -> the state before a clip's first frame."""
        return TrackState(start_xy=check_start(start_xy, batch, "P-Net"))

    def _velocities(self, diffs: Tensor, h: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """(B, n, 3, H, W) difference frames, GRU state -> (B, n, 2) displacements they show, GRU state after."""
        if diffs.shape[1] == 0:
            return diffs.new_zeros(diffs.shape[0], 0, 2), h
        states, h = self.gru(_encode(self.encoder, diffs, "P-Net's encoder", "difference frames"), h)
        return self.decoder(states), h

    def velocities(self, frames: Tensor) -> Tensor:
        """(B, T, 3, H, W) -> (B, T - 1, 2): element k is the displacement from frame k to frame k + 1."""
        return self._velocities(difference_frames(frames, None), None)[0]

    def forward_chunk(self, frames: Tensor, state: TrackState) -> tuple[Tensor, TrackState]:
        """(B, k, 3, H, W) frames, state -> (B, k', 2) positions of the chunk's frames from frame ``warmup`` on,
        new state. The first of them is ``state.start_xy``; each later one adds its frame's displacement."""
        B, k = frames.shape[:2]
        diffs = difference_frames(frames, state.previous)
        first = k - diffs.shape[1]  # chunk row of the first difference (1 at the clip's very first frame)
        v, h = self._velocities(diffs, state.hidden)  # v[:, j - first]: displacement from row j - 1 to row j
        j0 = min(k, max(0, self.warmup - state.frames_seen))  # the chunk's first predicted row
        position = state.position
        # Added up as a cumulative sum from the last known position, so that one chunk over the clip is
        # start + cumsum(v) and chunks of one frame are position + v.
        if j0 == k:
            positions = no_positions(frames)
        elif position is None:  # row j0 is the clip's first predicted frame: the true start
            start = check_start(state.start_xy, B, "P-Net").to(frames.dtype)
            steps = torch.cumsum(v[:, j0 + 1 - first:], dim=1)
            positions = start[:, None] + torch.cat([torch.zeros_like(start)[:, None], steps], dim=1)
        else:
            positions = position[:, None] + torch.cumsum(v[:, j0 - first:], dim=1)
        if positions.shape[1]:
            position = positions[:, -1].clone()  # kept apart from the output, which the caller owns
        return positions, replace(state, frames_seen=state.frames_seen + k, hidden=h,
                                  previous=frames[:, -1].clone(), position=position)


class CNNBaseline(TrackingModel):
    """(B, T, 3, H, W) frames -> (B, T, 2): every frame located on its own (ResNet-50, then the decoder)."""

    model_name = "cnn"
    needs_start = False
    warmup = 0

    def __init__(self, hidden: int = 128, backbone: str = "resnet50", backbone_width: int = 64,
                 decoder_activation: str = "sigmoid", linear_init: str = "normal") -> None:
        super().__init__()
        if hidden < 1:
            raise ValueError(f"hidden must be >= 1, got {hidden}")
        _check_options(hidden, 0, 1, decoder_activation, linear_init)
        self.hidden = hidden
        self.model_options: dict[str, Any] = {"hidden": hidden, "backbone": backbone,
                                              "backbone_width": backbone_width,
                                              "decoder_activation": decoder_activation, "linear_init": linear_init}
        self.encoder = make_backbone(backbone, hidden, backbone_width)
        self.decoder = decoder(hidden, decoder_activation)
        init_linears([self.encoder.fc, self.decoder], linear_init)

    def forward_chunk(self, frames: Tensor, state: TrackState) -> tuple[Tensor, TrackState]:
        """(B, k, 3, H, W) frames, state -> (B, k, 2) their positions, the state with k more frames seen."""
        positions = self.decoder(_encode(self.encoder, frames, "The CNN baseline's encoder"))
        return positions, replace(state, frames_seen=state.frames_seen + frames.shape[1])


class OnlineCNet(OnlineModel):
    """One frame in, one position out (None during the warm-up stage): :meth:`CNet.forward_chunk`, chunks of 1."""

    def __init__(self, net: CNet) -> None:
        super().__init__(net)


class OnlinePNet(OnlineModel):
    """One frame in, one position out (None before frame ``warmup``): :meth:`PNet.forward_chunk`, chunks of 1.

    ``reset(start_xy)`` with the true position (B, 2) at frame ``warmup`` is required before the first step.
    """

    def __init__(self, net: PNet) -> None:
        super().__init__(net)


class OnlineCNN(OnlineModel):
    """One frame in, one position out: :meth:`CNNBaseline.forward_chunk`, chunks of 1."""

    def __init__(self, net: CNNBaseline) -> None:
        super().__init__(net)
