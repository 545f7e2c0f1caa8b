"""``rig preview`` refusals: one line naming what is wrong, no traceback, nothing written."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from rig.cli import main
from rig.session.init import init_session


def test_missing_session_and_bad_options_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["preview", str(tmp_path / "nowhere")]) != 0
    err = capsys.readouterr().err
    assert "rig preview: error:" in err and "nowhere" in err and "Traceback" not in err
    session = tmp_path / "s"
    init_session(session)
    before = sorted(p.name for p in session.rglob("*"))
    assert main(["preview", str(session), "--fps", "0"]) != 0
    err = capsys.readouterr().err
    assert "--fps" in err and "Traceback" not in err
    assert sorted(p.name for p in session.rglob("*")) == before


def test_a_port_in_use_is_refused_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    session = tmp_path / "s"
    init_session(session)  # cameras 0 and 1 are absent here: their panels say so, the server still starts
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert main(["preview", str(session), "--port", str(port)]) != 0
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in err and "--port" in err and "Traceback" not in err


def test_record_preview_shows_the_frames_the_recorder_grabs(tmp_path: Path, example_session: Path) -> None:
    """rig record's grab threads feed the page through the tap; the take is recorded as without it."""
    import json
    import shutil
    import urllib.request

    import yaml

    from rig.preview.tap import RecordingPreview
    from rig.record.config import RecordConfig
    from rig.record.recorder import record_take

    folder = tmp_path / "lab"
    shutil.copytree(example_session, folder, ignore=shutil.ignore_patterns("processed", "truth", "charuco.avi"))
    path = folder / "session.yaml"
    data = yaml.safe_load(path.read_text())
    data["cameras"]["wall"].update(source="raw/take01/wall.mkv", codec="RAW")
    data["cameras"]["ceiling"].update(source="raw/take01/ceiling.avi", codec="MJPG")
    data["calibration"].pop("charuco_video", None)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    live = RecordingPreview(folder, port=0).start()
    try:
        cfg = RecordConfig(replay="realtime", lead_s=0.0, trail_s=0.0, disk_reserve_mb=10.0)
        result = record_take(folder, "walk", duration_s=2.0, config=cfg, pulses=False, skip_preflight=True,
                             frame_tap=live.offer)
        assert live.url is not None
        base, token = live.url.split("/?token=")
        with urllib.request.urlopen(f"{base}/api/state?token={token}", timeout=10) as r:
            state = json.load(r)
    finally:
        live.stop()
    assert result.ok, result.summary
    for cam in ("wall", "ceiling"):
        assert state["cameras"][cam]["frames"] >= 0.8 * result.manifest["streams"][cam]["frames"] - 2
        assert state["cameras"][cam]["width"] > 0  # a picture was made of it
    assert state["recording"] is True and state["pulse_light"] is False  # the recorder owns the port
