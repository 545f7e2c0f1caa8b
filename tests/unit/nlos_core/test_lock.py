"""The dataset lock against a real second process: refused naming the holder, shared readers, released by a crash."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from nlos_core import lock
from nlos_core.errors import MediaError, UserError
from tests.unit.nlos_core.lock_holder import holder


def test_a_second_writer_is_refused_naming_the_holder_and_a_crash_frees_the_lock(tmp_path: Path) -> None:
    with holder(tmp_path) as proc:
        with pytest.raises(lock.LockBusyError) as exc, lock.exclusive(tmp_path, command="rig process lab-a"):
            pass
        message = str(exc.value)
        assert str(tmp_path) in message and f"pid {proc.pid}" in message
        assert "`rig process lab-b --out ds`" in message and exc.value.exit_code == 75
        with pytest.raises(lock.LockBusyError, match="being written by `rig process lab-b"), lock.shared(tmp_path):
            pass
        proc.send_signal(signal.SIGKILL)  # no cleanup runs: the kernel releases the lock
        proc.wait(timeout=10)
    with lock.exclusive(tmp_path, command="rig process lab-a") as path:
        assert lock.read_holder(tmp_path)["command"] == "rig process lab-a"
        assert path == tmp_path / ".lock"
    assert lock.read_holder(tmp_path) == {}  # released: a later refusal names nobody stale


def test_readers_share_and_keep_a_writer_out(tmp_path: Path) -> None:
    with holder(tmp_path, "sh"), lock.shared(tmp_path) as path:
        assert path == tmp_path / ".lock"
        with pytest.raises(lock.LockBusyError, match="being read"), lock.exclusive(tmp_path, command="w"):
            pass


def test_a_writer_waits_when_asked(tmp_path: Path) -> None:
    with holder(tmp_path, hold_s=0.5):
        start = time.monotonic()
        with lock.exclusive(tmp_path, command="w", wait_s=20):
            assert time.monotonic() - start < 15
    with pytest.raises(UserError, match="wait: expected seconds >= 0"), lock.exclusive(tmp_path, command="w",
                                                                                        wait_s=float("nan")):
        pass


def test_a_file_where_the_folder_should_be_and_a_missing_folder_for_a_reader(tmp_path: Path) -> None:
    (tmp_path / "ds").write_text("not a folder")
    with pytest.raises(MediaError, match="ds: not a folder"), lock.exclusive(tmp_path / "ds", command="w"):
        pass
    with lock.shared(tmp_path / "missing") as path:  # the reader says what is missing itself
        assert path is None
    assert not (tmp_path / "missing").exists()


def test_a_forked_worker_does_not_keep_a_dead_writers_lock(tmp_path: Path) -> None:
    with holder(tmp_path, "fork", hold_s=30) as proc:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10
        while not (tmp_path / "child.pid").is_file() or not (tmp_path / "child.pid").read_text():
            assert time.monotonic() < deadline
            time.sleep(0.02)
        child = int((tmp_path / "child.pid").read_text())
        try:
            os.kill(child, 0)  # still there
            with lock.exclusive(tmp_path, command="w"):
                pass
        finally:
            os.kill(child, signal.SIGKILL)


NO_FLOCK = """
import errno, fcntl, os, sys, time
def no_flock(fd, op):  # a file system without flock (Lustre without -o flock): fcntl's record locks still work
    raise OSError(errno.ENOSYS, os.strerror(errno.ENOSYS))
fcntl.flock = no_flock
from nlos_core import lock
folder, hold_s = sys.argv[1], float(sys.argv[2])
with lock.exclusive(folder, command="rig process lab-b --out ds"):
    with lock.shared(folder):  # the writer's own process opening and closing the lock file again
        pass
    lock.read_holder(folder)
    print("held", flush=True)
    time.sleep(hold_s)
"""


def test_where_flock_is_missing_the_fcntl_lock_keeps_a_second_writer_and_readers_out(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno
    import fcntl
    import subprocess
    import sys

    from tests.unit.nlos_core.lock_holder import REPO

    def no_flock(fd: int, op: int) -> None:
        raise OSError(errno.ENOSYS, os.strerror(errno.ENOSYS))

    monkeypatch.setattr(fcntl, "flock", no_flock)
    proc = subprocess.Popen([sys.executable, "-c", NO_FLOCK, str(tmp_path), "60"], stdout=subprocess.PIPE, text=True,
                            cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        with pytest.raises(lock.LockBusyError, match=f"pid {proc.pid}"), lock.exclusive(tmp_path, command="w"):
            pass
        with pytest.raises(lock.LockBusyError, match="being written by `rig process lab-b"), lock.shared(tmp_path):
            pass
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        with lock.exclusive(tmp_path, command="rig process lab-a"):
            assert lock.read_holder(tmp_path)["command"] == "rig process lab-a"
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
