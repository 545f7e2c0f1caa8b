"""Waiting in the main thread for work in other threads or processes, without going deaf to Ctrl-C and SIGTERM.

The kernel may deliver a process's SIGINT or SIGTERM to any of its threads (one of FFmpeg's, a decode thread).
Python runs the signal's handler (KeyboardInterrupt, rig process's SIGTERM handler) in the main thread, and only
when that thread next runs Python code: a main thread blocked in ``future.result()`` with no timeout does not
until the future is done, so a Ctrl-C that landed elsewhere waited for the whole pass (seconds to minutes; seen
as `rig process` running its ceiling pass to the end after SIGTERM, now and then).
"""

from __future__ import annotations

import concurrent.futures
import threading
from typing import TypeVar

T = TypeVar("T")

#: How often a waiting main thread wakes to run pending signal handlers (s): the delay a Ctrl-C can see.
POLL_S = 0.1


def result_of(future: concurrent.futures.Future[T], poll_s: float = POLL_S) -> T:
    """``future.result()``, woken every ``poll_s`` so that a signal's handler runs within that time."""
    while not future.done():
        concurrent.futures.wait([future], timeout=poll_s)
    return future.result()


def joined(thread: threading.Thread, poll_s: float = POLL_S) -> None:
    """``thread.join()``, woken every ``poll_s`` so that a signal's handler runs within that time."""
    while thread.is_alive():
        thread.join(poll_s)
