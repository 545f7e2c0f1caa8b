"""``rig pulse [SESSION]``: check the sync pulse light (port, firmware, round trip) and with ``--fire`` flash marks."""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path


def cmd_pulse(args: argparse.Namespace) -> int:
    from nlos_core.errors import ConfigError
    from rig.pulselight.client import (
        PulseLightClient,
        PulseRecord,
        device_delta_us,
        fire_mark,
        mark_timing_ms,
        write_pulse_log,
    )
    from rig.session.manifest import PulseLight, load_session, manifest_path

    source: str | Path = "rig pulse (defaults)"
    light = PulseLight()
    if args.session:
        source = manifest_path(Path(args.session))
        light = load_session(Path(args.session), require_files=False).pulse_light
    port = args.port or light.port
    baud = args.baud or light.baud
    if args.count < 1:
        raise ConfigError("command line", "--count", f"expected a number of marks >= 1, got {args.count}")
    if not 1 <= args.pings <= 100:
        raise ConfigError("command line", "--pings", f"expected 1..100 pings, got {args.pings}")
    checks = (("--timeout", args.timeout, args.timeout > 0), ("--boot-s", args.boot_s, args.boot_s >= 0),
              ("--every", args.every, args.every >= 0))
    for option, value, ok in checks:
        if not ok:
            raise ConfigError("command line", option, f"expected seconds {'> 0' if option == '--timeout' else '>= 0'}, "
                                                   f"got {value}")
    if args.fire:
        pulse_ms, gap_ms = mark_timing_ms(light, source)
    log_rows: list[tuple[str, PulseRecord]] = []
    with PulseLightClient(port, baud, timeout_s=args.timeout, boot_s=args.boot_s) as client:
        print(f"pulse light on {port} at {baud} baud: {client.firmware}")
        rtts_ms = [client.ping() * 1e3 for _ in range(args.pings)]
        print(f"ping round trip: median {statistics.median(rtts_ms):.2f} ms (min {min(rtts_ms):.2f}, "
              f"max {max(rtts_ms):.2f}) over {len(rtts_ms)} pings")
        if not args.fire:
            print("ok (add --fire to flash a mark and check that both cameras see it)")
            return 0
        for k in range(args.count):
            if k:
                time.sleep(args.every)
            records = fire_mark(client, light)
            log_rows += [(f"mark{k + 1}", r) for r in records]
            first = records[0].device_us
            onsets = ", ".join(f"+{device_delta_us(first, r.device_us) / 1e3:.1f}" for r in records
                               if first is not None and r.device_us is not None)
            latency_ms = (records[0].t_host_after_ns - records[0].t_host_before_ns) / 1e6
            shape = f"{len(records)} pulses of {pulse_ms} ms, {gap_ms} ms dark between" if len(records) > 1 else \
                f"1 pulse of {pulse_ms} ms"
            print(f"mark {k + 1}/{args.count}: {shape}; device onsets {onsets} ms; "
                  f"command to first OK {latency_ms:.1f} ms")
    if args.log:
        write_pulse_log(Path(args.log), log_rows)
        print(f"wrote {args.log}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "pulse", help="check the sync pulse light; --fire flashes a start/stop mark (to position the light)",
        description="Opens the pulse light's serial port, checks the firmware (NLOSPULSE 1.x) and the round trip. "
                    "With --fire it flashes one mark as the session's pulse_light section says (pulses of pulse_s "
                    "with gap_s dark between them), or --count marks, so both cameras can be checked to see it. "
                    "Without SESSION, the defaults (/dev/ttyACM0, 115200 baud, one 0.2 s pulse) or --port/--baud.")
    p.add_argument("session", nargs="?", help="session folder or its session.yaml (its pulse_light section)")
    p.add_argument("--port", help="serial port, overriding the session's pulse_light.port (e.g. /dev/ttyACM0)")
    p.add_argument("--baud", type=int, help="baud rate, overriding the session's (the firmware uses 115200)")
    p.add_argument("--fire", action="store_true", help="flash the mark (default: only check the light)")
    p.add_argument("--count", type=int, default=1, help="with --fire: number of marks (default 1)")
    p.add_argument("--every", type=float, default=1.0, help="seconds between marks with --count (default 1)")
    p.add_argument("--pings", type=int, default=5, metavar="N", help="pings for the round-trip figure (default 5)")
    p.add_argument("--log", help="with --fire: write the pulses' host and device times to this CSV")
    p.add_argument("--timeout", type=float, default=0.5, help="seconds to wait for each answer (default 0.5)")
    p.add_argument("--boot-s", type=float, default=2.5,
                   help="seconds to wait for a board that resets when the port opens (default 2.5)")
    p.set_defaults(func=cmd_pulse)
