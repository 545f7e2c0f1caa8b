"""Frames for live tracking, preprocessed exactly as packaging writes clips (so the model sees what it trained on).

Per wall frame: :func:`rig.package.take.wall_transform` (the session's ``cameras.wall.crop``, a square or a
quadrilateral; without a crop the centred square), area-averaged to ``size_px`` square, BGR -> RGB, then rounded
to uint8 and put channels first as packaging does for ``video_128.npy`` -> ``(3, S, S)`` uint8 RGB.

Sources: a video file (:func:`video_frames`) or a camera of a session through the capture drivers
(:func:`camera_frames`, ``rig.capture.open_camera``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nlos_core.errors import ConfigError
from rig.session.manifest import CameraSpec, Session

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LiveFrame:
    """One preprocessed frame: ``frame`` its number in the source (sensor frame for cameras), ``t_s`` its
    time from the source's frame 0 (frame / fps), ``image`` (3, S, S) uint8 RGB."""

    frame: int
    t_s: float
    image: np.ndarray


def clip_preprocessor(spec: CameraSpec | None, size_px: int, frame_size: tuple[int, int]
                      ) -> Callable[[np.ndarray], np.ndarray]:
    """Wall camera spec (None: no crop, the centred square), output size, (width, height) of the source frames
    -> function ``(H, W, 3) BGR uint8 -> (3, S, S) uint8 RGB`` (packaging's transform and rounding)."""
    from rig.package.frames import quantize_frames, wall_transform

    if spec is None:
        spec = CameraSpec(source="", fps=1.0, resolution=frame_size)
    transform = wall_transform(spec, size_px, frame_size)

    def run(frame_bgr: np.ndarray) -> np.ndarray:
        if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or (frame_bgr.shape[1], frame_bgr.shape[0]) != frame_size:
            raise ValueError(f"expected a ({frame_size[1]}, {frame_size[0]}, 3) BGR frame, got {frame_bgr.shape}")
        return np.ascontiguousarray(quantize_frames(transform(frame_bgr)).transpose(2, 0, 1))

    return run


def video_frames(path: Path, *, spec: CameraSpec | None = None, size_px: int = 128) -> Iterator[LiveFrame]:
    """Every frame of a video file, preprocessed (decoded ahead on a thread); MediaError for an unreadable file."""
    from rig.media.video import decoded_frames, probe_video

    info = probe_video(Path(path))
    fps = info.fps if info.fps > 0 else 25.0
    prep = clip_preprocessor(spec, size_px, (info.width, info.height))
    frames = decoded_frames(Path(path), buffer=16)
    try:
        for i, bgr in enumerate(frames):
            yield LiveFrame(i, i / fps, prep(bgr))
    finally:
        frames.close()


def camera_frames(session: Session, camera: str = "wall", *, size_px: int = 128, timeout_s: float | None = None,
                  replay: str = "realtime") -> Iterator[LiveFrame]:
    """Frames of a session's camera (device, stream or file source) as they are grabbed, preprocessed with the
    session's wall crop. The camera's settings are applied and what it did not accept is logged. Ends when the
    source ends (file replay); ``rig.capture.CameraStalled`` when no frame comes within ``timeout_s``."""
    from rig.capture import check_settings, open_camera

    if camera not in ("wall", "ceiling"):
        raise ConfigError(session.manifest, "cameras", f"no camera {camera!r} (expected wall or ceiling)")
    spec: CameraSpec = getattr(session.cameras, camera)
    cam = open_camera(spec, name=camera, folder=session.folder, replay=replay)  # type: ignore[arg-type]
    with cam:
        for warning in check_settings(cam.apply(spec), spec, name=camera):
            log.warning("%s", warning)
        fps = cam.fps if cam.fps > 0 else spec.fps
        prep: Callable[[np.ndarray], np.ndarray] | None = None
        first: int | None = None
        last = -1
        dropped = 0
        while True:
            got = cam.read(timeout_s)
            if got is None:
                break
            if prep is None:
                h, w = got.image.shape[:2]
                prep = clip_preprocessor(spec, size_px, (w, h))
                first = got.sensor_frame
            assert first is not None
            frame = got.sensor_frame - first
            if last >= 0 and frame > last + 1:
                dropped += frame - last - 1
                log.warning("camera %s: %d frame(s) dropped before frame %d (%d in all): the difference frame "
                            "spans the gap", camera, frame - last - 1, frame, dropped)
            last = frame
            yield LiveFrame(frame, frame / fps, prep(got.image))
