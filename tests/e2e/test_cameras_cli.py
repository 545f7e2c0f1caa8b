"""``rig cameras``: the video devices of this machine, or a hint when there are none."""

from __future__ import annotations

from pathlib import Path

import pytest

from rig.capture import list_devices
from rig.cli import main


def test_rig_cameras_without_cameras_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    if list(Path("/dev").glob("video*")):
        pytest.skip("this machine has video devices")
    assert list_devices() == []
    assert main(["cameras"]) == 0
    out = capsys.readouterr().out
    assert "no video devices found" in out and "hint:" in out
    assert main(["cameras", "--probe"]) == 0
    assert "no video devices found" in capsys.readouterr().out
