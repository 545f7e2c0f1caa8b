"""Camera intrinsics from ChArUco views: detection, view selection, calibration with outlier rejection.

Pure functions over numpy arrays (no file I/O). Images are ``(H, W)`` uint8 grey or ``(H, W, 3)``
uint8 BGR; pixel coordinates are ``(x, y)`` rows; ``frame`` numbers are whatever the caller uses to
name its images (the video frame index, or the position in a sorted image list).

The pipeline::

    detector = CharucoViewDetector(spec)
    views = [detector.detect(image, frame=i) for i, image in enumerate(images)]
    chosen = select_views(views, image_size)
    result = calibrate_views(chosen, spec, image_size)

When too few boards are found, :func:`diagnose_detection` turns a few sample images into hints
(wrong dictionary, swapped squares_x/squares_y, a board printed in the pre-4.6 layout, ...).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from calibration.boards import CharucoSpec, aruco_dictionary, dictionary_size
from calibration.camera import CameraIntrinsics
from calibration.detect import to_gray

log = logging.getLogger(__name__)

#: Dictionaries tried when the board's own dictionary finds nothing (the ones labs actually print).
COMMON_DICTIONARIES: tuple[str, ...] = (
    "DICT_4X4_50", "DICT_4X4_250", "DICT_5X5_100", "DICT_5X5_250", "DICT_6X6_250", "DICT_7X7_250",
    "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11",
)


class NotEnoughViewsError(ValueError):
    """Not enough usable views to calibrate; the message says what was found and what to check."""


# ---------------------------------------------------------------------------------------------
# Detection


@dataclass(frozen=True)
class CharucoView:
    """The ChArUco corners found in one image.

    Attributes:
        frame: the image's frame number (video index or position in the image list).
        ids: (N,) int32 ChArUco corner ids (rows of ``spec.cv_board().getChessboardCorners()``), ascending.
        corners_px: (N, 2) float64 sub-pixel corner positions.
        sharpness: variance of the Laplacian over the board's bounding box (grey levels squared); 0 when
            no corner was found. Only comparable between images of the same board and camera.
        marker_ids: (M,) int32 ids of the board's ArUco markers that were detected.
    """

    frame: int
    ids: np.ndarray
    corners_px: np.ndarray
    sharpness: float = 0.0
    marker_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids, dtype=np.int32).reshape(-1)
        corners = np.asarray(self.corners_px, dtype=np.float64)
        if corners.shape != (len(ids), 2):
            raise ValueError(f"corners_px must have shape ({len(ids)}, 2) for {len(ids)} ids, got {corners.shape}")
        if len(np.unique(ids)) != len(ids):
            raise ValueError(f"ids must be unique, got {ids.tolist()}")
        order = np.argsort(ids, kind="stable")
        object.__setattr__(self, "ids", ids[order])
        object.__setattr__(self, "corners_px", corners[order])
        object.__setattr__(self, "marker_ids", np.asarray(self.marker_ids, dtype=np.int32).reshape(-1))

    def __len__(self) -> int:
        return len(self.ids)


class CharucoViewDetector:
    """Finds one ChArUco board's corners; reusable across images (keeps the OpenCV detector)."""

    def __init__(self, spec: CharucoSpec, *, legacy_pattern: bool = False) -> None:
        self.spec = spec
        board = spec.cv_board()
        board.setLegacyPattern(legacy_pattern)
        self.board = board
        params = cv2.aruco.DetectorParameters()
        # A finer threshold-window step finds the small markers of a board held far away; ChArUco
        # corners are refined on the chessboard itself, so marker-corner refinement is left off.
        params.adaptiveThreshWinSizeStep = 4
        charuco_params = cv2.aruco.CharucoParameters()
        charuco_params.tryRefineMarkers = True
        self._detector = cv2.aruco.CharucoDetector(board, charuco_params, params)
        self._n_corners = len(board.getChessboardCorners())

    def detect(self, image: np.ndarray, frame: int = 0) -> CharucoView:
        """(H, W) or (H, W, 3) uint8 image -> the view (possibly with no corners)."""
        gray = to_gray(image)
        corners, ids, _marker_corners, marker_ids = self._detector.detectBoard(gray)
        mids = np.zeros(0, np.int32) if marker_ids is None else np.asarray(marker_ids, np.int32).reshape(-1)
        if ids is None or len(ids) == 0:
            return CharucoView(frame, np.zeros(0, np.int32), np.zeros((0, 2)), 0.0, mids)
        ids = np.asarray(ids, np.int32).reshape(-1)
        pts = np.asarray(corners, np.float64).reshape(-1, 2)
        keep = (ids >= 0) & (ids < self._n_corners)
        ids, pts = ids[keep], pts[keep]
        return CharucoView(frame, ids, pts, board_sharpness(gray, pts), mids)


def detect_charuco(image: np.ndarray, spec: CharucoSpec, frame: int = 0) -> CharucoView:
    """(H, W) or (H, W, 3) uint8 image -> its ChArUco view (one-off; use CharucoViewDetector for many)."""
    return CharucoViewDetector(spec).detect(image, frame)


def board_sharpness(gray: np.ndarray, corners_px: np.ndarray) -> float:
    """(H, W) uint8, (N, 2) px -> variance of the Laplacian inside the corners' bounding box (0 if empty)."""
    if gray.ndim != 2:
        raise ValueError(f"gray must have shape (H, W), got {gray.shape}")
    pts = np.asarray(corners_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"corners_px must have shape (N, 2), got {pts.shape}")
    if len(pts) == 0:
        return 0.0
    h, w = gray.shape
    x0, y0 = np.floor(pts.min(axis=0)).astype(int)
    x1, y1 = np.ceil(pts.max(axis=0)).astype(int)
    # Measured on the board only: the room behind it is out of focus or plain and says nothing.
    patch = gray[max(y0, 0):min(y1 + 1, h), max(x0, 0):min(x1 + 1, w)]
    if patch.shape[0] < 3 or patch.shape[1] < 3:
        return 0.0
    return float(cv2.Laplacian(patch, cv2.CV_64F).var())


# ---------------------------------------------------------------------------------------------
# View selection


@dataclass(frozen=True)
class SelectionConfig:
    """How views are picked from a video.

    Attributes:
        min_corners: fewest ChArUco corners a view needs (fewer constrain the pose poorly).
        max_views: most views kept (calibration time grows with the count; 40 spread views are plenty).
        grid_cells: cells of the coverage grid along the image's longer side (the shorter gets as many as fit).
        blur_ratio: views whose sharpness is below this fraction of the median sharpness are skipped.
        min_pose_change: smallest change of the board's outline (mean corner shift, as a fraction of
            the image diagonal) for a view to count as new; hand-held videos repeat a pose for many frames.
    """

    min_corners: int = 6
    max_views: int = 40
    grid_cells: int = 10
    blur_ratio: float = 0.4
    min_pose_change: float = 0.03

    def __post_init__(self) -> None:
        if self.min_corners < 4:
            raise ValueError(f"min_corners must be >= 4, got {self.min_corners}")
        if self.max_views < 1:
            raise ValueError(f"max_views must be >= 1, got {self.max_views}")
        if self.grid_cells < 2:
            raise ValueError(f"grid_cells must be >= 2, got {self.grid_cells}")
        if not 0.0 <= self.blur_ratio < 1.0:
            raise ValueError(f"blur_ratio must be in [0, 1), got {self.blur_ratio}")
        if self.min_pose_change < 0.0:
            raise ValueError(f"min_pose_change must be >= 0, got {self.min_pose_change}")


def grid_shape(image_size: tuple[int, int], cells: int) -> tuple[int, int]:
    """``(width, height)`` px, cells along the longer side -> ``(cols, rows)`` of near-square cells."""
    width, height = _check_size(image_size)
    if width >= height:
        return cells, max(1, round(cells * height / width))
    return max(1, round(cells * width / height)), cells


def grid_cells_of(corners_px: np.ndarray, image_size: tuple[int, int], cells: int) -> set[int]:
    """(N, 2) px -> the set of flat cell indices ``row * cols + col`` of the coverage grid they fall in."""
    pts = np.asarray(corners_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"corners_px must have shape (N, 2), got {pts.shape}")
    width, height = _check_size(image_size)
    cols, rows = grid_shape(image_size, cells)
    c = np.clip((pts[:, 0] / width * cols).astype(int), 0, cols - 1)
    r = np.clip((pts[:, 1] / height * rows).astype(int), 0, rows - 1)
    return set((r * cols + c).tolist())


def coverage_fraction(views: Sequence[CharucoView], image_size: tuple[int, int], cells: int = 10) -> float:
    """Share (0..1) of the coverage grid's cells holding at least one corner of ``views``."""
    cols, rows = grid_shape(image_size, cells)
    covered: set[int] = set()
    for v in views:
        covered |= grid_cells_of(v.corners_px, image_size, cells)
    return len(covered) / (cols * rows)


def board_outline_px(view: CharucoView, spec: CharucoSpec, chessboard_m: np.ndarray | None = None
                     ) -> np.ndarray | None:
    """-> (4, 2) px: the board's outer rectangle mapped by the homography of the view's corners.

    None if the corners do not fix a homography (fewer than 4, or all on one line). The outline ignores
    lens distortion; it only serves to tell poses apart. ``chessboard_m``: (C, 3) the board's
    chessboard corners, if already at hand (saves building the OpenCV board per view).
    """
    if len(view) < 4:
        return None
    if chessboard_m is None:
        chessboard_m = np.asarray(spec.cv_board().getChessboardCorners(), np.float64)
    obj = np.asarray(chessboard_m, np.float64)[view.ids][:, :2]
    # Collinear corners (one row of the chessboard) give no homography.
    centred = obj - obj.mean(axis=0)
    if np.linalg.matrix_rank(centred, tol=1e-9) < 2:
        return None
    H, _ = cv2.findHomography(obj, view.corners_px, 0)
    if H is None or not np.all(np.isfinite(H)):
        return None
    W_m, H_m = spec.size_m()
    rect = np.array([[[0.0, 0.0]], [[W_m, 0.0]], [[W_m, H_m]], [[0.0, H_m]]])
    out = cv2.perspectiveTransform(rect, H).reshape(4, 2)
    return out if np.all(np.isfinite(out)) else None


def select_views(views: Sequence[CharucoView], spec: CharucoSpec, image_size: tuple[int, int],
                 config: SelectionConfig | None = None) -> list[CharucoView]:
    """N views -> at most ``config.max_views`` spread, sharp views that cover the image, in frame order.

    Views with fewer than ``min_corners`` corners, collinear corners or a sharpness below
    ``blur_ratio`` x the median are skipped. Then greedily: start from the view with most corners;
    keep adding the view that covers the most still-uncovered grid cells, ties broken by how far its
    board outline is from every chosen view's; a view whose outline is within ``min_pose_change`` of a
    chosen one is a repeat and never added.
    """
    cfg = config or SelectionConfig()
    width, height = _check_size(image_size)
    diag_px = math.hypot(width, height)
    chessboard_m = np.asarray(spec.cv_board().getChessboardCorners(), np.float64)
    candidates: list[tuple[CharucoView, np.ndarray, set[int]]] = []
    for v in views:
        if len(v) < cfg.min_corners:
            continue
        outline = board_outline_px(v, spec, chessboard_m)
        if outline is None:
            continue
        candidates.append((v, outline / diag_px, grid_cells_of(v.corners_px, image_size, cfg.grid_cells)))
    if not candidates:
        return []
    sharp = np.array([c[0].sharpness for c in candidates])
    floor = cfg.blur_ratio * float(np.median(sharp))
    blurred = [c[0].frame for c in candidates if c[0].sharpness < floor]
    if blurred:
        log.debug("skipped %d blurry views (sharpness < %.1f): frames %s", len(blurred), floor, blurred)
    candidates = [c for c in candidates if c[0].sharpness >= floor]

    chosen: list[int] = []
    covered: set[int] = set()
    # Distance of each candidate's outline to the nearest chosen one's (inf before the first pick).
    nearest = np.full(len(candidates), np.inf)
    alive = np.ones(len(candidates), dtype=bool)
    first = max(range(len(candidates)), key=lambda i: (len(candidates[i][0]), candidates[i][0].sharpness))
    pick = first
    while True:
        chosen.append(pick)
        alive[pick] = False
        covered |= candidates[pick][2]
        outline = candidates[pick][1]
        for i in np.flatnonzero(alive):
            d = float(np.linalg.norm(candidates[i][1] - outline, axis=1).mean())
            nearest[i] = min(nearest[i], d)
        alive &= nearest >= cfg.min_pose_change
        if len(chosen) >= cfg.max_views or not alive.any():
            break
        pick = max(np.flatnonzero(alive).tolist(),
                   key=lambda i: (len(candidates[i][2] - covered), nearest[i]))
    picked = sorted((candidates[i][0] for i in chosen), key=lambda v: v.frame)
    log.debug("selected %d of %d candidate views", len(picked), len(candidates))
    return picked


# ---------------------------------------------------------------------------------------------
# Calibration


@dataclass(frozen=True)
class CalibrationConfig:
    """Calibration, outlier rejection and quality thresholds.

    Attributes:
        min_views: fewest views calibrated at all (fewer raise NotEnoughViewsError).
        warn_views: fewer views than this give a warning (focal length and distortion are then poorly fixed).
        max_rms_px: overall RMS reprojection error above this gives a warning.
        outlier_factor, outlier_floor_px: a view whose RMS error exceeds
            ``max(outlier_factor * median, outlier_floor_px)`` is rejected (the worst first, then recalibrate).
        max_rejected_fraction: never reject more than this share of the views.
        k3: ``"auto"`` (default): fit k3, and hold it at 0 unless it exceeds ``k3_sigmas`` of its own
            standard deviation -- an undetermined k3 only fits noise and bends the image corners, where
            no board was seen; ``"free"``: always fit it; ``"fixed"``: always hold it at 0.
        k3_sigmas: significance needed to keep a fitted k3 with ``k3="auto"``.
        grid_cells: coverage grid cells along the image's longer side.
        min_coverage: coverage fraction below this gives a warning.
        corner_patch: side of the image-corner patches (fraction of width / height) that must hold corners.
    """

    min_views: int = 4
    warn_views: int = 10
    max_rms_px: float = 1.0
    outlier_factor: float = 3.0
    outlier_floor_px: float = 0.5
    max_rejected_fraction: float = 0.3
    k3: str = "auto"
    k3_sigmas: float = 3.0
    grid_cells: int = 10
    min_coverage: float = 0.5
    corner_patch: float = 0.25

    def __post_init__(self) -> None:
        if self.min_views < 3:
            raise ValueError(f"min_views must be >= 3, got {self.min_views}")
        if self.outlier_factor <= 1.0 or self.outlier_floor_px <= 0.0:
            raise ValueError(f"outlier_factor must be > 1 and outlier_floor_px > 0, got "
                             f"{self.outlier_factor} and {self.outlier_floor_px}")
        if not 0.0 <= self.max_rejected_fraction < 1.0:
            raise ValueError(f"max_rejected_fraction must be in [0, 1), got {self.max_rejected_fraction}")
        if self.k3 not in ("auto", "free", "fixed"):
            raise ValueError(f"k3 must be 'auto', 'free' or 'fixed', got {self.k3!r}")
        if not 0.0 < self.corner_patch <= 0.5:
            raise ValueError(f"corner_patch must be in (0, 0.5], got {self.corner_patch}")


@dataclass(frozen=True)
class RejectedView:
    """A view dropped by outlier rejection: its frame, its RMS error when dropped, and why."""

    frame: int
    err_px: float
    reason: str


@dataclass(frozen=True)
class IntrinsicsResult:
    """A finished calibration.

    Attributes:
        camera: the intrinsics (``extra`` empty; the edge adds provenance).
        rms_px: overall RMS reprojection error of the used views.
        frames_used: (V,) frame numbers of the views calibrated, ascending.
        view_err_px: (V,) per-view RMS reprojection error, same order.
        rejected: views dropped as outliers, in the order they were dropped.
        coverage: share of the coverage grid's cells holding a used corner.
        corner_patches_empty: names of the image corners (``top-left`` ...) with no used corner.
        std_intrinsics: (9,) standard deviations of fx, fy, cx, cy, k1, k2, p1, p2, k3 (OpenCV's estimate).
        warnings: quality warnings, one sentence each; empty when all is well.
    """

    camera: CameraIntrinsics
    rms_px: float
    frames_used: np.ndarray
    view_err_px: np.ndarray
    rejected: tuple[RejectedView, ...]
    coverage: float
    corner_patches_empty: tuple[str, ...]
    std_intrinsics: np.ndarray
    warnings: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.warnings


def view_points(view: CharucoView, spec: CharucoSpec) -> tuple[np.ndarray, np.ndarray]:
    """-> ((N, 3) float32 board-frame m, (N, 2) float32 px): the object/image point pairs of one view."""
    obj = np.asarray(spec.cv_board().getChessboardCorners(), np.float32)
    if len(view) and (view.ids.max() >= len(obj) or view.ids.min() < 0):
        raise ValueError(f"view of frame {view.frame} has corner ids outside 0..{len(obj) - 1}")
    return obj[view.ids].astype(np.float32), view.corners_px.astype(np.float32)


@dataclass(frozen=True)
class _Fit:
    """One cv2.calibrateCameraExtended solution."""

    rms_px: float
    K: np.ndarray          # (3, 3)
    dist: np.ndarray       # (5,) k1 k2 p1 p2 k3
    per_view_px: np.ndarray  # (V,) RMS per view
    std: np.ndarray        # (9,) std of fx fy cx cy k1 k2 p1 p2 k3


_K1_ONLY = cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST


def _fit(obj: list[np.ndarray], img: list[np.ndarray], image_size: tuple[int, int], flags: int,
         start: _Fit | None = None) -> _Fit:
    """(V,) lists of (N, 1, 3) m / (N, 1, 2) px -> a solution, started from ``start`` if given."""
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    if start is not None:
        K0, d0 = start.K.copy(), start.dist.copy()
        if flags & cv2.CALIB_FIX_K3:
            d0[4] = 0.0
        flags |= cv2.CALIB_USE_INTRINSIC_GUESS
    else:
        K0, d0 = np.eye(3), np.zeros(5)
    rms, K, dist, _rv, _tv, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        obj, img, image_size, K0, d0, flags=flags, criteria=criteria)
    std = np.asarray(std_in, np.float64).reshape(-1)[:9]
    d = np.asarray(dist, np.float64).reshape(-1)[:5]
    return _Fit(float(rms), np.asarray(K, np.float64), np.pad(d, (0, 5 - len(d))),
                np.asarray(per_view, np.float64).reshape(-1), np.pad(std, (0, 9 - len(std))))


def _calibrate_once(views: Sequence[CharucoView], spec: CharucoSpec, image_size: tuple[int, int],
                    k3: str, k3_sigmas: float) -> _Fit:
    """V views -> the best of two starts, with k3 handled as ``k3`` (auto / free / fixed) says."""
    pairs = [view_points(v, spec) for v in views]
    obj = [p[0].reshape(-1, 1, 3) for p in pairs]
    img = [p[1].reshape(-1, 1, 2) for p in pairs]
    flags = cv2.CALIB_FIX_K3 if k3 == "fixed" else 0
    # OpenCV's own start (a homography-based focal length, no distortion) can settle in a wrong minimum
    # for a wide-angle lens (seen: fx 20 % off at a low RMS). A k1-only fit first gives a second start
    # near the right one; the lower RMS wins.
    direct = _fit(obj, img, image_size, flags)
    staged = _fit(obj, img, image_size, flags, _fit(obj, img, image_size, _K1_ONLY))
    best = min(direct, staged, key=lambda f: f.rms_px)
    if k3 == "auto" and abs(best.dist[4]) < k3_sigmas * best.std[8]:
        log.debug("k3 = %.2g +- %.2g is not significant: held at 0", best.dist[4], best.std[8])
        best = _fit(obj, img, image_size, cv2.CALIB_FIX_K3, best)
    return best


def calibrate_views(views: Sequence[CharucoView], spec: CharucoSpec, image_size: tuple[int, int],
                    config: CalibrationConfig | None = None, *, name: str = "camera") -> IntrinsicsResult:
    """V views of ``spec`` in a ``(width, height)`` image -> the intrinsics, with outliers rejected.

    Iterative: calibrate, find the view with the largest RMS error; if it exceeds
    ``max(outlier_factor * median, outlier_floor_px)`` drop it (reason recorded) and calibrate again,
    at most ``max_rejected_fraction`` of the views and never below ``min_views``.

    Raises NotEnoughViewsError with fewer than ``min_views`` views, ValueError for bad inputs.
    """
    cfg = config or CalibrationConfig()
    width, height = _check_size(image_size)
    usable = [v for v in views if len(v) >= 4]
    if len(usable) < cfg.min_views:
        raise NotEnoughViewsError(f"only {len(usable)} usable ChArUco view(s), at least {cfg.min_views} are needed")
    frames = [v.frame for v in usable]
    if len(set(frames)) != len(frames):
        raise ValueError(f"views must come from distinct frames, got frames {frames}")

    current = list(usable)
    rejected: list[RejectedView] = []
    max_drop = int(cfg.max_rejected_fraction * len(usable))
    while True:
        fit = _calibrate_once(current, spec, (width, height), cfg.k3, cfg.k3_sigmas)
        rms, K, dist, per_view, std = fit.rms_px, fit.K, fit.dist, fit.per_view_px, fit.std
        median = float(np.median(per_view))
        limit = max(cfg.outlier_factor * median, cfg.outlier_floor_px)
        worst = int(np.argmax(per_view))
        if per_view[worst] <= limit or len(rejected) >= max_drop or len(current) <= cfg.min_views:
            break
        bad = current.pop(worst)
        reason = (f"RMS error {per_view[worst]:.2f} px > {limit:.2f} px "
                  f"(max of {cfg.outlier_factor:g} x median {median:.2f} px and {cfg.outlier_floor_px:g} px)")
        log.info("frame %d rejected: %s", bad.frame, reason)
        rejected.append(RejectedView(bad.frame, float(per_view[worst]), reason))

    camera = CameraIntrinsics(width, height, K, dist, name)
    coverage = coverage_fraction(current, (width, height), cfg.grid_cells)
    empty = _empty_corner_patches(current, (width, height), cfg.corner_patch)
    warnings = _quality_warnings(cfg, len(current), rms, coverage, empty, per_view, limit)
    for w in warnings:
        log.warning("%s", w)
    return IntrinsicsResult(camera, rms, np.array([v.frame for v in current], np.int64), per_view,
                            tuple(rejected), coverage, empty, std, tuple(warnings))


_PATCH_NAMES = ("top-left", "top-right", "bottom-right", "bottom-left")


def _empty_corner_patches(views: Sequence[CharucoView], image_size: tuple[int, int],
                          patch: float) -> tuple[str, ...]:
    """-> names of the image-corner patches (``patch`` x width by ``patch`` x height) holding no corner."""
    width, height = image_size
    pts = np.concatenate([v.corners_px for v in views]) if views else np.zeros((0, 2))
    left, right = pts[:, 0] < patch * width, pts[:, 0] >= (1 - patch) * width
    top, bottom = pts[:, 1] < patch * height, pts[:, 1] >= (1 - patch) * height
    masks = (left & top, right & top, right & bottom, left & bottom)
    return tuple(name for name, m in zip(_PATCH_NAMES, masks, strict=True) if not m.any())


def _quality_warnings(cfg: CalibrationConfig, n_views: int, rms_px: float, coverage: float,
                      empty: tuple[str, ...], per_view_px: np.ndarray, limit_px: float) -> list[str]:
    out: list[str] = []
    if n_views < cfg.warn_views:
        out.append(f"only {n_views} views were calibrated (want >= {cfg.warn_views}): record more poses, "
                   f"tilted and near the image edges")
    if rms_px > cfg.max_rms_px:
        out.append(f"RMS reprojection error {rms_px:.2f} px exceeds {cfg.max_rms_px:g} px: blurred frames, "
                   f"a board that is not flat, or a wrong square/marker length in the board file?")
    high = int(np.sum(per_view_px > limit_px))
    if high:
        out.append(f"{high} view(s) still above the outlier limit {limit_px:.2f} px (rejection stopped "
                   f"at its cap)")
    if coverage < cfg.min_coverage:
        out.append(f"corners cover only {coverage:.0%} of the image (want >= {cfg.min_coverage:.0%}): "
                   f"move the board over the whole image, including its edges")
    if empty:
        out.append(f"no corners in the {', '.join(empty)} corner(s) of the image: distortion there is "
                   f"extrapolated; hold the board into every corner")
    return out


# ---------------------------------------------------------------------------------------------
# Diagnosis when boards are missing


def count_markers(gray: np.ndarray, dictionary: str) -> np.ndarray:
    """(H, W) uint8 -> (M,) int32 ids of plain ArUco markers of ``dictionary`` found in the image."""
    if gray.ndim != 2:
        raise ValueError(f"gray must have shape (H, W), got {gray.shape}")
    detector = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), cv2.aruco.DetectorParameters())
    _corners, ids, _ = detector.detectMarkers(gray)
    return np.zeros(0, np.int32) if ids is None else np.asarray(ids, np.int32).reshape(-1)


def diagnose_detection(views: Sequence[CharucoView], samples: Sequence[np.ndarray], spec: CharucoSpec,
                       min_corners: int = 6) -> list[str]:
    """views of every frame, a few sample images -> hints why few or no boards were found.

    ``samples`` are (H, W) or (H, W, 3) uint8 images from across the source (a handful is enough).
    Tries the board's dictionary, the common dictionaries, swapped squares_x/squares_y and OpenCV's
    pre-4.6 ChArUco layout on the samples.
    """
    hints: list[str] = []
    grays = [to_gray(s) for s in samples]
    board = spec.cv_board()
    n_markers = len(board.getIds())
    with_markers = sum(1 for v in views if len(v.marker_ids))
    seen_ids = sorted({int(i) for v in views for i in v.marker_ids})
    if with_markers:
        hints.append(f"markers of {spec.dictionary} were seen in {with_markers} of {len(views)} frames "
                     f"(ids {_id_ranges(seen_ids)}; this board has ids 0-{n_markers - 1})")
    else:
        found: list[tuple[int, int, str, list[int]]] = []
        for name in COMMON_DICTIONARIES:
            if name == spec.dictionary:
                continue
            ids = sorted({int(i) for g in grays for i in count_markers(g, name)})
            if len(ids) >= 2:
                # Larger dictionaries contain the smaller ones of their family: at equal counts name the smallest.
                found.append((len(ids), -dictionary_size(name), name, ids))
        if found:
            found.sort(reverse=True)
            _, _, name, ids = found[0]
            hints.append(f"found markers of {name} (ids {_id_ranges(ids)}), but the board file says "
                         f"{spec.dictionary}: fix 'dictionary' in the board file")
        else:
            hints.append(f"no ArUco markers of {spec.dictionary} or of the common dictionaries were found: "
                         f"is the board in view, lit, in focus and large enough in the image (each marker "
                         f"at least about 20 px wide)?")
    if grays and with_markers:
        if max(seen_ids, default=-1) >= n_markers:
            hints.append(f"marker ids up to {max(seen_ids)} were seen but a {spec.squares_x} x {spec.squares_y} "
                         f"board has only ids 0-{n_markers - 1}: check squares_x / squares_y in the board file")
        base = _corners_found(CharucoViewDetector(spec), grays)
        best: tuple[int, str] | None = None
        for label, alt, legacy in _alternative_boards(spec, max(seen_ids)):
            found_alt = _corners_found(CharucoViewDetector(alt, legacy_pattern=legacy), grays)
            if found_alt > max(2 * base, min_corners) and (best is None or found_alt > best[0]):
                best = (found_alt, label)
        if best is not None:
            hints.append(f"the board is found much better {best[1]} ({best[0]} corners in {len(grays)} sample "
                         f"images against {base}): fix the board file")
        elif base < min_corners * len(grays):
            hints.append(f"few ChArUco corners were interpolated: check square_length_m / marker_length_m "
                         f"(the ratio must match the print) and that the board is not too small in the "
                         f"image; views need at least {min_corners} corners")
    return hints


def _alternative_boards(spec: CharucoSpec, max_id: int) -> list[tuple[str, CharucoSpec, bool]]:
    """Likely mistakes in a board file -> (description, corrected spec, legacy layout) to try."""
    out: list[tuple[str, CharucoSpec, bool]] = [("in OpenCV's pre-4.6 (legacy) ChArUco layout", spec, True)]
    sizes = {(spec.squares_y, spec.squares_x)}
    # A ChArUco board of sx x sy squares carries sx * sy // 2 markers, ids 0.. in row order: boards whose
    # last id is the highest seen are the likely true sizes.
    for sx in range(3, 21):
        for sy in range(3, 21):
            if sx * sy // 2 == max_id + 1:
                sizes.add((sx, sy))
    sizes.discard((spec.squares_x, spec.squares_y))
    for sx, sy in sorted(sizes):
        out.append((f"with squares_x: {sx}, squares_y: {sy}", replace(spec, squares_x=sx, squares_y=sy), False))
    return out


def _corners_found(detector: CharucoViewDetector, grays: Sequence[np.ndarray]) -> int:
    return sum(len(detector.detect(g)) for g in grays)


def _id_ranges(ids: Sequence[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2, 5, 7-8' (at most 6 runs shown)."""
    runs: list[tuple[int, int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1] = (runs[-1][0], i)
        else:
            runs.append((i, i))
    text = ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in runs[:6])
    return text + (", ..." if len(runs) > 6 else "") if runs else "none"


def _check_size(image_size: tuple[int, int]) -> tuple[int, int]:
    if len(image_size) != 2:
        raise ValueError(f"image_size must be (width, height), got {image_size}")
    width, height = int(image_size[0]), int(image_size[1])
    if width <= 0 or height <= 0:
        raise ValueError(f"image_size must be positive, got {image_size}")
    return width, height


__all__ = ["COMMON_DICTIONARIES", "CalibrationConfig", "CharucoView", "CharucoViewDetector", "IntrinsicsResult",
           "NotEnoughViewsError", "RejectedView", "SelectionConfig", "board_outline_px", "board_sharpness",
           "calibrate_views", "count_markers", "coverage_fraction", "detect_charuco", "diagnose_detection",
           "grid_cells_of", "grid_shape", "select_views", "view_points"]


def intrinsics_covariance(views: Sequence[CharucoView], spec: CharucoSpec, camera: CameraIntrinsics,
                          free: Sequence[bool] | np.ndarray | None = None) -> np.ndarray:
    """V views and the intrinsics calibrated from them -> (9, 9) covariance of fx fy cx cy k1 k2 p1 p2 k3.

    The full least-squares covariance ``s^2 (J^T J)^-1`` of the bundle over the intrinsics and every view's pose
    (its intrinsics block: the views' poses are marginalized, not held), ``s^2`` the residuals' variance per
    coordinate. OpenCV's ``stdDeviationsIntrinsics`` is the square root of this diagonal; the off-diagonal terms
    (fx with fy, the k's with each other) matter when propagating. ``free``: which of the 9 were fitted (a held
    parameter, e.g. k3 held at 0, has no variance); default: all.
    """
    free_mask = np.ones(9, bool) if free is None else np.asarray(free, bool)
    idx = np.flatnonzero(free_mask)
    p = len(idx)
    V = len(views)
    N = np.zeros((p + 6 * V, p + 6 * V))
    sse, n_obs = 0.0, 0
    for v, view in enumerate(views):
        obj, img = view_points(view, spec)
        ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            continue
        rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
        px, jac = cv2.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, camera.K, camera.dist)
        sse += float(np.sum((px.reshape(-1, 2) - img.reshape(-1, 2)) ** 2))
        n_obs += img.size
        # projectPoints' columns: rvec (3), tvec (3), fx fy (2), cx cy (2), k1 k2 p1 p2 k3 (5).
        J_int = jac[:, 6:15][:, idx]
        J_pose = jac[:, :6]
        s = slice(p + 6 * v, p + 6 * v + 6)
        N[:p, :p] += J_int.T @ J_int
        N[:p, s] += J_int.T @ J_pose
        N[s, :p] += J_pose.T @ J_int
        N[s, s] += J_pose.T @ J_pose
    dof = max(n_obs - (p + 6 * V), 1)
    cov_free = (sse / dof) * np.linalg.pinv(N)[:p, :p]
    cov = np.zeros((9, 9))
    cov[np.ix_(idx, idx)] = cov_free
    return cov
