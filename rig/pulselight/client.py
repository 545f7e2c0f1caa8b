"""Host driver of the sync pulse light: a microcontroller on a serial port that flashes an LED both cameras see.

The firmware (``firmware/pulse_light/pulse_light.ino``, identity ``NLOSPULSE 1.x``) speaks a line protocol at
115200 baud, one ASCII command per line, one or more answer lines each (``firmware/pulse_light/README.md``)::

    PING <token>                   -> PONG <token> <device_us>
    VERSION                        -> NLOSPULSE 1.0 led=9 max_pulses=10 max_ms=10000 max_gap_ms=10000
    STATUS                         -> STATUS <idle|busy> <last_seq> <device_us>
    PULSE <seq> <ms>               -> OK <seq> 0 <device_us> (LED on) ... DONE <seq> <device_us> (LED off)
    TRAIN <seq> <n> <ms> <gap_ms>  -> OK <seq> <i> <device_us> for i = 0..n-1 ... DONE <seq> <device_us>
    LOG <seq>                      -> LOG <seq> NONE | LOG <seq> <n> <fired> <done> <onset_us>...
    STOP                           -> STOPPED <last_seq> <fired>
    (a bad command)                -> ERR <seq|-> <reason>
    (after a reset)                <- READY NLOSPULSE 1.0

Retries never fire a pulse twice. PING/VERSION/STATUS/LOG are idempotent and are simply sent again. A
PULSE/TRAIN whose answer is lost or garbled is never resent blindly: the driver asks ``LOG <seq>``, and
resends the command (same sequence number) only when the device answers that it never received it (lines
are delivered in order, so ``NONE`` proves the command was lost); otherwise the device's own onset times
fill the records. The firmware also refuses a repeated sequence number.

Times: ``t_host_*_ns`` are ``time.monotonic_ns()`` (the clock of the frame timestamps); a pulse's onset lies
between ``t_host_before_ns`` (just before its command was written) and ``t_host_after_ns`` (when its ``OK``
line was read). ``device_us`` is the board's ``micros()`` at the onset, exact to a few microseconds but on
the board's clock, which wraps every 2^32 us (use :func:`device_delta_us`).

The client is not thread-safe: one thread owns it.
"""

from __future__ import annotations

import csv
import errno
import io
import logging
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, TypeVar

from nlos_core.atomic import atomic_write
from nlos_core.errors import ConfigError, UserError

if TYPE_CHECKING:
    import serial

    from rig.session.manifest import PulseLight

log = logging.getLogger(__name__)

FIRMWARE_NAME = "NLOSPULSE"
PROTOCOL_MAJOR = 1
BAUD = 115200
MAX_PULSES = 10
MAX_MS = 10_000
MAX_GAP_MS = 10_000
MAX_SEQ = 65535
DEVICE_WRAP_US = 1 << 32
LOG_COLUMNS = ("mark", "index", "pulse_ms", "t_host_before_ns", "t_host_after_ns", "device_us")

_READ_SLICE_S = 0.02
_ANSWERS = {
    "PONG": re.compile(r"PONG (\d+) (\d+)"),
    "OK": re.compile(r"OK (\d+) (\d+) (\d+)"),
    "DONE": re.compile(r"DONE (\d+) (\d+)"),
    "ERR": re.compile(r"ERR (\S+) (.+)"),
    "LOG": re.compile(r"LOG (\d+) (?:NONE|(\d+) (\d+) ([01])((?: \d+)*))"),
    "STATUS": re.compile(r"STATUS (idle|busy) (\d+) (\d+)"),
    "STOPPED": re.compile(r"STOPPED (\d+) (\d+)"),
    "READY": re.compile(r"READY (.+)"),
    FIRMWARE_NAME: re.compile(FIRMWARE_NAME + r" (\d+)\.(\d+)(.*)"),
}

T = TypeVar("T")


class PulseLightError(UserError):
    """The pulse light cannot be used; the message names the port and what to check."""

    def __init__(self, port: str, problem: str) -> None:
        super().__init__(f"pulse light on {port}: {problem}")
        self.port = port
        self.problem = problem


class PortMissing(PulseLightError):  # noqa: N818 (the names lab code knows)
    """The serial port does not exist (the message lists the ports that do)."""


class PortBusy(PulseLightError):  # noqa: N818 (the names lab code knows)
    """Another program holds the port."""


class PortDenied(PulseLightError):  # noqa: N818 (the names lab code knows)
    """No permission to open the port (on Linux: not in the ``dialout`` group)."""


class PortLost(PulseLightError):  # noqa: N818 (the names lab code knows)
    """The port went away while in use (cable pulled, board reset into another USB device)."""


class NoAnswer(PulseLightError):  # noqa: N818 (the names lab code knows)
    """Nothing came back within the timeout and retries."""


class WrongFirmware(PulseLightError):  # noqa: N818 (the names lab code knows)
    """Something answers, but not the NLOSPULSE firmware (another device, other firmware, another version)."""


class ProtocolError(PulseLightError):
    """Garbled or partial answers, a refused command, or a device that reset mid-command."""


@dataclass(frozen=True)
class PulseRecord:
    """One pulse: its onset lies in ``[t_host_before_ns, t_host_after_ns]`` (host monotonic) and at ``device_us``."""

    index: int
    pulse_ms: int
    t_host_before_ns: int
    t_host_after_ns: int
    device_us: int | None


@dataclass(frozen=True)
class _LogState:
    total: int
    fired: int
    done: bool
    onsets_us: tuple[int, ...]


@dataclass
class _Seen:
    """What came back while waiting for one answer: decides which error to raise."""

    lines: int = 0
    garbled: list[bytes] = field(default_factory=list)
    foreign: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)
    partial: list[bytes] = field(default_factory=list)
    banner: bool = False

    def error(self, port: str, what: str, waited: str) -> PulseLightError:
        if self.refused:
            return ProtocolError(port, f"the device refused {what}: {self.refused[-1]!r}")
        if self.foreign and not self.garbled:
            return WrongFirmware(port, f"answered {self.foreign[0]!r} to {what}, not the {FIRMWARE_NAME} protocol: "
                                       "is another device on this port, or other firmware flashed? (flash "
                                       "firmware/pulse_light/pulse_light.ino, see its README)")
        if self.garbled or self.partial:
            sample = (self.garbled or self.partial)[0]
            kind = "garbled" if self.garbled else "partial"
            return ProtocolError(port, f"{kind} answers to {what} ({len(self.garbled) + len(self.partial)} seen, "
                                       f"e.g. {sample[:40]!r}) {waited}: check the baud rate (the firmware uses "
                                       f"{BAUD}) and the USB cable")
        return NoAnswer(port, f"no answer to {what} {waited}: is the board plugged in, the pulse light firmware "
                              f"flashed, and this the right port? (serial ports seen: {list_serial_ports()})")


def list_serial_ports() -> str:
    """The serial ports pyserial sees, as ``"/dev/ttyACM0 (Arduino Uno), ..."``, or ``"none"``."""
    from serial.tools import list_ports

    ports = [f"{p.device} ({p.description})" if p.description and p.description != "n/a" else p.device
             for p in sorted(list_ports.comports(), key=lambda p: p.device)]
    return ", ".join(ports) or "none"


def device_delta_us(start_us: int, end_us: int) -> int:
    """Microseconds from ``start_us`` to ``end_us`` on the device clock, across its 2^32 us wrap."""
    return (end_us - start_us) % DEVICE_WRAP_US


def _is_printable(raw: bytes) -> bool:
    return all(32 <= b < 127 or b == 9 for b in raw)


class PulseLightClient:
    """The pulse light on one serial port (a device path, or a pyserial URL such as ``loop://``).

    ``open()`` (or ``with``) opens the port exclusively, waits up to ``boot_s`` for a board that resets on
    open (Arduino auto-reset: its ``READY`` banner, or PING answered), checks the firmware identity and reads
    the device's last sequence number. Each answer is awaited ``timeout_s``; idempotent queries are retried
    ``retries`` times, a lost PULSE/TRAIN is recovered through ``LOG`` (see the module docstring).
    """

    def __init__(self, port: str, baud: int = BAUD, *, timeout_s: float = 0.5, retries: int = 2,
                 boot_s: float = 2.5) -> None:
        if timeout_s <= 0 or retries < 0 or boot_s < 0:
            raise ValueError(f"need timeout_s > 0, retries >= 0, boot_s >= 0; got {timeout_s}, {retries}, {boot_s}")
        self.port = port
        self.baud = baud
        self.timeout_s = timeout_s
        self.retries = retries
        self.boot_s = boot_s
        self.firmware: str | None = None
        self.limits = {"max_pulses": MAX_PULSES, "max_ms": MAX_MS, "max_gap_ms": MAX_GAP_MS}
        self.resets_seen = 0
        self._ser: serial.Serial | None = None
        self._lines: list[tuple[bytes, int]] = []
        self._partial = bytearray()
        self._seq = 0
        self._token = 0

    # -- opening and closing ------------------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port and check that the pulse light firmware answers; raises a :class:`PulseLightError`."""
        if self._ser is not None:
            return
        self._ser = self._open_port()
        try:
            self._wait_ready()
            self.version()
            self._seq = self._status()[1]
        except BaseException:
            self.close()
            raise
        log.info("pulse light on %s: %s", self.port, self.firmware)

    def close(self) -> None:
        ser, self._ser = self._ser, None
        self._lines.clear()
        self._partial.clear()
        if ser is not None:
            try:
                ser.close()
            except OSError as exc:  # a port already gone
                log.debug("closing %s: %s", self.port, exc)

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def __enter__(self) -> PulseLightClient:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _open_port(self) -> serial.Serial:
        import serial

        try:
            ser = serial.serial_for_url(self.port, do_not_open=True, baudrate=self.baud, timeout=_READ_SLICE_S,
                                        write_timeout=max(self.timeout_s, 1.0), exclusive=True)
        except (ValueError, serial.SerialException) as exc:
            raise PulseLightError(self.port, f"not a usable serial port or URL: {exc}") from exc
        try:
            ser.open()
        except serial.SerialException as exc:
            raise self._open_error(exc) from exc
        except OSError as exc:
            raise self._open_error(exc) from exc
        return ser

    def _open_error(self, exc: OSError) -> PulseLightError:
        code = exc.errno
        text = str(exc)
        if code == errno.ENOENT or (code is None and not Path(self.port).exists() and "://" not in self.port):
            return PortMissing(self.port, f"no such serial port (serial ports seen: {list_serial_ports()}); "
                                          "plug the board in, or set pulse_light.port in session.yaml / --port")
        if code in (errno.EACCES, errno.EPERM):
            return PortDenied(self.port, "permission denied: add yourself to the serial group "
                                         "(Linux: sudo usermod -aG dialout $USER, then log in again)")
        if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY) or "exclusively lock" in text:
            return PortBusy(self.port, "in use by another program (another rig command, a serial monitor such as "
                                       "the Arduino IDE's, ModemManager?): close it and try again")
        if code == errno.ENOTTY:
            return PulseLightError(self.port, "not a serial port (the path exists but is not a terminal device)")
        return PulseLightError(self.port, f"cannot open the port: {text}")

    def _wait_ready(self) -> None:
        """Wait for the board: a PING answered (sent every ``timeout_s``, for ``boot_s`` and ``retries + 1`` times).

        A board that resets on open swallows the first PINGs while its bootloader runs; its ``READY`` banner
        then triggers a PING at once.
        """
        seen = _Seen()
        start = time.monotonic_ns()
        deadline = start + round(max(self.boot_s, self.timeout_s) * 1e9)
        self._drain()
        attempts = 0
        while attempts <= self.retries or time.monotonic_ns() < deadline:
            attempts += 1
            token = self._next_token()
            t_sent = self._send(f"PING {token}")
            wait_until = t_sent + round(self.timeout_s * 1e9)
            if attempts > self.retries:
                wait_until = min(wait_until, max(deadline, t_sent))
            while (got := self._next_line(wait_until)) is not None:
                raw, _t = got
                kind, match = self._parse(raw)
                if kind == "PONG" and match is not None and int(match.group(1)) == token:
                    return
                if kind == "READY":
                    log.info("pulse light on %s booted: %s", self.port, raw.decode("ascii", "replace"))
                    break  # the board just started: ask again at once
                _seen_line(seen, raw, kind, match)
                if seen.garbled and seen.garbled[-1] is raw:
                    break  # the answer was probably this line: ask again at once
        if self._partial:
            seen.partial.append(bytes(self._partial))
        waited = (time.monotonic_ns() - start) / 1e9
        raise seen.error(self.port, "PING", f"within {waited:.1f} s ({attempts} PINGs, {self.timeout_s:g} s timeout, "
                                            f"{self.baud} baud)")

    # -- queries ------------------------------------------------------------------------------------------------

    def ping(self) -> float:
        """-> seconds from writing PING to reading its PONG (the serial round trip)."""
        token = self._next_token()

        def parse(kind: str, m: re.Match[str] | None) -> int | None:
            return int(m.group(2)) if kind == "PONG" and m is not None and int(m.group(1)) == token else None

        _us, t_before, t_after = self._query(f"PING {token}", parse)
        return (t_after - t_before) / 1e9

    def version(self) -> str:
        """-> the firmware's VERSION line; :class:`WrongFirmware` unless it is NLOSPULSE with protocol 1.x."""
        def parse(kind: str, m: re.Match[str] | None) -> str | None:
            return m.group(0) if kind == FIRMWARE_NAME and m is not None else None

        line, _b, _a = self._query("VERSION", parse)
        m = _ANSWERS[FIRMWARE_NAME].fullmatch(line)
        assert m is not None
        if int(m.group(1)) != PROTOCOL_MAJOR:
            raise WrongFirmware(self.port, f"firmware {line!r} speaks protocol {m.group(1)}.x, this driver "
                                           f"{PROTOCOL_MAJOR}.x: flash firmware/pulse_light/pulse_light.ino")
        for key, value in re.findall(r"(\w+)=(\d+)", m.group(3)):
            if key in self.limits:
                self.limits[key] = int(value)
        self.firmware = line
        return line

    def status(self) -> tuple[bool, int]:
        """-> (busy, last sequence number the device accepted)."""
        busy, last, _us = self._status()
        return busy, last

    def _status(self) -> tuple[bool, int, int]:
        def parse(kind: str, m: re.Match[str] | None) -> tuple[bool, int, int] | None:
            if kind == "STATUS" and m is not None:
                return m.group(1) == "busy", int(m.group(2)), int(m.group(3))
            return None

        return self._query("STATUS", parse)[0]

    def stop(self) -> None:
        """Switch the light off now, aborting a running train."""
        def parse(kind: str, m: re.Match[str] | None) -> bool | None:
            return True if kind == "STOPPED" else None

        self._query("STOP", parse)

    def _log(self, seq: int) -> tuple[_LogState | None, int]:
        """-> (what the device did with command ``seq``, or None if it never received it; time of the answer)."""
        def parse(kind: str, m: re.Match[str] | None) -> tuple[_LogState | None] | None:
            if kind != "LOG" or m is None or int(m.group(1)) != seq:
                return None
            if m.group(2) is None:
                return (None,)
            onsets = tuple(int(v) for v in m.group(5).split())
            return (_LogState(int(m.group(2)), int(m.group(3)), m.group(4) == "1", onsets),)

        (state,), _before, after = self._query(f"LOG {seq}", parse)
        return state, after

    # -- pulses -------------------------------------------------------------------------------------------------

    def pulse(self, ms: int) -> PulseRecord:
        """Light the LED for ``ms`` milliseconds; returns once it is off again, with the onset's times."""
        return self._fire(1, ms, 0)[0]

    def train(self, pulses: int, pulse_ms: int, gap_ms: int) -> list[PulseRecord]:
        """``pulses`` pulses of ``pulse_ms`` ms, ``gap_ms`` ms dark between them, timed by the device.

        Returns when the last pulse is off: one record per pulse, in order.
        """
        return self._fire(pulses, pulse_ms, gap_ms)

    def _fire(self, n: int, ms: int, gap_ms: int) -> list[PulseRecord]:
        self._check_range(n, ms, gap_ms)
        seq = self._next_seq()
        command = f"PULSE {seq} {ms}" if n == 1 and gap_ms == 0 else f"TRAIN {seq} {n} {ms} {gap_ms}"
        try:
            return self._run_fire(command, seq, n, ms, gap_ms)
        except KeyboardInterrupt:
            log.warning("interrupted: switching the pulse light on %s off", self.port)
            try:
                self.stop()
            except PulseLightError as exc:
                log.warning("could not stop the pulse light: %s", exc)
            raise

    def _run_fire(self, command: str, seq: int, n: int, ms: int, gap_ms: int) -> list[PulseRecord]:
        period_ns = (ms + gap_ms) * 1_000_000
        timeout_ns = round(self.timeout_s * 1e9)
        onsets: dict[int, tuple[int, int]] = {}  # index -> (t_host_after_ns, device_us)
        self._drain()
        t_sent = self._send(command)
        sends = 1
        deadline = t_sent + timeout_ns
        done = False
        while not done:
            got = self._next_line(deadline)
            kind, match = self._parse(got[0]) if got is not None else ("", None)
            if got is not None and kind == "READY":
                self.resets_seen += 1
                raise ProtocolError(self.port, f"the device reset during {command!r} (banner {got[0]!r}): check "
                                               "its power supply and USB cable; the pulses may be incomplete")
            if got is not None and match is not None and kind in ("OK", "DONE", "ERR") and \
                    match.group(1) == str(seq):
                t_line = got[1]
                if kind == "OK":
                    index = int(match.group(2))
                    onsets.setdefault(index, (t_line, int(match.group(3))))
                    deadline = t_line + (ms * 1_000_000 if index == n - 1 else period_ns) + timeout_ns
                    continue
                if kind == "DONE" and len(onsets) == n:
                    done = True
                    continue
                if kind == "ERR" and match.group(2) != "repeat":
                    raise ProtocolError(self.port, f"the device refused {command!r}: {match.group(2)}")
                # DONE with an OK missing, or "repeat": fall through to ask the device what it did
            elif got is not None and match is not None:
                continue  # a stale answer to an earlier command
            elif got is not None and kind not in _ANSWERS and _is_printable(got[0]):
                log.warning("pulse light on %s: ignoring unexpected line %r", self.port, got[0])
                continue
            # a timeout, a garbled line or an inconsistent answer: ask the device what it did with `seq`
            state, t_log = self._log(seq)
            if state is None:
                if sends > self.retries:
                    raise NoAnswer(self.port, f"{command!r} never reached the device in {sends} tries (it says it "
                                              "did not receive it): check the USB cable")
                log.warning("pulse light on %s: %r was lost, sending it again", self.port, command)
                self._drain()
                t_sent = self._send(command)
                sends += 1
                deadline = t_sent + timeout_ns
                continue
            for index, device_us in enumerate(state.onsets_us):
                onsets.setdefault(index, (t_log, device_us))
            if state.done:
                if state.fired < n:
                    raise ProtocolError(self.port, f"{command!r} stopped after {state.fired} of {n} pulses "
                                                   "(a STOP from another program?)")
                done = True
            else:
                remaining = n - state.fired
                deadline = t_log + (remaining * period_ns if remaining else ms * 1_000_000) + timeout_ns
        return [PulseRecord(i, ms, t_sent, onsets[i][0], onsets[i][1]) for i in range(n)]

    def _check_range(self, n: int, ms: int, gap_ms: int) -> None:
        checks = (("pulses", n, 1, self.limits["max_pulses"]), ("pulse_ms", ms, 1, self.limits["max_ms"]),
                  ("gap_ms", gap_ms, 0, self.limits["max_gap_ms"]))
        for name, value, low, high in checks:
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise PulseLightError(self.port, f"{name} must be a whole number in {low}..{high}, got {value!r}")

    def _next_seq(self) -> int:
        self._seq = self._seq % MAX_SEQ + 1
        return self._seq

    def _next_token(self) -> int:
        self._token = self._token % MAX_SEQ + 1
        return self._token

    # -- line I/O -----------------------------------------------------------------------------------------------

    def _query(self, command: str, parse: Callable[[str, re.Match[str] | None], T | None]) -> tuple[T, int, int]:
        """Send an idempotent ``command`` until ``parse`` accepts an answer -> (value, t_sent_ns, t_answer_ns)."""
        seen = _Seen()
        for attempt in range(self.retries + 1):
            if attempt:
                log.info("pulse light on %s: no valid answer to %s, retry %d of %d", self.port, command.split()[0],
                         attempt, self.retries)
            self._drain()
            t_sent = self._send(command)
            deadline = t_sent + round(self.timeout_s * 1e9)
            while (got := self._next_line(deadline)) is not None:
                raw, t_line = got
                kind, match = self._parse(raw)
                value = parse(kind, match)
                if value is not None:
                    return value, t_sent, t_line
                if kind == "READY":
                    self.resets_seen += 1
                    log.warning("pulse light on %s reset (banner %r)", self.port, raw)
                    break
                _seen_line(seen, raw, kind, match)
                if seen.garbled and seen.garbled[-1] is raw:
                    break  # the answer was probably this line: ask again at once
            if self._partial:
                seen.partial.append(bytes(self._partial))
        raise seen.error(self.port, command.split()[0], f"in {self.retries + 1} tries of {self.timeout_s:g} s")

    @staticmethod
    def _parse(raw: bytes) -> tuple[str, re.Match[str] | None]:
        """-> (first word, its full match against that answer's grammar or None)."""
        if not _is_printable(raw):
            return "", None
        text = raw.decode("ascii").strip()
        kind = text.split(" ", 1)[0]
        pattern = _ANSWERS.get(kind)
        return kind, (pattern.fullmatch(text) if pattern is not None else None)

    def _port(self) -> serial.Serial:
        if self._ser is None:
            raise PulseLightError(self.port, "the port is not open (call open() or use `with`)")
        return self._ser

    def _send(self, command: str) -> int:
        """Write one command line -> host monotonic ns just before the write."""
        import serial

        ser = self._port()
        log.debug("-> %s", command)
        t_ns = time.monotonic_ns()
        try:
            ser.write(command.encode("ascii") + b"\n")
            ser.flush()
        except (serial.SerialException, OSError) as exc:
            raise PortLost(self.port, f"writing {command.split()[0]} failed: {exc} (cable pulled?)") from exc
        return t_ns

    def _drain(self) -> None:
        """Forget unread answers and any partial line, before a new command."""
        import serial

        ser = self._port()
        try:
            pending = ser.read(ser.in_waiting) if ser.in_waiting else b""
        except (serial.SerialException, OSError) as exc:
            raise PortLost(self.port, f"reading failed: {exc} (cable pulled?)") from exc
        stale = [raw for raw, _t in self._lines] + ([bytes(self._partial) + pending] if self._partial or pending
                                                      else [])
        if stale:
            log.debug("discarding stale input %r", stale)
        if any(raw.startswith(b"READY ") or b"\nREADY " in raw for raw in stale):
            self.resets_seen += 1
            log.warning("pulse light on %s reset since the last command", self.port)
        self._lines.clear()
        self._partial.clear()

    def _next_line(self, deadline_ns: int) -> tuple[bytes, int] | None:
        """-> (next line without its end, host ns when it was read), or None at ``deadline_ns``."""
        import serial

        ser = self._port()
        while not self._lines:
            if time.monotonic_ns() >= deadline_ns:
                return None
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except (serial.SerialException, OSError) as exc:
                raise PortLost(self.port, f"reading failed: {exc} (cable pulled?)") from exc
            if not chunk:
                continue
            t_ns = time.monotonic_ns()
            self._partial += chunk
            *complete, rest = bytes(self._partial).split(b"\n")
            self._partial = bytearray(rest)
            for raw in complete:
                raw = raw.rstrip(b"\r")
                if raw:
                    log.debug("<- %r", raw)
                    self._lines.append((raw, t_ns))
        return self._lines.pop(0)


def _seen_line(seen: _Seen, raw: bytes, kind: str, match: re.Match[str] | None) -> None:
    """Sort one line that was not the awaited answer into ``seen``."""
    seen.lines += 1
    if not _is_printable(raw) or (kind in _ANSWERS and match is None):
        seen.garbled.append(raw)
    elif kind == "ERR" and match is not None:
        seen.refused.append(raw.decode("ascii"))
    elif kind not in _ANSWERS:
        seen.foreign.append(raw.decode("ascii"))


def mark_timing_ms(light: PulseLight, source: str | Path = "session.yaml") -> tuple[int, int]:
    """-> (pulse_ms, gap_ms) of the manifest ``source``'s ``pulse_light``; :class:`ConfigError` out of range."""
    pulse_ms = round(light.pulse_s * 1000)
    gap_ms = round(light.gap_s * 1000)
    if not 1 <= pulse_ms <= MAX_MS:
        raise ConfigError(source, "pulse_light.pulse_s", f"expected 0.001..{MAX_MS / 1000:g} s, "
                                                                 f"got {light.pulse_s}")
    if not 0 <= gap_ms <= MAX_GAP_MS:
        raise ConfigError(source, "pulse_light.gap_s", f"expected 0..{MAX_GAP_MS / 1000:g} s, "
                                                               f"got {light.gap_s}")
    if not 1 <= light.pulses <= MAX_PULSES:
        raise ConfigError(source, "pulse_light.pulses", f"expected 1..{MAX_PULSES}, got {light.pulses}")
    return pulse_ms, gap_ms


def fire_mark(client: PulseLightClient, light: PulseLight) -> list[PulseRecord]:
    """Fire one start or stop mark as the manifest says: ``pulses`` pulses of ``pulse_s``, ``gap_s`` dark between.

    Returns when the light is off again, one record per pulse.
    """
    pulse_ms, gap_ms = mark_timing_ms(light)
    if light.pulses == 1:
        return [client.pulse(pulse_ms)]
    return client.train(light.pulses, pulse_ms, gap_ms)


def write_pulse_log(path: Path, records: Sequence[tuple[str, PulseRecord]]) -> None:
    """Write ``(mark, record)`` rows as CSV (columns :data:`LOG_COLUMNS`), atomically."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(LOG_COLUMNS)
    for mark, r in records:
        writer.writerow([mark, r.index, r.pulse_ms, r.t_host_before_ns, r.t_host_after_ns,
                         "" if r.device_us is None else r.device_us])
    atomic_write(Path(path), buf.getvalue())


def read_pulse_log(path: Path) -> list[tuple[str, PulseRecord]]:
    """Read a CSV written by :func:`write_pulse_log`; :class:`ConfigError` naming the row for a bad file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read the pulse log: {exc.strerror or exc}") from exc
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or tuple(rows[0]) != LOG_COLUMNS:
        raise ConfigError(path, "header", f"expected columns {','.join(LOG_COLUMNS)}")
    out: list[tuple[str, PulseRecord]] = []
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != len(LOG_COLUMNS):
            raise ConfigError(path, f"line {line_no}", f"expected {len(LOG_COLUMNS)} values, got {len(row)}")
        try:
            values: list[Any] = [int(v) for v in row[1:5]]
            device = int(row[5]) if row[5] else None
        except ValueError as exc:
            raise ConfigError(path, f"line {line_no}", f"expected whole numbers: {exc}") from exc
        out.append((row[0], PulseRecord(values[0], values[1], values[2], values[3], device)))
    return out
