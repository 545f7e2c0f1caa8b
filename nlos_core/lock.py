"""A folder's lock: one writer at a time, readers only while no writer is at work; released by the OS on a crash.

The lock is ``flock`` on ``FOLDER/.lock`` (the kernel drops it when its holder exits, however it ends, also on
``kill -9``). A writer (:func:`exclusive`) writes who it is into the file (host, pid, command, start time) so that
whoever is refused can say who holds it, and empties the file when done; readers (:func:`shared`) hold it
shared and write nothing. Neither waits unless asked (``wait_s``): a second writer is refused at once with
:class:`LockBusyError` naming the holder.

File systems: on a local disk ``flock`` locks are per open file. On NFS the Linux client emulates ``flock`` with
``fcntl`` byte-range locks, which the server arbitrates (NFSv4, or NLM on v3), so the lock holds across machines,
and a writer opens the file for writing as that emulation needs. On Lustre ``flock`` works only where the client
mounts with ``-o flock`` (``localflock`` makes it local to one node); otherwise it fails with ENOSYS or EINVAL,
and the lock falls back to ``fcntl.lockf``; where that fails too, a writer is refused with a message saying so
(``NLOS_RIG_UNLOCKED=1`` writes without a lock, at the user's own risk), and a reader goes on unlocked.
``fcntl`` locks belong to the process and any close of the file drops them, so a process that holds the lock
never opens the file again: a reader nested in its own writer or reader takes no second lock, and the holder's
record is read through the descriptor already open.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import time
from collections.abc import Iterator
from datetime import datetime, timezone
from pathlib import Path

from nlos_core.errors import MediaError, UserError

log = logging.getLogger(__name__)

LOCK_FILE = ".lock"
_POLL_S = 0.2
# errno values of a file system without (flock) locks: Lustre without -o flock, some FUSE and SMB mounts.
_UNSUPPORTED = {errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP, errno.ENOLCK}
_BUSY = {errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK}
# Lock files this process has open. A forked child (a --jobs worker) closes its copies at once: a flock belongs
# to the open file, which a child would otherwise keep locked after this process died.
_OPEN_FDS: set[int] = set()
# Locks this process holds, by the lock file's (device, inode) -> (fd, shared). The fcntl fallback's record locks
# belong to the process, not to an open file: closing *any* descriptor of the file drops them, so while one is
# held this process must not open and close the file again (a nested reader, or reading the holder record).
_HELD: dict[tuple[int, int], tuple[int, bool]] = {}


def _close_in_child() -> None:
    for fd in _OPEN_FDS:
        with contextlib.suppress(OSError):
            os.close(fd)
    _OPEN_FDS.clear()
    _HELD.clear()


def _file_key(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _held(path: Path) -> tuple[int, bool] | None:
    """This process's own hold on the lock file at ``path`` -> (fd, shared), or None."""
    key = _file_key(path)
    return None if key is None else _HELD.get(key)


@contextlib.contextmanager
def _holding(fd: int, shared: bool) -> Iterator[None]:
    st = os.fstat(fd)
    key = (st.st_dev, st.st_ino)
    _HELD[key] = (fd, shared)
    try:
        yield
    finally:
        _HELD.pop(key, None)


os.register_at_fork(after_in_child=_close_in_child)


def _open(path: Path, flags: int) -> int:
    fd = os.open(path, flags | os.O_CLOEXEC, 0o666)
    _OPEN_FDS.add(fd)
    return fd


def _mine(fd: int) -> bool:
    """Whether ``fd`` is still this process's lock file (not in a forked child, which closed it: the number may
    name another file there by now)."""
    return fd in _OPEN_FDS


def _close(fd: int) -> None:
    if _mine(fd):
        _OPEN_FDS.discard(fd)
        os.close(fd)


class LockBusyError(UserError):
    """The folder is locked by another process (a writer, or readers when a writer asked). Exit code 75
    (EX_TEMPFAIL: try again later)."""

    exit_code = 75


class LockUnsupportedError(UserError):
    """The folder's file system offers no lock at all (neither ``flock`` nor ``fcntl``)."""


def lock_path(folder: Path) -> Path:
    return Path(folder) / LOCK_FILE


def _try_lock(fd: int, shared: bool) -> str | None:
    """One non-blocking attempt -> how the lock is now held ("flock", or "lockf" where flock is not supported),
    or None when another process holds it; LockUnsupportedError (errno kept as the cause) where neither works."""
    op = (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB
    unsupported: list[str] = []
    for how, take in (("flock", fcntl.flock), ("lockf", fcntl.lockf)):
        try:
            take(fd, op)
            return how
        except OSError as exc:
            if exc.errno in _BUSY:
                return None
            if exc.errno not in _UNSUPPORTED:
                raise
            unsupported.append(f"{'fcntl' if how == 'lockf' else how}: {os.strerror(exc.errno or 0)}")
            last = exc
    raise LockUnsupportedError("; ".join(unsupported)) from last


def _unlock(fd: int, how: str) -> None:
    with contextlib.suppress(OSError):
        (fcntl.flock if how == "flock" else fcntl.lockf)(fd, fcntl.LOCK_UN)


def read_holder(folder: Path) -> dict[str, object]:
    """What the current (or last, if it crashed) writer wrote into the lock file; {} when nothing readable."""
    path = lock_path(folder)
    try:
        held = _held(path)
        raw = os.pread(held[0], 1 << 16, 0) if held is not None else path.read_bytes()  # see _HELD
        data = json.loads(raw.decode("utf-8") or "{}")
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return data if isinstance(data, dict) else {}


def describe_holder(holder: dict[str, object]) -> str:
    """A writer's record -> ``"`rig process ...` (pid 12, host lab1, since 2024-05-01T10:00:00+00:00)"``."""
    if not holder:
        return "another process (it left no details)"
    pid, host = holder.get("pid"), holder.get("host")
    where = f"pid {pid}, host {host}, since {holder.get('started_at')}"
    if host == socket.gethostname() and isinstance(pid, int) and not pid_alive(pid):
        where += "; that pid has exited, so a child process of it still holds the lock"
    return f"`{holder.get('command') or '?'}` ({where})"


def pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine (one of another user's counts: it exists)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _who_blocks(fd: int, folder: Path) -> str:
    """Why a lock could not be had: a writer (named from the lock file) or only readers."""
    try:
        how = _try_lock(fd, shared=True)
    except (OSError, LockUnsupportedError):
        how = None
    if how is not None:
        _unlock(fd, how)
        return "it is being read (by rig verify or a trainer opening it)"
    return "it is being written by " + describe_holder(read_holder(folder))


def _acquire(fd: int, folder: Path, shared: bool, wait_s: float, what: str, hint: str) -> str:
    """Take the lock, polling until ``wait_s`` has passed -> how it is held (see :func:`_try_lock`)."""
    if not wait_s >= 0:  # NaN too; inf is "as long as it takes"
        raise UserError(f"{folder}: wait: expected seconds >= 0, got {wait_s}")
    deadline = time.monotonic() + wait_s
    while (how := _try_lock(fd, shared)) is None:
        if time.monotonic() >= deadline:
            waited = f" (waited {wait_s:g} s)" if wait_s > 0 else ""
            tail = f"; {hint}" if hint else ""
            raise LockBusyError(f"{folder}: cannot {what}: {_who_blocks(fd, folder)}{waited}{tail}")
        time.sleep(_POLL_S)
    return how


@contextlib.contextmanager
def exclusive(folder: Path, *, command: str, wait_s: float = 0.0, hint: str = "") -> Iterator[Path]:
    """Hold ``folder``'s lock alone (creating the folder and ``.lock``) -> yields the lock file's path.

    Refused with LockBusyError naming the holder when a writer or reader holds it for longer than ``wait_s``;
    LockUnsupportedError where the file system has no locks (unless ``NLOS_RIG_UNLOCKED=1``).
    """
    folder = Path(folder)
    path = lock_path(folder)
    if folder.exists() and not folder.is_dir():
        raise MediaError(f"{folder}: not a folder (a dataset is a folder: name another one)")
    if (mine := _held(path)) is not None:
        held_as = "being read" if mine[1] else "being written"
        raise LockBusyError(f"{folder}: cannot write it: it is {held_as} by this process (pid {os.getpid()})")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd = _open(path, os.O_RDWR | os.O_CREAT)
    except OSError as exc:
        raise MediaError(f"{path}: cannot create the lock file ({exc.strerror or exc})") from exc
    try:
        try:
            how: str | None = _acquire(fd, folder, shared=False, wait_s=wait_s, what="write it", hint=hint)
        except LockUnsupportedError as exc:
            if os.environ.get("NLOS_RIG_UNLOCKED") != "1":
                raise LockUnsupportedError(
                    f"{path}: this file system offers no file locks ({exc}); on Lustre mount with -o flock, or "
                    "write the dataset on a local disk, or set NLOS_RIG_UNLOCKED=1 to write without a lock "
                    "(then make sure only one writer runs)") from None
            log.warning("%s: no file locks here (%s): writing without a lock (NLOS_RIG_UNLOCKED=1)", path, exc)
            how = None
        if how is not None:
            me = {"host": socket.gethostname(), "pid": os.getpid(), "command": command,
                  "started_at": datetime.now(timezone.utc).isoformat(timespec="seconds")}
            with contextlib.suppress(OSError):  # the record is for messages only; the lock itself is held
                os.ftruncate(fd, 0)
                os.pwrite(fd, (json.dumps(me) + "\n").encode("utf-8"), 0)
        try:
            with _holding(fd, shared=False):
                yield path
        finally:
            if how is not None and _mine(fd):
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, 0)  # nobody holds it any more: a later refusal must not name this run
                _unlock(fd, how)
    finally:
        _close(fd)


@contextlib.contextmanager
def shared(folder: Path, *, wait_s: float = 0.0, hint: str = "") -> Iterator[Path | None]:
    """Hold ``folder``'s lock shared with other readers -> yields the lock file's path (None when unlocked).

    Refused with LockBusyError naming the writer when one holds it for longer than ``wait_s``. A folder where no lock
    file can be made or locked (read-only, a file system without locks) is read without a lock: nobody can be
    writing it through this lock either.
    """
    folder = Path(folder)
    path = lock_path(folder)
    if _held(path) is not None:  # this process writes or reads it already: nobody else can be writing it
        yield path
        return
    fd = None
    for flags in (os.O_RDWR | os.O_CREAT, os.O_RDONLY):
        try:
            fd = _open(path, flags)
            break
        except OSError as exc:
            log.debug("%s: cannot open (%s)", path, exc.strerror or exc)
    if fd is None:
        yield None
        return
    try:
        try:
            how: str | None = _acquire(fd, folder, shared=True, wait_s=wait_s, what="read it", hint=hint)
        except LockUnsupportedError as exc:
            log.warning("%s: no file locks here (%s): reading without a lock", path, exc)
            how = None
        try:
            if how is None:
                yield None
            else:
                with _holding(fd, shared=True):
                    yield path
        finally:
            if how is not None and _mine(fd):
                _unlock(fd, how)
    finally:
        _close(fd)
