"""Raising the scheduling priority of the recorder's threads, where the OS permits it (Linux).

Why: under CPU load the grab threads came late and frames were lost at the device. On the 2-core
test machine with 4 busy processes (benchmarks/record_bench.py, 1080p25 RAW + 720p30 MJPG, 20 s), the
grab at normal priority came up to 616 ms late (99th percentile 203 ms) and lost 23 wall and 8
ceiling frames at the device, and the MJPG writer fell behind and dropped 86 at the queue; with the grab
threads at SCHED_RR and the writers at nice -10 nothing was lost (worst 51 ms late, 99th percentile 0 ms;
benchmarks/README.md has the runs with the load and a writer stall).
A grab thread mostly sleeps, waiting for the next frame: real-time priority costs the machine nothing but
lets it run the moment its frame is due. Linux applies both per thread (a thread id is a task id).
Files replayed as fast as they decode are left at normal priority: that grab never waits, and at
real-time priority it would starve the machine.

Raising needs CAP_SYS_NICE, an ``rtprio`` / ``nice`` limit (``/etc/security/limits.conf``:
``@video - rtprio 20`` and ``@video - nice -10``) or root; where it is refused, the thread keeps its
priority and one warning says so.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
from collections.abc import Iterator
from typing import Literal

log = logging.getLogger(__name__)

Priority = Literal["realtime", "nice", "normal"]

RT_PRIORITY = 10
"""SCHED_RR priority of the grab threads (1-99; low: above every normal task, below the kernel's own)."""
NICE = -10
"""Nice value of the writer threads (and of the grab threads where real-time is refused)."""
SWITCH_INTERVAL_S = 0.001
"""Python's GIL switch interval while recording (default 5 ms): a grab thread waiting for the GIL gets it sooner."""

_warned: set[str] = set()
_lock = threading.Lock()


def _set_nice(tid: int, nice: int) -> str:
    os.setpriority(os.PRIO_PROCESS, tid, nice)
    return f"nice {nice}"


def raise_thread(role: Literal["grab", "write"], mode: Priority, tid: int | None = None) -> str:
    """Raise thread ``tid`` (default: the calling thread) for ``role``; -> what it runs at now, e.g. ``SCHED_RR 10``.

    ``mode`` ``realtime``: a grab thread gets SCHED_RR (else nice -10), a writer nice -10; ``nice``: both
    nice -10; ``normal``: nothing is changed. Refusals are logged once per reason, never raised.
    """
    if mode == "normal":
        return "normal"
    if not sys.platform.startswith("linux"):  # elsewhere a thread id is not a process id setpriority takes
        _warn_once("per-thread priority is set on Linux only")
        return "normal (per-thread priority is set on Linux only)"
    tid = threading.get_native_id() if tid is None else tid
    refused: list[str] = []
    if mode == "realtime" and role == "grab" and hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(tid, os.SCHED_RR, os.sched_param(RT_PRIORITY))
            return f"SCHED_RR {RT_PRIORITY}"
        except OSError as exc:  # EPERM without CAP_SYS_NICE / rtprio limit
            refused.append(f"real-time priority: {exc.strerror or exc}")
    if hasattr(os, "setpriority"):
        try:
            return _set_nice(tid, NICE)
        except OSError as exc:
            refused.append(f"nice {NICE}: {exc.strerror or exc}")
    else:
        refused.append("this OS has no per-thread priority")
    why = "; ".join(refused)
    _warn_once(why)
    return f"normal ({why})"


@contextlib.contextmanager
def recording_thread(mode: Priority) -> Iterator[None]:
    """While active: the calling thread (the recorder's main loop) at nice -10 and a 1 ms GIL switch interval.

    Every thread of the process needs the GIL now and then; one at normal priority that is preempted while
    holding it keeps a real-time grab thread waiting (under a load of 6 the grab still came up to 265 ms
    late with only the grab and writer threads raised). Both are put back on exit.
    """
    if mode == "normal" or not sys.platform.startswith("linux"):
        yield
        return
    tid = threading.get_native_id()
    old_interval = sys.getswitchinterval()
    old_nice: int | None = None
    try:
        old_nice = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(old_nice, NICE))
    except (OSError, AttributeError) as exc:  # not permitted, or not this OS: the grab threads warn already
        log.debug("the recorder's main thread keeps its priority (%s)", exc)
        old_nice = None
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        yield
    finally:
        sys.setswitchinterval(old_interval)
        if old_nice is not None:
            with contextlib.suppress(OSError):
                os.setpriority(os.PRIO_PROCESS, tid, old_nice)


def _warn_once(why: str) -> None:
    with _lock:
        if why in _warned:
            return
        _warned.add(why)
    log.warning("cannot raise the recorder threads' priority (%s): under CPU load the grab may come late and "
                "frames be lost; grant CAP_SYS_NICE or an rtprio/nice limit (see rig/record/priority.py), or "
                "record on a quiet machine", why)


__all__ = ["NICE", "RT_PRIORITY", "SWITCH_INTERVAL_S", "Priority", "raise_thread", "recording_thread"]
