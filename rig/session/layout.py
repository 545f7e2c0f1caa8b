"""Where every derived file of a session lives: the one place that decides output paths.

Per-take results (tracking, the pulse signals, the reduced wall frames, sync) go to
``SESSION/processed/<take>/`` when the session folder is writable. A session on a read-only archive
(raw data on a shared mount) is processed all the same: its results go to ``--work DIR/<session>/``
when given, else to ``DATASET/.work/<session>/``. A *file* where one of these folders should be is a mistake,
not a read-only session: it is refused, naming it, rather than results going elsewhere unnoticed.
"""

from __future__ import annotations

import errno
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from nlos_core.errors import UserError

log = logging.getLogger(__name__)

PROCESSED = "processed"


@dataclass(frozen=True)
class TakePaths:
    """The derived files of one take, all in ``folder``."""

    folder: Path

    @property
    def track_csv(self) -> Path:
        return self.folder / "track.csv"

    @property
    def track_h5(self) -> Path:
        return self.folder / "track.h5"

    @property
    def track_plot(self) -> Path:
        return self.folder / "track_track.png"

    @property
    def ceiling_signal(self) -> Path:
        return self.folder / "ceiling_signal.npy"

    @property
    def wall_signal(self) -> Path:
        return self.folder / "wall_signal.npy"

    @property
    def wall_frames(self) -> Path:
        return self.folder / "wall_frames.npy"

    @property
    def sync_json(self) -> Path:
        return self.folder / "sync.json"

    @property
    def sync_plot(self) -> Path:
        return self.folder / "sync_sync.png"


def not_a_folder(path: Path) -> Path | None:
    """The file (``path`` or one of its parents) that stands where ``path`` needs a folder, or None."""
    for p in (path, *path.parents):
        if p.exists():
            return None if p.is_dir() else p
    return None


def check_output_folders(folders: dict[str, Path]) -> None:
    """Refuse, before any work, output folders that cannot be: a file in the place of one, or a read-only folder.

    ``folders``: how each is named in a message (e.g. ``--out``) -> the folder. Each is created only when none is a
    file, and tried, as :func:`_writable` does (``os.access`` is wrong both ways on some file systems).
    """
    for what, path in folders.items():
        blocker = not_a_folder(Path(path))
        if blocker is not None:
            where = "" if blocker == Path(path) else f"{blocker} "
            raise UserError(f"{what} {path}: {where}is a file, expected a folder")
    for what, path in folders.items():
        try:
            Path(path).mkdir(parents=True, exist_ok=True)
            probe = Path(path) / f".write-probe-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise UserError(f"{what} {path}: cannot be written ({exc.strerror or exc})") from None


def _writable(folder: Path) -> bool:
    """Whether files can be created in ``folder`` (created if missing): tried, since ``os.access`` says yes to root
    on a read-only mount's files and no on some network file systems that would accept the write."""
    blocker = not_a_folder(folder)
    if blocker is not None:
        raise UserError(f"{blocker}: is a file, expected a folder (for per-take results: move the file away, or "
                        "give --work DIR)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
        return True
    except OSError as exc:
        if exc.errno in (errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOENT, errno.ENOTDIR):
            return False
        raise UserError(f"{folder}: cannot be written ({exc.strerror or exc})") from exc


@dataclass(frozen=True)
class SessionLayout:
    """The derived-file folders of one session.

    Attributes:
        session: the session folder as the user typed it.
        root: the folder holding ``<take>/`` result folders.
    """

    session: Path
    root: Path

    def take(self, name: str) -> TakePaths:
        return TakePaths(self.root / name)


def session_layout(session: Path, name: str, *, work: Path | None = None, dataset: Path | None = None
                   ) -> SessionLayout:
    """Decide where a session's derived files go (see the module docstring); the folder is created."""
    session = Path(session)
    if work is not None:
        root = Path(work) / name
        if not _writable(root):
            raise UserError(f"--work {work}: cannot create {root} (choose a writable folder)")
        return SessionLayout(session, root)
    default = session / PROCESSED
    if _writable(default):
        return SessionLayout(session, default)
    if dataset is None:
        raise UserError(f"{session} is read-only: its results cannot go to {default}; give --work DIR")
    root = Path(dataset) / ".work" / name
    if not _writable(root):
        raise UserError(f"{session} is read-only and {root} cannot be created: give --work DIR")
    log.warning("%s is read-only: its per-take results go to %s", session, root)
    return SessionLayout(session, root)
