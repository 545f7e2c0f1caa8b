"""session.yaml set in place (rig.session.yamledit): the value changes, every other byte stays; under the lock."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from nlos_core.errors import ConfigError
from nlos_core.lock import LockBusyError
from rig.session import yamledit
from rig.session.edit import append_take, take_entry
from rig.session.init import init_session
from rig.session.yamledit import set_session_keys, set_text_value

REPO = Path(__file__).resolve().parents[4]
TEMPLATE = (REPO / "rig/session/templates/session.yaml").read_text(encoding="utf-8")


def _changed_lines(a: str, b: str) -> list[tuple[str, str]]:
    return [(x, y) for x, y in zip(a.splitlines(), b.splitlines(), strict=True) if x != y]


def test_template_values_are_set_with_every_comment_kept() -> None:
    text = set_text_value(TEMPLATE, ("cameras", "wall", "pulse_roi_px"), [5, 6, 7, 8])
    text = set_text_value(text, ("cameras", "wall", "crop"), {"square_px": [1, 2, 30]})
    text = set_text_value(text, ("cameras", "ceiling", "settings", "exposure_ms"), 6.5)
    data = yaml.safe_load(text)
    assert data["cameras"]["wall"]["pulse_roi_px"] == [5, 6, 7, 8]
    assert data["cameras"]["wall"]["crop"] == {"square_px": [1, 2, 30]}
    assert data["cameras"]["ceiling"]["settings"]["exposure_ms"] == 6.5
    changed = _changed_lines(TEMPLATE, text)
    assert len(changed) == 3
    for old, new in changed:
        # The comment stays, in its column.
        assert old[old.index("#"):] == new[new.index("#"):] and old.index("#") == new.index("#")


def test_block_values_and_missing_keys() -> None:
    text = "a: 1  # keep\ncam:\n  roi:   # the LED\n  - 1\n  - 2\n  crop:\n    square_px: [0, 0, 4]\n  # after\nb: 2\n"
    out = set_text_value(text, ("cam", "roi"), [3, 4])
    assert out.startswith("a: 1  # keep\ncam:\n  roi: [3, 4]  # the LED\n")
    out = set_text_value(out, ("cam", "crop"), {"quad_px": [[0, 0], [1, 0], [1, 1], [0, 1]]})
    assert "    quad_px: [[0, 0], [1, 0], [1, 1], [0, 1]]\n  # after\nb: 2\n" in out
    out = set_text_value(out, ("cam", "new"), 1.5)
    assert yaml.safe_load(out)["cam"]["new"] == 1.5 and out.endswith("# after\nb: 2\n")
    out = set_text_value("c: {x: 1}\n", ("c", "y"), True)
    assert yaml.safe_load(out) == {"c": {"x": 1, "y": True}}


def test_a_refused_value_leaves_session_yaml_unchanged(tmp_path: Path) -> None:
    session = tmp_path / "s"
    init_session(session)
    before = (session / "session.yaml").read_text()
    with pytest.raises(ConfigError) as err:
        set_session_keys(session, {("cameras", "wall", "pulse_roi_px"): [0, 0, 0, 5]})
    assert "pulse_roi_px" in str(err.value) and "session.yaml" in str(err.value)
    assert (session / "session.yaml").read_text() == before
    assert sorted(p.name for p in session.iterdir() if p.name.startswith(".")) == [".lock"]  # no partial file left
    sess = set_session_keys(session, {("cameras", "wall", "pulse_roi_px"): [1, 2, 3, 4]})
    assert sess.cameras.wall.pulse_roi_px == (1, 2, 3, 4)


def test_edits_share_the_lock_with_rig_record(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A second process holding the session's lock (as rig record's take registration does) holds an edit back."""
    session = tmp_path / "s"
    init_session(session)
    (session / "raw").mkdir(exist_ok=True)
    for name in ("w.mkv", "c.mkv"):
        shutil.copy(REPO / "capture_sessions/example/raw/take01/wall.mkv", session / "raw" / name)
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from nlos_core import lock\n"
                               "with lock.exclusive(sys.argv[1], command='rig record'):\n"
                               "    print('held', flush=True); time.sleep(30)", str(session)],
                              stdout=subprocess.PIPE, text=True, cwd=REPO, env={"PYTHONPATH": str(REPO)})
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        monkeypatch.setattr(yamledit, "MANIFEST_LOCK_WAIT_S", 0.3)
        t0 = time.monotonic()
        with pytest.raises(LockBusyError) as err:
            set_session_keys(session, {("cameras", "wall", "pulse_roi_px"): [1, 2, 3, 4]})
        assert time.monotonic() - t0 >= 0.3 and "rig record" in str(err.value)
        with pytest.raises(LockBusyError):
            append_take(session, take_entry("t1", Path("raw/w.mkv"), Path("raw/c.mkv")))
    finally:
        holder.kill()
        holder.wait()
    append_take(session, take_entry("t1", Path("raw/w.mkv"), Path("raw/c.mkv")))
    assert set_session_keys(session, {("cameras", "wall", "pulse_roi_px"): [1, 2, 3, 4]}).takes[0].name == "t1"
