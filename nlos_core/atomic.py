"""The one way a finished file is written: a temporary name beside it, fsync, rename, fsync of the folder.

A reader therefore sees either the old file or the whole new one, never a half-written file under the final
name, also after a crash or power loss. Writers that need a path (``np.save``, h5py, ``savemat``, matplotlib)
use :func:`atomic_path`; text and bytes go through :func:`atomic_write`. A failed write (full disk, no
permission) raises :class:`~nlos_core.errors.MediaError` naming the file, and leaves no temporary file.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from nlos_core.errors import MediaError


def partial_path(path: Path) -> Path:
    """``DIR/name.ext`` -> ``DIR/.name.partial.ext``: hidden, and keeps the suffix writers infer formats from."""
    path = Path(path)
    return path.with_name(f".{path.stem}.partial{path.suffix}")


def fsync_folder(folder: Path) -> None:
    """Make a rename or new file in ``folder`` durable (a no-op where folders cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems refuse fsync on a folder; the rename itself is still atomic
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as fh:
        os.fsync(fh.fileno())


def _why(exc: OSError) -> str:
    return exc.strerror or str(exc)


def commit_partial(tmp: Path, path: Path) -> None:
    """Move the finished file ``tmp`` (written by the caller, e.g. a streaming writer) to ``path`` durably.

    For writers that stream into :func:`partial_path` themselves and cannot use :func:`atomic_path`. On a
    failure ``tmp`` is removed and MediaError names ``path``.
    """
    path = Path(path)
    try:
        _fsync_file(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        discard_partial(tmp)
        raise MediaError(f"{path}: cannot be written ({_why(exc)})") from exc
    fsync_folder(path.parent)


def discard_partial(tmp: Path) -> None:
    """Remove an unfinished temporary file, if there is one (errors ignored: this runs while handling another)."""
    with contextlib.suppress(OSError):
        Path(tmp).unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path to write ``path``'s content to; on success it replaces ``path`` durably.

    The temporary path is :func:`partial_path` (same folder, same suffix). On any exception the temporary
    file is removed and ``path`` is left as it was; an OSError (full disk, no permission) becomes MediaError.
    """
    path = Path(path)
    tmp = partial_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        commit_partial(tmp, path)
    except OSError as exc:
        raise MediaError(f"{path}: cannot be written ({_why(exc)})") from exc
    finally:
        discard_partial(tmp)


def atomic_write(path: Path, data: str | bytes) -> None:
    """Write text (UTF-8) or bytes to ``path`` atomically and durably."""
    with atomic_path(path) as tmp:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)


def replace_folder(src: Path, dst: Path) -> None:
    """Move the finished folder ``src`` to ``dst`` (same file system) and make the rename durable."""
    try:
        os.replace(src, dst)
    except OSError as exc:
        raise MediaError(f"{dst}: cannot be moved into place from {src} ({_why(exc)})") from exc
    fsync_folder(Path(dst).parent)
