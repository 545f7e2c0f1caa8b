"""What every model of :func:`model.build_model` is: one chunk function, and the offline and online forms built on it.

A model implements ``forward_chunk(frames (B, k, 3, H, W), state) -> (positions (B, k', 2), new state)``: it
consumes the next k frames of a clip and returns the positions of those of them past the warm-up stage (the
last k' of the chunk). :class:`TrackState` carries everything a model needs from the frames before the chunk
(recurrent state, the previous frame for difference frames, the frame count, P-Net's running position).

- Offline (training, evaluation): :meth:`TrackingModel.forward` is one chunk over the whole clip.
- Online (live tracking): :class:`OnlineModel` feeds chunks of one frame; ``model.live.OnlineTracker`` feeds
  chunks of ``window`` frames.

Every chunking gives the same trajectory (to float rounding: the encoders see different batches).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn


@dataclass(frozen=True)
class TrackState:
    """A model's memory of a clip between two chunks (a new clip starts from :meth:`TrackingModel.initial_state`).

    Tensors have batch size B, that of the chunks. Models leave the fields they do not use at None.
    """

    frames_seen: int = 0
    """Frames of the clip consumed so far (which stage the next frame is in)."""
    hidden: Tensor | None = None
    """Recurrent state after the last frame: (B, hidden) for PAC-Net, (layers, B, hidden) for a GRU's; None: zeros."""
    previous: Tensor | None = None
    """(B, 3, H, W) the last frame consumed (difference frames); None before the clip's first frame."""
    position: Tensor | None = None
    """(B, 2) P-Net's position at the last predicted frame; None before the first one."""
    start_xy: Tensor | None = None
    """(B, 2) P-Net's true position at frame ``warmup``, where its accumulation starts."""


def check_frames(frames: Tensor, warmup: int) -> None:
    """Raise ValueError unless ``frames`` is (B, T, 3, H, W) with T > warmup."""
    if frames.ndim != 5 or frames.shape[2] != 3:
        raise ValueError(f"expected frames (B, T, 3, H, W), got {tuple(frames.shape)}")
    if frames.shape[1] <= warmup:
        raise ValueError(f"a clip of {frames.shape[1]} frames has no tracking stage after {warmup} warm-up frames")


def check_start(start_xy: Tensor | None, batch: int, model: str) -> Tensor:
    """(B, 2) true start position -> itself; ValueError when it is missing or misshapen."""
    if start_xy is None:
        raise ValueError(f"{model} accumulates velocities from the true initial position: pass start_xy (B, 2), "
                         "the true position at the first predicted frame (route[:, warmup])")
    if start_xy.shape != (batch, 2):
        raise ValueError(f"start_xy: expected shape ({batch}, 2), got {tuple(start_xy.shape)}")
    return start_xy


def stages(frames_seen: int, count: int, warmup: int) -> list[tuple[int, int, bool]]:
    """A chunk of ``count`` frames after ``frames_seen`` -> its rows [a, b) of one stage each: (a, b, warming up)."""
    split = min(count, max(0, warmup - frames_seen))
    return [(a, b, warming) for a, b, warming in ((0, split, True), (split, count, False)) if b > a]


def difference_frames(frames: Tensor, previous: Tensor | None) -> Tensor:
    """(B, k, 3, H, W) frames, (B, 3, H, W) frame before them or None -> (B, k, ...) or, without one, (B, k - 1, ...)
    differences ``I_t - I_{t-1}``, in the frames' memory layout (the live tracker's channels-last)."""
    if previous is None:
        return frames[:, 1:] - frames[:, :-1]
    if frames.shape[1] == 1:
        return frames - previous[:, None]
    # Filled in place rather than concatenated: torch.cat of 5-d tensors drops a channels-last layout.
    diffs = torch.empty_like(frames)
    diffs[:, :1] = frames[:, :1] - previous[:, None]
    diffs[:, 1:] = frames[:, 1:] - frames[:, :-1]
    return diffs


def no_positions(frames: Tensor) -> Tensor:
    """(B, k, 3, H, W) chunk -> (B, 0, 2): what a chunk entirely in the warm-up stage predicts."""
    return frames.new_zeros((frames.shape[0], 0, 2))


class TrackingModel(nn.Module):
    """What every model of :func:`model.build_model` has (PAC-Net, C-Net, P-Net, the CNN baseline).

    ``forward(frames (B, T, 3, H, W) in [0, 1], start_xy (B, 2) | None) -> (B, T - warmup, 2)`` positions in
    route units; ``start_xy`` (the true position at frame ``warmup``) is used only where ``needs_start``.
    Subclasses implement :meth:`forward_chunk`, the one form of their recurrence.
    """

    model_name: str
    """The name build_model knows it by."""
    model_options: dict[str, Any]
    """JSON-able options: ``build_model(model_name, **model_options)`` rebuilds the same architecture."""
    warmup: int
    """Leading frames of a clip that are not predicted."""
    needs_start: bool
    """Whether forward needs ``start_xy``."""

    def initial_state(self, batch: int, start_xy: Tensor | None = None) -> TrackState:
        """Batch size, (B, 2) true position at frame ``warmup`` (kept where ``needs_start``) -> the state before a
        clip's first frame."""
        return TrackState()

    def forward_chunk(self, frames: Tensor, state: TrackState) -> tuple[Tensor, TrackState]:
        """(B, k, 3, H, W) the clip's next frames in [0, 1], the state before them -> (B, k', 2) positions of the
        chunk's last k' frames (those past the warm-up), the state after them."""
        raise NotImplementedError

    def forward(self, frames: Tensor, start_xy: Tensor | None = None) -> Tensor:
        """(B, T, 3, H, W) in [0, 1], (B, 2) | None -> (B, T - warmup, 2): the whole clip as one chunk."""
        check_frames(frames, self.warmup)
        positions, _ = self.forward_chunk(frames, self.initial_state(frames.shape[0], start_xy))
        return positions


class OnlineModel:
    """One frame in, one position out (None during the warm-up stage): the model's chunk function, chunks of 1."""

    def __init__(self, net: TrackingModel) -> None:
        self.net = net
        self.reset()

    def reset(self, start_xy: Tensor | None = None) -> None:
        """Start a new clip; ``start_xy`` (B, 2) is the true position at frame ``warmup`` (only where the model
        ``needs_start``, e.g. P-Net; ignored by the others)."""
        self.start_xy = start_xy
        self.state: TrackState | None = None

    @torch.no_grad()
    def step(self, frame: Tensor) -> Tensor | None:
        """(B, 3, H, W) frame in [0, 1] -> (B, 2) position, or None while warming up."""
        if self.state is None:
            if self.net.needs_start and self.start_xy is None:
                raise ValueError(f"{type(self.net).__name__} starts from the true position at frame "
                                 f"{self.net.warmup}: reset(start_xy=(B, 2) positions) before the first step")
            self.state = self.net.initial_state(frame.shape[0], self.start_xy)
        positions, self.state = self.net.forward_chunk(frame[:, None], self.state)
        return positions[:, 0] if positions.shape[1] else None
