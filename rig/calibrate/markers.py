"""``rig markers``: printable sheets of the marker boards and the ChArUco board, at true scale.

Each board file (a marker board per the board YAML contract, or a ChArUco board file) becomes one
page: the board rasterised at the chosen dpi (marker side = ``marker_length_m * dpi / 0.0254`` px),
a 100 mm scale bar to check the print, and a caption naming the file, dictionary, ids and sizes.
Marker boards are drawn in their own plane axes (u right, v up), so image rows run down = -v.
PNG files carry the dpi (pHYs); PDF pages are the paper's physical size (both written with Pillow,
which keeps one raster pixel per printed dot).
"""

from __future__ import annotations

import logging
import textwrap
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from calibration.boards import CharucoSpec, MarkerBoard, aruco_dictionary, load_board, load_charuco
from nlos_core.atomic import atomic_path
from nlos_core.config import read_yaml_mapping
from nlos_core.errors import UserError

log = logging.getLogger(__name__)

MM_PER_INCH = 25.4
#: Paper sizes (width, height) in mm, portrait; either orientation is tried.
PAPERS_MM: dict[str, tuple[float, float]] = {"a4": (210.0, 297.0), "a3": (297.0, 420.0),
                                             "letter": (215.9, 279.4)}
MARGIN_MM = 10.0       # white paper around the board (printers cannot print the outer ~5 mm)
BAR_AREA_MM = 10.0     # scale bar (and its label) below the board
LINE_MM = 4.5          # one caption line (8 pt text)
CHAR_MM = 1.8          # generous width of one caption character, for wrapping
TEXT_MM = 2.8          # caption text height (about 8 pt)
SCALE_BAR_MM = 100.0
FORMATS = ("png", "pdf")


class SheetError(UserError):
    """A board that cannot be laid out on the chosen paper."""


@dataclass(frozen=True)
class Sheet:
    """One rendered page.

    Attributes:
        image: (H, W) uint8 page raster, 255 = paper, at ``dpi``.
        dpi: raster resolution, dots per inch.
        page_mm: ``(width, height)`` of the page in mm.
        caption: the text lines printed under the board (already wrapped to the page).
        footer_top_mm, footer_left_mm: distance from the page's top and left edges to the scale bar
            area under the board.
        warnings: layout problems worth telling the user (e.g. markers without a quiet zone).
    """

    image: np.ndarray
    dpi: float
    page_mm: tuple[float, float]
    caption: tuple[str, ...]
    footer_top_mm: float
    footer_left_mm: float
    warnings: tuple[str, ...]


def px_per_mm(dpi: float) -> float:
    return dpi / MM_PER_INCH


def load_any_board(path: Path) -> MarkerBoard | CharucoSpec:
    """A board YAML file -> MarkerBoard (``markers`` key) or CharucoSpec (``squares_x`` key)."""
    data = read_yaml_mapping(Path(path))
    if "squares_x" in data or "squares_y" in data:
        return load_charuco(path)
    return load_board(path)


def module_m(dictionary: str, marker_length_m: float) -> float:
    """Side of one marker bit (module), m: the black square holds markerSize + 2 border modules."""
    return marker_length_m / (aruco_dictionary(dictionary).markerSize + 2)


def quiet_zone_warnings(board: MarkerBoard, name: str = "board") -> list[str]:
    """Pairs of markers closer than one module of white between them (detectors need that quiet zone)."""
    module = module_m(board.dictionary, board.marker_length_m)
    out: list[str] = []
    c = board.centers_m
    for i in range(len(c)):
        for j in range(i + 1, len(c)):
            # Gap between two axis-aligned squares along the axis that separates them.
            gap = float(np.max(np.abs(c[i] - c[j]))) - board.marker_length_m
            if gap < module - 1e-9:
                out.append(f"{name}: markers {board.ids[i]} and {board.ids[j]} are only {gap * 1000:.1f} mm apart, "
                           f"less than one module ({module * 1000:.1f} mm) of white: detection may fail")
    return out


def _marker_board_raster(board: MarkerBoard, ppmm: float, margin_mm: float) -> np.ndarray:
    """-> (H, W) uint8: the markers on white, with ``margin_mm`` of paper around their extent."""
    u0, u1, v0, v1 = board.extent_m(margin_mm / 1000.0)
    w_px, h_px = round((u1 - u0) * 1000 * ppmm), round((v1 - v0) * 1000 * ppmm)
    img = np.full((h_px, w_px), 255, np.uint8)
    side_px = round(board.marker_length_m * 1000 * ppmm)
    dictionary = aruco_dictionary(board.dictionary)
    for mid, (u, v) in zip(board.ids, board.centers_m, strict=True):
        marker = cv2.aruco.generateImageMarker(dictionary, int(mid), side_px, borderBits=1)
        # Image x = u - u0, image y = v1 - v (v up on the board, rows down in the image).
        x0 = round((u - u0) * 1000 * ppmm - side_px / 2)
        y0 = round((v1 - v) * 1000 * ppmm - side_px / 2)
        img[y0:y0 + side_px, x0:x0 + side_px] = marker
    return img


def _charuco_raster(spec: CharucoSpec, ppmm: float, margin_mm: float) -> np.ndarray:
    """-> (H, W) uint8: the ChArUco board with ``margin_mm`` of paper around its squares."""
    w_m, h_m = spec.size_m()
    w_px, h_px = round(w_m * 1000 * ppmm), round(h_m * 1000 * ppmm)
    inner = spec.cv_board().generateImage((w_px, h_px), marginSize=0, borderBits=1)
    pad = round(margin_mm * ppmm)
    return cv2.copyMakeBorder(inner, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)


def _page_size_mm(board_mm: tuple[float, float], footer_mm: float, paper: str, label: str) -> tuple[float, float]:
    need = (board_mm[0], board_mm[1] + footer_mm)
    if paper == "fit":
        return (max(need[0], SCALE_BAR_MM + 30.0 + 2 * MARGIN_MM), need[1])
    if paper not in PAPERS_MM:
        raise SheetError(f"unknown paper {paper!r} (expected {', '.join(PAPERS_MM)} or fit)")
    pw, ph = PAPERS_MM[paper]
    for w, h in ((pw, ph), (ph, pw)):
        if need[0] <= w and need[1] <= h:
            return (w, h)
    raise SheetError(f"{label}: the board needs {need[0]:.0f} x {need[1]:.0f} mm with its margin and caption, "
                     f"which does not fit {paper.upper()} ({pw:.0f} x {ph:.0f} mm, either orientation); "
                     f"use a larger --paper or --paper fit (print shop / plotter)")


def render_sheet(board: MarkerBoard | CharucoSpec, *, dpi: float = 300.0, paper: str = "fit",
                 label: str = "board") -> Sheet:
    """A board -> its page: (H, W) uint8 raster at ``dpi``, board centred above a scale bar and caption.

    Raises SheetError when the board does not fit ``paper`` (a4, a3, letter; fit sizes the page to the board).
    """
    if not 50.0 <= dpi <= 2400.0:
        raise SheetError(f"dpi must be between 50 and 2400, got {dpi:g}")
    if paper != "fit" and paper not in PAPERS_MM:
        raise SheetError(f"unknown paper {paper!r} (expected {', '.join(PAPERS_MM)} or fit)")
    ppmm = px_per_mm(dpi)
    warnings: list[str] = []
    if isinstance(board, MarkerBoard):
        # Keep at least one module of white beyond the outer markers, as between them.
        margin_mm = max(MARGIN_MM, module_m(board.dictionary, board.marker_length_m) * 1000)
        raster = _marker_board_raster(board, ppmm, margin_mm)
        warnings += quiet_zone_warnings(board, label)
        ids = ", ".join(str(i) for i in board.ids)
        text = [f"{label}: {board.dictionary}, ids {ids}, marker {board.marker_length_m * 1000:.1f} mm "
                f"(black square side)"]
    else:
        raster = _charuco_raster(board, ppmm, MARGIN_MM)
        n_markers = len(board.cv_board().getIds())
        text = [f"{label}: ChArUco {board.squares_x} x {board.squares_y} squares of "
                f"{board.square_length_m * 1000:.1f} mm, markers {board.marker_length_m * 1000:.1f} mm, "
                f"{board.dictionary} ids 0-{n_markers - 1}"]
    text.append(f"print at 100% / actual size (no 'fit to page'); measure the {SCALE_BAR_MM:.0f} mm scale bar")
    board_mm = (raster.shape[1] / ppmm, raster.shape[0] / ppmm)
    # Wrap the caption to the narrowest page it may get; the footer grows with the lines.
    width_mm = max(board_mm[0], SCALE_BAR_MM + 30.0 + 2 * MARGIN_MM) - 2 * MARGIN_MM
    chars = max(20, int(width_mm / CHAR_MM))
    caption = tuple(line for t in text for line in textwrap.wrap(t, chars))
    footer_mm = BAR_AREA_MM + LINE_MM * len(caption) + MARGIN_MM / 2
    page_mm = _page_size_mm(board_mm, footer_mm, paper, label)
    page_w, page_h = round(page_mm[0] * ppmm), round(page_mm[1] * ppmm)
    page = np.full((page_h, page_w), 255, np.uint8)
    x0 = (page_w - raster.shape[1]) // 2
    y0 = max(0, (page_h - round(footer_mm * ppmm) - raster.shape[0]) // 2)
    page[y0:y0 + raster.shape[0], x0:x0 + raster.shape[1]] = raster
    footer_top_px = y0 + raster.shape[0]
    bar_x = max(round(MARGIN_MM * ppmm), x0 + round(MARGIN_MM * ppmm))
    _draw_scale_bar(page, ppmm, x=bar_x, y=footer_top_px + round(2 * ppmm))
    page = _draw_caption(page, ppmm, bar_x, footer_top_px, caption)
    return Sheet(page, float(dpi), page_mm, caption, footer_top_px / ppmm, bar_x / ppmm, tuple(warnings))


def _draw_scale_bar(page: np.ndarray, ppmm: float, x: int, y: int) -> None:
    """A 100 mm black bar with 10 mm ticks, top-left at (x, y) px, drawn into ``page`` in place."""
    length = round(SCALE_BAR_MM * ppmm)
    thick = max(2, round(1.5 * ppmm))
    page[y:y + thick, x:x + length] = 0
    tick_w = max(1, round(0.3 * ppmm))
    for k in range(11):
        tx = x + round(k * 10 * ppmm)
        tall = round((3.0 if k % 5 == 0 else 1.8) * ppmm)
        left = min(max(x, tx - tick_w // 2), x + length - tick_w)  # end ticks stay inside the 100 mm
        page[y:y + thick + tall, left:left + tick_w] = 0


def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    """A sans-serif font of ``size_px`` pixels: matplotlib's bundled DejaVu Sans, else PIL's default."""
    try:
        from matplotlib import font_manager

        return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), size_px)
    except (ImportError, OSError, ValueError):
        return ImageFont.load_default(size_px)


def _draw_caption(page: np.ndarray, ppmm: float, x_px: int, footer_top_px: int,
                  caption: tuple[str, ...]) -> np.ndarray:
    """(H, W) uint8 page -> a copy with the scale bar's label and the caption lines written in the footer."""
    img = Image.fromarray(page)
    draw = ImageDraw.Draw(img)
    font = _font(max(8, round(TEXT_MM * ppmm)))
    draw.text((x_px + round((SCALE_BAR_MM + 3.0) * ppmm), footer_top_px + round(1.0 * ppmm)),
              f"{SCALE_BAR_MM:.0f} mm", fill=0, font=font)
    for k, line in enumerate(caption):
        y = footer_top_px + round((BAR_AREA_MM + LINE_MM * k) * ppmm)
        draw.text((x_px, y), line, fill=0, font=font)
    return np.asarray(img, dtype=np.uint8).copy()


def save_sheet(path: Path, sheet: Sheet) -> None:
    """Write a sheet as PNG (dpi stored in pHYs) or PDF (page of the physical size), by suffix; atomic."""
    path = Path(path)
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise SheetError(f"{path}: unknown sheet format {fmt!r} (expected {', '.join(FORMATS)})")
    img = Image.fromarray(sheet.image)
    with atomic_path(path) as tmp:
        if fmt == "png":
            img.save(tmp, format="PNG", dpi=(sheet.dpi, sheet.dpi), optimize=False)
        else:
            # PIL sizes the PDF page as pixels / resolution inches: exactly the sheet's paper.
            img.save(tmp, format="PDF", resolution=sheet.dpi, title=path.stem)


@dataclass(frozen=True)
class WrittenSheet:
    """A sheet file written by :func:`write_marker_sheets`."""

    board_path: Path
    path: Path
    page_mm: tuple[float, float]
    warnings: tuple[str, ...]


def write_marker_sheets(board_paths: list[Path], out_dir: Path, *, fmt: str = "png", dpi: float = 300.0,
                        paper: str = "fit") -> list[WrittenSheet]:
    """Render every board file to ``out_dir/<board stem>.<fmt>``; all are laid out before any is written.

    Raises FormatError for a bad board file, SheetError for one that does not fit the paper.
    """
    if fmt not in FORMATS:
        raise SheetError(f"unknown format {fmt!r} (expected {', '.join(FORMATS)})")
    if not board_paths:
        raise SheetError("no board file given")
    sheets: list[tuple[Path, Sheet]] = []
    for bp in board_paths:
        bp = Path(bp)
        sheets.append((bp, render_sheet(load_any_board(bp), dpi=dpi, paper=paper, label=bp.name)))
    stems = [bp.stem for bp, _ in sheets]
    if len(set(stems)) != len(stems):
        raise SheetError(f"board files share a name ({', '.join(stems)}): their sheets would overwrite each other")
    out: list[WrittenSheet] = []
    for bp, sheet in sheets:
        path = Path(out_dir) / f"{bp.stem}.{fmt}"
        save_sheet(path, sheet)
        for w in sheet.warnings:
            log.warning("%s", w)
        log.info("wrote %s (%.0f x %.0f mm)", path, *sheet.page_mm)
        out.append(WrittenSheet(bp, path, sheet.page_mm, sheet.warnings))
    return out


def marker_side_px(marker_length_m: float, dpi: float) -> float:
    """Printed marker side in raster pixels: ``marker_length_m * dpi / 0.0254``."""
    return marker_length_m * dpi / (MM_PER_INCH / 1000.0)


__all__ = ["FORMATS", "PAPERS_MM", "Sheet", "SheetError", "WrittenSheet", "load_any_board", "marker_side_px",
           "module_m", "quiet_zone_warnings", "render_sheet", "save_sheet", "write_marker_sheets"]
