"""``rig markers``: printable true-scale sheets of board files (marker boards and the ChArUco board)."""

from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = """\
Render each board file as a printable sheet at true scale: a marker board (dictionary,
marker_length_m, markers) or a ChArUco board (squares_x, squares_y, ...). Each sheet carries a
100 mm scale bar and a caption; print at 100% / actual size and measure the bar. --paper fit
(default) sizes the page to the board (plotter / print shop); a4, a3 and letter refuse boards
that do not fit. Writes OUT/<board name>.png (dpi stored in the file) or .pdf.
"""


def cmd_markers(args: argparse.Namespace) -> int:
    from rig.calibrate.markers import write_marker_sheets

    written = write_marker_sheets([Path(b) for b in args.boards], Path(args.out), fmt=args.format,
                                  dpi=args.dpi, paper=args.paper)
    for w in written:
        print(f"wrote {w.path} ({w.page_mm[0]:.0f} x {w.page_mm[1]:.0f} mm)")
        for warning in w.warnings:
            print(f"WARNING: {warning}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("markers", help="printable true-scale sheets of board files",
                       description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("boards", nargs="+", metavar="BOARD.yaml", help="marker board or ChArUco board files")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the sheets into")
    p.add_argument("--format", choices=("png", "pdf"), default="png", help="sheet file format (default: png)")
    p.add_argument("--dpi", type=float, default=300.0, help="print resolution, dots per inch (default: 300)")
    p.add_argument("--paper", choices=("a4", "a3", "letter", "fit"), default="fit",
                   help="paper size; fit = page sized to the board (default: fit)")
    p.set_defaults(func=cmd_markers)
