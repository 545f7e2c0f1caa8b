"""A second process holding a folder's lock (nlos_core.lock) as another ``rig process`` or reader would: shared by
the lock's unit tests and the dataset's end-to-end tests."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]

HOLD = """
import os, sys, time
from nlos_core import lock
mode, folder, hold_s = sys.argv[1], sys.argv[2], float(sys.argv[3])
ctx = lock.shared(folder) if mode == "sh" else lock.exclusive(folder, command="rig process lab-b --out ds")
with ctx:
    if mode == "fork" and os.fork() == 0:  # a worker process (rig process --jobs) outliving its parent
        open(os.path.join(folder, "child.pid"), "w").write(str(os.getpid()))
        time.sleep(hold_s)
        os._exit(0)
    print("held", flush=True)
    time.sleep(hold_s)
"""


@contextmanager
def holder(folder: Path, mode: str = "ex", hold_s: float = 60.0) -> Iterator[subprocess.Popen[str]]:
    """A second process holding ``folder``'s lock (``ex``, ``sh``, or ``fork``: exclusive, then forking a worker
    that keeps it) until it is killed or ``hold_s`` passed; yields once it holds the lock."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, mode, str(folder), str(hold_s)], stdout=subprocess.PIPE,
                            text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
