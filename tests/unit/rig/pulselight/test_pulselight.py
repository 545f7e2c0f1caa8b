"""The pulse light host driver (real pyserial) against the simulated board on a pseudo-terminal.

Also the firmware itself, compiled for this PC with a tiny Arduino shim, on a pty (skipped without g++).
Timeouts are short so the file runs in seconds.
"""

from __future__ import annotations

import itertools
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from nlos_core.errors import ConfigError
from rig.pulselight.client import (
    NoAnswer,
    PortBusy,
    PortLost,
    PortMissing,
    ProtocolError,
    PulseLightClient,
    PulseLightError,
    PulseRecord,
    WrongFirmware,
    device_delta_us,
    fire_mark,
    read_pulse_log,
    write_pulse_log,
)
from rig.session.manifest import PulseLight
from rig.sim.pulse_device import DeviceFault, SimulatedPulseLight, simulated_pulse_light

TIMEOUT_S = 0.15
SPACING_TOL_US = 15_000  # the simulator is a Python thread on two busy cores
FIRMWARE = Path(__file__).resolve().parents[4] / "firmware" / "pulse_light"


def client(dev: SimulatedPulseLight | str, *, timeout_s: float = TIMEOUT_S, retries: int = 2,
           boot_s: float = 0.3) -> PulseLightClient:
    """A client with test-short timeouts for the simulator ``dev`` (or a port path)."""
    port = dev if isinstance(dev, str) else dev.port
    return PulseLightClient(port, timeout_s=timeout_s, retries=retries, boot_s=boot_s)


def onset_us(record: PulseRecord) -> int:
    assert record.device_us is not None
    return record.device_us


def assert_brackets(record: PulseRecord, dev: SimulatedPulseLight, k: int) -> None:
    """The host's bracket holds the simulated LED's real onset and the device time is the device's."""
    sim = dev.pulses[k]
    assert record.device_us == sim.on_us
    assert record.t_host_before_ns <= sim.on_ns <= record.t_host_after_ns


# -- working light ---------------------------------------------------------------------------------------------

def test_ping_version_pulse_and_train() -> None:
    with simulated_pulse_light() as dev, client(dev) as light:
        assert light.firmware is not None and light.firmware.startswith("NLOSPULSE 1.0")
        assert light.version() == light.firmware
        rtt_s = light.ping()
        assert 0 < rtt_s < TIMEOUT_S

        record = light.pulse(40)
        off_ns = dev.pulses[0].off_ns
        assert off_ns is not None and time.monotonic_ns() >= off_ns  # pulse() returns with the LED off
        assert record.index == 0 and record.pulse_ms == 40
        assert_brackets(record, dev, 0)
        on_ms = (off_ns - dev.pulses[0].on_ns) / 1e6
        assert 40 <= on_ms < 40 + SPACING_TOL_US / 1e3

        records = light.train(3, 30, 43)
        assert [r.index for r in records] == [0, 1, 2]
        assert len(dev.pulses) == 4
        for k, r in enumerate(records):
            assert_brackets(r, dev, k + 1)
        spacing_us = [device_delta_us(onset_us(a), onset_us(b))
                      for a, b in itertools.pairwise(records)]
        for s in spacing_us:
            assert abs(s - 73_000) < SPACING_TOL_US, spacing_us
        assert light.status() == (False, 2)  # idle, last sequence number 2
        assert dev.received.count("TRAIN 2 3 30 43") == 1


def test_fire_mark_follows_the_manifest() -> None:
    with simulated_pulse_light() as dev, client(dev) as light:
        records = fire_mark(light, PulseLight(port=dev.port, pulse_s=0.02, gap_s=0.03, pulses=3))
        assert len(records) == 3 and all(r.pulse_ms == 20 for r in records)
        starts = [p.on_us for p in dev.pulses]
        assert abs(device_delta_us(starts[0], starts[2]) - 100_000) < SPACING_TOL_US
        single = fire_mark(light, PulseLight(port=dev.port, pulse_s=0.01, gap_s=1.0, pulses=1))
        assert len(single) == 1 and dev.received[-1].startswith("PULSE ")


def test_device_clock_wrap_is_handled() -> None:
    with simulated_pulse_light(device_us_at_start=(1 << 32) - 60_000) as dev, client(dev) as light:
        records = light.train(3, 10, 30)
        raw = [onset_us(r) for r in records]
        assert raw[0] > raw[-1]  # the board's micros() wrapped during the train
        assert abs(device_delta_us(raw[0], raw[2]) - 80_000) < SPACING_TOL_US


def test_pulse_log_round_trip(tmp_path: Path) -> None:
    rows = [("start", PulseRecord(0, 200, 10, 20, 4_294_967_000)), ("stop", PulseRecord(1, 200, 30, 40, None))]
    path = tmp_path / "take" / "pulses.csv"
    write_pulse_log(path, rows)
    assert path.read_text().splitlines() == ["mark,index,pulse_ms,t_host_before_ns,t_host_after_ns,device_us",
                                             "start,0,200,10,20,4294967000", "stop,1,200,30,40,"]
    assert read_pulse_log(path) == rows
    assert [p.name for p in path.parent.iterdir()] == ["pulses.csv"]  # no partial file left behind
    path.write_text("mark,index\nstart,0\n")
    with pytest.raises(ConfigError, match="header"):
        read_pulse_log(path)


def test_out_of_range_requests_are_refused_before_and_by_the_device() -> None:
    with simulated_pulse_light() as dev, client(dev) as light:
        with pytest.raises(PulseLightError, match=f"{dev.port}: pulse_ms must be a whole number in 1..10000, got 0"):
            light.pulse(0)
        with pytest.raises(PulseLightError, match="pulses must be"):
            light.train(11, 10, 10)
        with pytest.raises(PulseLightError, match="gap_ms must be"):
            light.train(2, 10, 10_001)
        assert dev.pulses == []
        light.limits["max_ms"] = 20_000  # pretend the firmware allowed more: the device itself must refuse
        with pytest.raises(ProtocolError, match=r"refused .*range ms"):
            light.pulse(15_000)
        assert dev.pulses == []


# -- each error ------------------------------------------------------------------------------------------------

def test_missing_port_lists_the_ports_seen(tmp_path: Path) -> None:
    port = str(tmp_path / "ttyACM7")
    with pytest.raises(PortMissing, match=f"{port}.*no such serial port.*serial ports seen: "):
        client(port).open()


def test_busy_port() -> None:
    with simulated_pulse_light() as dev, client(dev) as first:
        with pytest.raises(PortBusy, match=f"{dev.port}.*in use by another program"):
            client(dev).open()
        first.ping()  # the first user is unaffected


def test_no_answer_from_a_silent_port() -> None:
    with simulated_pulse_light("silent") as dev:
        t0 = time.monotonic()
        with pytest.raises(NoAnswer, match=f"{dev.port}.*no answer to PING within 0.3 s"):
            client(dev).open()
        assert time.monotonic() - t0 < 1.5
        assert dev.received and all(line.startswith("PING ") for line in dev.received)  # it kept asking


def test_another_device_on_the_port_is_wrong_firmware() -> None:
    with (simulated_pulse_light("wrong_firmware") as dev,
          pytest.raises(WrongFirmware, match=r"answered \"Grbl 1.1h .*not the NLOSPULSE protocol")):
        client(dev).open()


def test_other_protocol_version_is_wrong_firmware() -> None:
    with simulated_pulse_light("old_firmware") as dev, pytest.raises(WrongFirmware, match=r"speaks protocol 2.x"):
        client(dev).open()


def test_garbled_answers_hint_at_the_baud_rate() -> None:
    with (simulated_pulse_light("garbled") as dev,
          pytest.raises(ProtocolError, match=f"{dev.port}: garbled answers to PING.*baud rate")):
        client(dev).open()


def test_partial_lines_are_reported() -> None:
    with simulated_pulse_light("partial") as dev, pytest.raises(ProtocolError, match="partial answers to PING"):
        client(dev).open()


def test_slow_answers_within_the_timeout_work_and_beyond_it_fail() -> None:
    with simulated_pulse_light(DeviceFault(delay_s=0.1)) as dev, client(dev, timeout_s=0.4) as light:
        assert 0.1 <= light.ping() < 0.4
    with simulated_pulse_light(DeviceFault(delay_s=0.5)) as dev, pytest.raises(NoAnswer, match="no answer"):
        client(dev, timeout_s=0.1, boot_s=0.3).open()


def test_lost_query_lines_are_retried() -> None:
    with simulated_pulse_light(DeviceFault(drop_in=1, drop_in_prefix="VERSION")) as dev, client(dev) as light:
        assert light.firmware is not None  # VERSION was lost once, sent again
        assert dev.received.count("VERSION") == 1
    with (simulated_pulse_light(DeviceFault(garble_out=1, garble_prefix="PONG")) as dev,
          client(dev, boot_s=0.0) as light):  # the opening PING was garbled and retried
        assert light.ping() > 0
    with (simulated_pulse_light(DeviceFault(drop_in=1, drop_in_prefix="STATUS")) as dev,
          pytest.raises(NoAnswer, match="no answer to STATUS in 1 tries")):
        client(dev, retries=0).open()  # without retries the same loss is an error


def test_lost_pulse_command_is_sent_again_and_fires_once() -> None:
    with simulated_pulse_light(DeviceFault(drop_in=1, drop_in_prefix="PULSE")) as dev, client(dev) as light:
        record = light.pulse(20)
        assert len(dev.pulses) == 1
        assert_brackets(record, dev, 0)
        assert dev.received[-2:] == ["LOG 1", "PULSE 1 20"]  # asked, then sent again: it had never arrived


def test_lost_or_garbled_answers_never_fire_twice() -> None:
    faults = [DeviceFault(drop_out=1, drop_out_prefix="OK"), DeviceFault(garble_out=1, garble_prefix="OK 1 1"),
              DeviceFault(drop_out=1, drop_out_prefix="DONE"), DeviceFault(partial_out=1, partial_prefix="OK 1 2")]
    for fault in faults:
        with simulated_pulse_light(fault) as dev, client(dev) as light:
            records = light.train(3, 20, 20)
            assert [p.seq for p in dev.pulses] == [1, 1, 1], fault  # exactly one train fired
            assert sum(line.startswith("TRAIN") for line in dev.received) == 1
            assert [r.device_us for r in records] == [p.on_us for p in dev.pulses]
            assert all(r.t_host_before_ns <= p.on_ns <= r.t_host_after_ns
                       for r, p in zip(records, dev.pulses, strict=True))
            assert any(line.startswith("LOG 1") for line in dev.received)  # recovered by asking the device


def test_board_that_resets_on_open_is_waited_for() -> None:
    with simulated_pulse_light(DeviceFault(boot_s=0.5)) as dev:
        t0 = time.monotonic()
        with client(dev, boot_s=2.0) as light:
            assert time.monotonic() - t0 >= 0.5
            assert light.firmware is not None
            light.pulse(10)
        assert dev.received[0].startswith("PING")  # after the banner; the earlier PINGs went to the "bootloader"
    with (simulated_pulse_light(DeviceFault(boot_s=0.8)) as dev,
          pytest.raises(NoAnswer, match=r"no answer to PING within [0-9.]+ s \(3 PINGs")):
        client(dev).open()  # waiting less than the board needs to boot


def test_reset_during_a_train_is_an_error() -> None:
    with simulated_pulse_light() as dev, client(dev) as light:
        threading.Timer(0.08, dev.reset).start()
        with pytest.raises(ProtocolError, match="reset during 'TRAIN 1 3 50 50'"):
            light.train(3, 50, 50)
        assert len(dev.pulses) == 1 and dev.pulses[0].off_ns is not None  # the LED went off with the reset
        assert light.ping() > 0  # usable again once it has booted


def test_closed_client_and_lost_port() -> None:
    with simulated_pulse_light() as dev:
        light = client(dev)
        with pytest.raises(PulseLightError, match="not open"):
            light.ping()
        light.open()
        light.close()
        light.close()  # twice is fine
        light.open()
    with pytest.raises(PortLost, match=f"{dev.port}: .*failed"):  # the board went away (cable pulled)
        light.ping()
    light.close()


def test_a_url_port_with_no_device_is_not_mistaken_for_one() -> None:
    with pytest.raises(WrongFirmware, match=r"loop://.*answered 'PING 1'"):
        client("loop://").open()  # pyserial's loopback echoes the commands


# -- the firmware source, compiled for this PC -----------------------------------------------------------------

@pytest.fixture(scope="module")
def firmware_binary(tmp_path_factory: pytest.TempPathFactory) -> Path:
    gxx = shutil.which("g++")
    if gxx is None:
        pytest.skip("g++ not installed: cannot build the firmware for the host")
    out = tmp_path_factory.mktemp("firmware") / "pulse_light"
    cmd = [gxx, "-std=c++17", "-O1", "-Wall", "-Wextra", "-Werror", "-include", "Arduino.h",
           f"-I{FIRMWARE / 'host'}", "-x", "c++", str(FIRMWARE / "pulse_light.ino"), "-x", "none",
           str(FIRMWARE / "host" / "host_main.cpp"), "-o", str(out)]
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    return out


@pytest.fixture
def firmware_port(firmware_binary: Path, tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """-> (tty path of a pty whose other end runs the firmware, its pin log)."""
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    pins = tmp_path / "pins.log"
    with pins.open("w") as pin_log:
        proc = subprocess.Popen([str(firmware_binary)], stdin=master, stdout=master, stderr=pin_log)
    try:
        yield os.ttyname(slave), pins
    finally:
        proc.kill()
        proc.wait(timeout=5)
        os.close(master)
        os.close(slave)


def test_firmware_source_speaks_the_protocol(firmware_port: tuple[str, Path]) -> None:
    port, pins = firmware_port
    with PulseLightClient(port, timeout_s=0.3, boot_s=1.0) as light:
        assert light.firmware == "NLOSPULSE 1.0 led=9 max_pulses=10 max_ms=10000 max_gap_ms=10000"
        assert light.ping() < 0.3
        records = light.train(3, 30, 40)
        spacing = [device_delta_us(onset_us(a), onset_us(b))
                   for a, b in itertools.pairwise(records)]
        assert all(abs(s - 70_000) < 5_000 for s in spacing), spacing
        light.limits["max_pulses"] = 20
        with pytest.raises(ProtocolError, match=r"refused .*range pulses"):
            light.train(11, 10, 10)
        assert light.status() == (False, 1)  # a refused command does not count as the last one
    # a repeated sequence number is never fired twice, even by a host that resends blindly
    with serial.Serial(port, 115200, timeout=0.5) as raw:
        raw.write(b"PULSE 7 10\n")
        assert raw.readline().startswith(b"OK 7 0 ")
        assert raw.readline().startswith(b"DONE 7 ")
        raw.write(b"PULSE 7 10\nBOGUS\nLOG 7\n")
        assert [raw.readline().strip() for _ in range(2)] == [b"ERR 7 repeat", b"ERR - unknown-command"]
        assert raw.readline().startswith(b"LOG 7 1 1 1 ")
    led = [line.split() for line in pins.read_text().splitlines() if line.startswith("PIN 9 ")]
    on_us = [int(f[3]) for f in led if f[2] == "1"]
    off_us = [int(f[3]) for f in led if f[2] == "0"][1:]  # the first: setup() switching it off
    assert len(on_us) == 4 == len(off_us)
    assert all(abs((b - a) - 30_000) < 5_000 for a, b in zip(on_us[:3], off_us[:3], strict=True))
    for pin_us, r in zip(on_us[:3], records, strict=True):  # OK's device time is the LED switching on
        assert 0 <= onset_us(r) - pin_us < 500
