"""How many CPUs this process may use."""

from __future__ import annotations

import os


def usable_cpus() -> int:
    """-> the CPUs this process may run on: its affinity (a cluster job's allocation, a taskset), else all of them."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
