"""The error budget of a take's labels: how far its packaged route is expected to be from the truth, by source.

Sources (each an RMS over the route's frames, mm; they add in quadrature, being independent):

- ``intrinsics``, ``room_pose``, ``tracker``: the calibration's uncertainty and the tracker's per-frame pixel
  noise at head height, where the route goes (calibration.budget, on a grid over the walking area).
- ``sync``: the clock mapping's stated uncertainty (:func:`mapping_std_frames`, from each pulse onset's
  interval) times the person's speed along the route.
- ``sampling``: the route between two measured ceiling frames, from the track's own curvature: a straight line
  between frames k and k+1 is off by ``d tau (1 - tau) / 2`` at phase tau, d the track's second difference;
  the Akima spline (the default) by about :data:`AKIMA_FACTOR` of that (measured on the simulator's walks).
- ``gap_fill``: frames the cleaning filled: a straight line over a gap of N ceiling frames is off by
  ``d i (N - i) / 2`` at its i-th frame.

Pure functions of arrays and the calibration, but for :func:`session_calibration_map` (reads the session's
calibration files).
"""

from __future__ import annotations

import hashlib
import logging
import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from calibration.boards import MarkerBoard, load_board
from calibration.budget import (
    FloorObservation,
    floor_observation,
    head_grid_m,
    intrinsics_covariance_of,
    intrinsics_covariance_xy,
    room_pose_covariance_xy,
    single_image_pose_covariance,
    tracker_covariance_xy,
)
from calibration.camera import CameraIntrinsics, load_camera_info
from calibration.room import RoomCalibration, load_room, load_transform
from nlos_core.errors import FormatError
from nlos_core.memo import Memo

log = logging.getLogger(__name__)

SOURCES = ("intrinsics", "room_pose", "tracker", "sync", "sampling", "gap_fill")

#: The Akima spline's sampling error over the straight line's, on the simulator's walks (example preset, seeds
#: 5-7: 0.58, 0.55, 0.55 of the RMS); the budget uses it for ``sampling="akima"``.
AKIMA_FACTOR = 0.56


@dataclass(frozen=True)
class CalibrationMap:
    """The calibration's part of the budget over the walking area at head height.

    Attributes:
        xs_m, ys_m: (nx,), (ny,) grid axes, room metres.
        head_height_m: the board's height the map is for.
        var_m2: per source, (ny, nx) variance of the x-y error (trace of its covariance), m^2; ``tracker`` is per
            px^2 of corner noise (multiply by a take's sigma_px^2).
        notes: per source, what it was computed from (or why it is missing).
    """

    xs_m: np.ndarray
    ys_m: np.ndarray
    head_height_m: float
    var_m2: dict[str, np.ndarray]
    notes: dict[str, str] = field(default_factory=dict)

    def at(self, source: str, xy_m: np.ndarray) -> np.ndarray:
        """(N, 2) room x-y -> (N,) variance of ``source`` there (bilinear, clamped to the grid), m^2."""
        from scipy.interpolate import RegularGridInterpolator

        grid = self.var_m2.get(source)
        xy = np.asarray(xy_m, float).reshape(-1, 2)
        if grid is None:
            return np.zeros(len(xy))
        f = RegularGridInterpolator((self.ys_m, self.xs_m), grid, bounds_error=False, fill_value=None)
        q = np.column_stack([np.clip(xy[:, 1], self.ys_m[0], self.ys_m[-1]), np.clip(xy[:, 0], self.xs_m[0],
                                                                                     self.xs_m[-1])])
        out = np.asarray(f(q), float)
        return np.where(np.isfinite(out), np.maximum(out, 0.0), 0.0)


def parse_intrinsics_covariance(extra: dict[str, Any], path: Path | str) -> np.ndarray | None:
    """camera_info ``intrinsics_covariance`` -> (9, 9) covariance of fx fy cx cy k1 k2 p1 p2 k3, or None if absent."""
    return intrinsics_covariance_of(extra, path)


def parse_room_covariance(extra: dict[str, Any] | None, path: Path | str) -> np.ndarray | None:
    """room.yaml ``camera_to_room_covariance`` -> (6, 6) covariance (rotation vector rad, translation m), or None."""
    return _room_matrix(extra, path, "camera_to_room_covariance", (6, 6),
                        "a 6 x 6 list of lists of numbers (rotation vector [3] rad, translation [3] m)")


def parse_room_sensitivity(extra: dict[str, Any] | None, path: Path | str) -> np.ndarray | None:
    """room.yaml ``camera_to_room_intrinsics_sensitivity`` -> (6, 9) d pose / d intrinsics, or None if absent."""
    return _room_matrix(extra, path, "camera_to_room_intrinsics_sensitivity", (6, 9),
                        "a 6 x 9 list of lists of numbers (d pose / d fx fy cx cy k1 k2 p1 p2 k3)")


def _room_matrix(extra: dict[str, Any] | None, path: Path | str, key: str, shape: tuple[int, int], expected: str
                 ) -> np.ndarray | None:
    entry = (extra or {}).get(key)
    if entry is None:
        return None
    try:
        m = np.asarray(entry, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise FormatError(path, key, f"expected {expected}")
    return m


def calibration_map(cam: CameraIntrinsics, room: RoomCalibration, head_board: MarkerBoard,
                    walking_area_m: tuple[float, float, float, float], head_height_m: float, *,
                    cov_intrinsics: np.ndarray | None, cov_room: np.ndarray | None,
                    floor: FloorObservation | None, floor_sigma_px: float | None, n: int = 9,
                    sensitivity: np.ndarray | None = None) -> CalibrationMap:
    """The calibration sources over a grid (``n`` points across the walking area's width) -> their map.

    ``cov_room`` None: estimated for a single-image solve of ``floor`` with pixel noise ``floor_sigma_px``
    (:func:`calibration.budget.single_image_pose_covariance`), when both are given. ``sensitivity``: the room
    solve's (6, 9) d pose / d intrinsics (room.yaml); the intrinsics term moves the room pose by it (else
    re-solves it from ``floor``), and ``cov_room`` is then the pose's covariance given the intrinsics.
    """
    xs, ys, pts = head_grid_m(walking_area_m, head_height_m, n)
    shape = (len(ys), len(xs))
    T = room.T_room_from_cam
    var: dict[str, np.ndarray] = {}
    notes: dict[str, str] = {}
    if cov_intrinsics is not None:
        c = intrinsics_covariance_xy(cam, cov_intrinsics, T, head_board, pts, floor, sensitivity)
        var["intrinsics"] = np.trace(c, axis1=1, axis2=2).reshape(shape)
        notes["intrinsics"] = ("camera_info intrinsics_covariance, the room pose moved by room.yaml "
                               "camera_to_room_intrinsics_sensitivity" if sensitivity is not None else
                               "camera_info intrinsics_covariance, the room pose re-solved from the floor board"
                               if floor is not None else "camera_info intrinsics_covariance, the room pose held")
    else:
        notes["intrinsics"] = "no intrinsics_covariance in camera_info (rerun `rig calibrate intrinsics`): not counted"
    if cov_room is not None:
        notes["room_pose"] = "room.yaml camera_to_room_covariance"
    elif floor is not None and floor_sigma_px is not None:
        cov_room = single_image_pose_covariance(cam, T, floor, floor_sigma_px)
        notes["room_pose"] = (f"estimated for one floor-board image, {floor_sigma_px:.3f} px noise per coordinate "
                              "(no camera_to_room_covariance in room.yaml; a tape-measured board pose adds its own "
                              "error, not counted)")
    else:
        notes["room_pose"] = "no camera_to_room_covariance in room.yaml and no floor-board residual: not counted"
    if cov_room is not None:
        var["room_pose"] = np.trace(room_pose_covariance_xy(cov_room, T, pts), axis1=1, axis2=2).reshape(shape)
    var["tracker"] = np.trace(tracker_covariance_xy(cam, T, head_board, pts, 1.0), axis1=1, axis2=2).reshape(shape)
    notes["tracker"] = "head-board corner noise from the take's reprojection residuals"
    return CalibrationMap(xs, ys, float(head_height_m), var, notes)


def session_calibration_map(sess: Any, head_height_m: float | None = None, n: int = 9) -> CalibrationMap | None:
    """A session's calibration map (rig.session.manifest.Session), or None without intrinsics and room.yaml."""
    cal = sess.calibration
    if cal.ceiling_intrinsics is None or cal.room is None:
        return None
    cam_path, room_path = sess.path(cal.ceiling_intrinsics), sess.path(cal.room)
    cam = load_camera_info(cam_path)
    room = load_room(room_path)
    head_board = load_board(sess.path(sess.boards.head))
    floor = None
    if sess.boards.floor is not None and cal.floor_board_pose is not None:
        floor_board = load_board(sess.path(sess.boards.floor))
        T_board = load_transform(sess.path(cal.floor_board_pose), "board_to_room")
        floor = floor_observation(cam, room.T_room_from_cam, floor_board, T_board)
    sigma = _floor_sigma_px(room.extra or {}, floor)
    height = head_height_m if head_height_m is not None else sess.head_height_m(sess.subject or None)
    args = (cam, room, head_board, sess.walking_area(), height)
    kwargs = {"cov_intrinsics": parse_intrinsics_covariance(cam.extra, cam_path),
              "cov_room": parse_room_covariance(room.extra, room_path), "floor": floor, "floor_sigma_px": sigma,
              "n": n, "sensitivity": parse_room_sensitivity(room.extra, room_path)}
    return _remembered_map(args, kwargs)


#: Calibration maps made in this process, by their inputs' values (16, the least recently used dropped first): a
#: session's takes share one, made once (2-7 ms with a lab's calibration; benchmarks/README.md, issue 18).
MAPS: Memo[bytes, CalibrationMap] = Memo(16)


def _remembered_map(args: tuple[Any, ...], kwargs: dict[str, Any]) -> CalibrationMap:
    """:func:`calibration_map` of these inputs, made once per process: the key is their pickled values (equal
    bytes, equal values: the map is a pure function of them), the map shared read-only."""
    try:
        key = hashlib.sha256(pickle.dumps((args, sorted(kwargs.items())), protocol=5)).digest()
    except (pickle.PicklingError, TypeError, AttributeError):  # a value that cannot be pickled: made, not kept
        return calibration_map(*args, **kwargs)
    known = MAPS.get(key)
    if known is not None:
        return known
    cmap = calibration_map(*args, **kwargs)
    for arr in (cmap.xs_m, cmap.ys_m, *cmap.var_m2.values()):
        arr.flags.writeable = False  # shared by the takes that use it: a change would be a bug, raised
    MAPS.put(key, cmap)
    return cmap


def _floor_sigma_px(extra: dict[str, Any], floor: FloorObservation | None) -> float | None:
    """room.yaml's ``residual_px`` (RMS length of the residual vectors) -> noise per pixel coordinate, corrected
    for the six pose parameters the fit took up; None without one."""
    r = extra.get("residual_px")
    if floor is None or not isinstance(r, int | float) or not math.isfinite(r) or r <= 0:
        return None
    m = 2 * len(floor.points_room_m)
    return float(r) / math.sqrt(2.0) * math.sqrt(m / max(m - 6, 1))


def tracker_sigma_px(reproj_px: np.ndarray, valid: np.ndarray, corners: int = 16) -> float:
    """The track's per-frame RMS reprojection errors -> corner noise per pixel coordinate: the median frame's RMS
    residual length over sqrt(2), corrected for the six pose parameters each frame's fit took up."""
    r = np.asarray(reproj_px, float)[np.asarray(valid, bool)]
    r = r[np.isfinite(r)]
    if not len(r):
        return 0.0
    m = 2 * corners
    return float(np.median(r)) / math.sqrt(2.0) * math.sqrt(m / (m - 6))


def mapping_std_frames(wall_onsets: np.ndarray, ceiling_onsets: np.ndarray, half_widths: np.ndarray,
                       f_wall: np.ndarray) -> np.ndarray:
    """The sync's stated uncertainty: (P,) paired onsets (sensor frames) and each pulse's half-width (ceiling
    frames: the sync fit's ``|scale u + offset - v| <= h``) -> (N,) std of the mapped ceiling frame at ``f_wall``.

    The mappings that satisfy every pulse's interval form a polygon in (value at the first pulse, value at the
    last); the truth is taken to lie anywhere in it: the std at f is the range of the mapping there over
    sqrt(12). Intervals that do not all intersect: a least-squares line with each pulse's std ``h / sqrt(3)``.
    """
    u, v, h = (np.asarray(a, float) for a in (wall_onsets, ceiling_onsets, half_widths))
    f = np.asarray(f_wall, float)
    span = u[-1] - u[0]
    lam_p = (u - u[0]) / span
    lam_f = (f - u[0]) / span
    # Constraint i: |(1 - lam_i) c0 + lam_i c1 - v_i| <= h_i; vertices: pairs of active constraint lines.
    rows = np.column_stack([1.0 - lam_p, lam_p])
    lines = [(rows[i], v[i] + s * h[i]) for i in range(len(u)) for s in (1.0, -1.0)]
    verts = []
    for i in range(len(lines)):
        for j in range(i + 1, len(lines)):
            A = np.stack([lines[i][0], lines[j][0]])
            if abs(np.linalg.det(A)) < 1e-12:
                continue
            c = np.linalg.solve(A, [lines[i][1], lines[j][1]])
            if np.all(np.abs(rows @ c - v) <= h + 1e-9):
                verts.append(c)
    if verts:
        V = np.array(verts)  # (K, 2)
        vals = (1.0 - lam_f)[:, None] * V[None, :, 0] + lam_f[:, None] * V[None, :, 1]
        return np.asarray((vals.max(axis=1) - vals.min(axis=1)) / math.sqrt(12.0))
    w = 3.0 / np.maximum(h, 1e-6) ** 2
    A = rows * np.sqrt(w)[:, None]
    cov = np.linalg.inv(A.T @ A)
    g = np.column_stack([1.0 - lam_f, lam_f])
    return np.sqrt(np.einsum("ni,ij,nj->n", g, cov, g))


def sync_half_widths(sync_data: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The sync JSON -> (wall onsets, ceiling onsets (sensor frames), half-widths in ceiling frames) as the sync
    fit (rig.sync.fit.pair_and_fit) bounds each pulse."""
    w, c = sync_data["wall"], sync_data["ceiling"]
    u = np.asarray(w.get("pulse_onsets_sensor", w["pulse_onsets"]), float)
    v = np.asarray(c.get("pulse_onsets_sensor", c["pulse_onsets"]), float)
    nominal = float(c["fps"]) / float(w["fps"])
    unc_u = np.asarray(w.get("onset_uncertainty", [0.0] * len(u)), float)
    unc_v = np.asarray(c.get("onset_uncertainty", [0.0] * len(v)), float)
    return u, v, unc_u * nominal + unc_v + 0.002


def second_differences_m(xyz_m: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """(N, 3) track on the sensor axis, (N,) measured -> (N,) length of the x-y second difference at each frame
    (NaN where frame k-1, k or k+1 is not measured), m."""
    xy = np.asarray(xyz_m, float)[:, :2]
    ok = np.asarray(measured, bool)
    d = np.full(len(xy), np.nan)
    if len(xy) >= 3:
        good = ok[:-2] & ok[1:-1] & ok[2:]
        dd = np.linalg.norm(xy[2:] - 2 * xy[1:-1] + xy[:-2], axis=1)
        d[1:-1] = np.where(good, dd, np.nan)
    return d


def _nearest_fill(d: np.ndarray) -> np.ndarray:
    """Fill the NaNs of (N,) with the nearest finite value (0 where none)."""
    ok = np.isfinite(d)
    if not ok.any():
        return np.zeros_like(d)
    idx = np.flatnonzero(ok)
    pos = np.searchsorted(idx, np.arange(len(d))).clip(0, len(idx) - 1)
    prev = idx[np.maximum(pos - 1, 0)]
    nxt = idx[pos]
    pick = np.where(np.abs(np.arange(len(d)) - prev) < np.abs(nxt - np.arange(len(d))), prev, nxt)
    return np.where(ok, d, d[pick])


def sampling_errors_m(xyz_m: np.ndarray, measured: np.ndarray, filled: np.ndarray, pos: np.ndarray,
                      sampling: str = "akima", sigma_track_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Expected route error from sampling between ceiling frames and from gap filling, m.

    (N, 3) cleaned track, (N,) measured, (N,) filled (sensor axis), (M,) sample coordinates (ceiling sensor frame
    coordinate minus 0.5 of each wall frame) -> ((M,) sampling error, (M,) gap-fill error). The second differences
    are corrected for the track's own noise (``6 sigma_track^2``).
    """
    d = second_differences_m(xyz_m, measured)
    d = np.sqrt(np.maximum(d ** 2 - 6.0 * sigma_track_m ** 2, 0.0))
    d = _nearest_fill(d)
    n = len(d)
    pos = np.asarray(pos, float)
    k0 = np.clip(np.floor(pos).astype(np.int64), 0, n - 1)
    k1 = np.clip(k0 + 1, 0, n - 1)
    tau = np.clip(pos - np.floor(pos), 0.0, 1.0)
    lin = 0.5 * 0.5 * (d[k0] + d[k1]) * tau * (1.0 - tau)
    meas = np.asarray(measured, bool)
    both = meas[k0] & meas[k1]
    sampling_m = np.where(both, lin * (AKIMA_FACTOR if sampling == "akima" else 1.0), lin)
    # Gap filling: position in the gap and its length, per filled frame, then along the route.
    fill = np.asarray(filled, bool)
    idx = np.arange(n)
    prev = np.maximum.accumulate(np.where(meas, idx, -1))
    nxt = np.minimum.accumulate(np.where(meas, idx, n)[::-1])[::-1]
    i = (idx - prev).astype(float)
    N = (nxt - prev).astype(float)
    ends = 0.5 * (d[np.clip(prev, 0, n - 1)] + d[np.clip(nxt, 0, n - 1)])
    gap = np.where(fill, 0.5 * ends * i * (N - i), 0.0)
    gap_m = (1.0 - tau) * gap[k0] + tau * gap[k1]
    return np.where(both, sampling_m, np.where(fill[k0] | fill[k1], 0.0, sampling_m)), gap_m


def p95_radial(var_total_m2: np.ndarray) -> float:
    """(N,) per-frame variance of an x-y error (isotropic Gaussian each) -> the 95th percentile of its length over
    the frames: x with mean_k exp(-x^2 / var_k) = 0.05."""
    v = np.asarray(var_total_m2, float)
    v = v[v > 0]
    if not len(v):
        return 0.0
    lo, hi = 0.0, float(np.sqrt(v.max() * -math.log(0.05 / len(v)) + 1e-30)) + 1e-12
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if np.mean(np.exp(-mid ** 2 / v)) > 0.05:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def summarize(var_m2: dict[str, np.ndarray], interpolated: np.ndarray | None = None) -> dict[str, Any]:
    """Per source (N,) variances over a clip's frames -> the manifest's ``label_error_mm``: rms, p95 and the
    sources' RMS (mm), and the RMS over measured and over gap-filled frames apart."""
    total = sum(var_m2.values())
    assert isinstance(total, np.ndarray)
    out: dict[str, Any] = {"rms": round(1000 * float(np.sqrt(np.mean(total))), 3),
                           "p95": round(1000 * p95_radial(total), 3),
                           "sources": {k: round(1000 * float(np.sqrt(np.mean(v))), 3) for k, v in var_m2.items()}}
    if interpolated is not None:
        interp = np.asarray(interpolated, bool)
        for name, mask in (("measured_frames_rms", ~interp), ("gap_filled_frames_rms", interp)):
            out[name] = round(1000 * float(np.sqrt(np.mean(total[mask]))), 3) if mask.any() else None
    return out


def route_variances(cmap: CalibrationMap | None, route_xy_m: np.ndarray, sigma_px: float, speed_m_s: np.ndarray,
                    sync_std_frames: np.ndarray, ceiling_fps: float, sampling_m: np.ndarray, gap_m: np.ndarray
                    ) -> dict[str, np.ndarray]:
    """Per-frame variance (m^2) of each source along a route (N, 2) -> {source: (N,)} in :data:`SOURCES` order."""
    n = len(route_xy_m)
    out: dict[str, np.ndarray] = {}
    for s in ("intrinsics", "room_pose"):
        out[s] = cmap.at(s, route_xy_m) if cmap is not None else np.zeros(n)
    out["tracker"] = sigma_px ** 2 * cmap.at("tracker", route_xy_m) if cmap is not None else np.zeros(n)
    out["sync"] = (np.asarray(sync_std_frames, float) / ceiling_fps * np.asarray(speed_m_s, float)) ** 2
    out["sampling"] = np.asarray(sampling_m, float) ** 2
    out["gap_fill"] = np.asarray(gap_m, float) ** 2
    return out


def max_route_error_flag(budget: dict[str, Any], limit_mm: float) -> bool:
    """Whether a clip's budget exceeds ``quality.max_route_error_mm``: its expected RMS route error (the limit's
    name's quantity; the 95th percentile, reported beside it, is not what is flagged)."""
    return bool(budget["rms"] > limit_mm)


def write_budget_map(path: Path, cmap: CalibrationMap, sigma_px: float, title: str = "",
                     routes_xy_m: list[np.ndarray] | None = None) -> Path:
    """A PNG (matplotlib Agg) of the expected x-y error at head height over the walking area, mm: the calibration
    and the tracker's per-frame noise (``sigma_px``) together, with each take's route drawn over it."""
    from matplotlib.figure import Figure

    from rig.figures import save_png

    total = sum(cmap.var_m2.get(s, 0.0) * (sigma_px ** 2 if s == "tracker" else 1.0) for s in cmap.var_m2)
    mm = 1000 * np.sqrt(np.asarray(total, float))
    fig = Figure(figsize=(6.4, 4.8))
    ax = fig.add_subplot(1, 1, 1)
    dx = (cmap.xs_m[1] - cmap.xs_m[0]) / 2
    dy = (cmap.ys_m[1] - cmap.ys_m[0]) / 2
    im = ax.imshow(mm, origin="lower", cmap="magma", extent=(cmap.xs_m[0] - dx, cmap.xs_m[-1] + dx,
                                                             cmap.ys_m[0] - dy, cmap.ys_m[-1] + dy))
    fig.colorbar(im, ax=ax, label="expected x-y error (RMS), mm")
    for xy in routes_xy_m or []:
        ax.plot(xy[:, 0], xy[:, 1], color="cyan", lw=0.8)
    worst = np.unravel_index(int(np.argmax(mm)), mm.shape)
    ax.plot(cmap.xs_m[worst[1]], cmap.ys_m[worst[0]], "wx")
    ax.set_xlabel("room x (m, along the relay wall)")
    ax.set_ylabel("room y (m)")
    ax.set_title(title or f"labels at head height {cmap.head_height_m:.2f} m: weakest at x (max {mm.max():.1f} mm)",
                 fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_png(fig, path, dpi=100)
    return path


def clip_budgets(cmap: CalibrationMap | None, route_xyz_m: np.ndarray, interpolated: np.ndarray,
                 ceiling_sensor: np.ndarray, wall_sensor: np.ndarray, wall_fps: float, ceiling_fps: float,
                 track_xyz_m: np.ndarray, measured: np.ndarray, filled: np.ndarray, sigma_px: float,
                 sync_data: dict[str, Any], ranges: list[tuple[int, int]], sampling: str = "akima"
                 ) -> list[dict[str, Any]]:
    """A packaged take's route (N_wall, 3) and what it was made from -> each clip's ``label_error_mm``.

    ``ceiling_sensor``: (N_wall,) the ceiling sensor coordinate of each wall frame's mid-exposure;
    ``wall_sensor``: (N_wall,) the wall sensor coordinate of the same; the track (N_sensor, 3) with its
    measured / filled masks on the ceiling's sensor axis.
    """
    u, v, h = sync_half_widths(sync_data)
    sync_std = mapping_std_frames(u, v, h, wall_sensor)
    sigma_track_m = 0.0
    if cmap is not None:
        sigma_track_m = float(np.sqrt(np.median(sigma_px ** 2 * cmap.var_m2["tracker"]) / 2.0))
    samp, gap = sampling_errors_m(track_xyz_m, measured, filled, np.asarray(ceiling_sensor) - 0.5, sampling,
                                  sigma_track_m)
    out = []
    for a, b in ranges:
        xy = np.asarray(route_xyz_m[a:b, :2], float)
        speed = np.linalg.norm(np.gradient(xy, axis=0), axis=1) * wall_fps if b - a > 1 else np.zeros(b - a)
        var = route_variances(cmap, xy, sigma_px, speed, sync_std[a:b], ceiling_fps, samp[a:b], gap[a:b])
        out.append(summarize(var, interpolated[a:b]))
    return out


def take_label_budgets(cmap: CalibrationMap | None, result: Any, track: Any, sync_data: dict[str, Any],
                       sync: Any, sampling: str) -> tuple[list[dict[str, Any]], float]:
    """A packaged take (rig.package.take.TakeResult), its track (TrackTable), sync JSON content and SyncMap ->
    (each clip's ``label_error_mm``, the corner noise sigma_px used)."""
    sigma = tracker_sigma_px(track.reproj_px, track.valid)
    n_wall = len(result.route.xyz_m)
    wall_sensor = sync.wall.to_sensor(np.arange(n_wall) + 0.5)
    c = result.clean
    budgets = clip_budgets(cmap, result.route.xyz_m, result.route.interpolated, result.route.ceiling_sensor,
                           wall_sensor, float(sync_data["wall"]["fps"]), float(sync_data["ceiling"]["fps"]),
                           c.xyz_m, c.measured, c.filled, sigma, sync_data, result.ranges, sampling)
    return budgets, sigma


def processed_take_budget(sess: Any, take: str, track_csv: Path, sync_json: Path, cmap: CalibrationMap | None,
                          sampling: str = "akima") -> dict[str, Any]:
    """A take's budget from its processed track and sync (as `rig process` left them), over the usable wall frames
    between its marks -> ``label_error_mm`` of that stretch (the clips are cut from it)."""
    import json

    from rig.groundtruth.clean import clean_track
    from rig.groundtruth.io import load_track_csv
    from rig.package.clips import on_sensor_axis, route_at_wall_frames, walk_window
    from rig.sync.io import load_sync

    track = load_track_csv(track_csv)
    sync = load_sync(sync_json)
    data = json.loads(Path(sync_json).read_text(encoding="utf-8"))
    xyz_s, valid_s = on_sensor_axis(track.position_room_m, track.valid, sync.ceiling.sensor_of_video)
    cleaned = clean_track(xyz_s, valid_s, sess.cameras.ceiling.fps)
    n_wall = len(sync.wall.sensor_of_video)
    route = route_at_wall_frames(cleaned, sync, n_wall, sampling)
    a, b = walk_window(np.array(data["wall"]["pulse_onsets"]), np.array(data["wall"]["pulse_ends"]),
                       sess.pulse_light.pulses, n_wall)
    keep = np.zeros(n_wall, bool)
    keep[a:b] = route.usable[a:b]
    if not keep.any():
        raise ValueError("no usable wall frame between the marks")
    sigma = tracker_sigma_px(track.reproj_px, track.valid)
    wall_sensor = sync.wall.to_sensor(np.arange(n_wall) + 0.5)
    u, v, h = sync_half_widths(data)
    sync_std = mapping_std_frames(u, v, h, wall_sensor)
    sigma_track_m = float(np.sqrt(np.median(sigma ** 2 * cmap.var_m2["tracker"]) / 2.0)) if cmap else 0.0
    samp, gap = sampling_errors_m(cleaned.xyz_m, cleaned.measured, cleaned.filled, route.ceiling_sensor - 0.5,
                                  sampling, sigma_track_m)
    xy = route.xyz_m[:, :2]
    speed = np.linalg.norm(np.gradient(np.nan_to_num(xy), axis=0), axis=1) * float(data["wall"]["fps"])
    var = route_variances(cmap, xy[keep], sigma, speed[keep], sync_std[keep], float(data["ceiling"]["fps"]),
                          samp[keep], gap[keep])
    out = summarize(var, route.interpolated[keep])
    out["sigma_px"] = round(sigma, 4)
    out["route_xy_m"] = xy[keep]
    return out
