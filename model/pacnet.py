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

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from model.resnet import ResNet, resnet18, resnet34, resnet50

_BACKBONES = {"resnet18": resnet18, "resnet34": resnet34, "resnet50": resnet50}


def backbone(name: str, features: int) -> ResNet:
    try:
        return _BACKBONES[name](num_outputs=features)
    except KeyError:
        raise ValueError(f"unknown backbone {name!r} (expected one of {', '.join(_BACKBONES)})") from None


class PACCell(nn.Module):
    """A P-Cell (ResNet on the difference frame, GRU cell) and a C-Cell (ResNet on the raw frame, GRU cell)."""

    def __init__(self, hidden: int = 128, backbone_name: str = "resnet18") -> None:
        super().__init__()
        self.p_encoder = backbone(backbone_name, hidden)
        self.c_encoder = backbone(backbone_name, hidden)
        self.p_gru = nn.GRUCell(hidden, hidden)
        self.c_gru = nn.GRUCell(hidden, hidden)

    def run(self, frames: Tensor, h: Tensor, previous: Tensor | None) -> tuple[Tensor, Tensor]:
        """(B, T, 3, H, W) frames, (B, hidden) state, (B, 3, H, W) frame before them or None
        -> (B, T, hidden) state after each frame, (B, hidden) final state. Encoders run on all frames at once."""
        B, T = frames.shape[:2]
        before = frames[:, :-1] if previous is None else torch.cat([previous[:, None], frames[:, :-1]], dim=1)
        diffs = frames[:, 1:] - before if previous is None else frames - before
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
        if previous is not None:
            h = self.p_gru(self.p_encoder(frame - previous), h)
        return self.c_gru(self.c_encoder(frame), h)


@dataclass(frozen=True)
class PACNetConfig:
    """PAC-Net's shape (saved with every checkpoint)."""

    hidden: int = 128
    warmup: int = 32
    backbone: str = "resnet18"

    def __post_init__(self) -> None:
        if self.hidden < 1 or self.warmup < 0:
            raise ValueError(f"hidden must be >= 1 and warmup >= 0, got {self.hidden} and {self.warmup}")
        if self.backbone not in _BACKBONES:
            raise ValueError(f"unknown backbone {self.backbone!r} (expected one of {', '.join(_BACKBONES)})")


class PACNet(nn.Module):
    """(B, T, 3, H, W) frames in [0, 1] -> (B, T - warmup, 2) positions of the tracking stage."""

    def __init__(self, config: PACNetConfig | None = None) -> None:
        super().__init__()
        self.config = config or PACNetConfig()
        c = self.config
        self.warmup_cell = PACCell(c.hidden, c.backbone) if c.warmup > 0 else None
        self.tracking_cell = PACCell(c.hidden, c.backbone)
        self.decoder = nn.Sequential(nn.Linear(c.hidden, 64), nn.ReLU(inplace=True), nn.Linear(64, 2))

    def forward(self, frames: Tensor) -> Tensor:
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

    def reset(self) -> None:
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


def build_model(name: str, **options: object) -> nn.Module:
    """``pacnet`` (options: hidden, warmup, backbone) -> the model. The ablations are added with their trainer."""
    if name == "pacnet":
        return PACNet(PACNetConfig(**options))  # type: ignore[arg-type]
    raise ValueError(f"unknown model {name!r} (available: pacnet)")
