"""The dataset's ``real_shot/``: the name the authors' loader opens for the clips of ``real-shot/`` (contracts.md).

Two forms, recorded as the manifest's ``alias``:

- ``link`` (the default): a relative symbolic link ``real_shot -> real-shot``, which moves with the dataset;
- ``copy`` (``rig process --alias copy``, for a filesystem without symbolic links: FAT/exFAT drives, some SMB
  shares): a copy of the manifest's clips, brought up to date at the end of every run (clips unchanged since the
  last copy are kept, checked byte for byte against the manifest).

Anything else already named ``real_shot`` (a file, a link elsewhere, a folder rig process did not make) is the
user's: it is refused, naming what it is, before any work, and never deleted.
"""

from __future__ import annotations

import errno
import logging
import os
import shutil
from pathlib import Path
from typing import Any

from nlos_core.digest import hash_bytes_of
from nlos_core.errors import MediaError

log = logging.getLogger(__name__)

ALIAS = "real_shot"
SUBSET = "real-shot"
MODES = ("link", "copy")
_NEW = ".real_shot.partial"
_OLD = ".real_shot.old"


def held_mode(manifest: dict[str, Any] | None) -> str | None:
    """The alias form a dataset's manifest records (None for a dataset from before it was recorded)."""
    mode = (manifest or {}).get("alias")
    return mode if mode in MODES else None


def _is_ours_link(dataset: Path) -> bool:
    path = dataset / ALIAS
    return path.is_symlink() and path.resolve() == (dataset / SUBSET).resolve()


def prepare_alias(dataset: Path, mode: str | None, held: str | None, clips: list[dict[str, Any]]) -> str:
    """Check ``DATASET/real_shot`` before a run -> the form in effect ("link" or "copy"); :func:`finish_alias`
    makes it once the clips are in.

    ``mode`` is what the user asked (None: keep the dataset's ``held`` form, a link for a new dataset); ``clips``
    are the manifest's (a folder holding exactly them, as a copy that followed the link leaves, is ours). Called
    before any heavy work, so a filesystem that refuses links (probed with a dot-named link, removed at once), or a
    file in the way, stops the run at once (MediaError, one line naming the path).
    """
    dataset = Path(dataset)
    effective = mode or held or "link"
    path = dataset / ALIAS
    if path.is_symlink():
        if not _is_ours_link(dataset):
            raise MediaError(f"{path}: a link to {os.readlink(path)}, not to {SUBSET}/ (the authors' loader opens "
                             f"{ALIAS}/ and would read other clips): remove it, and rig process makes it an alias")
    elif path.is_dir():
        if held != "copy" and not is_copy_of(path, clips):
            raise MediaError(f"{path}: a folder that rig process did not make (the manifest records no copy of "
                             f"{SUBSET}/ under that name): move it out of the dataset, and rig process makes "
                             f"{ALIAS}/ an alias of {SUBSET}/")
    elif path.exists():
        raise MediaError(f"{path}: a file, not an alias of {SUBSET}/ (a link unpacked or checked out where links "
                         f"are not supported becomes such a file): remove it; on a filesystem without symbolic "
                         f"links, --alias copy writes a copy of the clips under that name")
    if effective == "link" and not (path.is_symlink() and os.readlink(path) == SUBSET):
        _new_link(dataset).unlink()  # can a link be made here at all? Known now, not after hours of work
    return effective


def finish_alias(dataset: Path, effective: str, clips: list[dict[str, Any]]) -> None:
    """Make ``DATASET/real_shot`` the relative link or the up-to-date copy, once ``real-shot/`` exists."""
    dataset = Path(dataset)
    if not (dataset / SUBSET).is_dir():  # nothing packaged yet: nothing to alias
        return
    path = dataset / ALIAS
    if effective == "copy":
        refresh_copy(dataset, clips)
    elif not (path.is_symlink() and os.readlink(path) == SUBSET):  # absent, absolute (breaks on a move), a copy
        _make_link(path)


def _new_link(dataset: Path) -> Path:
    """A relative link ``DATASET/.real_shot.link -> real-shot`` (MediaError naming real_shot where links fail)."""
    tmp, path = dataset / ".real_shot.link", dataset / ALIAS
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(SUBSET, tmp, target_is_directory=True)
    except OSError as exc:
        hint = (" (this filesystem does not support symbolic links)"
                if exc.errno in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOSYS, errno.EACCES) else "")
        raise MediaError(f"{path}: cannot be made a link to {SUBSET}/: {exc.strerror or exc}{hint}: run again with "
                         f"--alias copy to write a copy of the clips under that name") from None
    return tmp


def _make_link(path: Path) -> None:
    """Make ``path`` a relative link to real-shot/, replacing what rig process had there (a link, its copy)."""
    tmp = _new_link(path.parent)
    old = path.with_name(_OLD)
    try:
        if path.is_dir() and not path.is_symlink():  # rig process's copy: moved away whole, then deleted
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
        os.replace(tmp, path)
    except OSError as exc:
        raise MediaError(f"{path}: cannot be replaced by a link to {SUBSET}/ ({exc.strerror or exc})") from None
    shutil.rmtree(old, ignore_errors=True)


def _copy_current(folder: Path, clip: dict[str, Any]) -> bool:
    """Whether a clip folder of the old copy holds exactly the manifest's files, every byte as recorded."""
    sums: dict[str, str] = clip["sha256"]
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return False
    if names != set(sums):
        return False
    try:
        return all(hash_bytes_of(folder / n) == d for n, d in sums.items())
    except MediaError:
        return False


def is_copy_of(folder: Path, clips: list[dict[str, Any]]) -> bool:
    """Whether ``folder`` holds exactly the clip folders ``clips``, every file as the manifest records it (what
    copying a dataset with its links followed, e.g. ``shutil.copytree`` or ``cp -rL``, makes of the link)."""
    try:
        names = {p.name for p in folder.iterdir()}
    except OSError:
        return False
    return bool(clips) and names == {c["id"] for c in clips} and all(_copy_current(folder / c["id"], c) for c in clips)


def refresh_copy(dataset: Path, clips: list[dict[str, Any]]) -> int:
    """Bring the copy ``DATASET/real_shot/`` up to date with the manifest's ``clips`` -> clip folders copied.

    Built as ``.real_shot.partial`` (clips still current moved over from the old copy) and swapped in whole, so
    ``real_shot/`` never holds a half-copied clip; a failure (a full disk) leaves the old copy and says so.
    """
    dataset = Path(dataset)
    path, new = dataset / ALIAS, dataset / _NEW
    old_copy = path if path.is_dir() and not path.is_symlink() else None
    copied = 0
    try:
        shutil.rmtree(new, ignore_errors=True)
        new.mkdir()
        for clip in clips:
            src, dst = dataset / SUBSET / clip["id"], new / clip["id"]
            if old_copy is not None and _copy_current(old_copy / clip["id"], clip):
                os.replace(old_copy / clip["id"], dst)
            else:
                shutil.copytree(src, dst)
                copied += 1
        old = dataset / _OLD
        shutil.rmtree(old, ignore_errors=True)
        if path.is_symlink():
            path.unlink()
        elif old_copy is not None:
            os.replace(path, old)
        os.replace(new, path)
    except (OSError, shutil.Error) as exc:
        shutil.rmtree(new, ignore_errors=True)
        raise MediaError(f"{path}: the copy of {SUBSET}/ cannot be written ({exc}): rig verify reports it stale "
                         "until a run writes it") from None
    shutil.rmtree(dataset / _OLD, ignore_errors=True)
    return copied


def alias_problems(dataset: Path, clips: list[dict[str, Any]], held: str | None) -> list[str]:
    """What is wrong with ``DATASET/real_shot`` (for ``rig verify``): [] when it is absent, a link to real-shot/,
    or the copy the manifest records (``held`` "copy") holding exactly its clips, every byte as recorded."""
    dataset = Path(dataset)
    path = dataset / ALIAS
    if path.is_symlink():
        if _is_ours_link(dataset):
            return []
        return [f"{path}: not an alias of {SUBSET}/ (a link to {os.readlink(path)}; the authors' loader opens "
                f"{ALIAS}/, and would read other clips): make it a link to it, or remove it"]
    if not path.exists():
        return []
    if not path.is_dir():
        return [f"{path}: not an alias of {SUBSET}/ (a file; the authors' loader opens {ALIAS}/): make it a link "
                f"to it, or remove it"]
    if held != "copy" and not is_copy_of(path, clips):
        return [f"{path}: not an alias of {SUBSET}/ (a folder the manifest records no copy of; the authors' loader "
                f"opens {ALIAS}/, and would read other clips): move it away, and rig process makes the alias"]
    problems = []
    listed = {c["id"]: c for c in clips}
    try:
        present = {p.name for p in path.iterdir()}
    except OSError as exc:
        return [f"{path}: cannot be read ({exc.strerror or exc})"]
    for extra in sorted(present - set(listed)):
        problems.append(f"{path / extra}: not in the manifest (the copy of {SUBSET}/ is stale; the authors' "
                        f"loader would read it): run rig process again")
    for cid, clip in listed.items():
        if cid not in present:
            problems.append(f"{path / cid}: missing from the copy of {SUBSET}/ (stale): run rig process again")
        elif not _copy_current(path / cid, clip):
            problems.append(f"{path / cid}: differs from the manifest (the copy of {SUBSET}/ is stale): run rig "
                            "process again")
    return problems
