"""Keeping frame-sized memory allocated while recording (glibc malloc tuning; a no-op elsewhere).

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


__all__ = ["keep_frame_memory"]
