"""ArUco marker detection with OpenCV's current API (cv2.aruco.ArucoDetector), tuned for small markers.

One detector set-up for every board the rig reads (head board, floor reference board), so the room
calibration and the tracker see markers the same way. Detection can be limited to a region of
interest; corners always come back in full-image pixel coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.boards import MarkerBoard, aruco_dictionary
from calibration.edges import refine_corners_by_edges

_REFINEMENT = {
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}


@dataclass(frozen=True)
class DetectorConfig:
    """ArUco detector settings.

    Attributes:
        refinement: corner refinement, one of none, subpix, contour, apriltag. Sub-pixel refinement on the
            marker's own black-white corners is the most precise on sharp and mildly blurred images.
        refine_win_px: largest half-size of the sub-pixel refinement window.
        refine_win_rel: the window's half-size as a fraction of the marker's module (bit) size. OpenCV's default,
            0.3, leaves a 3x3 window on markers under about 20 px, where cornerSubPix slides off the corner;
            0.75 keeps it inside the black border and clear of the inner bits' edges.
        adaptive_win_step: step between the adaptive-threshold window sizes tried (3..23 px); a finer step
            finds more markers in soft or unevenly lit images at a small cost.
        min_perimeter_rate: smallest marker perimeter accepted, as a fraction of the image's larger side.
        edge_refine: then locate each marker's corners on its four edges (calibration.edges), several times
            more precise than any corner-window method on small, blurred markers.
    """

    refinement: str = field(default="subpix")
    refine_win_px: int = 5
    refine_win_rel: float = 0.75
    adaptive_win_step: int = 4
    min_perimeter_rate: float = 0.02
    edge_refine: bool = True

    def __post_init__(self) -> None:
        if self.refinement not in _REFINEMENT:
            raise ValueError(f"refinement must be one of {', '.join(_REFINEMENT)}, got {self.refinement!r}")
        if self.refine_win_px < 1 or self.adaptive_win_step < 1:
            raise ValueError(f"refine_win_px and adaptive_win_step must be >= 1, got "
                             f"{self.refine_win_px} and {self.adaptive_win_step}")
        if not 0.0 < self.refine_win_rel <= 1.0:
            raise ValueError(f"refine_win_rel must be in (0, 1], got {self.refine_win_rel}")
        if not 0.0 < self.min_perimeter_rate < 4.0:
            raise ValueError(f"min_perimeter_rate must be in (0, 4), got {self.min_perimeter_rate}")

    def parameters(self) -> cv2.aruco.DetectorParameters:
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = _REFINEMENT[self.refinement]
        p.cornerRefinementWinSize = self.refine_win_px
        p.relativeCornerRefinmentWinSize = self.refine_win_rel
        p.cornerRefinementMaxIterations = 50
        p.cornerRefinementMinAccuracy = 0.01
        p.adaptiveThreshWinSizeStep = self.adaptive_win_step
        p.minMarkerPerimeterRate = self.min_perimeter_rate
        return p


MIN_MODULE_PX = 2.5
"""Smallest module (one bit cell, or the black border's width) in px that :class:`MarkerDetector` reads.

Not a setting: what OpenCV's contour search and bit sampling manage with these parameters. Measured on
rendered DICT_4X4 markers (6 modules across; area-sampled, 0.6 px blur, 1.5 grey levels of noise, every
5 degrees of rotation): found in 28 % of images at 10 px (1.7 px per module), 56 % at 14 px, 83 % at 15 px
(2.5 px per module), 92 % at 18 px and all from 20 px. In the simulator's 5 x 3.5 m room the tracker (all
four markers needed, motion blur) measured 22 % of the frames whose smallest marker was 11 px, about half
at 12-13 px and 86-93 % from 14-16 px. Pinned by tests/unit/calibration/test_coverage.py.
"""


@dataclass(frozen=True)
class MarkerSizeLimit:
    """The smallest marker side, px, the detector finds in an image, and what sets it.

    Attributes:
        side_px: the binding minimum, the larger of the two below.
        perimeter_side_px: ``minMarkerPerimeterRate`` x the image's larger side / 4 (OpenCV drops contours
            whose perimeter is shorter).
        module_side_px: :data:`MIN_MODULE_PX` x the modules across a marker (its bits plus
            ``markerBorderBits`` on each side): smaller, the bits cannot be read.
        modules: modules across one marker.
    """

    side_px: float
    perimeter_side_px: float
    module_side_px: float
    modules: int
    min_perimeter_rate: float
    image_side_px: int

    def describe(self) -> str:
        """-> e.g. ``15.0 px (2.5 px per module x 6 modules; minMarkerPerimeterRate 0.02 x 640 px / 4 = 3.2 px)``."""
        return (f"{self.side_px:.1f} px ({MIN_MODULE_PX:g} px per module x {self.modules} modules; "
                f"minMarkerPerimeterRate {self.min_perimeter_rate:g} x {self.image_side_px} px / 4 = "
                f"{self.perimeter_side_px:.1f} px)")


def min_marker_side_px(config: DetectorConfig, image_size_px: tuple[int, int], dictionary: str) -> MarkerSizeLimit:
    """Detector settings, ``(width, height)`` px, a board's dictionary -> the smallest marker side it finds.

    OpenCV applies ``minMarkerPerimeterRate`` to the image it searches: a whole frame here, the tracker's
    first search of every take (a search window round the last pose has a smaller limit, but only after the
    board was found in a whole frame).
    """
    params = config.parameters()
    side = max(int(image_size_px[0]), int(image_size_px[1]))
    perimeter_side = float(params.minMarkerPerimeterRate) * side / 4.0
    modules = int(aruco_dictionary(dictionary).markerSize) + 2 * int(params.markerBorderBits)
    module_side = MIN_MODULE_PX * modules
    return MarkerSizeLimit(max(perimeter_side, module_side), perimeter_side, module_side, modules,
                           float(params.minMarkerPerimeterRate), side)


@dataclass(frozen=True)
class MarkerDetections:
    """Markers found in one image.

    Attributes:
        ids: (M,) int64 marker ids, unique, ascending.
        corners_px: (M, 4, 2) float64 corners (TL, TR, BR, BL of the marker image), full-image pixels.
        refined: (M,) bool, whether edge refinement located the marker's four sides (all True when it was
            not asked for). A marker whose edges cannot be found is often partly covered.
    """

    ids: np.ndarray
    corners_px: np.ndarray
    refined: np.ndarray | None = None

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        corners = np.asarray(self.corners_px, dtype=np.float64).reshape(len(ids), 4, 2)
        refined = np.ones(len(ids), bool) if self.refined is None else np.asarray(self.refined, bool).reshape(-1)
        if refined.shape != ids.shape:
            raise ValueError(f"refined must have shape {ids.shape}, got {refined.shape}")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "corners_px", corners)
        object.__setattr__(self, "refined", refined)

    def __len__(self) -> int:
        return len(self.ids)

    @staticmethod
    def empty() -> MarkerDetections:
        return MarkerDetections(np.zeros(0, np.int64), np.zeros((0, 4, 2)))

    def select(self, keep: np.ndarray) -> MarkerDetections:
        """(M,) bool mask or index array -> the detections it picks."""
        assert self.refined is not None  # set in __post_init__
        return MarkerDetections(self.ids[keep], self.corners_px[keep], self.refined[keep])


class MarkerDetector:
    """Detects one board's markers; reusable across frames (keeps the OpenCV detector).

    With the camera's ``K`` (3, 3) and ``dist`` (5,), edge refinement fits the sides as straight lines in
    undistorted coordinates, exact even where the lens bends them.
    """

    def __init__(self, board: MarkerBoard, config: DetectorConfig | None = None, *,
                 K: np.ndarray | None = None, dist: np.ndarray | None = None) -> None:
        self.board = board
        self.config = config or DetectorConfig()
        dictionary = aruco_dictionary(board.dictionary)
        self._detector = cv2.aruco.ArucoDetector(dictionary, self.config.parameters())
        self._bits = int(dictionary.markerSize)
        self._board_ids = set(board.ids.tolist())
        self._K, self._dist = K, dist

    def detect(self, image: np.ndarray, roi_px: tuple[float, float, float, float] | None = None) -> MarkerDetections:
        """(H, W) or (H, W, 3) uint8 image -> the board's markers, corners in full-image px.

        ``roi_px = (x, y, w, h)`` limits the search to that rectangle (clipped to the image). Ids not on the
        board are ignored; an id seen twice is dropped (it cannot be told which one is the board's).
        """
        full = to_gray(image)
        gray, x0, y0 = full, 0, 0
        if roi_px is not None:
            x0, y0, x1, y1 = clip_roi(roi_px, full.shape[1], full.shape[0])
            gray = full[y0:y1, x0:x1]
            if gray.size == 0:
                return MarkerDetections.empty()
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return MarkerDetections.empty()
        ids = ids.reshape(-1).astype(np.int64)
        pts = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2) + np.array([x0, y0], dtype=np.float64)
        unique, counts = np.unique(ids, return_counts=True)
        good = {int(i) for i, c in zip(unique, counts, strict=True) if c == 1} & self._board_ids
        keep = np.array([int(i) in good for i in ids], dtype=bool)
        order = np.argsort(ids[keep], kind="stable")
        ids, pts = ids[keep][order], pts[keep][order]
        if not self.config.edge_refine or len(ids) == 0:
            return MarkerDetections(ids, pts)
        refined_px, ok = refine_corners_by_edges(full, pts, self._bits, K=self._K, dist=self._dist)
        return MarkerDetections(ids, refined_px, ok)


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3) BGR uint8 -> (H, W) uint8."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {arr.dtype}")
    if arr.ndim == 2:
        return arr
    if arr.ndim == 3 and arr.shape[2] == 3:
        return cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"image must have shape (H, W) or (H, W, 3), got {arr.shape}")


def clip_roi(roi_px: tuple[float, float, float, float], width_px: int, height_px: int) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` -> ``(x0, y0, x1, y1)`` clipped to a ``width_px`` x ``height_px`` image."""
    x, y, w, h = (round(float(v)) for v in roi_px)
    return max(x, 0), max(y, 0), min(x + w, width_px), min(y + h, height_px)


def board_object_points(board: MarkerBoard, ids: np.ndarray) -> np.ndarray:
    """(M,) ids present on the board -> (M, 4, 3) float m: their corners in the board frame."""
    index = {int(i): k for k, i in enumerate(board.ids.tolist())}
    try:
        rows = [index[int(i)] for i in np.asarray(ids).reshape(-1)]
    except KeyError as exc:
        raise ValueError(f"marker id {exc.args[0]} is not on the board (ids {board.ids.tolist()})") from None
    return board.corners_board_m()[rows]
