"""Online tracking (the paper's real-time pipeline, Fig. 2): frames in one at a time, positions out as they are ready.

:class:`OnlineTracker` wraps a trained model and keeps the recurrent state between frames. The first ``warmup``
frames warm the state up and give no position; every later frame gives one, in route units (``x / W``,
``y / D``): the trajectory the model's offline ``forward`` computes for the same frames (to float rounding).

Two modes of one computation:

- ``batch1``: each frame runs through the encoders at batch 1 as it arrives and its position comes back from
  the same :meth:`OnlineTracker.push` call (lowest latency).
- ``windowed``: frames are collected into windows of ``window`` frames; the encoders (which do not depend on the
  hidden state) run over a whole window as one batch, then the GRU recurrence steps through the window frame by
  frame. A frame's position comes back at most ``window - 1`` frames after it was pushed; throughput on CPU is
  higher because convolutions at batch 4-8 use the cores better than at batch 1. :meth:`OnlineTracker.flush`
  runs a partial window (end of a stream).

Both modes call the model's own chunk function, ``net.forward_chunk(window (1, k, 3, H, W), state)``
(:mod:`model.tracking`), with chunks of 1 or ``window`` frames: the tracker only buffers frames and keeps the
:class:`model.tracking.TrackState` between calls; it has no recurrence of its own.

Frames are ``(3, H, W)`` RGB, float in [0, 1] or uint8 (divided by 255, as the training loader does with
``video_128.npy``), at the size the model was trained on (128 x 128 for the dataset layout).

Models: PAC-Net, C-Net (with or without warm-up), P-Net (give the true start position, ``start_xy``) and the
CNN baseline, all in both modes.

Speed-ups that leave the function unchanged (options, on by default where they measured faster; see
benchmarks/online_tracker.py): BatchNorm folded into the preceding convolution (on a copy of the model),
channels-last memory layout, a preallocated window buffer, ``torch.inference_mode``.
"""

from __future__ import annotations

import copy
import logging
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from model.tracking import TrackingModel, TrackState

log = logging.getLogger(__name__)

MODES: tuple[str, ...] = ("batch1", "windowed")

Position = tuple[int, np.ndarray]
"""(frame index counted from the first frame pushed after a reset, (2,) float32 position in route units)."""


# -- inference-only rewrites -----------------------------------------------------------------------------------


def _folded(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """conv followed by bn (eval statistics) -> one conv with bias computing the same function."""
    assert bn.running_var is not None and bn.running_mean is not None, "BatchNorm without running statistics"
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size,  # type: ignore[arg-type]
                    stride=conv.stride, padding=conv.padding, dilation=conv.dilation,  # type: ignore[arg-type]
                    groups=conv.groups, bias=True, padding_mode=conv.padding_mode,
                    device=conv.weight.device, dtype=conv.weight.dtype)
    bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(scale)
    with torch.no_grad():
        out.weight.copy_(conv.weight.detach() * scale[:, None, None, None])
        assert out.bias is not None
        out.bias.copy_((bias - bn.running_mean) * scale + bn.bias.detach())
    return out


def fold_batchnorm(module: nn.Module) -> int:
    """Fold every BatchNorm2d that directly follows a Conv2d into it, in place (eval only) -> how many.

    Recognises the ResNet layout: attribute pairs ``convN``/``bnN`` of one module and ``Sequential(conv, bn)``
    (the downsample branch). The BatchNorm becomes ``nn.Identity``.
    """
    n = 0
    for child in module.children():
        n += fold_batchnorm(child)
    children = dict(module.named_children())
    if isinstance(module, nn.Sequential):
        for i in range(len(module) - 1):
            conv, bn = module[i], module[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                module[i] = _folded(conv, bn)
                module[i + 1] = nn.Identity()
                n += 1
        return n
    for name, child in children.items():
        if isinstance(child, nn.Conv2d) and name.startswith("conv"):
            norm = children.get("bn" + name[4:])
            if isinstance(norm, nn.BatchNorm2d):
                setattr(module, name, _folded(child, norm))
                setattr(module, "bn" + name[4:], nn.Identity())
                n += 1
    return n


# -- the tracker ----------------------------------------------------------------------------------------------


class OnlineTracker:
    """Frames ``(3, H, W)`` one at a time -> ``[(frame index, (2,) position)]`` as positions become ready.

    Args:
        net: a trained PAC-Net, C-Net, P-Net or CNN baseline (``model.build_model``). It is put in eval mode;
            with ``fold_bn`` the tracker runs on a copy, else on ``net`` itself (moved to ``device``).
        mode: ``"batch1"`` (a position per pushed frame, at once) or ``"windowed"`` (encoders over ``window``
            frames at once; positions at most ``window - 1`` frames late).
        window: frames per encoder batch in windowed mode (>= 1; ignored in batch-1 mode).
        device: torch device to run on.
        start_xy: (2,) true position at the first predicted frame (P-Net only; or give it to :meth:`reset`).
        fold_bn: fold BatchNorm into the convolutions (same function, fewer passes over memory).
        channels_last: run convolutions in the channels-last memory layout.
    """

    def __init__(self, net: nn.Module, *, mode: str = "batch1", window: int = 4, device: str | torch.device = "cpu",
                 start_xy: Sequence[float] | np.ndarray | Tensor | None = None, fold_bn: bool = True,
                 channels_last: bool = True) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
        if isinstance(window, bool) or int(window) < 1:
            raise ValueError(f"window must be an integer >= 1 frame, got {window!r}")
        if not isinstance(net, TrackingModel):
            raise ValueError(f"online tracking supports PAC-Net, C-Net, P-Net and the CNN baseline, "
                             f"not {type(net).__name__}")
        self.mode: str = mode
        self.window = int(window) if mode == "windowed" else 1
        self.device = torch.device(device)
        self.channels_last = bool(channels_last)
        self.model_name: str = net.model_name
        self.warmup = int(net.warmup)
        self.needs_start = bool(net.needs_start)
        net.eval()
        if fold_bn:
            net = copy.deepcopy(net)
            fold_batchnorm(net)
        self.net: TrackingModel = net.to(self.device)
        if self.channels_last:
            self.net.to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        self._shape: tuple[int, int, int] | None = None
        self.reset(start_xy)

    # -- state ---------------------------------------------------------------------------------------------------

    def reset(self, start_xy: Sequence[float] | np.ndarray | Tensor | None = None) -> None:
        """Forget the stream: the next frame pushed is frame 0 of a new warm-up (buffers are kept).

        ``start_xy``: P-Net's (2,) true position at the first predicted frame (frame ``warmup``); kept from the
        constructor or the last reset when not given.
        """
        if start_xy is not None:
            start = torch.as_tensor(np.asarray(start_xy, dtype=np.float32).reshape(-1))
            if start.shape != (2,):
                raise ValueError(f"start_xy: expected a position (x, y) in route units, got shape {tuple(start.shape)}")
            self._start: Tensor | None = start.to(self.device)[None]
        elif not hasattr(self, "_start"):
            self._start = None
        self.frames_in = 0  # frames pushed since the last reset
        self._pending = 0  # frames waiting in the window buffer
        self._state: TrackState | None = None  # made at the first window, once start_xy must be known

    @property
    def latency_frames(self) -> int:
        """Most frames a position can come back after its own frame was pushed (0 in batch-1 mode)."""
        return self.window - 1

    def _allocate(self, shape: tuple[int, int, int]) -> None:
        fmt = torch.channels_last if self.channels_last else torch.contiguous_format
        n = self.window
        with torch.inference_mode():
            self._win = torch.empty((n, *shape), device=self.device).contiguous(memory_format=fmt)
        self._shape = shape

    def _store(self, frame: np.ndarray | Tensor, slot: int) -> None:
        """Copy one frame into window slot ``slot`` as float32 in [0, 1] (uint8 is divided by 255)."""
        src = torch.from_numpy(np.ascontiguousarray(frame)) if isinstance(frame, np.ndarray) else frame
        if src.ndim != 3 or src.shape[0] != 3:
            raise ValueError(f"expected a frame of shape (3, H, W) (RGB, channels first), got {tuple(src.shape)}")
        if src.dtype != torch.uint8 and not src.is_floating_point():
            raise ValueError(f"frames must be uint8 or float in [0, 1], got {src.dtype}")
        shape = (int(src.shape[0]), int(src.shape[1]), int(src.shape[2]))
        if self._shape is None:
            self._allocate(shape)
        elif shape != self._shape:
            raise ValueError(f"frame {self.frames_in} has shape {shape}, earlier frames {self._shape}")
        dst = self._win[slot]
        dst.copy_(src)
        if src.dtype == torch.uint8:
            dst.div_(255.0)

    # -- the computation -----------------------------------------------------------------------------------------

    def push(self, frame: np.ndarray | Tensor) -> list[Position]:
        """One ``(3, H, W)`` frame (float in [0, 1] or uint8) -> the positions that became ready (maybe none)."""
        with torch.inference_mode():
            self._store(frame, self._pending)
            self._pending += 1
            self.frames_in += 1
            if self._pending < self.window:
                return []
            return self._run()

    def flush(self) -> list[Position]:
        """Run the frames still waiting in a partial window -> their positions (end of a stream)."""
        if self._pending == 0:
            return []
        with torch.inference_mode():
            return self._run()

    def _run(self) -> list[Position]:
        """The frames waiting in the window -> the positions of those past the warm-up (the window's last ones)."""
        n, self._pending = self._pending, 0
        state = self._state if self._state is not None else self._initial_state()
        done = state.frames_seen
        positions, self._state = self.net.forward_chunk(self._win[None, :n], state)
        ready = positions.shape[1]
        if not ready:
            return []
        values = positions[0].float().cpu().numpy()
        return [(done + n - ready + i, values[i]) for i in range(ready)]

    def _initial_state(self) -> TrackState:
        """-> the model's state before frame 0 of the stream (ValueError: a model that needs_start has none)."""
        if self.needs_start and self._start is None:
            raise ValueError(f"model {self.model_name!r} starts from the true position at frame {self.warmup}: give "
                             "start_xy to OnlineTracker or reset()")
        return self.net.initial_state(1, self._start)


def track_frames(tracker: OnlineTracker, frames: np.ndarray | Tensor,
                 start_xy: Sequence[float] | np.ndarray | Tensor | None = None) -> np.ndarray:
    """(T, 3, H, W) frames through ``tracker`` (reset first, flushed at the end) -> (T - warmup, 2) positions."""
    tracker.reset(start_xy)
    out: list[Position] = []
    for t in range(frames.shape[0]):
        out += tracker.push(frames[t])
    out += tracker.flush()
    if not out:
        return np.zeros((0, 2), np.float32)
    idx = [k for k, _ in out]
    if idx != list(range(tracker.warmup, tracker.warmup + len(idx))):
        raise RuntimeError(f"positions came back out of order or with gaps: {idx[:8]}")
    return np.stack([p for _, p in out])
