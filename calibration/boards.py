"""Marker boards (head board, floor reference board) and the ChArUco calibration board.

Board YAML (contract): ``dictionary``, ``marker_length_m``, ``markers: [{id, center_m: [u, v]}]``.
Board plane axes: u right, v up, w = u x v out of the printed face, metres. A marker's corners in
OpenCV order (TL, TR, BR, BL of the marker image) lie at (u-h, v+h), (u+h, v+h), (u+h, v-h),
(u-h, v-h) with h = marker_length_m / 2.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.yamlio import number, require
from nlos_core.config import describe, read_yaml_mapping, write_yaml
from nlos_core.errors import FormatError

# Corner offsets (in units of h) of a marker, OpenCV order: TL, TR, BR, BL.
_CORNER_SIGNS = np.array([[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]])


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """The predefined cv2.aruco dictionary called ``name`` (e.g. ``DICT_4X4_50``)."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        raise ValueError(f"unknown ArUco dictionary {name!r} (expected a name such as DICT_4X4_50)")
    return cv2.aruco.getPredefinedDictionary(code)


def dictionary_size(name: str) -> int:
    """How many marker ids the dictionary ``name`` holds."""
    return int(aruco_dictionary(name).bytesList.shape[0])


@dataclass(frozen=True)
class MarkerBoard:
    """A flat board carrying unrotated ArUco markers.

    Attributes:
        dictionary: cv2.aruco predefined dictionary name.
        marker_length_m: side of each marker's black square.
        ids: (M,) int marker ids, in file order.
        centers_m: (M, 2) float marker centres (u, v) in the board plane.
    """

    dictionary: str
    marker_length_m: float
    ids: np.ndarray
    centers_m: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        centers = np.asarray(self.centers_m, dtype=np.float64)
        if centers.shape != (len(ids), 2):
            raise ValueError(f"centers_m must have shape ({len(ids)}, 2), got {centers.shape}")
        if len(set(ids.tolist())) != len(ids):
            raise ValueError(f"marker ids must be unique, got {ids.tolist()}")
        if self.marker_length_m <= 0:
            raise ValueError(f"marker_length_m must be > 0, got {self.marker_length_m}")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "centers_m", centers)

    @property
    def half_m(self) -> float:
        return self.marker_length_m / 2.0

    def corners_board_m(self) -> np.ndarray:
        """-> (M, 4, 3) float m: each marker's corners (TL, TR, BR, BL) in the board frame, w = 0."""
        uv = self.centers_m[:, None, :] + self.half_m * _CORNER_SIGNS[None, :, :]
        return np.concatenate([uv, np.zeros((*uv.shape[:2], 1))], axis=2)

    def extent_m(self, margin_m: float = 0.0) -> tuple[float, float, float, float]:
        """``(u_min, u_max, v_min, v_max)`` of the markers, grown by ``margin_m``."""
        c = self.corners_board_m()
        return (float(c[..., 0].min() - margin_m), float(c[..., 0].max() + margin_m),
                float(c[..., 1].min() - margin_m), float(c[..., 1].max() + margin_m))

    def white_mask(self, px_per_m: float, margin_m: float = 0.0
                   ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
        """-> ((H, W) bool: True where the printed board is white, each marker drawn from its dictionary with a
        one-module black border; u right, v up, row 0 at v_max), the mask's extent_m(margin_m)).

        The one rasterisation of the board: the simulator prints it, the model-based tracker fits it.
        """
        u0, u1, v0, v1 = self.extent_m(margin_m)
        w, h = round((u1 - u0) * px_per_m), round((v1 - v0) * px_per_m)
        white = np.ones((h, w), bool)
        side = round(self.marker_length_m * px_per_m)
        dictionary = aruco_dictionary(self.dictionary)
        for mid, (u, v) in zip(self.ids, self.centers_m, strict=True):
            marker = cv2.aruco.generateImageMarker(dictionary, int(mid), side, borderBits=1)
            c = round((u - self.half_m - u0) * px_per_m)
            r = round((v1 - (v + self.half_m)) * px_per_m)
            white[r:r + side, c:c + side] = marker > 127
        return white, (u0, u1, v0, v1)

    def cv_board(self) -> cv2.aruco.Board:
        """The equivalent cv2.aruco.Board (for matchImagePoints / drawing)."""
        obj = self.corners_board_m().astype(np.float32)
        return cv2.aruco.Board(list(obj), aruco_dictionary(self.dictionary), self.ids.astype(np.int32))


def load_board(path: Path) -> MarkerBoard:
    """Read a board YAML file; every mistake names the file and the key."""
    path = Path(path)
    data = read_yaml_mapping(path)
    unknown = sorted(set(data) - {"dictionary", "marker_length_m", "markers", "name", "notes"})
    if unknown:
        raise FormatError(path, unknown[0], "unknown key (expected dictionary, marker_length_m, markers)")
    name = require(data, "dictionary", path)
    if not isinstance(name, str):
        raise FormatError(path, "dictionary", f"expected a dictionary name such as DICT_4X4_50, got {describe(name)}")
    try:
        size = dictionary_size(name)
    except ValueError as exc:
        raise FormatError(path, "dictionary", str(exc)) from None
    length = number(require(data, "marker_length_m", path), path, "marker_length_m", positive=True)
    markers = require(data, "markers", path)
    if not isinstance(markers, list) or not markers:
        raise FormatError(path, "markers", f"expected a non-empty list of {{id, center_m}}, got {describe(markers)}")
    ids: list[int] = []
    centers: list[tuple[float, float]] = []
    for i, m in enumerate(markers):
        key = f"markers[{i}]"
        if not isinstance(m, dict) or set(m) != {"id", "center_m"}:
            raise FormatError(path, key, f"expected {{id: N, center_m: [u, v]}}, got {describe(m)}")
        mid = m["id"]
        if isinstance(mid, bool) or not isinstance(mid, int) or not 0 <= mid < size:
            raise FormatError(path, f"{key}.id", f"expected a marker id 0..{size - 1} of {name}, got {describe(mid)}")
        if mid in ids:
            raise FormatError(path, f"{key}.id", f"duplicate marker id {mid} (also markers[{ids.index(mid)}])")
        c = m["center_m"]
        if not isinstance(c, list) or len(c) != 2:
            raise FormatError(path, f"{key}.center_m", f"expected [u, v] in metres, got {describe(c)}")
        centers.append((number(c[0], path, f"{key}.center_m[0]"), number(c[1], path, f"{key}.center_m[1]")))
        ids.append(mid)
    board = MarkerBoard(name, length, np.array(ids), np.array(centers))
    _check_no_overlap(board, path)
    return board


def _check_no_overlap(board: MarkerBoard, path: Path) -> None:
    c = board.centers_m
    for i in range(len(c)):
        for j in range(i + 1, len(c)):
            if np.all(np.abs(c[i] - c[j]) < board.marker_length_m):
                raise FormatError(path, f"markers[{j}].center_m",
                                  f"marker {board.ids[j]} overlaps marker {board.ids[i]} "
                                  f"(centres closer than marker_length_m = {board.marker_length_m})")


def save_board(path: Path, board: MarkerBoard) -> None:
    """Write a board YAML file (contract format)."""
    data: dict[str, Any] = {
        "dictionary": board.dictionary,
        "marker_length_m": float(board.marker_length_m),
        "markers": [{"id": int(i), "center_m": [float(c[0]), float(c[1])]}
                    for i, c in zip(board.ids, board.centers_m, strict=True)],
    }
    write_yaml(Path(path), data)


def square_board(dictionary: str, marker_length_m: float, spacing_m: float, first_id: int = 0) -> MarkerBoard:
    """Four markers at the corners of a square board, ids TL, TR, BR, BL, as in the contract example.

    ``spacing_m`` is the distance between neighbouring marker centres.
    """
    s = spacing_m / 2.0
    centers = np.array([[-s, s], [s, s], [s, -s], [-s, -s]])
    return MarkerBoard(dictionary, marker_length_m, np.arange(first_id, first_id + 4), centers)


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco calibration board (project YAML: ``squares_x, squares_y, square_length_m,
    marker_length_m, dictionary``)."""

    squares_x: int
    squares_y: int
    square_length_m: float
    marker_length_m: float
    dictionary: str

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length_m,
                                      self.marker_length_m, aruco_dictionary(self.dictionary))

    def size_m(self) -> tuple[float, float]:
        return (self.squares_x * self.square_length_m, self.squares_y * self.square_length_m)


def load_charuco(path: Path) -> CharucoSpec:
    """Read a ChArUco board YAML file."""
    path = Path(path)
    data = read_yaml_mapping(path)
    keys = ("squares_x", "squares_y", "square_length_m", "marker_length_m", "dictionary")
    unknown = sorted(set(data) - set(keys))
    if unknown:
        raise FormatError(path, unknown[0], f"unknown key (expected {', '.join(keys)})")
    for k in ("squares_x", "squares_y"):
        v = require(data, k, path)
        if isinstance(v, bool) or not isinstance(v, int) or v < 2:
            raise FormatError(path, k, f"expected a whole number >= 2, got {describe(v)}")
    square = number(require(data, "square_length_m", path), path, "square_length_m", positive=True)
    marker = number(require(data, "marker_length_m", path), path, "marker_length_m", positive=True)
    if marker >= square:
        raise FormatError(path, "marker_length_m", f"expected less than square_length_m = {square}, got {marker}")
    name = require(data, "dictionary", path)
    if not isinstance(name, str):
        raise FormatError(path, "dictionary", f"expected a dictionary name, got {describe(name)}")
    try:
        aruco_dictionary(name)
    except ValueError as exc:
        raise FormatError(path, "dictionary", str(exc)) from None
    return CharucoSpec(data["squares_x"], data["squares_y"], square, marker, name)


def save_charuco(path: Path, spec: CharucoSpec) -> None:
    """Write a ChArUco board YAML file."""
    write_yaml(Path(path), {"squares_x": spec.squares_x, "squares_y": spec.squares_y,
                            "square_length_m": spec.square_length_m, "marker_length_m": spec.marker_length_m,
                            "dictionary": spec.dictionary})
