"""Adding a take to ``session.yaml`` without losing the file's comments.

The manifest is edited as text: the new take is appended as a block-style list item under the
top-level ``takes:`` key (``takes: []`` of the template becomes a block list), every other line is
kept as it was. The result is written under a partial name, loaded with
:func:`rig.session.manifest.load_session` (so a take whose files are missing, or a duplicate name, is
refused before session.yaml changes) and only then moved over session.yaml.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path
from typing import Any

import yaml

from nlos_core.config import parse_yaml
from nlos_core.errors import ConfigError
from rig.session.manifest import Session, manifest_path
from rig.session.yamledit import manifest_lock, validate_and_replace

log = logging.getLogger(__name__)

_TAKES_LINE = re.compile(r"^takes:[ \t]*(?P<value>[^#\n]*?)[ \t]*(?P<comment>#[^\n]*)?$", re.MULTILINE)
_TOP_LEVEL_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*[ \t]*:", re.MULTILINE)


def take_entry(name: str, wall: Path, ceiling: Path, *, wall_timestamps: Path | None = None,
               ceiling_timestamps: Path | None = None, subject: str | None = None, outfit: str | None = None,
               notes: str = "") -> dict[str, Any]:
    """-> the manifest mapping of one take (paths as given: relative to the session folder where possible)."""
    entry: dict[str, Any] = {"name": name, "wall": Path(wall).as_posix(), "ceiling": Path(ceiling).as_posix()}
    if wall_timestamps is not None:
        entry["wall_timestamps"] = Path(wall_timestamps).as_posix()
    if ceiling_timestamps is not None:
        entry["ceiling_timestamps"] = Path(ceiling_timestamps).as_posix()
    if subject:
        entry["subject"] = subject
    if outfit:
        entry["outfit"] = outfit
    if notes:
        entry["notes"] = notes
    return entry


def append_take(session: Path, entry: dict[str, Any], *, replace: bool = False) -> Session:
    """Append ``entry`` (see :func:`take_entry`) to the manifest's takes; -> the re-validated Session.

    A take of the same name is refused (ConfigError) unless ``replace``, which drops the old entry
    (the takes list is then rewritten as a block list; comments elsewhere are kept).
    """
    path = manifest_path(Path(session))
    # The session's lock, shared with every other edit of session.yaml (rig preview's regions and settings).
    with manifest_lock(path.parent):
        return _append_locked(path, entry, replace=replace)


def _append_locked(path: Path, entry: dict[str, Any], *, replace: bool) -> Session:
    text = path.read_text(encoding="utf-8")
    data = parse_yaml(text, path) or {}
    takes = data.get("takes") or []
    if not isinstance(takes, list):
        raise ConfigError(path, "takes", f"expected a list of takes, got {type(takes).__name__}")
    names = [t.get("name") for t in takes if isinstance(t, dict)]
    if entry["name"] in names:
        if not replace:
            raise ConfigError(path, "takes", f"a take named {entry['name']!r} is already registered "
                                             f"(choose another name, or replace it explicitly)")
        kept = [t for t in takes if not (isinstance(t, dict) and t.get("name") == entry["name"])]
        new_text = _rewrite_takes(text, [*kept, entry])
    else:
        new_text = _append_entry(text, entry)
    check = parse_yaml(new_text, path) or {}
    if [t.get("name") for t in check.get("takes") or []] != [*[n for n in names if n != entry["name"]],
                                                             entry["name"]]:
        raise RuntimeError(f"{path}: editing the takes list went wrong; session.yaml left unchanged")
    return validate_and_replace(path, new_text)


def _entry_lines(entry: dict[str, Any], indent: str) -> str:
    dumped = yaml.safe_dump([entry], sort_keys=False, default_flow_style=False, allow_unicode=True, width=1000)
    return "".join(f"{indent}{line}\n" for line in dumped.splitlines())


def _takes_block(text: str) -> tuple[re.Match[str], int] | None:
    """-> (the ``takes:`` line match, offset where the takes block ends) or None where there is no such key."""
    match = _TAKES_LINE.search(text)
    if match is None:
        return None
    after = match.end()
    nxt = _TOP_LEVEL_KEY.search(text, after + 1)
    end = len(text) if nxt is None else nxt.start()
    return match, end


def _append_entry(text: str, entry: dict[str, Any]) -> str:
    found = _takes_block(text)
    if found is None:
        sep = "" if text.endswith("\n") or not text else "\n"
        return f"{text}{sep}takes:\n{_entry_lines(entry, '')}"
    match, end = found
    value = match.group("value").strip()
    if value in ("", "[]", "null", "~"):
        comment = match.group("comment") or ""
        if value == "[]" and "none recorded yet" in comment:
            comment = ""
        head = "takes:" + (f"   {comment}" if comment else "")
        if value == "":
            # A block list already: add the entry after its last item line, with the same indentation.
            body = text[match.end():end]
            items = list(re.finditer(r"^(?P<indent>[ \t]*)- ", body, re.MULTILINE))
            indent = items[0].group("indent") if items else ""
            insert = match.end() + _last_content_end(body)
            return text[:insert].rstrip("\n") + "\n" + _entry_lines(entry, indent) + text[insert:].lstrip("\n")
        return text[:match.start()] + head + "\n" + _entry_lines(entry, "") + text[match.end():].lstrip("\n")
    data = parse_yaml(text, "session.yaml") or {}
    return _rewrite_takes(text, [*(data.get("takes") or []), entry])


def _last_content_end(body: str) -> int:
    """Offset just after the last line of ``body`` that is neither blank nor a comment (0 if none)."""
    end = 0
    pos = 0
    for line in body.splitlines(keepends=True):
        pos += len(line)
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            end = pos
    return end


def _rewrite_takes(text: str, takes: list[dict[str, Any]]) -> str:
    """Replace the whole takes value with a block list of ``takes`` (comments in that block are lost)."""
    found = _takes_block(text)
    lines = "".join(_entry_lines(t, "") for t in takes)
    if found is None:
        sep = "" if text.endswith("\n") or not text else "\n"
        return f"{text}{sep}takes:\n{lines}"
    match, end = found
    block = "takes:\n" + lines if takes else "takes: []\n"
    return text[:match.start()] + block + text[end:]


__all__ = ["append_take", "take_entry", "validate_and_replace"]
