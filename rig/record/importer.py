"""``rig import``: bring videos recorded elsewhere (a camera's own card) into a session's take layout.

Each video is checked before anything is copied: it decodes to its end; its frames are evenly
spaced in time where the container stores per-frame times (ffprobe where installed, else OpenCV's
``CAP_PROP_POS_MSEC`` frame by frame); the number of frames matches its duration (a file cut short, or
one whose header promises more than it holds, is refused); its size and rate match the manifest's
camera. The take then gets ``raw/<take>/{wall,ceiling}<ext>``, the optional timestamps CSVs, a
``take.json`` (state ``complete``, ``imported: true``, with what was checked) and its session.yaml entry.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from nlos_core.atomic import atomic_path, fsync_folder
from nlos_core.errors import MediaError, UserError
from rig.media.timestamps import load_timestamps
from rig.media.video import open_video
from rig.session.edit import append_take, take_entry
from rig.session.manifest import CameraSpec, Session, load_session
from rig.session.take import TAKE_MANIFEST, new_manifest, refuse_existing, take_folder, utc_now, write_manifest

log = logging.getLogger(__name__)

Mode = Literal["copy", "move", "link"]

INTERVAL_TOLERANCE = 0.25
"""Largest deviation of one frame interval from the nominal period, as a fraction of the period."""

_CODEC_OF_FOURCC = {"FFV1": "FFV1", "MJPG": "MJPG", "RAWV": "RAW", "MP4V": "mp4v", "FMP4": "mp4v"}

FPS_TOLERANCE = 0.01
"""Largest relative difference between a file's frame rate and the manifest's (as ``rig check``)."""


@dataclass(frozen=True)
class VideoCheck:
    """What :func:`check_video` found in one file."""

    path: str
    frames: int
    header_frames: int
    fps: float
    width: int
    height: int
    fourcc: str
    duration_s: float | None
    timing: str
    interval_min_ms: float | None
    interval_max_ms: float | None


def _frame_times_ffprobe(path: Path) -> np.ndarray | None:
    """-> (N,) float s: each frame's presentation time from ffprobe, or None where ffprobe is not installed."""
    exe = shutil.which("ffprobe")
    if exe is None:
        return None
    cmd = [exe, "-v", "error", "-select_streams", "v:0", "-show_entries", "frame=pts_time,best_effort_timestamp_time",
           "-of", "json", str(path)]
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=True).stdout
        frames = json.loads(out).get("frames", [])
    except (OSError, subprocess.SubprocessError, json.JSONDecodeError) as exc:
        log.warning("ffprobe failed on %s (%s): using OpenCV's frame times", path, exc)
        return None
    times = [f.get("pts_time", f.get("best_effort_timestamp_time")) for f in frames]
    if any(t is None for t in times):
        return None
    return np.array([float(t) for t in times])


def _decode_all(path: Path) -> tuple[int, np.ndarray, tuple[int, int]]:
    """-> (frames decoded, (N,) float s frame times from CAP_PROP_POS_MSEC, (width, height) of the frames)."""
    import cv2

    cap = open_video(path)
    times: list[float] = []
    size = (0, 0)
    try:
        while True:
            ok, frame = cap.read()
            if not ok or frame is None:
                break
            if not times:
                size = (frame.shape[1], frame.shape[0])
            times.append(cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0)
    finally:
        cap.release()
    return len(times), np.array(times), size


def check_video(path: Path) -> VideoCheck:
    """Decode ``path`` to its end and check its timing; MediaError saying what is wrong with it."""
    import cv2

    path = Path(path)
    cap = open_video(path)
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        header = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        code = int(cap.get(cv2.CAP_PROP_FOURCC))
    finally:
        cap.release()
    fourcc = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00")
    if not fps > 0:
        raise MediaError(f"{path}: the file does not say its frame rate: it cannot be imported as a camera stream")
    frames, cv_times, (width, height) = _decode_all(path)
    if frames == 0:
        raise MediaError(f"{path}: no frame decodes (a damaged file, or an unknown codec)")
    probed = _frame_times_ffprobe(path)
    times, source = (probed, "ffprobe") if probed is not None and len(probed) == frames else (cv_times, "OpenCV")
    period = 1.0 / fps
    intervals = np.diff(times)
    timing = "no per-frame times"
    imin = imax = None
    if len(intervals) and np.ptp(times) > 0:
        imin, imax = float(intervals.min() * 1000), float(intervals.max() * 1000)
        bad = np.flatnonzero(np.abs(intervals - period) > INTERVAL_TOLERANCE * period)
        if len(bad):
            k = int(bad[0])
            raise MediaError(
                f"{path}: variable frame rate ({source} frame times): {len(bad)} of {len(intervals)} intervals "
                f"differ from the {period * 1000:.1f} ms period of {fps:g} fps by more than "
                f"{INTERVAL_TOLERANCE:.0%}, the first between frames {k} and {k + 1} "
                f"({intervals[k] * 1000:.1f} ms); intervals range {imin:.1f}..{imax:.1f} ms. Re-record at a fixed "
                f"rate (or convert to constant frame rate) before importing")
        span_frames = (times[-1] - times[0]) / period + 1
        if abs(span_frames - frames) > 1:
            raise MediaError(f"{path}: {frames} frames over {times[-1] - times[0]:.2f} s of frame times: expected "
                             f"{span_frames:.0f} at {fps:g} fps")
        timing = f"constant ({source}: intervals {imin:.1f}..{imax:.1f} ms)"
    if header > 0 and abs(header - frames) > 1:
        raise MediaError(f"{path}: decodes to {frames} frames, but its header announces {header} "
                         f"({header / fps:.2f} s at {fps:g} fps): the file is truncated or damaged")
    duration = float(times[-1] - times[0] + period) if len(times) else None
    return VideoCheck(str(path), frames, header, fps, width, height, fourcc, duration, timing, imin, imax)


def _check_against(sess: Session, cam: str, check: VideoCheck) -> list[str]:
    """Errors (raised) and warnings (returned) comparing a checked file with ``cameras.<cam>``."""
    spec: CameraSpec = getattr(sess.cameras, cam)
    key = f"cameras.{cam}"
    W, H = spec.resolution
    if (check.width, check.height) != (W, H):
        raise UserError(f"{check.path}: frames are {check.width}x{check.height}, expected {key}.resolution {W}x{H} "
                       f"of {sess.manifest}")
    if abs(check.fps - spec.fps) > FPS_TOLERANCE * spec.fps:
        raise UserError(f"{check.path}: plays at {check.fps:g} fps, expected {key}.fps {spec.fps:g} of {sess.manifest}")
    warnings = []
    if cam == "wall" and check.fourcc.upper() not in ("FFV1", "RAWV"):
        warnings.append(f"{check.path}: the wall video is {check.fourcc} (lossy?): the faint wall signal may be lost")
    return warnings


def _bring(src: Path, dst: Path, mode: Mode) -> None:
    """Put ``src`` at ``dst`` by a hard link, a move (a rename, else copy and remove) or a copy.

    A copy goes through a partial name, so ``dst`` never exists half-copied.
    """
    dst.parent.mkdir(parents=True, exist_ok=True)
    if mode == "link":
        try:
            os.link(src, dst)
        except OSError as exc:
            raise UserError(f"--link: cannot hard-link {src} into {dst.parent} ({exc.strerror}); use --copy") from exc
        return
    if mode == "move":
        try:
            os.replace(src, dst)
            fsync_folder(dst.parent)
            return
        except OSError:
            pass  # another disk: copy, then remove the source
    with atomic_path(dst) as partial:
        shutil.copy2(src, partial)
    if mode == "move":
        src.unlink()


def import_take(session: Path, take: str, wall: Path, ceiling: Path | None = None, *,
                wall_timestamps: Path | None = None, ceiling_timestamps: Path | None = None, mode: Mode = "copy",
                overwrite: bool = False, subject: str | None = None, outfit: str | None = None,
                notes: str = "") -> dict[str, Any]:
    """Check and import the files of one take (see the module docstring); -> the take.json contents.

    Without ``ceiling`` the take must exist already (registered): its ceiling stream is kept and the
    wall stream is replaced by ``wall``.
    """
    sess = load_session(Path(session))
    folder = take_folder(sess.folder, take)
    names = [t.name for t in sess.takes]
    existing = sess.take(take) if take in names else None
    if ceiling is None and existing is None:
        raise UserError(f"--ceiling FILE is needed: take {take!r} is not in {sess.manifest} (without --ceiling the "
                       f"wall video replaces the wall stream of an existing take)")
    if ceiling is not None:
        refuse_existing(sess.folder, take, existing is not None, overwrite)
    inputs: dict[str, tuple[Path, Path | None]] = {"wall": (Path(wall), wall_timestamps)}
    if ceiling is not None:
        inputs["ceiling"] = (Path(ceiling), ceiling_timestamps)
    checks: dict[str, VideoCheck] = {}
    warnings: list[str] = []
    for cam, (src, ts) in inputs.items():
        if not src.is_file():
            raise UserError(f"--{cam} {src}: no such file")
        checks[cam] = check_video(src)
        warnings.extend(_check_against(sess, cam, checks[cam]))
        if ts is not None:
            rows = len(load_timestamps(ts))
            if rows != checks[cam].frames:
                raise UserError(f"--{cam}-timestamps {ts}: holds {rows} rows, but {src} holds {checks[cam].frames} "
                               f"frames (one row per frame expected)")
    for w in warnings:
        log.warning("%s", w)
    if ceiling is not None and overwrite and folder.exists():
        shutil.rmtree(folder)
    rel = Path("raw") / take
    entry_paths: dict[str, Path | None] = {}
    streams: dict[str, Any] = {}
    for cam, (src, ts) in inputs.items():
        name = f"{cam}{src.suffix.lower()}" if ceiling is not None else f"{cam}_imported{src.suffix.lower()}"
        if (folder / name).exists():
            raise UserError(f"{folder / name} exists already: not overwriting it")
        _bring(src, folder / name, mode)
        ts_name = None
        if ts is not None:
            ts_name = f"{cam}_timestamps.csv" if ceiling is not None else f"{cam}_imported_timestamps.csv"
            _bring(ts, folder / ts_name, "copy")  # copied under a partial name, like the video
        entry_paths[cam] = rel / name
        entry_paths[f"{cam}_timestamps"] = None if ts_name is None else rel / ts_name
        streams[cam] = {"video": name, "timestamps": ts_name, "source": str(src.resolve()) if mode != "move"
                        else str(src), "mode": mode, "fourcc": checks[cam].fourcc, "frames": checks[cam].frames,
                        "fps": checks[cam].fps, "codec": _CODEC_OF_FOURCC.get(checks[cam].fourcc.upper(), "other"),
                        "resolution": [checks[cam].width, checks[cam].height],
                        "finalized": True, "check": asdict(checks[cam])}
    if existing is not None and ceiling is None:
        entry_paths["ceiling"] = existing.ceiling
        entry_paths["ceiling_timestamps"] = existing.ceiling_timestamps
        streams["ceiling"] = {"video": existing.ceiling.name, "kept_from": "existing take"}
    ceiling_path = entry_paths["ceiling"]
    assert ceiling_path is not None and entry_paths["wall"] is not None
    entry = take_entry(take, entry_paths["wall"], ceiling_path, wall_timestamps=entry_paths.get("wall_timestamps"),
                       ceiling_timestamps=entry_paths.get("ceiling_timestamps"),
                       subject=subject if subject is not None else (existing.subject if existing else None),
                       outfit=outfit if outfit is not None else (existing.outfit if existing else None),
                       notes=notes or (existing.notes if existing else ""))
    manifest = _load_or_new(folder, take, sess)
    manifest.update(state="complete", imported=True, finished_utc=utc_now(), warnings=warnings,
                    stop_reason="imported")
    manifest.setdefault("streams", {}).update(streams)
    write_manifest(folder, manifest)
    append_take(sess.folder, entry, replace=existing is not None)
    manifest["registered"] = True
    write_manifest(folder, manifest)
    return manifest


def _load_or_new(folder: Path, take: str, sess: Session) -> dict[str, Any]:
    from rig.session.take import read_manifest

    folder.mkdir(parents=True, exist_ok=True)
    if (folder / TAKE_MANIFEST).is_file():
        return read_manifest(folder)
    m = new_manifest(take, sess.folder)
    m.pop("pid", None)
    return m


def format_import(manifest: dict[str, Any]) -> str:
    """-> a few lines: each imported stream's frames, rate, timing check and where it went."""
    lines = [f"Imported take {manifest['take']!r} into {Path(manifest['session']) / 'raw' / manifest['take']}"]
    for cam, s in manifest.get("streams", {}).items():
        if "check" not in s:
            lines.append(f"  {cam:<8} kept {s.get('video')} ({s.get('kept_from', '')})")
            continue
        c = s["check"]
        lines.append(f"  {cam:<8} {c['frames']} frames, {c['width']}x{c['height']} {c['fourcc']} at {c['fps']:g} fps, "
                     f"timing {c['timing']} -> {s['video']} ({s['mode']})")
    lines.extend(f"  warning: {w}" for w in manifest.get("warnings", []))
    lines.append("  registered in session.yaml")
    return "\n".join(lines)


__all__ = ["VideoCheck", "check_video", "format_import", "import_take"]
