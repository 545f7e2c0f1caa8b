"""Frame memory while recording: the budget that sizes the frame queues, and glibc malloc tuning.

The queues between each grab thread and its writer are sized by a memory budget (:func:`queue_sizes`,
default min(25 % of RAM, 4 GB)) rather than a frame count: a fixed 48 frames rode out 1.9 s of writer
stall at 1080p25, less than a disk stall lasts. The budget is shared so that both queues absorb the same
seconds (18 s at 1080p25 RAW + 720p30 with 4 GB); the memory is only taken while the writer is behind.

Malloc tuning (a no-op outside glibc):

A 1920x1080 BGR frame is 6.2 MB. By default glibc serves such a block with its own mmap, or returns
freed heap memory to the system once 2 x that is free at the top; either way the next frame's buffer
is fresh memory, and the grab thread pays a page fault per 4 kB page of it (about 1,500 per frame).
Measured on the 2-core test machine (benchmarks/record_bench.py, 1080p25 RAW + 720p30 MJPG, shared with
other jobs), three back-to-back pairs: the 99th percentile of how late the wall grab came after its frame
was due went from 165 to 0 ms, 123 to 31 ms and 10 to 0 ms with the thresholds raised (worst 265 -> 27 ms
in the first pair, where the defaults also lost 2 frames at the simulated device).
The price: the process keeps the memory of its largest queue (``queue_frames`` x frame size) until it exits.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import math
import os
from dataclasses import dataclass

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20
"""Blocks below this come from the heap (32 MB: glibc's largest allowed value on 64-bit; a 4K frame is 25 MB)."""
TRIM_THRESHOLD_BYTES = 1 << 30
"""Free memory at the heap's top is returned to the system only beyond this."""

_done = False


def keep_frame_memory() -> bool:
    """Raise glibc's mmap and trim thresholds for this process (once); -> whether it took effect."""
    global _done
    if _done:
        return True
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to tune
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    ok = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD,
                                                                                TRIM_THRESHOLD_BYTES))
    _done = ok
    log.debug("malloc thresholds for frame buffers %s", "set" if ok else "not accepted")
    return ok


DEFAULT_BUDGET_FRACTION = 0.25
"""The frame queues may take this fraction of the machine's RAM by default ..."""
DEFAULT_BUDGET_CAP_BYTES = 4 << 30
"""... but never more than 4 GB (26 s of stall at 1080p25 RAW + 720p30 alone)."""
MIN_QUEUE_FRAMES = 2


def total_ram_bytes() -> int | None:
    """-> the machine's physical memory, bytes (None where the OS does not say)."""
    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def default_budget_bytes(ram_bytes: int | None) -> int:
    """-> min(25 % of ``ram_bytes``, 4 GB): what the frame queues of one take may hold together."""
    if ram_bytes is None or ram_bytes <= 0:
        return DEFAULT_BUDGET_CAP_BYTES // 4  # unknown RAM: a modest 1 GB
    return int(min(ram_bytes * DEFAULT_BUDGET_FRACTION, DEFAULT_BUDGET_CAP_BYTES))


def frame_bytes(resolution: tuple[int, int]) -> int:
    """(width, height) -> bytes of one grabbed frame: (H, W, 3) uint8 BGR."""
    return int(resolution[0]) * int(resolution[1]) * 3


@dataclass(frozen=True)
class QueueSize:
    """One stream's queue: frames it holds, the seconds of writer stall that is, and the memory it may take."""

    frames: int
    seconds: float
    bytes: int


def queue_sizes(streams: dict[str, tuple[int, float]], budget_bytes: int,
                fixed_frames: int | None = None) -> dict[str, QueueSize]:
    """``{name: (frame bytes, fps)}`` and a memory budget -> each stream's queue.

    The budget is shared so that every queue absorbs the same seconds of stall (a disk that stalls
    stalls both writers): ``seconds = budget / sum(frame bytes x fps)``, ``frames = seconds x fps``
    (at least 2). ``fixed_frames`` (``queue_frames`` set by hand) gives every queue that many instead.
    """
    if fixed_frames is not None:
        return {name: QueueSize(fixed_frames, fixed_frames / fps if fps > 0 else 0.0, fixed_frames * size)
                for name, (size, fps) in streams.items()}
    rate = sum(size * fps for size, fps in streams.values())
    seconds = budget_bytes / rate if rate > 0 else 0.0
    out = {}
    for name, (size, fps) in streams.items():
        frames = max(MIN_QUEUE_FRAMES, math.floor(seconds * fps))
        out[name] = QueueSize(frames, frames / fps if fps > 0 else 0.0, frames * size)
    return out


__all__ = ["DEFAULT_BUDGET_CAP_BYTES", "DEFAULT_BUDGET_FRACTION", "QueueSize", "default_budget_bytes",
           "frame_bytes", "keep_frame_memory", "queue_sizes", "total_ram_bytes"]
