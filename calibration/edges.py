"""Sub-pixel marker corners from the marker's four edges rather than from its corner pixels.

A marker's outer edge is a long, straight black-to-white step. Locating it at many points along
each side (the 50 % crossing of the intensity profile across the edge, which a symmetric blur such
as motion blur over a centred shutter leaves in place), fitting a line per side and intersecting
neighbouring sides uses every edge pixel, where corner-window methods see only the few pixels
round the corner that anti-aliasing and blur round off. With a camera model the edge points are
undistorted first, so the sides are exact straight lines even near the image border.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class EdgeRefineConfig:
    """Edge sampling settings.

    Attributes:
        samples_per_side: points located along each side.
        side_trim: fraction of the side left out at each end, where the neighbouring side's edge interferes.
        reach_modules: how far across the edge the profile reaches, in marker modules (bits) on each side; the
            black border is one module wide, so the inner level is read within it.
        step_px: profile sampling step.
        max_shift_px: a refined corner that moved further than this from its initial estimate is rejected
            (the initial corner is kept).
    """

    samples_per_side: int = 16
    side_trim: float = 0.12
    reach_modules: float = 0.6
    step_px: float = 0.25
    max_shift_px: float = 6.0

    def __post_init__(self) -> None:
        if self.samples_per_side < 3:
            raise ValueError(f"samples_per_side must be >= 3, got {self.samples_per_side}")
        if not 0.0 <= self.side_trim < 0.5:
            raise ValueError(f"side_trim must be in [0, 0.5), got {self.side_trim}")
        if not 0.1 <= self.reach_modules <= 1.0:
            raise ValueError(f"reach_modules must be in [0.1, 1], got {self.reach_modules}")
        if self.step_px <= 0 or self.max_shift_px <= 0:
            raise ValueError(f"step_px and max_shift_px must be > 0, got {self.step_px}, {self.max_shift_px}")


def _undistort(points_px: np.ndarray, K: np.ndarray | None, dist: np.ndarray | None) -> np.ndarray:
    """(N, 2) px -> (N, 2) ideal pinhole px (same K), or the input without a camera model."""
    if K is None:
        return points_px
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
    und = cv2.undistortPoints(points_px.reshape(-1, 1, 2), K, dist, P=K, criteria=crit)
    return und.reshape(-1, 2)


def _distort(points_px: np.ndarray, K: np.ndarray | None, dist: np.ndarray | None) -> np.ndarray:
    """(N, 2) ideal pinhole px -> (N, 2) distorted px (inverse of :func:`_undistort`)."""
    if K is None:
        return points_px
    rays = cv2.undistortPoints(points_px.reshape(-1, 1, 2), K, None).reshape(-1, 2)  # normalized coordinates
    obj = np.concatenate([rays, np.ones((len(rays), 1))], axis=1)
    proj, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, dist)
    return proj.reshape(-1, 2)


_NEXT = np.array([1, 2, 3, 0])  # the corner after corner k (side k runs from corner k to corner k + 1)
_PREV = np.array([3, 0, 1, 2])


def _fit_lines(points: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(L, S, 2) points with (L, S) validity -> (L, 2) unit normals n, (L,) offsets c with n . p = c."""
    w = ok.astype(np.float64)
    count = np.maximum(w.sum(axis=1), 1.0)
    mean = np.einsum("lsi,ls->li", points, w) / count[:, None]
    d = (points - mean[:, None, :]) * w[..., None]
    cov = np.einsum("lsi,lsj->lij", d, d)
    # Across the line: the eigenvector of each 2x2 scatter's smallest eigenvalue, in closed form (the line runs at
    # half the angle of (sxx - syy, 2 sxy)); np.linalg.eigh cost more than the rest of the fit on 16 sides.
    theta = 0.5 * np.arctan2(2.0 * cov[:, 0, 1], cov[:, 0, 0] - cov[:, 1, 1])
    normal = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    return normal, np.einsum("li,li->l", normal, mean)


def refine_corners_by_edges(gray: np.ndarray, corners_px: np.ndarray, bits: int, *,
                            K: np.ndarray | None = None, dist: np.ndarray | None = None,
                            config: EdgeRefineConfig | None = None, passes: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) uint8 image, (M, 4, 2) px corners -> (M, 4, 2) refined px corners, (M,) bool refined.

    ``bits`` is the marker's data size (4 for DICT_4X4_*): a marker is ``bits + 2`` modules across.
    Markers whose sides cannot be located well (too few clean edge crossings, or a corner that would
    move more than ``max_shift_px``) keep their input corners and are flagged False.
    """
    cfg = config or EdgeRefineConfig()
    corners = np.asarray(corners_px, dtype=np.float64)
    if corners.ndim != 3 or corners.shape[1:] != (4, 2):
        raise ValueError(f"corners_px must have shape (M, 4, 2), got {corners.shape}")
    if gray.ndim != 2:
        raise ValueError(f"gray must be a (H, W) image, got shape {gray.shape}")
    if len(corners) == 0:
        return corners.copy(), np.zeros(0, dtype=bool)
    # Only the pixels round the markers are ever sampled: convert that window, not the whole frame (this
    # runs on every frame of a take). The margin covers a profile's reach from a corner that a pass may
    # have moved by up to max_shift_px.
    module_px = np.linalg.norm(corners - corners[:, _NEXT], axis=2).max() / (bits + 2)
    margin = int(np.ceil(max(cfg.reach_modules * module_px, 1.5) + cfg.max_shift_px + 2.0))
    h, w = gray.shape
    lo = np.floor(corners.reshape(-1, 2).min(axis=0)) - margin
    hi = np.ceil(corners.reshape(-1, 2).max(axis=0)) + margin + 1
    x0, y0 = int(min(max(lo[0], 0), w)), int(min(max(lo[1], 0), h))
    x1, y1 = int(min(max(hi[0], x0), w)), int(min(max(hi[1], y0), h))
    window = gray[y0:y1, x0:x1].astype(np.float32)
    origin = np.array([x0, y0], dtype=np.float64)
    frac = np.linspace(cfg.side_trim, 1.0 - cfg.side_trim, cfg.samples_per_side)  # where along a side it is sampled
    current, ok = corners, np.zeros(len(corners), dtype=bool)
    # A second pass starts from the first pass's corners: the detector's corners can sit several px
    # inside a strongly blurred edge, and the profile is best centred on the edge.
    for _ in range(max(1, passes)):
        current, ok_pass = _refine_once(window, origin, current, bits, K, dist, cfg, frac)
        ok |= ok_pass
    moved = np.linalg.norm(current - corners, axis=2)
    ok &= (moved < cfg.max_shift_px).all(axis=1)
    return np.where(ok[:, None, None], current, corners), ok


def _refine_once(window: np.ndarray, origin: np.ndarray, corners: np.ndarray, bits: int, K: np.ndarray | None,
                 dist: np.ndarray | None, cfg: EdgeRefineConfig, frac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One pass of :func:`refine_corners_by_edges` on a float32 image window whose top-left pixel is at
    ``origin`` (full-image px), sampling each side at ``frac`` (S,) of its length; unrefined markers keep their
    corners. Written for numpy's per-call overhead: it runs twice on every frame of a take, on arrays of a few
    thousand numbers."""
    M = len(corners)
    S = cfg.samples_per_side
    start = corners
    side = corners[:, _NEXT] - start  # (M, 4, 2)
    side_len = np.sqrt(np.einsum("mki,mki->mk", side, side))  # (M, 4)
    module_px = side_len.mean(axis=1) / (bits + 2)  # (M,)
    reach = np.maximum(cfg.reach_modules * module_px, 1.5)
    n_steps = int(np.ceil(reach.max() / cfg.step_px))
    offsets = np.arange(-n_steps, n_steps + 1) * cfg.step_px  # (P,) signed distance along the outward normal
    P = len(offsets)
    base = start[:, :, None, :] + side[:, :, None, :] * frac[None, None, :, None]  # (M, 4, S, 2)
    tangent = side / np.maximum(side_len[..., None], 1e-9)
    # OpenCV's corner order runs clockwise in the image (y down), so the outward normal is the tangent
    # turned by -90 degrees: (t_y, -t_x).
    outward = tangent[..., ::-1] * np.array([1.0, -1.0])  # (M, 4, 2)
    samples = (base - origin)[..., None, :] + outward[:, :, None, None, :] * offsets[:, None]
    flat = samples.reshape(-1, P, 2).astype(np.float32)
    prof = cv2.remap(window, flat[..., 0], flat[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).reshape(M, 4, S, P)
    # Levels: the darkest sample inside (the black border is one module wide, so it is within reach
    # even when the initial edge is off by a few px) and the brightest outside (the white quiet zone).
    within = np.abs(offsets)[None, :] <= reach[:, None]  # (M, P)
    inner_sel = (within & (offsets[None, :] < 0))[:, None, None, :]
    outer_sel = (within & (offsets[None, :] > 0))[:, None, None, :]
    dark = np.where(inner_sel, prof, np.inf).min(-1)
    light = np.where(outer_sel, prof, -np.inf).max(-1)
    contrast = light - dark
    mid = (dark + light) / 2.0
    rel = np.where(within[:, None, None, :], prof - mid[..., None], np.nan)
    # The crossing nearest the initial edge: sign change between consecutive samples.
    a, b = rel[..., :-1], rel[..., 1:]
    cross = (a < 0) & (b >= 0)
    centre = (offsets[:-1] + offsets[1:]) / 2.0
    dist_to_zero = np.where(cross, np.abs(centre), np.inf)
    j = np.argmin(dist_to_zero, axis=-1)  # (M, 4, S)
    flat_j = j.reshape(-1)
    rows = np.arange(flat_j.size)
    found = np.isfinite(dist_to_zero.reshape(-1, P - 1)[rows, flat_j]).reshape(j.shape)
    aj = a.reshape(-1, P - 1)[rows, flat_j].reshape(j.shape)
    bj = b.reshape(-1, P - 1)[rows, flat_j].reshape(j.shape)
    t = np.where(found, aj / np.where(found, aj - bj, 1.0), 0.0)
    shift = offsets[j] + t * cfg.step_px
    # Real edges have contrast; a crossing in a flat patch (occluder, glare) is noise.
    good = found & (contrast > 20.0) & (np.abs(shift) < reach[:, None, None])
    edge_pts = base + outward[:, :, None, :] * shift[..., None]
    ideal = _undistort(edge_pts.reshape(-1, 2), K, dist).reshape(M * 4, S, 2)
    normal, c = _fit_lines(ideal, good.reshape(M * 4, S))
    normal, c = normal.reshape(M, 4, 2), c.reshape(M, 4)
    n_prev, c_prev = normal[:, _PREV], c[:, _PREV]
    # Corner k is where side k-1 (ending at it) meets side k (starting at it): n_prev . p = c_prev and
    # normal . p = c, solved by Cramer's rule.
    det = n_prev[..., 0] * normal[..., 1] - n_prev[..., 1] * normal[..., 0]
    safe = np.abs(det) > 1e-6
    d = np.where(safe, det, 1.0)
    inter = np.stack([(c_prev * normal[..., 1] - n_prev[..., 1] * c) / d,
                      (n_prev[..., 0] * c - c_prev * normal[..., 0]) / d], axis=-1)
    refined = _distort(inter.reshape(-1, 2), K, dist).reshape(M, 4, 2)
    enough = good.sum(axis=2) >= max(3, S // 2)  # (M, 4) per side
    ok = enough.all(axis=1) & safe.all(axis=1) & np.isfinite(refined).all(axis=(1, 2))
    return np.where(ok[:, None, None], refined, corners), ok
