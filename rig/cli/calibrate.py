"""``rig calibrate intrinsics|room``: camera intrinsics from a ChArUco video, the room frame from a floor board."""

from __future__ import annotations

import argparse

from rig.cli import calibrate_intrinsics, calibrate_room


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="calibrate the ceiling camera: intrinsics, then the room frame")
    inner = p.add_subparsers(dest="calibrate_command", metavar="WHAT", required=True)
    calibrate_intrinsics.register(inner)
    calibrate_room.register(inner)
