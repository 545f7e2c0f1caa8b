"""Which backend opens a manifest's camera ``source``: a device, a stream URL or a video file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from rig.capture.camera import Camera, CameraError
from rig.capture.file_camera import FileCamera
from rig.capture.opencv_camera import OpenCVCamera
from rig.session.manifest import CameraSpec

SourceKind = Literal["device", "stream", "file"]


def source_kind(source: int | str) -> SourceKind:
    """-> how a manifest ``source`` is opened: a device index/path, a stream URL or a video file."""
    if isinstance(source, int) or source.isdigit() or source.startswith("/dev/"):
        return "device"
    if "://" in source and not source.startswith("file://"):
        return "stream"
    return "file"


def open_camera(spec: CameraSpec, *, name: str, folder: Path = Path("."),
                replay: Literal["realtime", "fast"] = "realtime", timestamps: Path | None = None,
                buffer_frames: int | None = None) -> Camera:
    """-> an unopened Camera for ``spec.source``: call ``open()`` (or use ``with``) before ``read``.

    ``source`` is a device index (``0`` or ``"0"``), a device path (``/dev/video0``), a stream URL
    (``rtsp://...``, ``http://...``) or a video file (relative to ``folder``; any format
    :func:`rig.media.video.open_video` reads, ``.rawv`` included). For files, ``replay`` paces frames at the
    file's frame rate on the monotonic clock (``"realtime"``) or delivers them as fast as they are read
    (``"fast"``); ``timestamps`` (a timestamps CSV of the file; a path as it is, not relative to ``folder``)
    makes the replay carry its ``sensor_frame`` numbers, so dropped frames show; ``buffer_frames`` (realtime
    only) makes the replay drop frames, as a device with that many buffers does, when the reader falls more
    than that many frames behind (None: it never drops). ``replay``, ``timestamps`` and ``buffer_frames``
    apply only to files.
    """
    kind = source_kind(spec.source)
    if kind == "file":
        src = Path(str(spec.source).removeprefix("file://"))
        path = src if src.is_absolute() else Path(folder) / src
        # ``timestamps`` is a path as the caller found it (rig.record.recorder.source_timestamps gives one already
        # under ``folder``), not a manifest path: joining it to ``folder`` again broke a relative session path.
        return FileCamera(path, name=name, fps=spec.fps, resolution=spec.resolution, replay=replay,
                          timestamps=timestamps, buffer_frames=buffer_frames)
    if timestamps is not None:
        raise CameraError(f"camera {name}: a timestamps CSV replays only with a video file source, "
                          f"not {spec.source!r}")
    source: int | str = spec.source
    if isinstance(source, str) and source.isdigit():
        source = int(source)
    return OpenCVCamera(source, name=name, fps=spec.fps, resolution=spec.resolution, stream=(kind == "stream"))
