"""A simulated pulse light: the NLOSPULSE 1.0 firmware's protocol on a pseudo-terminal, for tests and demos.

``with simulated_pulse_light() as dev:`` starts a thread that plays the board on the master side of an
``os.openpty()`` pair; ``dev.port`` is the slave's tty path, which the real host driver opens with real
pyserial. ``dev.pulses`` lists what the "LED" did (:class:`SimPulse`, with the device's ``micros()`` and the
host's monotonic clock), ``dev.received`` every command line that reached the device.

Faults for tests (:class:`DeviceFault`, or a preset name from :data:`PRESETS`): a silent port, another
device or firmware, garbled or partial answer lines, slow answers, lost command or answer lines, and a board
that resets when the port is opened. A real Arduino resets when the host opens the port (DTR); a pty has no
DTR, so the simulated reset starts when the first byte arrives from the host: the "bootloader" swallows
input for ``boot_s``, then the sketch prints its ``READY`` banner, as the real board does.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import select
import threading
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

from rig.pulselight.client import FIRMWARE_NAME, MAX_GAP_MS, MAX_MS, MAX_PULSES, MAX_SEQ

log = logging.getLogger(__name__)

SIM_VERSION = f"{FIRMWARE_NAME} 1.0 led=9 max_pulses={MAX_PULSES} max_ms={MAX_MS} max_gap_ms={MAX_GAP_MS}"
_LINE_MAX = 48
_NUMBER = re.compile(r"\d{1,9}")


@dataclass(frozen=True)
class DeviceFault:
    """How the simulated device misbehaves (the default: not at all).

    ``*_prefix`` limits a count to lines starting with that text, e.g. ``drop_in=1, drop_in_prefix="PULSE"``
    loses the first PULSE command; ``garble_out=-1`` garbles every answer.
    """

    silent: bool = False
    foreign: str | None = None
    version_line: str | None = None
    delay_s: float = 0.0
    drop_in: int = 0
    drop_in_prefix: str = ""
    drop_out: int = 0
    drop_out_prefix: str = ""
    garble_out: int = 0
    garble_prefix: str = ""
    partial_out: int = 0
    partial_prefix: str = ""
    boot_s: float | None = None


PRESETS: dict[str, DeviceFault] = {
    "silent": DeviceFault(silent=True),
    "wrong_firmware": DeviceFault(foreign="Grbl 1.1h ['$' for help]"),
    "old_firmware": DeviceFault(version_line=f"{FIRMWARE_NAME} 2.0 led=9"),
    "garbled": DeviceFault(garble_out=-1),
    "partial": DeviceFault(partial_out=-1),
    "slow": DeviceFault(delay_s=1.0),
    "drop_first": DeviceFault(drop_in=2),
    "reset_on_open": DeviceFault(boot_s=0.8),
}


@dataclass(frozen=True)
class SimPulse:
    """One pulse the simulated LED gave: device ``micros()`` and host ``time.monotonic_ns()`` at on and off."""

    seq: int
    index: int
    pulse_ms: int
    on_us: int
    on_ns: int
    off_us: int | None = None
    off_ns: int | None = None


@dataclass
class _Train:
    seq: int
    total: int
    pulse_ns: int
    period_ns: int
    base_ns: int
    fired: int = 0
    led_on: bool = False
    done: bool = False
    onsets_us: list[int] = field(default_factory=list)


class SimulatedPulseLight:
    """The device side of the protocol on the master end of a pty; start with :meth:`start` (or ``with``)."""

    def __init__(self, fault: DeviceFault | str | None = None, *, device_us_at_start: int = 0,
                 led_file: str | os.PathLike[str] | None = None) -> None:
        if isinstance(fault, str):
            if fault not in PRESETS:
                raise ValueError(f"unknown fault preset {fault!r}; presets: {', '.join(PRESETS)}")
            fault = PRESETS[fault]
        self.fault = fault or DeviceFault()
        self.pulses: list[SimPulse] = []
        self.received: list[str] = []
        self.resets = 0
        self._lock = threading.Lock()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing: a UART
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sim-pulse-light", daemon=True)
        self._t0_ns = time.monotonic_ns()
        self._us_at_start = device_us_at_start
        self._inbuf = bytearray()
        self._out: list[tuple[int, bytes]] = []
        self._counts = {"drop_in": 0, "drop_out": 0, "garble_out": 0, "partial_out": 0}
        self._booting_until: int | None = None
        self._booted = self.fault.boot_s is None
        self._last_seq = 0
        self._train: _Train | None = None
        # Where the LED's state goes ("1"/"0", replaced atomically), for a simulated camera in another process to
        # draw the light from (rig.sim.led_camera); None: nowhere.
        self.led_file = None if led_file is None else os.fspath(led_file)
        self._write_led(False)

    def _write_led(self, on: bool) -> None:
        if self.led_file is None:
            return
        tmp = f"{self.led_file}.tmp"
        try:
            with open(tmp, "w", encoding="ascii") as f:
                f.write("1\n" if on else "0\n")
            os.replace(tmp, self.led_file)
        except OSError as exc:
            log.warning("sim pulse light: cannot write the LED state to %s: %s", self.led_file, exc)

    # -- lifecycle ----------------------------------------------------------------------------------------------

    def start(self) -> SimulatedPulseLight:
        self._thread.start()  # with boot_s, the banner comes when the "bootloader" is done
        return self

    def close(self) -> None:
        self._stop.set()
        os.write(self._wake_w, b"x")
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> SimulatedPulseLight:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def reset(self, boot_s: float = 0.05) -> None:
        """Reset the board now (as a brown-out would): LED off, state lost, banner after ``boot_s``."""
        with self._lock:
            self._reset_locked(time.monotonic_ns(), boot_s)
        os.write(self._wake_w, b"r")

    def device_us(self, t_ns: int | None = None) -> int:
        """The device's ``micros()`` at host monotonic time ``t_ns`` (now by default), wrapping at 2^32."""
        t = time.monotonic_ns() if t_ns is None else t_ns
        return (self._us_at_start + (t - self._t0_ns) // 1000) % (1 << 32)

    # -- the device thread --------------------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic_ns()
            with self._lock:
                wake = self._next_event_ns()
            timeout = 0.05 if wake is None else max(0.0, (wake - now) / 1e9)
            readable, _, _ = select.select([self._master, self._wake_r], [], [], min(timeout, 0.05))
            if self._wake_r in readable:
                os.read(self._wake_r, 64)
            data = b""
            if self._master in readable:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
            with self._lock:
                self._step(time.monotonic_ns(), data)
                outgoing = self._due_output(time.monotonic_ns())
            for chunk in outgoing:
                try:
                    os.write(self._master, chunk)
                except OSError as exc:
                    log.debug("sim pulse light write failed: %s", exc)

    def _next_event_ns(self) -> int | None:
        times = [t for t, _ in self._out[:1]]
        if self._booting_until is not None:
            times.append(self._booting_until)
        tr = self._train
        if tr is not None and not tr.done:
            times.append(tr.base_ns + tr.pulse_ns if tr.led_on else tr.base_ns)
        return min(times) if times else None

    def _step(self, now: int, data: bytes) -> None:
        if data:
            if not self._booted and self._booting_until is None:
                self._booting_until = now + round((self.fault.boot_s or 0.0) * 1e9)
            if self._booting_until is not None:
                data = b""  # the bootloader swallows it
        if self._booting_until is not None and now >= self._booting_until:
            self._booting_until = None
            self._booted = True
            self._emit(self._banner())
        self._service_light(now)
        if not data:
            return
        self._inbuf += data
        while b"\n" in self._inbuf:
            raw, _, rest = bytes(self._inbuf).partition(b"\n")
            self._inbuf = bytearray(rest)
            self._line(raw.rstrip(b"\r"), time.monotonic_ns())
            self._service_light(time.monotonic_ns())

    def _line(self, raw: bytes, now: int) -> None:
        f = self.fault
        text = raw.decode("ascii", "replace")
        if not text.strip():
            return
        if self._take("drop_in", f.drop_in, f.drop_in_prefix, text):
            log.debug("sim pulse light drops received line %r", text)
            return
        self.received.append(text)
        if f.silent:
            return
        if f.foreign is not None:
            self._emit(f.foreign)
            return
        if len(raw) > _LINE_MAX:
            self._emit("ERR - line-too-long")
            return
        self._command(text.split(), now)

    def _command(self, argv: list[str], now: int) -> None:
        cmd, args = argv[0], argv[1:]
        if len(argv) > 6:
            self._emit("ERR - bad-args too many")
        elif cmd == "PING":
            if len(args) > 1 or (args and not _NUMBER.fullmatch(args[0])):
                self._emit("ERR - bad-args PING [token]")
            else:
                self._emit(f"PONG {int(args[0]) if args else 0} {self.device_us(now)}")
        elif cmd == "VERSION":
            self._emit(self.fault.version_line or SIM_VERSION)
        elif cmd == "STATUS":
            busy = self._train is not None and not self._train.done
            self._emit(f"STATUS {'busy' if busy else 'idle'} {self._last_seq} {self.device_us(now)}")
        elif cmd in ("PULSE", "TRAIN"):
            n_args = 2 if cmd == "PULSE" else 4
            seq_text = args[0] if args else "-"
            if len(args) != n_args or not all(_NUMBER.fullmatch(a) for a in args):
                usage = "PULSE <seq> <ms>" if cmd == "PULSE" else "TRAIN <seq> <n> <ms> <gap_ms>"
                self._emit(f"ERR {seq_text} bad-args {usage}")
                return
            values = [int(a) for a in args]
            seq, n, ms, gap = (values[0], 1, values[1], 0) if cmd == "PULSE" else tuple(values)
            self._start_train(seq_text, seq, n, ms, gap, now)
        elif cmd == "LOG":
            if len(args) != 1 or not _NUMBER.fullmatch(args[0]):
                self._emit("ERR - bad-args LOG <seq>")
                return
            seq = int(args[0])
            tr = self._train
            if tr is None or seq != self._last_seq:
                self._emit(f"LOG {seq} NONE")
            else:
                onsets = "".join(f" {us}" for us in tr.onsets_us)
                self._emit(f"LOG {seq} {tr.total} {tr.fired} {int(tr.done)}{onsets}")
        elif cmd == "STOP":
            tr = self._train
            if tr is not None and not tr.done:
                if tr.led_on:
                    self._led_off(tr, now)
                tr.done = True
            self._emit(f"STOPPED {self._last_seq} {tr.fired if tr else 0}")
        else:
            self._emit("ERR - unknown-command")

    def _start_train(self, seq_text: str, seq: int, n: int, ms: int, gap: int, now: int) -> None:
        for ok, reason in ((1 <= seq <= MAX_SEQ, "range seq 1..65535"), (1 <= n <= MAX_PULSES, "range pulses 1..10"),
                           (1 <= ms <= MAX_MS, "range ms 1..10000"), (0 <= gap <= MAX_GAP_MS, "range gap_ms 0..10000"),
                           (seq != self._last_seq, "repeat"),
                           (self._train is None or self._train.done, "busy")):
            if not ok:
                self._emit(f"ERR {seq_text} {reason}")
                return
        self._last_seq = seq
        self._train = _Train(seq, n, ms * 1_000_000, (ms + gap) * 1_000_000, now)
        self._service_light(now)

    def _service_light(self, now: int) -> None:
        tr = self._train
        while tr is not None and not tr.done:
            if tr.led_on and now >= tr.base_ns + tr.pulse_ns:
                self._led_off(tr, now)
                if tr.fired >= tr.total:
                    tr.done = True
                    self._emit(f"DONE {tr.seq} {self.device_us(now)}")
                else:
                    tr.base_ns += tr.period_ns
            elif not tr.led_on and now >= tr.base_ns:
                tr.led_on = True
                self._write_led(True)
                on_us = self.device_us(now)
                tr.onsets_us.append(on_us)
                self.pulses.append(SimPulse(tr.seq, tr.fired, tr.pulse_ns // 1_000_000, on_us, now))
                self._emit(f"OK {tr.seq} {tr.fired} {on_us}")
                tr.fired += 1
            else:
                return

    def _led_off(self, tr: _Train, now: int) -> None:
        tr.led_on = False
        self._write_led(False)
        for i in range(len(self.pulses) - 1, -1, -1):
            p = self.pulses[i]
            if p.seq == tr.seq and p.off_ns is None:
                self.pulses[i] = replace(p, off_us=self.device_us(now), off_ns=now)
                break

    def _reset_locked(self, now: int, boot_s: float) -> None:
        self.resets += 1
        tr = self._train
        if tr is not None and tr.led_on:
            self._led_off(tr, now)
        self._train = None
        self._last_seq = 0
        self._out.clear()
        self._inbuf.clear()
        self._booted = False
        self._booting_until = now + round(boot_s * 1e9)

    # -- answers ------------------------------------------------------------------------------------------------

    def _banner(self) -> str:
        return f"READY {FIRMWARE_NAME} 1.0"

    def _take(self, counter: str, limit: int, prefix: str, text: str) -> bool:
        """Whether this line is one of the first ``limit`` (all when -1) matching ``prefix``; counts it."""
        if limit == 0 or not text.startswith(prefix):
            return False
        if limit > 0 and self._counts[counter] >= limit:
            return False
        self._counts[counter] += 1
        return True

    def _emit(self, text: str) -> None:
        f = self.fault
        if self._take("drop_out", f.drop_out, f.drop_out_prefix, text):
            log.debug("sim pulse light drops answer %r", text)
            return
        data = text.encode("ascii") + b"\r\n"
        if self._take("garble_out", f.garble_out, f.garble_prefix, text):
            data = bytes(b ^ 0xA5 if i % 3 == 1 else b for i, b in enumerate(data[:-2])) + b"\r\n"
        elif self._take("partial_out", f.partial_out, f.partial_prefix, text):
            data = data[: max(1, len(text) // 2)]
        now = time.monotonic_ns()
        due = now + round(f.delay_s * 1e9)
        if self._out:
            due = max(due, self._out[-1][0])
        self._out.append((due, data))

    def _due_output(self, now: int) -> list[bytes]:
        out: list[bytes] = []
        while self._out and self._out[0][0] <= now:
            out.append(self._out.pop(0)[1])
        return out


@contextlib.contextmanager
def simulated_pulse_light(fault: DeviceFault | str | None = None, *, device_us_at_start: int = 0,
                          led_file: str | os.PathLike[str] | None = None) -> Iterator[SimulatedPulseLight]:
    """``with simulated_pulse_light(fault) as dev:`` open ``dev.port`` with the real driver; see the module doc.

    ``led_file``: a file the LED's state is written to ("1" on, "0" off), for :mod:`rig.sim.led_camera`.
    """
    dev = SimulatedPulseLight(fault, device_us_at_start=device_us_at_start, led_file=led_file)
    with dev:
        yield dev


def main(argv: list[str] | None = None) -> int:
    """``python -m rig.sim.pulse_device [--led-file F]``: play the board until Ctrl-C (for demos of rig preview)."""
    import argparse
    import signal

    p = argparse.ArgumentParser(prog="python -m rig.sim.pulse_device", description=main.__doc__)
    p.add_argument("--led-file", help="write the LED's state here (for rig preview --sim-led)")
    args = p.parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with simulated_pulse_light(led_file=args.led_file) as dev:
        print(f"simulated pulse light on {dev.port} (set pulse_light.port to it); Ctrl-C stops it", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
