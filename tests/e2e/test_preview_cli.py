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
