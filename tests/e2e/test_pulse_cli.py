"""``rig pulse``: check the pulse light of a session (the simulated board on a pty) and fire marks; errors name
the port."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from rig.cli import main
from rig.pulselight.client import read_pulse_log
from rig.session.init import init_session
from rig.sim.pulse_device import simulated_pulse_light
from tests.conftest import ManifestEditor


def test_cli_checks_and_fires_a_mark(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     edit_manifest: ManifestEditor) -> None:
    folder = tmp_path / "lab"
    init_session(folder)
    with simulated_pulse_light() as dev:
        def use_sim(data: dict[str, Any]) -> None:
            data["pulse_light"] = {"port": dev.port, "baud": 115200, "pulse_s": 0.02, "gap_s": 0.023, "pulses": 3}

        edit_manifest(folder, use_sim)
        assert main(["pulse", str(folder), "--timeout", "0.2"]) == 0
        out = capsys.readouterr().out
        assert f"pulse light on {dev.port} at 115200 baud: NLOSPULSE 1.0" in out and "ping round trip" in out
        assert dev.pulses == []

        log_csv = tmp_path / "pulses.csv"
        assert main(["pulse", str(folder), "--fire", "--count", "2", "--every", "0.05", "--log", str(log_csv)]) == 0
        out = capsys.readouterr().out
        assert "mark 2/2: 3 pulses of 20 ms, 23 ms dark between" in out
        assert len(dev.pulses) == 6
        rows = read_pulse_log(log_csv)
        assert [m for m, _ in rows] == ["mark1"] * 3 + ["mark2"] * 3
        assert [r.device_us for _, r in rows] == [p.on_us for p in dev.pulses]


def test_cli_errors_name_the_port(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = str(tmp_path / "ttyUSB9")
    assert main(["pulse", "--port", missing]) == 2
    err = capsys.readouterr().err
    assert f"rig pulse: error: pulse light on {missing}: no such serial port" in err and "Traceback" not in err
    with simulated_pulse_light("silent") as dev:
        assert main(["pulse", "--port", dev.port, "--timeout", "0.1", "--boot-s", "0.2"]) == 2
        assert f"pulse light on {dev.port}: no answer to PING" in capsys.readouterr().err
    assert main(["pulse", "--port", missing, "--fire", "--count", "0"]) == 2
    assert "--count" in capsys.readouterr().err
