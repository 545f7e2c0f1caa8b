"""``rig preview SESSION``: the live set-up page (see :mod:`rig.preview`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_preview(args: argparse.Namespace) -> int:
    from rig.preview.run import run_preview

    return run_preview(Path(args.session), host=args.host, port=args.port, fps=args.fps,
                       sim_led=Path(args.sim_led) if args.sim_led else None,
                       model=Path(args.model) if args.model else None)


def register(sub: argparse._SubParsersAction) -> None:
    from rig.preview.run import DEFAULT_PORT, LOOPBACK

    p = sub.add_parser(
        "preview", help="live page of both cameras, the pulse light and the set-up checks, in a browser",
        description="Opens both cameras as rig record does and serves a page (on this machine only, unless --host) "
                    "showing them live: the head board's markers, sharpness and room position, the walking area, "
                    "the wall's crop, histogram and signal view, the pulse light's Fire button and brightness "
                    "traces; boxes drawn on the page set pulse_roi_px and the wall crop in session.yaml. Prints the "
                    "page's URL with its token (every request needs it). Ctrl-C stops it.")
    p.add_argument("session", help="session folder or its session.yaml")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0: any free one)")
    p.add_argument("--host", default=LOOPBACK,
                   help=f"address to listen on (default {LOOPBACK}: this machine only; another one opens the page "
                        "to that network, with a warning)")
    p.add_argument("--fps", type=float, default=5.0, help="pictures per second on the page (default 5)")
    p.add_argument("--sim-led", metavar="FILE",
                   help="draw the simulated pulse light's LED (python -m rig.sim.pulse_device --led-file FILE) into "
                        "the frames, for demos and tests without hardware")
    p.add_argument("--model", metavar="RUN",
                   help="a trained run (or checkpoint): track the person from the wall camera live and draw it on the "
                        "room map next to the head board's measured position, with the running error")
    p.set_defaults(func=cmd_preview)
