"""Content digests of files and settings: what a cached result is checked against before it is reused.

A file's digest is the SHA-256 of every byte (a sampled hash would miss a swapped video). Hashing a
video costs a read of it, so digests are remembered per file, keyed by what any rewrite of the file
changes: (device, inode, size, mtime_ns, ctime_ns). ``cp -p``, ``rsync -a`` and ``tar x`` restore an
old mtime but not the inode or ctime, so a swapped file is always hashed afresh. The memory is a small
SQLite file (safe for several processes at once) in ``$NLOS_RIG_CACHE`` or ``~/.cache/nlos-rig``; when it
cannot be written, files are simply hashed every time.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from nlos_core.errors import MediaError

log = logging.getLogger(__name__)

_BLOCK = 1 << 20
_SCHEMA = ("CREATE TABLE IF NOT EXISTS digests (path TEXT PRIMARY KEY, dev INTEGER, ino INTEGER, size INTEGER, "
           "mtime_ns INTEGER, ctime_ns INTEGER, sha256 TEXT)")


def cache_file() -> Path:
    """Where file digests are remembered (``$NLOS_RIG_CACHE/digests.sqlite``)."""
    explicit = os.environ.get("NLOS_RIG_CACHE")
    if explicit:
        return Path(explicit) / "digests.sqlite"
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "nlos-rig" / "digests.sqlite"


def stat_key(st: os.stat_result) -> tuple[int, int, int, int, int]:
    """What any rewrite of a file changes (device, inode, size, mtime_ns, ctime_ns): equal keys, the same file
    content, as far as this project trusts (a result remembered for a file is reused under it)."""
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


_con_lock = threading.Lock()
_con: tuple[int, Path, sqlite3.Connection] | None = None  # this process's connection, with its pid and file


@contextlib.contextmanager
def _cache() -> Iterator[sqlite3.Connection | None]:
    """The digest cache, one connection per process and cache file, used by one thread at a time (None when it
    cannot be opened: hashing without it).

    Kept open: opening it (and checking its table) cost ~0.3 ms, and a take's stages look up a dozen files. A
    forked child (a ``--jobs`` worker) opens its own: a SQLite connection must not cross a fork.
    """
    global _con
    path = cache_file()
    with _con_lock:
        if _con is None or _con[0] != os.getpid() or _con[1] != path:
            if _con is not None and _con[0] == os.getpid():
                _con[2].close()
            _con = None
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                con = sqlite3.connect(path, timeout=30, check_same_thread=False)
                con.execute(_SCHEMA)
                _con = (os.getpid(), path, con)
            except (OSError, sqlite3.Error) as exc:
                log.debug("digest cache %s unusable (%s): hashing without it", path, exc)
        yield None if _con is None else _con[2]


def hash_bytes_of(path: Path) -> str:
    """SHA-256 of every byte of ``path`` (no cache)."""
    h = hashlib.sha256()
    try:
        with Path(path).open("rb") as fh:
            while block := fh.read(_BLOCK):
                h.update(block)
    except OSError as exc:
        raise MediaError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    return h.hexdigest()


def file_digest(path: Path) -> str:
    """``"sha256:<hex>"`` of the file's content, from the cache when the file is provably unchanged."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise MediaError(f"{path}: cannot be read ({exc.strerror or exc})") from exc
    key = stat_key(st)
    name = str(path.resolve())
    with _cache() as con:
        row = None
        if con is not None:
            with contextlib.suppress(sqlite3.Error):
                row = con.execute("SELECT dev, ino, size, mtime_ns, ctime_ns, sha256 FROM digests WHERE path = ?",
                                  (name,)).fetchone()
    if row is not None and tuple(row[:5]) == key:
        return f"sha256:{row[5]}"
    digest = hash_bytes_of(path)  # not holding the cache: other threads look theirs up meanwhile
    if stat_key(path.stat()) == key:  # not rewritten while it was read
        _remember(name, key, digest)
    return f"sha256:{digest}"


def _remember(name: str, key: tuple[int, int, int, int, int], sha256_hex: str) -> None:
    with _cache() as con:
        if con is not None:
            with contextlib.suppress(sqlite3.Error), con:
                con.execute("INSERT OR REPLACE INTO digests VALUES (?, ?, ?, ?, ?, ?, ?)", (name, *key, sha256_hex))


def remember_digest(path: Path, sha256_hex: str) -> None:
    """Remember ``sha256_hex`` as the digest of ``path`` as it is now (its writer hashed the bytes as it wrote them),
    so that :func:`file_digest` need not read it back. The caller vouches that the file is unchanged since."""
    path = Path(path)
    try:
        key, name = stat_key(path.stat()), str(path.resolve())
    except OSError:
        return
    _remember(name, key, sha256_hex)


def data_digest(data: Any) -> str:
    """``"sha256:<hex>"`` of plain data (settings), as canonical JSON: key order does not matter."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return "sha256:" + hashlib.sha256(text.encode("utf-8")).hexdigest()


def source_digest(modules: tuple[str, ...]) -> str:
    """Digest of the source files of the named modules: a stage's code version, changing with any edit of them."""
    import importlib.util

    h = hashlib.sha256()
    for name in modules:
        spec = importlib.util.find_spec(name)
        origin = spec.origin if spec is not None else None
        if origin is None or not os.path.isfile(origin):
            h.update(f"{name}:missing".encode())
            continue
        h.update(name.encode() + b"\0" + Path(origin).read_bytes())
    return "sha256:" + h.hexdigest()
