"""session.yaml's walking area and subjects' head heights, and ``rig check``'s set-up check on them."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from nlos_core.errors import ConfigError
from rig.session.check import check_session
from rig.session.init import init_session
from rig.session.manifest import DEFAULT_HEAD_HEIGHT_M, WALKING_MARGIN_M, default_walking_area_m, load_session

ManifestEditor = Callable[[Path, Callable[[dict[str, Any]], None]], None]


def test_defaults_keep_old_manifests_valid(tmp_path: Path, example_session: Path) -> None:
    init_session(tmp_path / "s")
    fresh = load_session(tmp_path / "s")
    assert fresh.walking_area_m is None and fresh.subjects == {}
    assert fresh.walking_area() == (WALKING_MARGIN_M, WALKING_MARGIN_M, 4.0 - WALKING_MARGIN_M, 3.0 - WALKING_MARGIN_M)
    assert fresh.head_heights_m() == {"": DEFAULT_HEAD_HEIGHT_M}
    example = load_session(example_session)  # written before these keys existed
    assert example.walking_area() == pytest.approx((0.4, 0.4, 2.6, 2.1))
    assert example.head_heights_m() == {"sim-subject": 1.7}
    assert default_walking_area_m((0.7, 3.0)) == (0.0, 0.4, 0.7, 2.6)  # too narrow for the margin: all of it


def test_walking_area_and_head_heights_are_read(tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    def change(data: dict[str, Any]) -> None:
        data["walking_area_m"] = [1.0, 0.5, 3.0, 2.5]
        data["subjects"] = {"alice": {"head_height_m": 1.62}, "bob": {"head_height_m": 1.85}}
        data["takes"].append({**data["takes"][0], "name": "walk02", "subject": "bob"})
        data["takes"].append({**data["takes"][0], "name": "walk03", "subject": "carol"})

    edit_manifest(tiny_session, change)
    sess = load_session(tiny_session)
    assert sess.walking_area() == (1.0, 0.5, 3.0, 2.5)
    assert sess.head_heights_m() == {"alice": 1.62, "bob": 1.85, "carol": DEFAULT_HEAD_HEIGHT_M}


@pytest.mark.parametrize(("key", "value", "expected"), [
    ("walking_area_m", [0.5, 0.5, 4.5, 2.5], "inside the 4 x 3 m room of room_size_m (0 <= x0 < x1 <= 4"),
    ("walking_area_m", [-0.1, 0.5, 3.0, 2.5], "inside the 4 x 3 m room"),
    ("walking_area_m", [3.0, 0.5, 1.0, 2.5], "x0 < x1 and y0 < y1"),
    ("walking_area_m", [1.0, 0.5, ".inf", 2.5], "(finite)"),
    ("walking_area_m", [1.0, 0.5, 3.0], "a list of 4 items"),
    ("subjects", {"alice": {"head_height_m": 3.2}}, "subjects.alice.head_height_m"),
    ("subjects", {"alice": {"height": 1.6}}, "subjects.alice.height"),
])
def test_mistakes_name_the_file_and_the_key(tiny_session: Path, edit_manifest: ManifestEditor, key: str,
                                            value: Any, expected: str) -> None:
    if value and isinstance(value, list) and ".inf" in value:
        value = [float("inf") if v == ".inf" else v for v in value]
    edit_manifest(tiny_session, lambda d: d.update({key: value}))
    with pytest.raises(ConfigError) as err:
        load_session(tiny_session)
    text = str(err.value)
    assert "session.yaml" in text and key in text and expected in text, text
    # rig check: the same one error, no traceback.
    report = check_session(tiny_session)
    assert not report.ok and len(report.errors) == 1 and key in report.format()


def test_check_warns_where_the_ceiling_camera_cannot_measure_the_walking_area(
        tiny_session: Path, edit_manifest: ManifestEditor) -> None:
    # tiny_session's ceiling camera: 64x48 px, f 51 px, 2.8 m over the middle of the 4 x 3 m room.
    report = check_session(tiny_session)
    setup = [p for p in report.warnings if p.ref == "calibration.room"]
    assert [p.key for p in setup] == ["walking_area_m", "boards.head"], report.format()
    view, markers = setup
    assert view.file == tiny_session / "session.yaml" and markers.file == tiny_session / "session.yaml"
    assert "of the walking area [0.40, 0.40, 3.60, 2.60] m at head height 1.7 m is outside the ceiling camera's " \
           "view" in view.message
    assert "the ceiling camera of calibration/room.yaml at x 2.00, y 1.50 m, 2.80 m high, 64x48 px" in view.message
    assert "walking_area_m unset: the room less 0.4 m" in view.message and "alice" in view.message
    assert "the head board's markers (80 mm) are" in markers.message and "smaller than the 15.0 px" in markers.message
    assert report.ok  # warnings only
    assert "walking area [0.4, 0.4, 3.6, 2.6] m (default)" in report.format()

    # A walking area the camera does see: only the markers' size is left; head heights come from subjects.
    edit_manifest(tiny_session, lambda d: d.update(walking_area_m=[1.7, 1.3, 2.3, 1.7],
                                                   subjects={"alice": {"head_height_m": 1.5}}))
    setup = [p for p in check_session(tiny_session).warnings if p.ref == "calibration.room"]
    assert [p.key for p in setup] == ["boards.head"]
    assert "head height 1.5 m: alice" in setup[0].message


def test_no_setup_check_without_calibration(tmp_path: Path) -> None:
    init_session(tmp_path / "s")
    report = check_session(tmp_path / "s")
    assert report.problems == () and report.setup == ()
