"""Creating a session folder (``rig init``): a commented ``session.yaml`` from the template and default boards."""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Callable
from importlib import resources
from pathlib import Path

from calibration.boards import CharucoSpec, MarkerBoard, save_board, save_charuco, square_board
from nlos_core.atomic import atomic_write
from nlos_core.errors import UserError
from rig.session.manifest import MANIFEST_NAME, NAME_PATTERN, NAME_RULE

log = logging.getLogger(__name__)

#: Default board files written by :func:`init_session`, relative to the session folder (as in the template).
HEAD_BOARD = Path("calibration/head_board.yaml")
FLOOR_BOARD = Path("calibration/floor_board.yaml")
CHARUCO_BOARD = Path("calibration/charuco_board.yaml")



def template_text() -> str:
    """-> the commented session.yaml template shipped with the package."""
    return resources.files("rig.session").joinpath("templates", MANIFEST_NAME).read_text(encoding="utf-8")


def default_head_board() -> MarkerBoard:
    """-> the contract's example head board: DICT_4X4_50, 0.08 m markers, ids 0..3 at (±0.095, ±0.095) m."""
    return square_board("DICT_4X4_50", 0.08, 0.19, first_id=0)


def default_floor_board() -> MarkerBoard:
    """-> the floor reference board: DICT_4X4_50 ids 10..13 (none shared with the head board), 0.15 m, 0.4 m apart."""
    return square_board("DICT_4X4_50", 0.15, 0.4, first_id=10)


def default_charuco() -> CharucoSpec:
    """-> the ChArUco board: 7 x 5 squares of 0.04 m (fits A4), 0.03 m markers.

    DICT_5X5_100 rather than the boards' 4x4 family, so a ChArUco marker is never read as a head or
    floor marker (and vice versa) when both are in view.
    """
    return CharucoSpec(7, 5, 0.04, 0.03, "DICT_5X5_100")


def init_session(folder: Path, *, name: str | None = None) -> Path:
    """Session folder (created if needed) -> path of the new session.yaml, with calibration/, raw/ and boards.

    ``name`` defaults to the folder's name. Refuses with :class:`UserError` where a session.yaml
    already exists; board files already there are kept, never overwritten.
    """
    folder = Path(folder)
    manifest = folder / MANIFEST_NAME
    session_name = name if name is not None else (folder.name or folder.resolve().name)
    if not NAME_PATTERN.match(session_name):  # refused now, not by every later command
        option = "--name" if name is not None else "the folder's name (or give --name)"
        raise UserError(f"{folder}: {option} {session_name!r} cannot name a session: expected {NAME_RULE}")
    if manifest.exists():
        raise UserError(f"{manifest} already exists: not overwriting it (edit it, or choose a new folder)")
    if folder.exists() and not folder.is_dir():
        raise UserError(f"{folder} exists and is not a folder")
    for sub in ("calibration", "raw"):
        (folder / sub).mkdir(parents=True, exist_ok=True)
    _write_default_boards(folder)
    # The manifest is written last, so a failed init leaves no session.yaml and can simply be rerun.
    atomic_write(manifest, _fill_template(session_name))
    log.info("created session %s", manifest)
    return manifest


def _write_default_boards(folder: Path) -> None:
    writers: tuple[tuple[Path, Callable[[Path], None]], ...] = (
        (HEAD_BOARD, lambda p: save_board(p, default_head_board())),
        (FLOOR_BOARD, lambda p: save_board(p, default_floor_board())),
        (CHARUCO_BOARD, lambda p: save_charuco(p, default_charuco())),
    )
    for rel, write in writers:
        path = folder / rel
        if path.exists():
            log.info("keeping existing board file %s", path)
            continue
        write(path)


def _fill_template(name: str) -> str:
    # A JSON string is a valid YAML double-quoted scalar: names like 2024-05-01 or "yes" stay strings.
    def fill(match: re.Match[str]) -> str:
        value = f"name: {json.dumps(name, ensure_ascii=not name.isprintable())}"
        return value + " " * max(1, len(match.group(0)) - len(value))  # keep the comment column

    text, count = re.subn(r'^name: "" *', fill, template_text(), count=1, flags=re.MULTILINE)
    if count != 1:
        raise RuntimeError("the session template has no top-level `name: \"\"` line")
    return text
