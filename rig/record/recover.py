"""``rig record SESSION --recover TAKE``: make an interrupted or failed take whole and register it.

Per stream: count the frames on disk, keep ``n = min(frames, timestamp rows)`` (for a video the
recorder never closed, the last decodable frame is dropped too: the kill may have cut it), cut both
files to ``n``: a ``.rawv`` file is truncated (exact), an MJPG AVI is remuxed packet for packet (bit
exact, and it gains the index a killed writer never wrote), an FFV1 Matroska is decoded and
re-encoded (lossless, so exact); the timestamps CSV is rewritten with its first ``n`` rows. Then the
take manifest says ``complete`` (``recovered: true``) and the take goes into session.yaml.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import cv2

from nlos_core.atomic import atomic_path, atomic_write
from nlos_core.errors import ConfigError, MediaError, UserError
from rig.media.rawvideo import HEADER_BYTES, RawVideoReader
from rig.media.timestamps import FrameTimestamps, load_timestamps, save_timestamps
from rig.media.video import VideoWriter, iter_frames, probe_video
from rig.record.status import format_summary
from rig.session.edit import append_take, take_entry
from rig.session.manifest import load_session
from rig.session.take import SUMMARY_NAME, effective_state, read_manifest, take_folder, utc_now, write_manifest

log = logging.getLogger(__name__)


def count_frames(path: Path, codec: str) -> int:
    """-> frames of ``path`` that read back (RAW: complete frames in the file; others: decoded to the end)."""
    if codec == "RAW":
        with RawVideoReader(path) as reader:
            return reader.frames
    try:
        return probe_video(path, count_frames=True).frames
    except MediaError:
        return 0


def trim_video(path: Path, codec: str, frames: int) -> None:
    """Cut ``path`` to its first ``frames`` frames, as a finalized file (see the module docstring)."""
    if codec == "RAW":
        with RawVideoReader(path) as reader:
            frame_bytes = reader.frame_bytes
        os.truncate(path, HEADER_BYTES + frames * frame_bytes)
        return
    if codec == "MJPG":
        _remux_prefix(path, frames)
        return
    info = probe_video(path, count_frames=True)
    with VideoWriter(path, codec, info.fps, (info.width, info.height)) as writer:
        for _, image in iter_frames(path, 0, frames):
            writer.write(image)
    if writer.frames != frames:
        raise MediaError(f"{path}: re-encoded {writer.frames} frames, expected {frames}")


def _remux_prefix(path: Path, frames: int) -> None:
    """Copy the first ``frames`` compressed packets of an AVI into a new, indexed AVI (no re-encoding)."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_FORMAT, -1])
    if not cap.isOpened():
        raise MediaError(f"{path}: cannot be opened to repair it")
    fps = cap.get(cv2.CAP_PROP_FPS)
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    try:
        with atomic_path(path) as partial:
            n = _copy_packets(cap, partial, fps, size, frames)
            if n != frames or count_frames(partial, "MJPG") != frames:
                raise MediaError(f"{path}: repairing kept {n} packets, expected {frames}")
    finally:
        cap.release()


def _copy_packets(cap: cv2.VideoCapture, out_path: Path, fps: float, size: tuple[int, int], frames: int) -> int:
    """Write up to ``frames`` next packets of ``cap`` into a new MJPG AVI at ``out_path`` -> packets written."""
    out = cv2.VideoWriter(str(out_path), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*"MJPG"), fps, size,
                          [cv2.VIDEOWRITER_PROP_RAW_VIDEO, 1])
    if not out.isOpened():
        raise MediaError(f"{out_path}: OpenCV cannot write a repaired MJPG copy")
    n = 0
    try:
        while n < frames:
            ok, packet = cap.read()
            if not ok:
                break
            out.write(packet)
            n += 1
    finally:
        out.release()
    return n


def _trim_timestamps(path: Path, ts: FrameTimestamps, n: int) -> None:
    dev = None if ts.t_device_ns is None else ts.t_device_ns[:n]
    save_timestamps(path, FrameTimestamps(ts.frame[:n], ts.sensor_frame[:n], ts.t_host_before_ns[:n],
                                          ts.t_host_after_ns[:n], dev))


def recover_stream(folder: Path, cam: str, stream: dict[str, Any], *, finalized: bool) -> int:
    """Make one stream's video and timestamps agree; -> the frames kept."""
    video = folder / stream["video"]
    ts_path = folder / stream["timestamps"]
    codec = stream["codec"]
    if not video.is_file():
        raise UserError(f"{video}: the {cam} video is missing: nothing to recover for this camera")
    on_disk = count_frames(video, codec)
    frames = on_disk - 1 if codec != "RAW" and not finalized and on_disk > 0 else on_disk
    # (the last frame a killed encoder left may be cut short)
    try:
        ts = load_timestamps(ts_path)
        rows = len(ts)
    except ConfigError as exc:
        raise UserError(f"{ts_path}: {exc.problem}: the {cam} stream recorded no usable frames") from None
    n = min(frames, rows)
    if n == 0:
        raise UserError(f"{video}: no complete frame on disk: nothing to recover for camera {cam}")
    if n != on_disk or (codec != "RAW" and not finalized):
        trim_video(video, codec, n)
    if rows != n:
        _trim_timestamps(ts_path, ts, n)
    log.info("%s: kept %d frames (%d on disk, %d timestamp rows)", cam, n, frames, rows)
    return n


def recover_take(session: Path, take: str) -> dict[str, Any]:
    """Recover take ``take`` of ``session`` (see the module docstring); -> its updated take.json contents."""
    sess = load_session(Path(session))
    folder = take_folder(sess.folder, take)
    m = read_manifest(folder)
    state = effective_state(m)
    if state == "recording":
        raise UserError(f"{folder}: take {take!r} is being recorded right now by process {m.get('pid')}")
    registered = take in [t.name for t in sess.takes]
    if state == "complete" and registered:
        raise UserError(f"take {take!r} is complete and registered already: nothing to recover")
    if not m.get("streams"):
        raise UserError(f"{folder / 'take.json'}: lists no streams: the recorder stopped before writing any frame")
    kept = {}
    for cam, stream in m["streams"].items():
        kept[cam] = recover_stream(folder, cam, stream, finalized=bool(stream.get("finalized")))
    for cam, n in kept.items():
        video = folder / m["streams"][cam]["video"]
        m["streams"][cam].update(frames=n, bytes=video.stat().st_size, finalized=True)
    previous = state
    m.update(state="complete", recovered=True, recovered_from=previous, recovered_utc=utc_now(),
             stop_reason=m.get("stop_reason") or f"{previous}: recovered from what was on disk")
    write_manifest(folder, m)
    if not registered:
        rel = Path("raw") / take
        s = m["streams"]
        entry = take_entry(take, rel / s["wall"]["video"], rel / s["ceiling"]["video"],
                           wall_timestamps=rel / s["wall"]["timestamps"],
                           ceiling_timestamps=rel / s["ceiling"]["timestamps"],
                           notes=f"recovered after the recording was {previous}")
        append_take(sess.folder, entry)
    m["registered"] = True
    write_manifest(folder, m)
    atomic_write(folder / SUMMARY_NAME, format_summary(m) + "\n")
    return m


__all__ = ["count_frames", "recover_stream", "recover_take", "trim_video"]
