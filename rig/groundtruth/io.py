"""The track CSV (contract) and its per-frame HDF5 detail file: the one reader and writer of each.

Track CSV: a header, then one row per video frame, every frame, in order:
``frame,x_m,y_m,z_m,valid,markers,reproj_px`` (the contract) followed by ``rule`` (``all``: every
marker of the board detected and used, the paper's policy; ``partial``: fewer, accepted by option;
``model``: detection failed and the board's rendered model was fitted to the image, every marker inside
the image and fitting; empty when invalid; reproj_px is empty on model rows), ``reason`` (why an invalid
frame was not measured: ``no_markers``, ``too_few_markers``, ``reproj``, ``no_pose``, ``model_fit``: a
model fit was tried and refused), ``detected`` (markers found, used or not), ``yaw_rad`` (board heading in
the room), ``search`` (``roi``, ``full`` or ``none``) and ``method`` (``detected`` on ``all``/``partial`` rows,
``model`` on model rows, empty when invalid). x, y, z are empty where ``valid`` is 0.

The HDF5 file beside it (same stem, ``.h5``) keeps what the later steps and a person inspecting a
take want: per frame and per board marker the corners in px, the board pose and the room position,
and as attributes the inputs, the configuration and a summary.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from nlos_core.errors import ConfigError, MediaError

CONTRACT_COLUMNS = ("frame", "x_m", "y_m", "z_m", "valid", "markers", "reproj_px")
COLUMNS = (*CONTRACT_COLUMNS, "rule", "reason", "detected", "yaw_rad", "search", "method")
RULES = ("", "all", "partial", "model")
REASONS = ("", "no_markers", "too_few_markers", "reproj", "no_pose", "model_fit")
SEARCHES = ("none", "roi", "full")


@dataclass
class TrackResult:
    """Per-frame tracking results of one video, N frames and K board markers (axis order: frame, marker).

    Attributes:
        ids: (K,) board marker ids, in board-file order.
        position_room_m: (N, 3) board origin in the room frame; NaN where no pose.
        valid: (N,) bool, measured under the policy.
        markers: (N,) int, markers used for the pose.
        detected: (N, K) bool, which markers were found.
        corners_px: (N, K, 4, 2) float32 refined corners; NaN where not found.
        T_cam_from_board: (N, 4, 4) board pose in the camera; NaN where no pose.
        reproj_px: (N,) RMS reprojection error; NaN where no pose.
        ambiguity: (N,) planar-twin error ratio (inf when unambiguous); NaN where no pose.
        yaw_rad: (N,) heading of the board's u axis in the room; NaN where no pose.
        rule, reason, search: (N,) uint8 codes into RULES, REASONS, SEARCHES.
        fit_residual: (N,) RMS residual of the model fit over the fitted contrast where one was made; else NaN.
    """

    ids: np.ndarray
    position_room_m: np.ndarray
    valid: np.ndarray
    markers: np.ndarray
    detected: np.ndarray
    corners_px: np.ndarray
    T_cam_from_board: np.ndarray
    reproj_px: np.ndarray
    ambiguity: np.ndarray
    yaw_rad: np.ndarray
    rule: np.ndarray
    reason: np.ndarray
    search: np.ndarray
    fit_residual: np.ndarray

    @staticmethod
    def empty(n_frames: int, ids: np.ndarray) -> TrackResult:
        k = len(ids)
        nan = np.full(n_frames, np.nan)
        return TrackResult(
            ids=np.asarray(ids, dtype=np.int64), position_room_m=np.full((n_frames, 3), np.nan),
            valid=np.zeros(n_frames, bool), markers=np.zeros(n_frames, np.int64),
            detected=np.zeros((n_frames, k), bool), corners_px=np.full((n_frames, k, 4, 2), np.nan, np.float32),
            T_cam_from_board=np.full((n_frames, 4, 4), np.nan), reproj_px=nan.copy(), ambiguity=nan.copy(),
            yaw_rad=nan.copy(), rule=np.zeros(n_frames, np.uint8), reason=np.zeros(n_frames, np.uint8),
            search=np.zeros(n_frames, np.uint8), fit_residual=nan.copy())

    def __len__(self) -> int:
        return len(self.valid)

    def truncate(self, n_frames: int) -> TrackResult:
        """The first ``n_frames`` frames (for a video that held fewer frames than its header said)."""
        kw = {name: getattr(self, name)[:n_frames] for name in self.__dataclass_fields__ if name != "ids"}
        return TrackResult(ids=self.ids, **kw)


def _fmt(value: float, digits: int) -> str:
    return "" if not math.isfinite(value) else f"{value:.{digits}f}"


def _method(rule: str) -> str:
    """How a row's position was measured: ``detected`` (the markers found by ArUco), ``model`` (the board's
    rendered model fitted to the image), or empty (not measured)."""
    return "model" if rule == "model" else ("detected" if rule else "")


def csv_text(track: TrackResult) -> str:
    """-> the whole track CSV as text."""
    lines = [",".join(COLUMNS)]
    for i in range(len(track)):
        valid = bool(track.valid[i])
        x, y, z = (track.position_room_m[i] if valid else (math.nan,) * 3)
        lines.append(",".join([
            str(i), _fmt(float(x), 5), _fmt(float(y), 5), _fmt(float(z), 5), "1" if valid else "0",
            str(int(track.markers[i])), _fmt(float(track.reproj_px[i]), 4), RULES[track.rule[i]],
            REASONS[track.reason[i]], str(int(track.detected[i].sum())),
            _fmt(float(track.yaw_rad[i]), 5) if valid else "", SEARCHES[track.search[i]],
            _method(RULES[track.rule[i]])]))
    return "\n".join(lines) + "\n"


def partial_path(path: Path) -> Path:
    """Where an output is written before it is complete: ``track.csv`` -> ``track.csv.partial``."""
    return path.with_name(path.name + ".partial")


def write_track_h5(path: Path, track: TrackResult, attrs: dict[str, Any]) -> None:
    """Write the per-frame detail file (to ``path`` directly: callers write to a partial name)."""
    with h5py.File(path, "w") as f:
        f.create_dataset("frame", data=np.arange(len(track), dtype=np.int64))
        for name in ("ids", "position_room_m", "valid", "markers", "detected", "T_cam_from_board", "reproj_px",
                     "ambiguity", "yaw_rad", "rule", "reason", "search", "fit_residual"):
            f.create_dataset(name, data=getattr(track, name))
        f.create_dataset("corners_px", data=track.corners_px, compression="gzip", compression_opts=4)
        for name, labels in (("rule", RULES), ("reason", REASONS), ("search", SEARCHES)):
            f[name].attrs["labels"] = ",".join(labels)
        f["position_room_m"].attrs["axes"] = "frame, (x, y, z) room frame, metres"
        f["corners_px"].attrs["axes"] = "frame, marker (order of ids), corner (TL, TR, BR, BL), (x, y) px"
        f["T_cam_from_board"].attrs["axes"] = "frame, 4x4 homogeneous; p_cam = T @ p_board"
        for key, value in attrs.items():
            f.attrs[key] = value


#: Datasets added after the first detail files were written: filled in when an older file lacks them.
_ADDED = ("fit_residual",)


def read_track_h5(path: Path) -> tuple[TrackResult, dict[str, Any]]:
    """Read a detail file written by :func:`write_track_h5` -> (track, attributes)."""
    path = Path(path)
    try:
        with h5py.File(path, "r") as f:
            data = {name: f[name][()] for name in TrackResult.__dataclass_fields__ if name in f or name not in _ADDED}
            n = len(data["valid"])
            data.update({name: np.full(n, np.nan) for name in _ADDED if name not in data})
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    except (OSError, KeyError) as exc:
        raise MediaError(f"{path}: not a readable track detail file ({exc})") from None
    return TrackResult(**data), attrs


@dataclass(frozen=True)
class TrackTable:
    """A track CSV read back: N rows; the contract's columns, plus ``rule`` where the file has it.

    Attributes:
        frame: (N,) int, 0..N-1.
        position_room_m: (N, 3) float, NaN where not valid.
        valid: (N,) bool.
        markers: (N,) int.
        reproj_px: (N,) float (NaN where empty).
        rule: (N,) str ("" where invalid or absent).
    """

    frame: np.ndarray
    position_room_m: np.ndarray
    valid: np.ndarray
    markers: np.ndarray
    reproj_px: np.ndarray
    rule: np.ndarray


def _cell(value: str | None) -> float:
    return math.nan if value in (None, "") else float(value)


def load_track_csv(path: Path) -> TrackTable:
    """Read a track CSV (contract columns required, more allowed); mistakes name the file, row and column."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            reader = csv.reader(fh)
            header = next(reader, [])
            missing = [c for c in CONTRACT_COLUMNS if c not in header]
            if missing:
                raise ConfigError(path, "header", f"missing column(s) {', '.join(missing)} "
                                                  f"(expected {','.join(CONTRACT_COLUMNS)} first)")
            rows = [cells for cells in reader if cells]  # blank lines skipped, as csv.DictReader does
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read the track CSV ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(path, "", f"is not a track CSV: not UTF-8 text (byte {exc.start}: {exc.reason}); expected "
                                    f"the header {','.join(CONTRACT_COLUMNS)} and one row per frame") from None
    except csv.Error as exc:
        raise ConfigError(path, "", f"is not a track CSV ({exc})") from None
    # By column index into lists (csv.DictReader and numpy item assignment per row took 2.9 ms for a 12 s take's
    # track, read by every packaging run).
    c_frame, c_valid, c_markers, c_reproj, c_x, c_y, c_z = (header.index(c) for c in (
        "frame", "valid", "markers", "reproj_px", "x_m", "y_m", "z_m"))
    c_rule = header.index("rule") if "rule" in header else None
    n = len(rows)
    frame, valid, markers, reproj = [0] * n, [False] * n, [0] * n, [math.nan] * n
    pos = [(math.nan, math.nan, math.nan)] * n
    rule = [""] * n
    for i, cells in enumerate(rows):
        try:
            frame[i] = int(cells[c_frame])
            valid[i] = int(cells[c_valid]) == 1
            markers[i] = int(cells[c_markers] or 0)
            reproj[i] = _cell(cells[c_reproj])
            if valid[i]:
                pos[i] = (float(cells[c_x]), float(cells[c_y]), _cell(cells[c_z]))
        except (IndexError, ValueError):
            row = dict(zip(header, cells, strict=False))  # as csv.DictReader gives it: what the person sees
            raise ConfigError(path, f"row {i + 2}", f"expected numbers in {','.join(CONTRACT_COLUMNS)}, got "
                                                    f"{row}") from None
        if c_rule is not None and c_rule < len(cells):
            rule[i] = cells[c_rule]
        if frame[i] != i:
            raise ConfigError(path, f"row {i + 2}.frame", f"expected frame {i} (every frame, in order), got "
                                                          f"{frame[i]}")
    return TrackTable(np.array(frame, np.int64), np.array(pos, float).reshape(n, 3), np.array(valid, bool),
                      np.array(markers, np.int64), np.array(reproj, float), np.array(rule, dtype=str))
