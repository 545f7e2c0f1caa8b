"""The take folder a recording writes, and its manifest ``take.json``.

Layout of ``SESSION/raw/<take>/``::

    wall.rawv | wall.mkv | wall.avi         the wall video (codec of cameras.wall.codec; RAW by default)
    ceiling.avi | ceiling.mkv | ...         the ceiling video
    wall_timestamps.csv                     per-frame timestamps (rig.media.timestamps), appended as frames are written
    ceiling_timestamps.csv
    pulses.csv                              host times of every pulse command (rig.pulselight.client)
    take.json                               this manifest: state, streams, settings, pulses, drops
    summary.txt                             the take summary, once finished

``take.json`` is rewritten atomically (and fsynced) as the take goes on. Its ``state`` is
``recording`` while the recorder runs, then ``complete`` (finished and registered in session.yaml),
``failed`` (stopped by an error; what was written is kept) or, as seen by a later command, interrupted:
``recording`` left behind by a process that no longer runs.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from nlos_core.atomic import atomic_write
from nlos_core.errors import ConfigError, UserError
from nlos_core.lock import pid_alive
from nlos_core.version import package_version

log = logging.getLogger(__name__)

TAKE_MANIFEST = "take.json"
SUMMARY_NAME = "summary.txt"
PULSE_LOG = "pulses.csv"
FORMAT = "rig take"
VERSION = 1
State = Literal["recording", "complete", "failed", "interrupted"]


def take_folder(session_folder: Path, take: str) -> Path:
    """-> ``SESSION/raw/<take>``."""
    return Path(session_folder) / "raw" / take


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def new_manifest(take: str, session_folder: Path, **fields: Any) -> dict[str, Any]:
    """-> a fresh take manifest in state ``recording``, owned by this process."""
    now = utc_now()
    data: dict[str, Any] = {
        "format": FORMAT, "version": VERSION, "take": take, "session": str(Path(session_folder).resolve()),
        "state": "recording", "started_utc": now, "updated_utc": now, "finished_utc": None,
        "stop_reason": None, "error": None, "pid": os.getpid(), "host": socket.gethostname(),
        "software": package_version(), "registered": False, "recovered": False,
        "streams": {}, "pulses": [], "preflight": None,
    }
    data.update(fields)
    return data


def write_manifest(folder: Path, data: dict[str, Any]) -> None:
    """Write ``take.json`` atomically and durably; MediaError (naming the file) where it cannot be written."""
    data["updated_utc"] = utc_now()
    atomic_write(Path(folder) / TAKE_MANIFEST, json.dumps(data, indent=2, default=str) + "\n")


def read_manifest(folder: Path) -> dict[str, Any]:
    """-> the take.json of a take folder; ConfigError where it is missing or not a take manifest."""
    path = Path(folder) / TAKE_MANIFEST
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(path, "", "no take manifest here (this folder was not written by `rig record` "
                                    "or `rig import`)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(path, "", f"not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ConfigError(path, "format", f"expected {FORMAT!r}")
    return data


def effective_state(data: dict[str, Any]) -> State:
    """The take's state as seen now: ``recording`` by a process that is gone reads as ``interrupted``."""
    state = data.get("state")
    if state == "recording":
        same_host = data.get("host") == socket.gethostname()
        pid = data.get("pid")
        if same_host and isinstance(pid, int) and pid != os.getpid() and pid_alive(pid):
            return "recording"
        return "interrupted"
    if state in ("complete", "failed", "interrupted"):
        return state
    return "interrupted"


@dataclass(frozen=True)
class UnfinishedTake:
    """A take folder that is not a complete, registered take."""

    name: str
    folder: Path
    state: State
    message: str


def unfinished_takes(session_folder: Path) -> list[UnfinishedTake]:
    """-> every take under ``SESSION/raw/`` whose take.json is not complete-and-registered, with what to do."""
    raw = Path(session_folder) / "raw"
    out: list[UnfinishedTake] = []
    if not raw.is_dir():
        return out
    for folder in sorted(p for p in raw.iterdir() if (p / TAKE_MANIFEST).is_file()):
        try:
            data = read_manifest(folder)
        except ConfigError as exc:
            out.append(UnfinishedTake(folder.name, folder, "interrupted", str(exc)))
            continue
        state = effective_state(data)
        if state == "complete" and data.get("registered"):
            continue
        out.append(UnfinishedTake(folder.name, folder, state, _advice(session_folder, folder.name, state, data)))
    return out


def _advice(session_folder: Path, name: str, state: State, data: dict[str, Any]) -> str:
    recover = f"`rig record {session_folder} --recover {name}`"
    if state == "recording":
        return f"take {name!r} is being recorded right now by process {data.get('pid')}"
    if state == "interrupted":
        return (f"take {name!r} was interrupted (the recorder stopped without finishing it): {recover} keeps the "
                f"frames on disk, trims the timestamps to match and registers it")
    if state == "failed":
        why = data.get("error") or data.get("stop_reason") or "an error"
        return f"take {name!r} failed ({why}): {recover} registers what was written"
    return f"take {name!r} is complete but not in session.yaml: {recover} registers it"


def refuse_existing(session_folder: Path, take: str, registered: bool, overwrite: bool) -> None:
    """Raise UserError where a recording or a registration of ``take`` exists and ``overwrite`` was not asked."""
    folder = take_folder(session_folder, take)
    if overwrite:
        manifest = folder / TAKE_MANIFEST
        if manifest.is_file() and effective_state(read_manifest(folder)) == "recording":
            raise UserError(f"{folder}: take {take!r} is being recorded right now by another process")
        return
    if registered:
        raise UserError(f"take {take!r} is already in {Path(session_folder) / 'session.yaml'}: not overwriting a "
                       f"recording (choose another --take name, or pass --overwrite to replace it)")
    if folder.exists() and any(folder.iterdir()):
        hint = ""
        if (folder / TAKE_MANIFEST).is_file():
            hint = " " + _advice(session_folder, take, effective_state(read_manifest(folder)),
                                 read_manifest(folder)) + ";"
        raise UserError(f"{folder} already holds files:{hint} choose another --take name, or pass --overwrite "
                       f"to replace it")


__all__ = ["PULSE_LOG", "SUMMARY_NAME", "TAKE_MANIFEST", "UnfinishedTake", "effective_state", "new_manifest",
           "read_manifest", "refuse_existing", "take_folder", "unfinished_takes", "utc_now", "write_manifest"]
