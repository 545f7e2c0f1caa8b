"""``rig calibrate intrinsics``: a ChArUco video (or image folder) -> ROS camera_info YAML and a coverage plot.

The edge around :mod:`calibration.intrinsics`: decode the source once (with a progress bar), detect
the board in every frame, pick spread views, calibrate, then write the camera_info file (with its
provenance keys) and ``<out stem>_coverage.png`` beside it. Nothing is written unless the
calibration succeeded, and every file is written through a temporary name and a rename.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibration.boards import CharucoSpec, load_charuco
from calibration.budget import INTRINSIC_NAMES
from calibration.camera import save_camera_info
from calibration.intrinsics import (
    CalibrationConfig,
    CharucoView,
    CharucoViewDetector,
    IntrinsicsResult,
    NotEnoughViewsError,
    SelectionConfig,
    calibrate_views,
    diagnose_detection,
    intrinsics_covariance,
    select_views,
)
from nlos_core.errors import MediaError, UserError
from rig.figures import save_png
from rig.media.video import iter_frames, probe_video

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: Sample images kept for diagnosis when too few boards are found.
_N_SAMPLES = 8


class IntrinsicsError(UserError):
    """The source decoded but held too few usable ChArUco views; the message carries hints."""


@dataclass(frozen=True)
class IntrinsicsRun:
    """What :func:`calibrate_intrinsics` did.

    Attributes:
        result: the calibration (camera, errors, coverage, warnings).
        views: every view selected for calibration (used and rejected), frame order.
        frames_read: images decoded from the source.
        frames_with_board: images with at least ``min_corners`` ChArUco corners.
        image_size: ``(width, height)`` px.
        source: the video file or image folder.
        frame_names: image file names by frame number for an image folder, else empty.
        camera_info_path: the camera_info YAML written.
        plot_path: the coverage plot written, or None with ``plot=False``.
    """

    result: IntrinsicsResult
    views: tuple[CharucoView, ...]
    frames_read: int
    frames_with_board: int
    image_size: tuple[int, int]
    source: Path
    frame_names: tuple[str, ...]
    camera_info_path: Path
    plot_path: Path | None


def list_images(folder: Path) -> list[Path]:
    """The image files (png/jpg/jpeg/bmp/tif) directly in ``folder``, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _iter_source(source: Path) -> tuple[int | None, tuple[str, ...], Iterator[tuple[int, np.ndarray]]]:
    """-> (expected frame count or None, image names, iterator of (frame, (H, W) uint8 grey))."""
    if source.is_dir():
        files = list_images(source)
        if not files:
            raise MediaError(f"{source}: folder holds no images (expected {', '.join(IMAGE_SUFFIXES)} files)")

        def images() -> Iterator[tuple[int, np.ndarray]]:
            for i, path in enumerate(files):
                gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
                if gray is None:
                    raise MediaError(f"{path}: cannot be read as an image")
                yield i, gray

        return len(files), tuple(p.name for p in files), images()
    info = probe_video(source)

    def frames() -> Iterator[tuple[int, np.ndarray]]:
        for i, bgr in iter_frames(source):
            yield i, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)

    return info.frames, (), frames()


def detect_source(source: Path, spec: CharucoSpec, *, progress: bool = True
                  ) -> tuple[list[CharucoView], list[np.ndarray], tuple[int, int], tuple[str, ...]]:
    """Decode ``source`` once -> (a view per frame, a few (H, W) sample images, (width, height), image names).

    Raises MediaError for an unreadable, empty or truncated source, or images of different sizes.
    """
    source = Path(source)
    if not source.exists():
        raise MediaError(f"{source}: does not exist (expected a video file or a folder of images)")
    expected, names, frames = _iter_source(source)
    detector = CharucoViewDetector(spec)
    step = max(1, (expected or _N_SAMPLES) // _N_SAMPLES)
    views: list[CharucoView] = []
    samples: list[np.ndarray] = []
    size: tuple[int, int] | None = None
    with _progress(expected, f"detecting board in {source.name}", progress) as bar:
        for i, gray in frames:
            here = (gray.shape[1], gray.shape[0])
            if size is None:
                size = here
            elif here != size:
                what = source / names[i] if names else f"{source} frame {i}"
                raise MediaError(f"{what}: image is {here[0]}x{here[1]} px, the first was {size[0]}x{size[1]}; "
                                 f"all images must come from one camera mode")
            views.append(detector.detect(gray, frame=i))
            if i % step == 0 and len(samples) < _N_SAMPLES:
                samples.append(gray)
            bar.update(1)
    if size is None:
        raise MediaError(f"{source}: no frame could be decoded (damaged file or unsupported codec)")
    if not names and expected is not None and len(views) < expected - max(2, expected // 100):
        # AVI/MKV headers state the frame count; far fewer decoded frames means a cut-off file.
        raise MediaError(f"{source}: decoding stopped after {len(views)} of the {expected} frames the file "
                         f"announces (truncated or damaged file?)")
    return views, samples, size, names


def _progress(total: int | None, desc: str, enabled: bool) -> Any:
    """A tqdm bar (a context manager with ``update``), disabled unless ``enabled``."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", leave=False, disable=not enabled)


def calibrate_intrinsics(source: Path, board_path: Path, out_path: Path, *, camera_name: str = "ceiling",
                         max_views: int = 40, progress: bool = True, plot: bool = True,
                         selection: SelectionConfig | None = None,
                         config: CalibrationConfig | None = None) -> IntrinsicsRun:
    """Calibrate a camera from a ChArUco video or image folder and write ``out_path`` (camera_info YAML).

    Extra keys written: ``reprojection_error_px``, ``frames_used`` and ``views_used`` (how many views went
    into the calibration), ``view_frames`` (their frame numbers),
    ``views_rejected`` (frame numbers), ``view_errors_px``, ``coverage``, ``source``, ``board``,
    ``calibrated_at`` (ISO time, UTC) and ``warnings``; for an image folder also ``images_used``.
    With ``plot`` also ``<out stem>_coverage.png`` beside it.

    Raises FormatError for a bad board file, MediaError for an unreadable source, IntrinsicsError
    (with hints) when too few boards are found.
    """
    source, board_path, out_path = Path(source), Path(board_path), Path(out_path)
    spec = load_charuco(board_path)
    sel_cfg = replace(selection or SelectionConfig(), max_views=max_views)
    cal_cfg = config or CalibrationConfig()
    views, samples, size, names = detect_source(source, spec, progress=progress)
    with_board = sum(1 for v in views if len(v) >= sel_cfg.min_corners)
    chosen = select_views(views, spec, size, sel_cfg)
    log.info("%d frames, %d with a board, %d views selected", len(views), with_board, len(chosen))
    try:
        if len(chosen) < cal_cfg.min_views:
            raise NotEnoughViewsError(f"only {len(chosen)} usable view(s)")
        result = calibrate_views(chosen, spec, size, cal_cfg, name=camera_name)
    except NotEnoughViewsError:
        hints = diagnose_detection(views, samples, spec, sel_cfg.min_corners)
        lines = [f"{source}: too few usable ChArUco views to calibrate: a board with >= {sel_cfg.min_corners} "
                 f"corners was found in {with_board} of {len(views)} frames, {len(chosen)} distinct views "
                 f"(need >= {cal_cfg.min_views}); board file {board_path} says {spec.squares_x} x "
                 f"{spec.squares_y} squares of {spec.dictionary}"]
        lines += [f"  hint: {h}" for h in hints]
        raise IntrinsicsError("\n".join(lines)) from None

    extra: dict[str, object] = {
        "reprojection_error_px": round(result.rms_px, 4),
        "frames_used": len(result.frames_used),
        "views_used": len(result.frames_used),
        "view_frames": [int(f) for f in result.frames_used],
        "views_rejected": [int(r.frame) for r in result.rejected],
        "view_errors_px": [round(float(e), 4) for e in result.view_err_px],
        "coverage": round(result.coverage, 4),
        "source": source.name,
        "board": board_path.name,
        "calibrated_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "warnings": list(result.warnings),
    }
    if names:
        extra["images_used"] = [names[int(f)] for f in result.frames_used]
    extra["intrinsics_covariance"] = _covariance_entry(result, chosen, spec)
    camera = replace(result.camera, extra=extra)
    result = replace(result, camera=camera)
    plot_path = out_path.with_name(f"{out_path.stem}_coverage.png") if plot else None
    if plot_path is not None:
        write_coverage_plot(plot_path, result, chosen, size, title=f"{source.name}: {camera_name}")
    save_camera_info(out_path, camera)
    log.info("wrote %s (RMS %.3f px)", out_path, result.rms_px)
    return IntrinsicsRun(result, tuple(chosen), len(views), with_board, size, source, names, out_path, plot_path)


def _covariance_entry(result: IntrinsicsResult, chosen: Sequence[CharucoView], spec: CharucoSpec
                      ) -> dict[str, object]:
    """camera_info's ``intrinsics_covariance``: the full covariance of the 9 parameters over the views used
    (a parameter OpenCV held, e.g. k3 at 0, has none)."""
    used = {int(f) for f in result.frames_used}
    views = [v for v in chosen if v.frame in used]
    cov = intrinsics_covariance(views, spec, result.camera, free=np.asarray(result.std_intrinsics) > 0)
    return {"names": list(INTRINSIC_NAMES), "matrix": [[float(f"{x:.6g}") for x in row] for row in cov],
            "notes": "covariance of fx fy cx cy (px) and k1 k2 p1 p2 k3 from the ChArUco bundle (views' poses free)"}


def write_coverage_plot(path: Path, result: IntrinsicsResult, views: tuple[CharucoView, ...] | list[CharucoView],
                        image_size: tuple[int, int], *, title: str = "") -> None:
    """Write a PNG: every selected view's corners over the image (rejected views grey), and per-view errors."""
    import matplotlib
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    width, height = image_size
    used = {int(f): k for k, f in enumerate(result.frames_used)}
    rejected = {r.frame: r for r in result.rejected}
    fig = Figure(figsize=(12, 5), dpi=100, layout="constrained")
    ax_img, ax_err = fig.subplots(1, 2, width_ratios=[1.3, 1])
    cmap = matplotlib.colormaps["turbo"]
    ax_img.add_patch(Rectangle((0, 0), width, height, fill=False, color="black"))
    for v in views:
        if v.frame in used:
            colour = cmap(used[v.frame] / max(1, len(used) - 1))
            ax_img.scatter(v.corners_px[:, 0], v.corners_px[:, 1], s=8, color=colour)
        elif v.frame in rejected:
            ax_img.scatter(v.corners_px[:, 0], v.corners_px[:, 1], s=14, color="0.6", marker="x")
    ax_img.set_xlim(-0.02 * width, 1.02 * width)
    ax_img.set_ylim(1.02 * height, -0.02 * height)  # image y down
    ax_img.set_aspect("equal")
    ax_img.set_title(f"corners of {len(used)} views (grey x: rejected), coverage {result.coverage:.0%}")
    ax_img.set_xlabel("x (px)")
    ax_img.set_ylabel("y (px)")

    frames = [int(f) for f in result.frames_used] + [r.frame for r in result.rejected]
    errs = [float(e) for e in result.view_err_px] + [r.err_px for r in result.rejected]
    colours = [cmap(k / max(1, len(used) - 1)) for k in range(len(used))] + ["0.6"] * len(result.rejected)
    order = np.argsort(frames, kind="stable")
    ax_err.bar(range(len(frames)), [errs[i] for i in order], color=[colours[i] for i in order])
    ax_err.set_xticks(range(len(frames)), [str(frames[i]) for i in order], rotation=90, fontsize=7)
    ax_err.axhline(result.rms_px, color="black", linestyle="--", linewidth=1, label=f"RMS {result.rms_px:.3f} px")
    ax_err.set_xlabel("frame")
    ax_err.set_ylabel("RMS reprojection error (px)")
    ax_err.legend(loc="upper right")
    ax_err.set_title("per-view error")
    if title:
        fig.suptitle(title)
    save_png(fig, Path(path), dpi=100)


def format_report(run: IntrinsicsRun) -> str:
    """The short quality report: camera, per-view error table, coverage, rejections and warnings."""
    r = run.result
    cam = r.camera
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    s = r.std_intrinsics
    lines = [
        f"source: {run.source} ({run.frames_read} frames, {run.image_size[0]}x{run.image_size[1]} px; "
        f"board found in {run.frames_with_board}, {len(run.views)} views selected)",
        f"fx {fx:.2f} ± {s[0]:.2f}   fy {fy:.2f} ± {s[1]:.2f}   cx {cx:.2f} ± {s[2]:.2f}   "
        f"cy {cy:.2f} ± {s[3]:.2f} px",
        "dist (k1 k2 p1 p2 k3): " + " ".join(f"{d:+.5f}" for d in cam.dist),
        f"RMS reprojection error {r.rms_px:.3f} px over {len(r.frames_used)} views; coverage {r.coverage:.0%}",
        "",
        "  frame  corners  err_px",
    ]
    by_frame = {v.frame: v for v in run.views}
    rows = [(int(f), float(e), "") for f, e in zip(r.frames_used, r.view_err_px, strict=True)]
    rows += [(x.frame, x.err_px, "rejected") for x in r.rejected]
    for frame, err, note in sorted(rows):
        name = f"  {run.frame_names[frame]}" if run.frame_names else ""
        n = len(by_frame[frame]) if frame in by_frame else 0
        lines.append(f"  {frame:5d}  {n:7d}  {err:6.3f}  {note}{name}".rstrip())
    for x in r.rejected:
        lines.append(f"rejected frame {x.frame}: {x.reason}")
    lines.append("")
    lines += [f"WARNING: {w}" for w in r.warnings]
    lines.append(f"wrote {run.camera_info_path}" + (f" and {run.plot_path}" if run.plot_path else ""))
    return "\n".join(lines)


__all__ = ["IMAGE_SUFFIXES", "IntrinsicsError", "IntrinsicsRun", "calibrate_intrinsics", "detect_source",
           "format_report", "list_images", "write_coverage_plot"]
