"""Model-based board pose: render the printed board through the camera and fit its pose to the image.

Where marker detection fails (motion blur, defocus), the board's appearance is still known exactly: its
markers from the board YAML, seen through the calibrated camera (with distortion). This module renders
that appearance in an image window for a board pose, integrated over the shutter (the sharp board at
instants along its sliding and turning motion, averaged) and smoothed by a Gaussian for defocus and the
pixel's area, and fits the 6-DoF pose, the blur vector, the board's turn over the shutter and the defocus
width to the image by direct photometric alignment (Levenberg-Marquardt), with a photometric gain (and its
linear gradient over the window) and offset solved in closed form at every step (variable projection).
Every derivative comes from the rendering at the current parameters, as in Lucas-Kanade: the pose's from
the image gradient times each pixel's image motion, the blur's and the turn's from the gradient of the
instants weighted by their time in the shutter, the defocus's from the same instants under a wider
Gaussian; so an iteration renders the board once, not once per parameter.

The fit reports what its caller needs to refuse a poor result rather than guess: each marker's
normalised residual (a hand over a marker shows there), the conditioning of the pose's normal equations
and the standard error of the board origin.

Reflectance units: 0 is the markers' ink, 1 the paper; images are (H, W) grey levels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.boards import MarkerBoard
from calibration.camera import CameraIntrinsics
from calibration.room import RigidTransform, rotation_from_rpy

# Parameter units of the fit (so that one unit moves the image by about a tenth of a pixel to a pixel):
# rotation 10 mrad, translation 1 mm, blur and defocus 1 px.
_ROT_UNIT_RAD = 0.01
_T_UNIT_M = 0.001
# Parameters: rotation vector (3), translation (3), blur (2), defocus, the board's turn over the shutter.
_N_PARAMS = 10
# The most the board may turn (in the image plane) during the shutter.
_MAX_SPIN_RAD = 0.12
# Relative finite-difference step of the numeric Jacobian, in those units: large enough to stay clear of the
# float32 rounding of the rendering, small against the image's smoothing.
_DIFF_STEP = 0.05
# Smoothing of the texture before it is sampled at pixel centres (px): band-limits the rendering so that it is
# smooth in the pose (the pixel box alone has a standard deviation of 0.29 px).
AREA_SIGMA_PX = 0.35
# The point-spread function's Gaussian at zero defocus (px): keeps the sampled kernel smooth in its offsets.
PSF_BASE_SIGMA_PX = 0.45


@dataclass(frozen=True)
class BoardAppearance:
    """The printed board as a reflectance map, (h, w) float32 in [0, 1] covering ``extent_m``.

    Row 0 lies at v = v1 (v points up in the board plane), column 0 at u = u0; paper is assumed to go on
    beyond the extent. ``blurred(sigma)`` gives the map smoothed by ``sigma`` texels (cached), so that a
    rendering sampled at pixel centres is area-integrated and smooth in the pose.
    """

    image: np.ndarray
    extent_m: tuple[float, float, float, float]
    px_per_m: float
    _cache: dict[int, np.ndarray] = field(default_factory=dict, compare=False, repr=False)

    def blurred(self, sigma_texels: float) -> np.ndarray:
        """-> the map smoothed by a Gaussian of about ``sigma_texels`` (quantised to 1/4 texel, cached)."""
        key = max(0, round(sigma_texels * 4))
        if key not in self._cache:
            self._cache[key] = self.image if key == 0 else cv2.GaussianBlur(self.image, (0, 0), key / 4.0)
        return self._cache[key]


def board_appearance(board: MarkerBoard, px_per_m: float = 2000.0, margin_m: float = 0.03) -> BoardAppearance:
    """The board's markers (from its YAML: dictionary, ids, centres, length) as a reflectance map."""
    white, extent = board.white_mask(px_per_m, margin_m)
    img = white.astype(np.float32)
    return BoardAppearance(img, extent, px_per_m)


def psf_kernel(blur_px: np.ndarray, sigma_px: float, radius_px: int, samples: int) -> np.ndarray:
    """Line blur along ``blur_px`` (2,) (the image motion over the shutter, centred) convolved with a Gaussian
    of ``sigma_px`` -> (2r+1, 2r+1) float32 kernel summing to 1 (smooth in both, for a fixed ``samples``)."""
    r = int(radius_px)
    ax = np.arange(-r, r + 1, dtype=np.float64)
    n = max(int(samples), 1)
    t = (np.arange(n) + 0.5) / n - 0.5  # the middles of n equal parts of the shutter
    px = t * float(blur_px[0])
    py = t * float(blur_px[1])
    s2 = 2.0 * max(float(sigma_px), 0.05) ** 2
    gx = np.exp(-(ax[None, :] - px[:, None]) ** 2 / s2)  # (samples, 2r+1)
    gy = np.exp(-(ax[None, :] - py[:, None]) ** 2 / s2)
    k = gy.T @ gx  # sum over samples of the separable Gaussians: rows y, columns x
    return (k / k.sum()).astype(np.float32)


def window_rays(cam: CameraIntrinsics, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """Pixel window (x0, y0, w, h) -> (h, w, 2) float32 undistorted normalised coordinates of each pixel's ray."""
    xs, ys = np.meshgrid(np.arange(x0, x0 + w, dtype=np.float64), np.arange(y0, y0 + h, dtype=np.float64))
    rays = cam.pixel_rays(np.column_stack([xs.ravel(), ys.ravel()]))[:, :2]
    return rays.reshape(h, w, 2).astype(np.float32)


class PixelRays:
    """A camera's pixel rays (:func:`window_rays`), computed once per tile of the image as windows ask for them:
    a take's fits mostly fall where the last ones did, and undistorting a window's pixels costs as much as a
    third of a fit."""

    def __init__(self, cam: CameraIntrinsics, tile_px: int = 64) -> None:
        self.cam, self.tile = cam, int(tile_px)
        w, h = cam.size
        self._rays = np.zeros((h, w, 2), np.float32)
        self._done = np.zeros((-(-h // self.tile), -(-w // self.tile)), bool)

    def window(self, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        """Pixel window (x0, y0, w, h) inside the image -> (h, w, 2) float32 rays (the same as :func:`window_rays`)."""
        t = self.tile
        W, H = self.cam.size
        for ty in range(y0 // t, (y0 + h - 1) // t + 1):
            for tx in range(x0 // t, (x0 + w - 1) // t + 1):
                if not self._done[ty, tx]:
                    tw, th = min(t, W - tx * t), min(t, H - ty * t)
                    self._rays[ty * t:ty * t + th, tx * t:tx * t + tw] = window_rays(self.cam, tx * t, ty * t, tw, th)
                    self._done[ty, tx] = True
        return np.ascontiguousarray(self._rays[y0:y0 + h, x0:x0 + w])  # a copy: each rendering reshapes it


def plane_uv(rays_xy: np.ndarray, T_cam_from_board: RigidTransform) -> np.ndarray:
    """(..., 2) normalised rays -> (..., 2) float32 m: where they meet the board plane (w = 0)."""
    R, t = T_cam_from_board.rotation, T_cam_from_board.translation_m
    H = np.column_stack([R[:, 0], R[:, 1], t])
    out = cv2.perspectiveTransform(rays_xy.reshape(-1, 1, 2), np.linalg.inv(H))
    return out.reshape(rays_xy.shape)


def _texel_homography(app: BoardAppearance, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3, 3): a normalised ray (x, y, 1) -> the texel (column, row) of the map where it meets the board plane of
    the pose (R, t): the plane's homography followed by the map's own axes (row 0 at v = v1, texel centres)."""
    u0, _, _, v1 = app.extent_m
    s = app.px_per_m
    to_texels = np.array([[s, 0.0, -u0 * s - 0.5], [0.0, -s, v1 * s - 0.5], [0.0, 0.0, 1.0]])
    return to_texels @ np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))


def _sample_board(app: BoardAppearance, rays_xy: np.ndarray, R: np.ndarray, t: np.ndarray, sigma_texels: float
                  ) -> np.ndarray:
    """(h, w, 2) normalised rays -> (h, w) float32 reflectance of the (area-smoothed) board they see at pose (R, t)."""
    maps = cv2.perspectiveTransform(rays_xy.reshape(-1, 1, 2), _texel_homography(app, R, t)).reshape(rays_xy.shape)
    return cv2.remap(app.blurred(sigma_texels), maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=1.0)


def _texels_per_px(app: BoardAppearance, cam: CameraIntrinsics, T_cam_from_board: RigidTransform) -> float:
    return app.px_per_m * float(T_cam_from_board.translation_m[2]) / float(cam.K[0, 0])


def render_board(app: BoardAppearance, cam: CameraIntrinsics, T_cam_from_board: RigidTransform,
                 rays_xy: np.ndarray, blur_px: np.ndarray, defocus_px: float, radius_px: int, samples: int
                 ) -> np.ndarray:
    """The board's image in a window whose rays are ``rays_xy`` (h, w, 2) -> (h, w) float32 reflectance,
    blurred along ``blur_px`` over the shutter (a line kernel) and by ``defocus_px`` (Gaussian sigma)."""
    sharp = _sample_board(app, rays_xy, T_cam_from_board.rotation, T_cam_from_board.translation_m,
                          AREA_SIGMA_PX * _texels_per_px(app, cam, T_cam_from_board))
    kernel = psf_kernel(blur_px, float(np.hypot(defocus_px, PSF_BASE_SIGMA_PX)), radius_px, samples)
    return cv2.filter2D(sharp, -1, kernel, borderType=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class MovingRendering:
    """The board integrated over the shutter (:func:`render_moving`), (h, w) float32 each.

    Attributes:
        image: the board's image: the instants averaged, then the defocus.
        instants_mean: the instants averaged, before the defocus (another defocus needs no new rendering).
        moment: the instants weighted by their time in the shutter (-1/2 ... 1/2) and averaged, then the defocus.
            Moving every instant by its time times ``d`` changes ``image`` by ``-grad(moment) . d``: the
            derivative of the image in the blur and the turn, from one rendering.
    """

    image: np.ndarray
    instants_mean: np.ndarray
    moment: np.ndarray


def render_moving(app: BoardAppearance, cam: CameraIntrinsics, T_cam_from_board: RigidTransform,
                  rays_xy: np.ndarray, blur_px: np.ndarray, spin_rad: float, defocus_px: float, radius_px: int,
                  instants: int) -> MovingRendering:
    """The board's image integrated over the shutter in the window of ``rays_xy`` (h, w, 2) -> (h, w) images.

    The pose at mid-exposure is ``T_cam_from_board``; over the shutter the board origin moves by ``blur_px`` (2,) in
    the image and the board turns by ``spin_rad`` about its normal, both at a constant rate (centred on
    mid-exposure). The sharp board is rendered at ``instants`` middles of equal parts of the shutter and averaged
    (so every marker gets the smear its own motion gives, curved where the board turns), then smoothed by a
    Gaussian of ``defocus_px`` (with the pixel's own) within ``radius_px``.
    """
    z = float(T_cam_from_board.translation_m[2])
    sigma_tex = AREA_SIGMA_PX * _texels_per_px(app, cam, T_cam_from_board)
    # The board origin's image motion as a camera-frame translation parallel to the image (distortion neglected:
    # the fit's own blur parameters absorb it).
    d_m = np.array([float(blur_px[0]) * z / float(cam.K[0, 0]), float(blur_px[1]) * z / float(cam.K[1, 1]), 0.0])
    R, t = T_cam_from_board.rotation, T_cam_from_board.translation_m
    n = max(int(instants), 1)
    mean = np.zeros(rays_xy.shape[:2], np.float32)
    moment = np.zeros_like(mean)
    for s in (np.arange(n) + 0.5) / n - 0.5:
        Rz = rotation_from_rpy(0.0, 0.0, float(s) * float(spin_rad))  # the turn about the board's normal so far
        b = _sample_board(app, rays_xy, R @ Rz, t + float(s) * d_m, sigma_tex)
        mean += b
        if n > 1:
            moment += np.float32(s) * b
    mean /= n
    moment /= n
    return MovingRendering(defocused(mean, defocus_px, radius_px), mean, defocused(moment, defocus_px, radius_px))


def render_board_moving(app: BoardAppearance, cam: CameraIntrinsics, T_cam_from_board: RigidTransform,
                        rays_xy: np.ndarray, blur_px: np.ndarray, spin_rad: float, defocus_px: float, radius_px: int,
                        instants: int) -> np.ndarray:
    """The board's image integrated over the shutter -> (h, w) float32 reflectance (:func:`render_moving`)."""
    return render_moving(app, cam, T_cam_from_board, rays_xy, blur_px, spin_rad, defocus_px, radius_px,
                         instants).image


def defocused(image: np.ndarray, defocus_px: float, radius_px: int) -> np.ndarray:
    """(h, w) float32 -> the same smoothed by the lens's Gaussian of ``defocus_px`` and the pixel's own
    (:data:`PSF_BASE_SIGMA_PX`), truncated at ``radius_px``."""
    g = psf_kernel(np.zeros(2), float(np.hypot(defocus_px, PSF_BASE_SIGMA_PX)), radius_px, 1).sum(axis=0)
    return cv2.sepFilter2D(image, -1, g, g, borderType=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class FitSettings:
    """Limits of one model fit (see :func:`fit_board_pose`)."""

    max_defocus_px: float = 3.0
    pad_px: int = 4
    max_iterations: int = 10
    step_tol: float = 0.05
    covered_residual: float = 0.2
    pose_first_iterations: int = 2
    # After the first iteration that moves everything, a marker still this far off (normalised residual), and twice
    # as far as the others' median, is under a hand: the fit stops there rather than polish a pose its caller
    # refuses (0.35 against 0.10-0.17 on the frames a hand covers; a converging fit is at 0.01-0.05 by then).
    give_up_residual: float = 0.3


@dataclass(frozen=True)
class ModelFit:
    """The result of one model fit.

    Attributes:
        T_cam_from_board: fitted pose (None when no fit was made: board not wholly inside the image).
        blur_px: (2,) fitted image motion of the board over the shutter.
        defocus_px: fitted Gaussian sigma beyond the pixel's own.
        marker_residual: (M,) each marker's RMS residual over the fitted contrast (paper minus ink), board order.
        residual: the same over the whole fitted region.
        condition: condition number of the pose's (scaled) normal equations.
        position_cov_m2: (3, 3) covariance of the board origin in the camera frame (from the normal equations).
        pixels: how many pixels were fitted.
        evaluations: renderings the fit needed.
        inside: whether every marker (with its blur) lies inside the image.
    """

    T_cam_from_board: RigidTransform | None
    blur_px: np.ndarray
    defocus_px: float
    marker_residual: np.ndarray
    residual: float
    condition: float
    position_cov_m2: np.ndarray
    pixels: int
    evaluations: int
    inside: bool


def _vecs(T: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
    rvec, _ = cv2.Rodrigues(T.rotation)
    return rvec.reshape(3), T.translation_m.copy()


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> RigidTransform:
    R, _ = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))
    return RigidTransform(R, np.asarray(tvec, np.float64))


def project_px(cam: CameraIntrinsics, points_cam_m: np.ndarray) -> np.ndarray:
    """(N, 3) m in the camera frame -> (N, 2) px with plumb_bob distortion: ``cam.project`` in numpy (OpenCV's
    projectPoints is many times slower on thousands of points)."""
    z = points_cam_m[:, 2]
    x, y = points_cam_m[:, 0] / z, points_cam_m[:, 1] / z
    k1, k2, p1, p2, k3 = (float(v) for v in cam.dist)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    K = cam.K
    return np.column_stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]])


def markers_px(board: MarkerBoard, cam: CameraIntrinsics, T_cam_from_board: RigidTransform) -> np.ndarray:
    """-> (M, 4, 2) px: the markers' corners (board order, TL TR BR BL) in the image."""
    corners = board.corners_board_m().reshape(-1, 3)
    return cam.project(T_cam_from_board.apply(corners)).reshape(len(board.ids), 4, 2)


def _gain_basis(mask_xy: np.ndarray) -> np.ndarray:
    """(n, 2) px (window-centred) -> (n, 3): the gain's constant and linear terms."""
    return np.column_stack([np.ones(len(mask_xy)), mask_xy[:, 0], mask_xy[:, 1]])


def fit_board_pose(gray: np.ndarray, cam: CameraIntrinsics, board: MarkerBoard, app: BoardAppearance,
                   T_pred: RigidTransform, blur_pred_px: np.ndarray, defocus_pred_px: float = 0.5,
                   settings: FitSettings | None = None, screen: bool = False, spin_pred_rad: float = 0.0,
                   pixel_rays: PixelRays | None = None) -> ModelFit:
    """(H, W) grey image, a predicted pose and blur -> the pose fitted by photometric alignment.

    Only a window round the predicted board is rendered and fitted: the pixels whose rays meet the board's
    marker area under the predicted pose (fixed during the fit), with a border as wide as the blur. The
    image is modelled as ``(g0 + gx x + gy y) * render + offset``; gain and offset are solved in closed form
    at every step. The 10 parameters (pose, blur vector, defocus and the board's turn over the shutter, from
    ``spin_pred_rad``) are fitted by Levenberg-Marquardt; the blur is rendered by integrating the board over the
    shutter (:func:`render_moving`). No fit is made (``inside`` False) when a marker, grown by the blur,
    leaves the image; nor, with ``screen`` (``T_pred`` measured from this image's other markers, or predicted from
    a frame where one marker was covered), when one marker's residual at ``T_pred`` stands far above the others'
    (a hand over it): then ``T_cam_from_board`` is None and ``marker_residual`` holds those residuals.
    ``pixel_rays``: the camera's rays, kept from fit to fit (computed for the window when not given).
    """
    st = settings or FitSettings()
    H, W = gray.shape[:2]
    blur0 = np.asarray(blur_pred_px, np.float64).reshape(2)
    blur_len = float(np.hypot(*blur0))
    max_defocus = float(min(st.max_defocus_px, max(2.0 * defocus_pred_px, 2.0)))
    corners = markers_px(board, cam, T_pred)
    centres0 = corners.mean(axis=1)  # (M, 2) px
    arm = centres0 - centres0.mean(axis=0)
    spin_px = _MAX_SPIN_RAD * float(np.max(np.hypot(arm[:, 0], arm[:, 1])))  # the most a turn adds to a marker's blur
    # The kernel's reach and the instants are fixed for the fit (a smooth cost): room for the widest defocus
    # allowed, and instants no more than a pixel apart at the most-moving marker with the blur grown by a third.
    radius = int(np.ceil(3.0 * np.hypot(max_defocus, PSF_BASE_SIGMA_PX))) + 1
    samples = int(np.ceil(1.33 * blur_len + spin_px)) + 2
    reach = 0.5 * blur_len + 2.0 * max(defocus_pred_px, 1.0)
    none = ModelFit(None, blur0, defocus_pred_px, np.full(len(board.ids), np.inf), np.inf, np.inf,
                    np.full((3, 3), np.inf), 0, 0, False)
    if not _inside(corners, W, H, reach):
        return none
    pad = st.pad_px + radius + int(np.ceil(0.5 * blur_len)) + int(np.ceil(0.5 * (1.33 * blur_len + spin_px)))
    lo = np.floor(corners.reshape(-1, 2).min(axis=0)).astype(int) - pad
    hi = np.ceil(corners.reshape(-1, 2).max(axis=0)).astype(int) + pad + 1
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]), W), min(int(hi[1]), H)
    rays = (pixel_rays.window(x0, y0, x1 - x0, y1 - y0) if pixel_rays is not None
            else window_rays(cam, x0, y0, x1 - x0, y1 - y0))
    u0, u1, v0, v1 = board.extent_m(0.0)
    uv_pred = plane_uv(rays, T_pred)
    on_board = (uv_pred[..., 0] >= u0) & (uv_pred[..., 0] <= u1) & (uv_pred[..., 1] >= v0) & (uv_pred[..., 1] <= v1)
    rows, cols = np.nonzero(on_board)
    if len(rows) < 50:
        return none
    size = float(max(x1 - x0, y1 - y0))
    A_gain = np.column_stack([np.ones(len(rows)), (cols - (x1 - x0) / 2.0) / size, (rows - (y1 - y0) / 2.0) / size])
    observed = gray[y0:y1, x0:x1][rows, cols].astype(np.float64)
    r_pred, t_pred = _vecs(T_pred)

    def unpack(p: np.ndarray) -> tuple[RigidTransform, np.ndarray, float]:
        return _pose(r_pred + _ROT_UNIT_RAD * p[:3], t_pred + _T_UNIT_M * p[3:6]), blur0 + p[6:8], float(p[8])

    # The board points under the window's pixels (at the predicted pose; their motion with the parameters is what
    # the derivatives need, and that changes little since the prediction).
    board_pts = np.column_stack([uv_pred[rows, cols].astype(np.float64), np.zeros(len(rows))])

    def photometric(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, w) rendering -> (residual (n,), gain and offset (4,)) with the gain and offset fitted to it."""
        img = image[rows, cols].astype(np.float64)
        A = np.column_stack([A_gain * img[:, None], np.ones(len(img))])
        coef = np.linalg.solve(A.T @ A + 1e-9 * np.eye(4), A.T @ observed)
        return observed - A @ coef, coef

    def model(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, MovingRendering]:
        """-> (residual (n,), gain and offset (4,), the rendering)."""
        T, blur, defocus = unpack(p)
        rendering = render_moving(app, cam, T, rays, blur, _ROT_UNIT_RAD * p[9], defocus, radius, samples)
        return *photometric(rendering.image), rendering

    def image_motion(grad: np.ndarray, X: np.ndarray, x_now: np.ndarray, X_moved: np.ndarray) -> np.ndarray:
        """(n,) the derivative of the residual for board points moving from ``X`` to ``X_moved`` (camera frame) per
        ``_DIFF_STEP``: the image moving by dx renders B(x - dx), so the residual I - gain B changes by
        +gain grad(B) . dx (``grad`` holds gain grad(B) at the pixels, (n, 2))."""
        dx = project_px(cam, X_moved) - x_now
        return (grad[:, 0] * dx[:, 0] + grad[:, 1] * dx[:, 1]) / _DIFF_STEP

    def gradient(image: np.ndarray, gain: np.ndarray) -> np.ndarray:
        """(h, w) -> (n, 2) gain times the image's x and y derivatives at the fitted pixels."""
        return image_gradient(image)[rows, cols].astype(np.float64) * gain[:, None]

    def jacobian(p: np.ndarray, r: np.ndarray, coef: np.ndarray, rendering: MovingRendering, pose_only: bool = False
                 ) -> np.ndarray:
        """(n, 10) derivatives of the residual, all from the rendering at ``p`` (Lucas-Kanade: the blurred board moves
        rigidly with a small change of pose). Pose: the rendering's image gradient times each pixel's image motion.
        Blur and turn: each instant moves by its time in the shutter times the motion, so the moment image's gradient
        takes the rendering's place. Defocus: the same instants under a wider Gaussian (a forward difference)."""
        T, _, defocus = unpack(p)
        gain: np.ndarray = A_gain @ coef[:3]
        grad = gradient(rendering.image, gain)
        X = T.apply(board_pts)
        x_now = project_px(cam, X)
        out = np.zeros((len(r), _N_PARAMS))
        for i in range(6):
            q = p.copy()
            q[i] += _DIFF_STEP
            out[:, i] = image_motion(grad, X, x_now, unpack(q)[0].apply(board_pts))
        if pose_only:
            return out
        grad_moment = gradient(rendering.moment, gain)
        z = float(T.translation_m[2])
        for k in range(2):  # the blur moves the board origin by a camera-frame translation parallel to the image
            dX = np.zeros(3)
            dX[k] = _DIFF_STEP * z / float(cam.K[k, k])
            out[:, 6 + k] = image_motion(grad_moment, X, x_now, X + dX)
        R_turn = T.rotation @ rotation_from_rpy(0.0, 0.0, _ROT_UNIT_RAD * _DIFF_STEP)
        out[:, 9] = image_motion(grad_moment, X, x_now, board_pts @ R_turn.T + T.translation_m)
        h = _DIFF_STEP if p[8] + _DIFF_STEP <= upper[8] else -_DIFF_STEP
        out[:, 8] = (photometric(defocused(rendering.instants_mean, defocus + h, radius))[0] - r) / h
        return out

    h = board.half_m

    def marker_residuals(T: RigidTransform, r: np.ndarray, contrast: float) -> np.ndarray:
        """(M,) each marker's RMS residual over the fitted contrast, on the pixels of its square under ``T``."""
        uv = plane_uv(rays, T)[rows, cols]
        out = np.full(len(board.ids), np.inf)
        for j, (cu, cv) in enumerate(board.centers_m):
            on = (np.abs(uv[:, 0] - cu) <= h) & (np.abs(uv[:, 1] - cv) <= h)
            if on.sum() >= 20:
                out[j] = float(np.sqrt(np.mean(r[on] ** 2))) / contrast
        return out

    def contrast_of(coef: np.ndarray) -> float:
        """The fitted contrast (paper minus ink) over the region, kept off zero to divide by."""
        return max(abs(float(np.mean(A_gain @ coef[:3]))), 1e-6)

    def one_marker_off(res: np.ndarray, floor: float, times: float) -> bool:
        """Whether the worst marker's residual is above ``floor`` and ``times`` the other markers' median."""
        return bool(res.max() > floor and res.max() > times * float(np.median(np.sort(res)[:-1])))

    lower = np.full(_N_PARAMS, -np.inf)
    upper = np.full(_N_PARAMS, np.inf)
    lower[8], upper[8] = 0.0, max_defocus
    lower[9], upper[9] = -_MAX_SPIN_RAD / _ROT_UNIT_RAD, _MAX_SPIN_RAD / _ROT_UNIT_RAD
    # The blur may change by a third of its predicted length (and 3 px) either way.
    span = 0.33 * blur_len + 3.0
    lower[6:8], upper[6:8] = -span, span
    p = np.zeros(_N_PARAMS)
    p[8] = float(np.clip(defocus_pred_px, 0.0, max_defocus))
    p[9] = float(np.clip(spin_pred_rad / _ROT_UNIT_RAD, lower[9], upper[9]))
    r, coef, rendering = model(p)
    if screen:
        # One marker far worse than the rest at a pose the other markers were detected at: it is covered. No fit.
        res0 = marker_residuals(T_pred, r, contrast_of(coef))
        if one_marker_off(res0, st.covered_residual, 3.0):
            return ModelFit(None, blur0, float(p[8]), res0, float(np.sqrt(_sq(r) / len(r))), np.inf,
                            np.full((3, 3), np.inf), len(r), 1, True)
    cost = _sq(r)
    lam, evaluations = 1e-3, 1
    J = np.zeros((len(r), _N_PARAMS))
    for it in range(st.max_iterations):
        # The first iterations move the pose alone: from a start a few pixels or degrees off, a free blur and
        # defocus would smear the board over the misalignment instead of moving it.
        pose_only = it < st.pose_first_iterations
        J = jacobian(p, r, coef, rendering, pose_only)
        JtJ, g = J.T @ J, J.T @ r
        if pose_only:
            JtJ[6:, :] = 0.0
            JtJ[:, 6:] = 0.0
            JtJ[6:, 6:] = np.eye(_N_PARAMS - 6)
            g[6:] = 0.0
        improved, taken = False, 0.0
        for _ in range(6):
            step = np.linalg.solve(JtJ + lam * np.diag(np.diag(JtJ) + 1e-9), -g)
            q = np.clip(p + step, lower, upper)
            if not pose_only and float(np.max(np.abs(q - p))) < st.step_tol:
                break  # converged: a step this small is not worth a rendering (nor, refused, five more)
            rq, cq, fq = model(q)
            evaluations += 1
            if _sq(rq) < cost:
                # The step as taken: a parameter held at its bound (the defocus at 0) asks for more every time.
                taken = float(np.max(np.abs(q - p)))
                p, r, coef, rendering, cost, improved = q, rq, cq, fq, _sq(rq), True
                lam = max(lam / 3.0, 1e-7)
                break
            lam *= 4.0
        if (not improved or taken < st.step_tol) and not pose_only:
            break
        if it == st.pose_first_iterations and one_marker_off(
                marker_residuals(unpack(p)[0], r, contrast_of(coef)), st.give_up_residual, 2.0):
            break
    T, blur, defocus = unpack(p)
    gain = float(np.mean(A_gain @ coef[:3]))
    contrast = contrast_of(coef)
    n, k = len(r), _N_PARAMS
    s2 = cost / max(n - k, 1)
    JtJ = J[:, :6].T @ J[:, :6]
    if not JtJ.any():  # no iteration asked for (a start scored by its residual): no pose statistics
        cond, cov_m2 = np.inf, np.full((3, 3), np.inf)
    else:
        try:
            cond = float(np.linalg.cond(JtJ))
            cov_m2 = _T_UNIT_M ** 2 * s2 * np.linalg.inv(JtJ)[3:6, 3:6]
        except np.linalg.LinAlgError:
            cond, cov_m2 = np.inf, np.full((3, 3), np.inf)
    per_marker = marker_residuals(T, r, contrast)
    if gain <= 0:  # an inverted board is no fit
        per_marker[:] = np.inf
    all_in = _inside(markers_px(board, cam, T), W, H, 0.5 * float(np.hypot(*blur)) + 2.0 * defocus)
    return ModelFit(T, blur, defocus, per_marker, float(np.sqrt(cost / n)) / contrast, cond, cov_m2, n,
                    evaluations, all_in)


#: A fourth-order central difference: the two-point one (np.gradient's) reads the slope of edges as sharp as the
#: rendering's (a Gaussian of 0.57 px) 15-30 % low, and the fit's steps then over- and undershoot in turn.
_DERIVATIVE = np.array([1.0, -8.0, 0.0, 8.0, -1.0], np.float32) / 12.0
_SMOOTH = np.array([0.0, 0.0, 1.0, 0.0, 0.0], np.float32)


def image_gradient(image: np.ndarray) -> np.ndarray:
    """(h, w) float32 -> (h, w, 2) float32: its x and y derivatives (per px)."""
    gx = cv2.sepFilter2D(image, cv2.CV_32F, _DERIVATIVE, _SMOOTH, borderType=cv2.BORDER_REPLICATE)
    gy = cv2.sepFilter2D(image, cv2.CV_32F, _SMOOTH, _DERIVATIVE, borderType=cv2.BORDER_REPLICATE)
    return np.dstack([gx, gy])


def _sq(v: np.ndarray) -> float:
    """Sum of squares of a vector (einsum: OpenBLAS's threaded dot stalls for milliseconds on a busy machine)."""
    return float(np.einsum("i,i->", v, v))


def _inside(corners_px: np.ndarray, width: int, height: int, reach_px: float) -> bool:
    """Whether every (..., 2) px point lies ``reach_px`` or more inside the image."""
    c = corners_px.reshape(-1, 2)
    return bool(np.all(c[:, 0] >= reach_px) and np.all(c[:, 0] <= width - 1 - reach_px)
                and np.all(c[:, 1] >= reach_px) and np.all(c[:, 1] <= height - 1 - reach_px))

