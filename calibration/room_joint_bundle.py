"""The joint room calibration's bundle: its parameters, residuals, Jacobian and covariance, and the helpers that
start it (first pose, first pixel noise, the intrinsics' prior).

Parameter layout (free ones): camera pose (local rotation ``d`` with ``R = exp(d) R0`` [3], centre [3]), the
intrinsics when refined [9], each placement's deviation from its tape-measured pose (rotation vector [3],
translation [3]) and each measured point's shift (none: their tape error weights their pixels). Residuals:
pixels over the pixel noise, then each prior's deviations over its sigma.
"""

from __future__ import annotations

import logging
import math

import cv2
import numpy as np
from scipy import optimize

from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform
from calibration.room_joint_geometry import (
    INTRINSICS_NAMES,
    _central_jacobian,
    _exp,
    _inv_psd,
    _project,
    _rms,
    _rodrigues,
    _rvec,
    _rvec_chart,
    _without_intrinsics,
    covariance_in_rvec_chart,
    intrinsics_vector,
    with_intrinsics,
)
from calibration.room_joint_types import (
    DEFAULT_INTRINSICS_SIGMA,
    BoardView,
    JointConfig,
    JointResult,
    JointRoomError,
    PointsView,
    SourceReport,
)

log = logging.getLogger(__name__)


class _Problem:
    """Parameters and residuals of one bundle; ``active`` marks the placements whose views and priors count.

    Parameter vector: camera d (3), t (3); intrinsics (9, refinement only); per placement d (3), t (3) (also
    for inactive ones, held at zero); per measured point its shift (3).
    """

    def __init__(self, cam: CameraIntrinsics, boards: list[BoardView], points: list[PointsView], cfg: JointConfig,
                 intr_prior_cov: np.ndarray | None, sigma_px: float, T0: RigidTransform, active: list[bool],
                 drop_prior: int | None = None) -> None:
        self.cam, self.boards, self.points, self.cfg = cam, boards, points, cfg
        self.intr_prior_cov = intr_prior_cov
        self.sigma_px, self.T0, self.active, self.drop_prior = sigma_px, T0, list(active), drop_prior
        self.p0 = intrinsics_vector(cam)
        self.n_intr = 9 if intr_prior_cov is not None else 0
        self.intr_sqrt_info = (np.linalg.cholesky(np.linalg.inv(intr_prior_cov)).T
                               if intr_prior_cov is not None else None)
        self.off_boards = 6 + self.n_intr
        self.off_points = self.off_boards + 6 * len(boards)
        # Measured points are not unknowns (each would absorb its own pixels): their tape error enters as pixel
        # noise instead, sigma_eff^2 = sigma_px^2 + (f / depth * points_sigma_m)^2, from the first pose's depths.
        self.n_point_params = 0
        self.point_px_per_m = np.concatenate(
            [float(np.mean(np.diag(cam.K)[:2])) / np.maximum(T0.inverse().apply(p.points_room_m)[:, 2], 0.1)
             for p in points]) if points else np.zeros(0)
        self.n = self.off_points + self.n_point_params
        self.R0_boards = [v.T_room_from_board.rotation for v in boards]
        self.prior_sigma = cfg.prior_sigma()
        self.final_x: np.ndarray = np.zeros(self.n)

    # -- bookkeeping
    def x0(self) -> np.ndarray:
        return np.zeros(self.n)

    def with_active(self, i: int, value: bool) -> _Problem:
        active = list(self.active)
        active[i] = value
        return _Problem(self.cam, self.boards, self.points, self.cfg, self.intr_prior_cov, self.sigma_px, self.T0,
                        active)

    def with_sigma(self, sigma_px: float) -> _Problem:
        return _Problem(self.cam, self.boards, self.points, self.cfg, self.intr_prior_cov, sigma_px, self.T0,
                        self.active, self.drop_prior)

    def drop_into(self, x: np.ndarray) -> np.ndarray:
        """Inactive placements' parameters back to zero."""
        x = x.copy()
        for i, a in enumerate(self.active):
            if not a:
                x[self.off_boards + 6 * i:self.off_boards + 6 * i + 6] = 0.0
        return x

    def camera(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, CameraIntrinsics]:
        """-> (rvec of R_room_from_cam, t, intrinsics) at ``x``."""
        R = _exp(x[:3]) @ self.T0.rotation
        t = self.T0.translation_m + x[3:6]
        cam = self.cam if not self.n_intr else with_intrinsics(self.cam, self.p0 + x[6:15])
        return _rvec(R), t, cam

    def board_pose(self, x: np.ndarray, i: int) -> RigidTransform:
        o = self.off_boards + 6 * i
        prior = self.boards[i].T_room_from_board
        return RigidTransform(_exp(x[o:o + 3]) @ self.R0_boards[i], prior.translation_m + x[o + 3:o + 6])

    def point_shifts(self, x: np.ndarray) -> list[np.ndarray]:
        """Measured points are held where measured: zero shifts (N, 3) per set."""
        return [np.zeros((len(p.pixels_px), 3)) for p in self.points]

    # -- residuals
    def image_residuals(self, x: np.ndarray) -> list[np.ndarray]:
        """Per source (boards, then points) (N, 2) reprojected minus observed px (inactive boards: empty)."""
        flat = self._pixel_residuals(x)
        out, o = [], 0
        for i, v in enumerate(self.boards):
            n = len(v.pixels_px) if self.active[i] else 0
            out.append(flat[o:o + n])
            o += n
        for p in self.points:
            out.append(flat[o:o + len(p.pixels_px)])
            o += len(p.pixels_px)
        return out

    def _pixel_residuals(self, x: np.ndarray) -> np.ndarray:
        """(N, 2) reprojected minus observed px of all points used, boards then measured points (one projection)."""
        pts, obs = [], []
        for i, v in enumerate(self.boards):
            if self.active[i]:
                o = self.off_boards + 6 * i
                R = _exp(x[o:o + 3]) @ self.R0_boards[i]
                pts.append(v.object_board_m @ R.T + (v.T_room_from_board.translation_m + x[o + 3:o + 6]))
                obs.append(v.pixels_px)
        for p, shift in zip(self.points, self.point_shifts(x), strict=True):
            pts.append(p.points_room_m + shift)
            obs.append(p.pixels_px)
        if not pts:
            return np.zeros((0, 2))
        R_cam = _exp(x[:3]) @ self.T0.rotation
        t_cam = self.T0.translation_m + x[3:6]
        if self.n_intr:
            p9 = self.p0 + x[6:15]
            K = np.array([[p9[0], self.cam.K[0, 1], p9[2]], [0.0, p9[1], p9[3]], [0.0, 0.0, 1.0]])
            dist = p9[4:9]
        else:
            K, dist = self.cam.K, self.cam.dist
        rvec_cam, _ = cv2.Rodrigues(R_cam.T)
        all_pts = np.concatenate(pts).reshape(-1, 1, 3)
        px, _ = cv2.projectPoints(all_pts, rvec_cam, -R_cam.T @ t_cam, K, dist)
        return np.asarray(px.reshape(-1, 2) - np.concatenate(obs))

    def residuals(self, x: np.ndarray) -> np.ndarray:
        r = self._pixel_residuals(x)
        n_pts = len(self.point_px_per_m)
        w = np.full(len(r), self.sigma_px)
        if n_pts:
            w[len(r) - n_pts:] = np.hypot(self.sigma_px, self.point_px_per_m * self.cfg.points_sigma_m)
        parts = [(r / w[:, None]).ravel()]
        for i, a in enumerate(self.active):
            if a and i != self.drop_prior:
                o = self.off_boards + 6 * i
                parts.append(x[o:o + 6] / self.prior_sigma)
        if self.n_point_params:
            parts.append(x[self.off_points:] / self.cfg.points_sigma_m)
        if self.intr_sqrt_info is not None:
            parts.append(self.intr_sqrt_info @ x[6:15])
        return np.concatenate(parts)

    def free_mask(self) -> np.ndarray:
        """Parameters that are solved (inactive placements' are held)."""
        mask = np.ones(self.n, bool)
        for i, a in enumerate(self.active):
            if not a:
                mask[self.off_boards + 6 * i:self.off_boards + 6 * i + 6] = False
        return mask

    def solve(self, x: np.ndarray, *, robust: bool = False) -> np.ndarray:
        mask = self.free_mask()
        full = x.copy()

        def fun(z: np.ndarray) -> np.ndarray:
            full[mask] = z
            return self.residuals(full)

        res = optimize.least_squares(fun, x[mask], method="trf", loss="soft_l1" if robust else "linear",
                                     f_scale=self.cfg.robust_scale, x_scale="jac", xtol=1e-10, ftol=1e-10,
                                     gtol=1e-10, max_nfev=100)
        out = x.copy()
        out[mask] = res.x
        self.final_x = out
        return out

    def information(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> ((F, F) J^T J over the free parameters, x) at ``x``."""
        J = self.jacobian(x)
        return J.T @ J, x

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        mask = self.free_mask()
        full = x.copy()

        def fun(z: np.ndarray) -> np.ndarray:
            full[mask] = z
            return self.residuals(full)

        return _central_jacobian(fun, x[mask])

    def covariance(self, x: np.ndarray) -> np.ndarray:
        """(F, F) covariance of the free parameters at ``x`` (pixels weighted by ``sigma_px``)."""
        H, _ = self.information(x)
        return _inv_psd(H)

    def intrinsics_sensitivity(self, x: np.ndarray) -> np.ndarray:
        """(6, 9) d(camera pose: rotation vector rad, translation m) / d(:data:`INTRINSICS_NAMES`) at ``x``: how
        this solve's pose follows an error of the intrinsics (the mean of the other unknowns given them,
        ``-H_rr^-1 H_ri``), refined or not (held intrinsics still have pixel derivatives)."""
        ext, xe = self, x
        if not self.n_intr:
            ext = _Problem(self.cam, self.boards, self.points, self.cfg, _intrinsics_prior(self.cam, None),
                           self.sigma_px, self.T0, self.active, self.drop_prior)
            xe = np.concatenate([x[:6], np.zeros(9), x[6:]])
        H, _ = ext.information(xe)
        intr = np.arange(6, 15)
        rest = np.r_[np.arange(6), np.arange(15, H.shape[0])]
        try:
            S = -np.linalg.solve(H[np.ix_(rest, rest)], H[np.ix_(rest, intr)])[:6]
        except np.linalg.LinAlgError:
            S = -(np.linalg.pinv(H[np.ix_(rest, rest)], rcond=1e-12) @ H[np.ix_(rest, intr)])[:6]
        return np.asarray(_rvec_chart(_exp(x[:3]) @ self.T0.rotation) @ S)

    def covariance_with_candidate(self, x: np.ndarray, H: np.ndarray, view: BoardView) -> np.ndarray:
        """(6, 6) pose covariance (rvec chart) with one more placement ``view`` (tape prior) added."""
        ext = _Problem(self.cam, [*self.boards, view], self.points, self.cfg, self.intr_prior_cov, self.sigma_px,
                       self.T0, [*self.active, True])
        # The candidate's rows depend on the global parameters and its own 6; everything else is unchanged.
        n_glob = self.off_boards

        def fun(z: np.ndarray) -> np.ndarray:
            rvec, t, cam = ext.camera(np.concatenate([z[:n_glob], np.zeros(ext.n - n_glob)]))
            T_b = RigidTransform(_exp(z[n_glob:n_glob + 3]) @ view.T_room_from_board.rotation,
                                 view.T_room_from_board.translation_m + z[n_glob + 3:n_glob + 6])
            r = (_project(cam.K, cam.dist, rvec, t, T_b.apply(view.object_board_m)) - view.pixels_px).ravel()
            return np.concatenate([r / self.sigma_px, z[n_glob:n_glob + 6] / self.prior_sigma])

        z0 = np.concatenate([x[:n_glob], np.zeros(6)])
        Jc = _central_jacobian(fun, z0)
        F = H.shape[0]
        Hn = np.zeros((F + 6, F + 6))
        Hn[:F, :F] = H
        glob = np.r_[np.arange(n_glob), F + np.arange(6)]
        Hn[np.ix_(glob, glob)] += Jc.T @ Jc
        cov = _inv_psd(_without_intrinsics(Hn, self.n_intr))[:6, :6]
        R = _exp(x[:3]) @ self.T0.rotation
        return covariance_in_rvec_chart(R, cov)

    def placement_deviation(self, x: np.ndarray, i: int) -> tuple[float, float]:
        """-> (mm, deg) of placement ``i`` from its tape-measured pose at ``x``."""
        o = self.off_boards + 6 * i
        return 1000.0 * float(np.linalg.norm(x[o + 3:o + 6])), math.degrees(float(np.linalg.norm(x[o:o + 3])))

    def leave_one_out(self, x: np.ndarray, i: int) -> tuple[float, tuple[float, float]]:
        """Placement ``i``'s tape-measured pose against where the other sources and its image put it.

        -> (chi-square, 6 dof; (mm, deg) from its pose file to where the others put it).
        """
        loo = _Problem(self.cam, self.boards, self.points, self.cfg, self.intr_prior_cov, self.sigma_px, self.T0,
                       self.active, drop_prior=i)
        xl = loo.solve(x)
        cov = loo.covariance(xl)
        # Position of placement i's parameters among the free ones.
        mask = loo.free_mask()
        idx = np.cumsum(mask) - 1
        o = self.off_boards + 6 * i
        sel = idx[o:o + 6]
        d = xl[o:o + 6]
        S = cov[np.ix_(sel, sel)] + np.diag(self.prior_sigma**2)
        return float(d @ np.linalg.solve(S, d)), loo.placement_deviation(xl, i)

    def result(self, x: np.ndarray, chi2: dict[int, float], reasons: dict[int, str], warnings: list[str]
               ) -> JointResult:
        self.final_x = x
        rvec, t, cam = self.camera(x)
        R = _rodrigues(rvec)
        H, _ = self.information(x)
        intr_cov = _inv_psd(H)[6:15, 6:15].copy() if self.n_intr else None
        # The pose's covariance given the intrinsics (their own uncertainty is reported apart, and an error
        # budget adds it): f and the camera height trade off along the floor, which the marginal would mix in.
        cov_local = _inv_psd(_without_intrinsics(H, self.n_intr))[:6, :6]
        cov = covariance_in_rvec_chart(R, cov_local)
        res = self.image_residuals(x)
        sources: list[SourceReport] = []
        for i, v in enumerate(self.boards):
            if self.active[i]:
                dev = self.placement_deviation(x, i)
                sources.append(SourceReport(v.name, "placement", True, len(v.pixels_px), _rms(res[i]), dev[0],
                                            dev[1], chi2.get(i)))
            else:
                own = _own_pose_rms(cam, rvec, t, v)
                sources.append(SourceReport(v.name, "placement", False, len(v.pixels_px), own, None, None,
                                            chi2.get(i), reasons.get(i, "rejected")))
        for k, (p, shift) in enumerate(zip(self.points, self.point_shifts(x), strict=True)):
            r = res[len(self.boards) + k]
            sources.append(SourceReport(p.name, "points", True, len(p.pixels_px), _rms(r),
                                        1000.0 * float(np.sqrt(np.mean(np.sum(shift**2, axis=1))))))
        used = np.concatenate([r for r in res if len(r)]) if any(len(r) for r in res) else np.zeros((0, 2))
        norms = np.linalg.norm(used, axis=1)
        T = RigidTransform(R, t)
        return JointResult(T, cam, cov, self.sigma_px, _rms(used), float(norms.max()) if len(norms) else 0.0,
                           tuple(sources), intr_cov, tuple(warnings), self,
                           intrinsics_sensitivity=self.intrinsics_sensitivity(x))


def _all_on_one_height(boards: list[BoardView], points: list[PointsView], used: list[int]) -> bool:
    """Whether every used board placement and measured point lies within 5 cm of one height."""
    z = [float(boards[i].T_room_from_board.translation_m[2]) for i in used]
    z += [float(v) for p in points for v in p.points_room_m[:, 2]]
    return bool(z) and max(z) - min(z) < 0.05


def _reestimate_sigma(problem: _Problem, x: np.ndarray) -> tuple[_Problem, np.ndarray]:
    """Pixel noise from the residuals (degrees of freedom: corners less the pose each view fits), then re-solve."""
    n_views = sum(problem.active)
    all_res = problem.image_residuals(x)
    # The board corners' residuals tell the detection noise; measured points' also carry the tape's error.
    res = [r for r in (all_res[:len(problem.boards)] if n_views else all_res) if len(r)]
    n = sum(2 * len(r) for r in res)
    dof = n - 6 * n_views - problem.n_intr - (6 if not n_views else 0)
    ss = sum(float(np.sum(r**2)) for r in res)
    sigma = max(problem.cfg.min_pixel_sigma_px, math.sqrt(ss / max(dof, 1)))
    if not n_views:
        # Points alone: the whole residual is pixel noise plus the points' tape error; solve for the pixel part.
        tape = float(np.mean((problem.point_px_per_m * problem.cfg.points_sigma_m) ** 2))
        sigma = max(problem.cfg.min_pixel_sigma_px, math.sqrt(max(ss / max(dof, 1) - tape, 0.0)))
    if abs(sigma - problem.sigma_px) < 0.05 * problem.sigma_px:
        return problem, x
    p = problem.with_sigma(sigma)
    return p, p.solve(x)


def _initial_pixel_sigma(cam: CameraIntrinsics, boards: list[BoardView], points: list[PointsView],
                         cfg: JointConfig) -> float:
    """Pooled single-view PnP residuals -> a first pixel noise estimate."""
    ss, dof = 0.0, 0
    for obj, px in [(v.object_board_m, v.pixels_px) for v in boards] + [(p.points_room_m, p.pixels_px)
                                                                        for p in points]:
        if len(px) < 4:
            continue
        try:
            T = _pnp(cam, obj, px)
        except JointRoomError:
            continue
        r = cam.project(T.apply(obj)) - px
        ss += float(np.sum(r**2))
        dof += 2 * len(px) - 6
    return max(cfg.min_pixel_sigma_px, math.sqrt(ss / dof)) if dof > 0 else 0.3


def _initial_pose(cam: CameraIntrinsics, boards: list[BoardView], points: list[PointsView]) -> RigidTransform:
    """T_room_from_cam from PnP on the source with the most points."""
    cands = [(len(v.pixels_px), "board", i) for i, v in enumerate(boards)]
    cands += [(len(p.pixels_px), "points", i) for i, p in enumerate(points)]
    for _, kind, i in sorted(cands, reverse=True):
        try:
            if kind == "board":
                v = boards[i]
                T_cam_from_board = _pnp(cam, v.object_board_m, v.pixels_px)
                return v.T_room_from_board.compose(T_cam_from_board.inverse())
            p = points[i]
            return _pnp(cam, p.points_room_m, p.pixels_px).inverse()
        except JointRoomError:
            continue
    raise JointRoomError("no source has 4 or more points from which a first pose can be found")


def _pnp(cam: CameraIntrinsics, obj_m: np.ndarray, px: np.ndarray) -> RigidTransform:
    """(N, 3), (N, 2) -> T_cam_from_object: IPPE when planar in z (both solutions refined, best kept), else SQPnP."""
    obj = np.ascontiguousarray(obj_m, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(px, dtype=np.float64).reshape(-1, 1, 2)
    planar = bool(np.all(np.abs(obj[:, 0, 2] - obj[0, 0, 2]) < 1e-9)) and abs(float(obj[0, 0, 2])) < 1e-9
    flags = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, cam.K, cam.dist, flags=flags)
    except cv2.error as exc:
        raise JointRoomError(f"PnP failed ({exc.err})") from None
    best: tuple[float, RigidTransform] | None = None
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    for r, t in zip(rvecs[:n], tvecs[:n], strict=True):
        r, t = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, r.copy(), t.copy(), crit)
        T = RigidTransform(_rodrigues(r.ravel()), t.ravel())
        if np.any(T.apply(obj.reshape(-1, 3))[:, 2] <= 0):
            continue
        e = float(np.sum((cam.project(T.apply(obj.reshape(-1, 3))) - px) ** 2))
        if best is None or e < best[0]:
            best = (e, T)
    if best is None:
        raise JointRoomError("PnP found no pose with the points in front of the camera")
    return best[1]


def _intrinsics_prior(cam: CameraIntrinsics, cov: np.ndarray | None) -> np.ndarray:
    if cov is not None:
        C = np.asarray(cov, dtype=np.float64)
        if C.shape != (9, 9):
            raise ValueError(f"intrinsics_covariance must have shape (9, 9), got {C.shape}")
        # A covariance of exactly zero somewhere (a fixed parameter) would make the prior infinitely stiff.
        return C + np.diag(np.maximum(np.diag(C) * 1e-6, 1e-16))
    p = intrinsics_vector(cam)
    s = np.array([DEFAULT_INTRINSICS_SIGMA[n] * (abs(p[k]) if n in ("fx", "fy") else 1.0)
                  for k, n in enumerate(INTRINSICS_NAMES)])
    return np.diag(s**2)


def _own_pose_rms(cam: CameraIntrinsics, rvec: np.ndarray, t: np.ndarray, v: BoardView) -> float:
    """A rejected view's reprojection RMS through its own best board pose relative to the solved camera."""
    try:
        T_cam_from_board = _pnp(cam, v.object_board_m, v.pixels_px)
    except JointRoomError:
        return float("nan")
    return _rms(cam.project(T_cam_from_board.apply(v.object_board_m)) - v.pixels_px)


def _check_view(name: str, obj: np.ndarray, px: np.ndarray) -> None:
    o, p = np.asarray(obj), np.asarray(px)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"{name}: points must have shape (N, 3), got {o.shape}")
    if p.shape != (len(o), 2):
        raise ValueError(f"{name}: pixels must have shape ({len(o)}, 2), got {p.shape}")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(p))):
        raise ValueError(f"{name}: points and pixels must be finite")
