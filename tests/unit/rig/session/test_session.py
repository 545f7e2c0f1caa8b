"""rig.session.manifest: the session.yaml schema, its template, and the messages for each kind of mistake."""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml

from calibration.boards import save_board, square_board
from nlos_core.errors import ConfigError, FormatError, UserError
from rig.media.video import CODECS as VIDEO_CODECS
from rig.session.init import init_session, template_text
from rig.session.manifest import CODECS, Session, load_session, referenced_files

Change = Callable[[dict[str, Any]], None]


def minimal_manifest() -> dict[str, Any]:
    """-> the smallest valid manifest: two cameras, a head board, one take."""
    return {
        "name": "unit",
        "room_size_m": [4.0, 3.0],
        "cameras": {
            "wall": {"source": 0, "fps": 25.0, "resolution": [64, 48], "codec": "FFV1",
                     "settings": {"exposure_ms": 20.0, "white_balance_k": 4600}},
            "ceiling": {"source": 1, "fps": 30.0, "resolution": [64, 48], "codec": "MJPG"},
        },
        "boards": {"head": "calibration/head_board.yaml"},
        "takes": [{"name": "walk01", "wall": "raw/walk01/wall.mkv", "ceiling": "raw/walk01/ceiling.avi"}],
    }


def write_session(folder: Path, data: dict[str, Any], *, with_files: bool = True) -> Path:
    """Write ``data`` as folder/session.yaml (and, with ``with_files``, every file it names) -> manifest path."""
    folder.mkdir(parents=True, exist_ok=True)
    manifest = folder / "session.yaml"
    manifest.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    if with_files:
        save_board(folder / "calibration/head_board.yaml", square_board("DICT_4X4_50", 0.08, 0.19))
        takes = data.get("takes")
        for take in takes if isinstance(takes, list) else []:
            for key in ("wall", "ceiling"):
                (folder / take[key]).parent.mkdir(parents=True, exist_ok=True)
                (folder / take[key]).write_bytes(b"placeholder")
    return manifest


def load_error(folder: Path, data: dict[str, Any], require_files: bool = False) -> ConfigError:
    write_session(folder, data)
    with pytest.raises(ConfigError) as info:
        load_session(folder, require_files=require_files)
    return info.value


def test_minimal_manifest_loads_with_paths_resolved_against_the_folder(tmp_path: Path) -> None:
    manifest = write_session(tmp_path / "s", minimal_manifest())
    sess = load_session(tmp_path / "s")
    assert sess.folder == tmp_path / "s"
    assert sess.cameras.wall.fps == 25.0 and sess.cameras.wall.resolution == (64, 48)
    assert sess.path(sess.takes[0].wall) == tmp_path / "s/raw/walk01/wall.mkv"
    assert load_session(manifest) == sess  # the manifest's own path works as well as the folder
    assert [k for k, _ in referenced_files(sess)] == ["boards.head", "takes[0].wall", "takes[0].ceiling"]


def _set(path: str, value: Any) -> Change:
    """-> a change that sets the dotted ``path`` (list items as ``[i]``) of a manifest to ``value``."""

    def change(data: dict[str, Any]) -> None:
        node: Any = data
        parts = path.replace("[", ".").replace("]", "").split(".")
        for part in parts[:-1]:
            node = node[int(part)] if part.isdigit() else node[part]
        last = parts[-1]
        node[int(last) if last.isdigit() else last] = value

    return change


def _delete(path: str) -> Change:
    def change(data: dict[str, Any]) -> None:
        node: Any = data
        *parents, last = path.split(".")
        for part in parents:
            node = node[part]
        del node[last]

    return change


def _add_take(name: str) -> Change:
    def change(data: dict[str, Any]) -> None:
        data["takes"].append({"name": name, "wall": "raw/w2.mkv", "ceiling": "raw/c2.avi"})

    return change


# (change, dotted key named in the message, fragments the message must hold)
MISTAKES: dict[str, tuple[Change, str, tuple[str, ...]]] = {
    "wrong type": (_set("cameras.wall.fps", "fast"), "cameras.wall.fps", ("expected a number", "'fast'")),
    "missing camera": (_delete("cameras.ceiling"), "cameras.ceiling", ("required key is missing",)),
    "negative fps": (_set("cameras.ceiling.fps", -5), "cameras.ceiling.fps", ("expected a frame rate > 0", "-5")),
    "unknown key": (_set("cameras.wall.fsp", 25), "cameras.wall.fsp",
                    ("unknown key", "known keys here:", "fps", "resolution", "codec")),
    "take name with a space": (_set("takes[0].name", "walk 01"), "takes[0].name",
                               ("no spaces", "'walk 01'")),
    "unknown codec": (_set("cameras.wall.codec", "H264"), "cameras.wall.codec",
                      ("expected one of 'FFV1', 'MJPG'", "'H264'")),
    "wrong-length resolution": (_set("cameras.wall.resolution", [64, 48, 3]), "cameras.wall.resolution",
                                ("expected a list of 2 items", "got 3")),
    "resolution not numbers": (_set("cameras.ceiling.resolution", ["64", 48]), "cameras.ceiling.resolution[0]",
                               ("expected a whole number", "'64'")),
    "negative room size": (_set("room_size_m", [4.0, -3.0]), "room_size_m", ("[W > 0, D > 0] metres",)),
    "settings not a mapping": (_set("cameras.wall.settings", "fixed"), "cameras.wall.settings",
                               ("expected a mapping", "'fixed'")),
    "white balance out of range": (_set("cameras.wall.settings.white_balance_k", 50), "cameras.wall.settings."
                                   "white_balance_k", ("1000..15000 K", "50")),
    "roi with zero width": (_set("cameras.wall.pulse_roi_px", [0, 0, 0, 5]), "cameras.wall.pulse_roi_px",
                            ("w > 0",)),
    "two crop shapes": (_set("cameras.wall.crop", {"square_px": [0, 0, 8],
                                                   "quad_px": [[0, 0], [8, 0], [8, 8], [0, 8]]}),
                        "cameras.wall.crop", ("either square_px or quad_px",)),
    "takes not a list": (_set("takes", "walk01"), "takes", ("expected a list",)),
    "wrong format version": (_set("format_version", 2), "format_version", ("expected 1", "2")),
}


@pytest.mark.parametrize("mistake", list(MISTAKES))
def test_each_manifest_mistake_names_file_key_and_expectation(tmp_path: Path, mistake: str) -> None:
    change, key, fragments = MISTAKES[mistake]
    data = minimal_manifest()
    change(data)
    exc = load_error(tmp_path / "s", data)
    message = str(exc)
    assert message.startswith(f"{tmp_path / 's' / 'session.yaml'}: {key}: "), message
    assert exc.key == key
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    assert isinstance(exc, UserError)  # the CLI turns it into a message, not a traceback


def test_duplicate_take_name_is_named(tmp_path: Path) -> None:
    data = minimal_manifest()
    _add_take("walk01")(data)
    message = str(load_error(tmp_path / "s", data))
    assert message.startswith(str(tmp_path / "s" / "session.yaml"))
    assert "takes" in message and "duplicate take name 'walk01'" in message


def test_missing_board_file_is_named_only_when_files_are_required(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    write_session(folder, minimal_manifest())
    (folder / "calibration/head_board.yaml").unlink()
    load_session(folder, require_files=False)
    with pytest.raises(ConfigError) as info:
        load_session(folder)
    message = str(info.value)
    assert message.startswith(f"{folder / 'session.yaml'}: boards.head: ")
    assert f"file {folder / 'calibration/head_board.yaml'} does not exist" in message


def test_missing_take_video_names_the_take_key(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    write_session(folder, minimal_manifest())
    (folder / "raw/walk01/ceiling.avi").unlink()
    with pytest.raises(ConfigError, match=r"takes\[0\]\.ceiling: file .*ceiling\.avi does not exist"):
        load_session(folder)


def test_invalid_yaml_names_the_line(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "session.yaml").write_text("name: t\nroom_size_m: [4, 3]\ncameras:\n  wall:\n    fps: 25\n"
                                         "   resolution: [64, 48]\n", encoding="utf-8")
    with pytest.raises(FormatError) as info:
        load_session(folder)
    message = str(info.value)
    assert message.startswith(f"{folder / 'session.yaml'}: is not valid YAML at line 6"), message


def test_top_level_not_a_mapping(tmp_path: Path) -> None:
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "session.yaml").write_text("- just\n- a list\n", encoding="utf-8")
    with pytest.raises(FormatError, match="expected a mapping of keys at the top level, got a list of 2 items"):
        load_session(folder)


def test_missing_session_folder_says_so_and_how_to_create_one(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as info:
        load_session(tmp_path / "nowhere")
    message = str(info.value)
    assert str(tmp_path / "nowhere") in message
    assert "no such session folder" in message and "rig init" in message


def test_folder_without_manifest_says_so(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"has no session\.yaml"):
        load_session(tmp_path)


def test_take_lookup_names_known_takes(tmp_path: Path) -> None:
    write_session(tmp_path / "s", minimal_manifest())
    sess = load_session(tmp_path / "s")
    assert sess.take("walk01").ceiling == Path("raw/walk01/ceiling.avi")
    with pytest.raises(ConfigError, match=r"no take named 'walk02' \(takes: walk01\)"):
        sess.take("walk02")


# ------------------------------------------------------------------------------------------ template


def test_template_loads_without_files(tmp_path: Path) -> None:
    (tmp_path / "session.yaml").write_text(template_text(), encoding="utf-8")
    sess = load_session(tmp_path, require_files=False)
    assert sess.cameras.wall.fps == 25.0 and sess.cameras.wall.codec == "RAW"
    assert sess.cameras.ceiling.fps == 30.0
    assert not sess.cameras.wall.settings.auto_exposure and not sess.cameras.wall.allow_auto_exposure
    assert sess.takes == ()
    assert sess.calibration.ceiling_intrinsics is None and sess.calibration.room is None
    assert sess.boards.head == Path("calibration/head_board.yaml")
    assert sess.boards.floor == Path("calibration/floor_board.yaml")
    assert sess.boards.charuco == Path("calibration/charuco_board.yaml")


def _schema_keys(cls: type) -> set[str]:
    """-> every key of the dataclass schema ``cls``, recursively, as bare names."""
    keys: set[str] = set()
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        keys.add(f.name)
        for tp in _dataclasses_in(hints[f.name]):
            keys |= _schema_keys(tp)
    return keys


def _dataclasses_in(tp: Any) -> list[type]:
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return [tp]
    return [inner for arg in typing.get_args(tp) for inner in _dataclasses_in(arg)]


def test_template_explains_every_schema_key_in_a_comment() -> None:
    lines = template_text().splitlines()
    for key in sorted(_schema_keys(Session)):
        mentions = [line for line in lines if f"{key}:" in line]
        assert mentions, f"template never mentions {key}"
        # Explained: the key sits in a comment, or a comment follows it on its line.
        assert any("#" in line for line in mentions), f"template has no comment for {key}"


def test_template_names_the_codecs_and_what_they_mean() -> None:
    text = template_text()
    for codec in CODECS:
        assert codec in text
    assert "lossless" in text and "lossy" in text
    assert set(VIDEO_CODECS) <= set(CODECS)


def test_init_then_load_with_files_required(tmp_path: Path) -> None:
    init_session(tmp_path / "lab01")
    sess = load_session(tmp_path / "lab01", require_files=True)
    assert sess.name == "lab01"
