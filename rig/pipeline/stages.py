"""The cached stages of a take, each with its provenance.

Per take, each video is decoded once:

- **ceiling** pass: the head board tracked in every frame (track CSV, HDF5 detail, plot) and, from the same
  decoded frames, the ceiling's pulse-light reductions;
- **wall** pass: the wall's pulse-light reductions and every wall frame reduced as clips store it (the crop,
  area-averaged to ``size_px`` square and rounded; before rounding too, for ``--high-precision``);
- **sync**: pulses found in both signals, paired, clock model fitted (sync JSON, plot): no decoding;
- **package** (:mod:`rig.pipeline.process`): the cleaned track sampled at every wall frame, cut into clips,
  written into the dataset.

Each of the first three is a :class:`Stage` whose result is cached in the take's work folder
(:mod:`rig.session.layout`) with its provenance (:mod:`nlos_core.provenance`): it is reused only when the
inputs' content, the settings the stage reads, its code and its own output files are as recorded; otherwise
it is recomputed and the log says why.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np

from nlos_core.atomic import atomic_path
from nlos_core.config import to_plain
from nlos_core.digest import remember_digest, source_digest
from nlos_core.errors import ConfigError, MediaError
from nlos_core.provenance import digests, record_path, why_stale, write_record
from rig.groundtruth.track import TrackConfig, run_track
from rig.package.frames import quantize_frames, wall_transform
from rig.session.layout import TakePaths
from rig.session.manifest import FPS_TOLERANCE, Session, Take, fps_agrees
from rig.sync.fit import SyncError, sync_signals
from rig.sync.pulses import PulseConfig
from rig.sync.run import camera_source, plot_refusal, write_sync_outputs
from rig.sync.signals import SignalReducer, SignalSource, check_roi, load_signal, reduce_video, save_signal, stream_data

log = logging.getLogger(__name__)


_DECODE = ("rig.media.video", "rig.media.rawvideo")


CODE = {
    "ceiling": ("rig.pipeline.stages", "rig.groundtruth.track", "rig.groundtruth.io", "calibration.detect",
                "calibration.edges", "calibration.headpose", "calibration.room", "calibration.camera",
                "calibration.boards", "calibration.board_model", "rig.sync.signals", *_DECODE),
    "ceiling_signal": ("rig.pipeline.stages", "rig.sync.signals", *_DECODE),
    "wall": ("rig.pipeline.stages", "rig.package.frames", "rig.sync.signals", *_DECODE),
    "sync": ("rig.pipeline.stages", "rig.sync.signals", "rig.sync.pulses", "rig.sync.fit", "rig.sync.io",
             "rig.sync.run"),
    "package": ("rig.pipeline.staging", "rig.package.take", "rig.package.clips", "rig.package.dataset",
                "rig.groundtruth.clean", "rig.package.frames", "rig.package.budget", "calibration.budget",
                "calibration.room_joint", "calibration.room_joint_geometry", "calibration.room_joint_covariance"),
}
"""The modules whose source is each stage's code version."""


@dataclass(frozen=True)
class Stage:
    """One cached step of a take.

    Attributes:
        name: ``ceiling``, ``wall`` or ``sync``.
        folder: where its outputs and provenance live.
        inputs: input name -> file (their content is digested).
        settings: the settings the stage reads, as plain data.
        outputs: output name -> file the run writes (the plots are not results and not listed).
        run: computes and writes the outputs.
    """

    name: str
    folder: Path
    inputs: dict[str, Path]
    settings: dict[str, Any]
    outputs: dict[str, Path]
    run: Callable[[], None]


def ensure(stage: Stage, *, context: str = "") -> str | None:
    """Run ``stage`` unless its cached result is provably current -> why it was (re)computed, or None."""
    code = source_digest(CODE[stage.name])
    if not record_path(stage.folder, stage.name).exists():
        # A first run: nothing to compare with, so the inputs are hashed while the stage decodes them (a thread
        # of its own; hashlib lets go of the GIL), not before it.
        with ThreadPoolExecutor(max_workers=1) as pool:
            hashing = pool.submit(digests, stage.inputs)
            stage.run()
            inputs = hashing.result()
        write_record(stage.folder, stage.name, code, inputs, stage.settings, stage.outputs)
        return "no earlier result"
    inputs = digests(stage.inputs)
    why = why_stale(stage.folder, stage.name, code, inputs, stage.settings, stage.outputs)
    if why is None:
        return None
    log.warning("%s%s: recomputing (%s)", context, stage.name, why)
    stage.run()
    write_record(stage.folder, stage.name, code, inputs, stage.settings, stage.outputs)
    return why


def _signal_source(sess: Session, take: Take, cam: str) -> SignalSource:
    spec = sess.cameras.wall if cam == "wall" else sess.cameras.ceiling
    video = take.wall if cam == "wall" else take.ceiling
    ts = take.wall_timestamps if cam == "wall" else take.ceiling_timestamps
    return camera_source(spec, sess.path(video), sess.path(ts) if ts else None)


def check_video_fps(sess: Session, take: Take, cam: str) -> None:
    """ConfigError where ``cam``'s video of ``take`` does not play at the manifest's ``cameras.<cam>.fps``.

    Sync (the exposure as a share of the frame period) and packaging (the ceiling's frame times) use the
    manifest's rate: one that is not the video's moves the route without any error (``rig check`` says so too).
    """
    from rig.media.video import probe_video

    spec = sess.cameras.wall if cam == "wall" else sess.cameras.ceiling
    video = sess.path(take.wall if cam == "wall" else take.ceiling)
    fps = probe_video(video).fps
    if not fps_agrees(spec.fps, fps):
        raise ConfigError(sess.manifest, f"cameras.{cam}.fps",
                          f"is {spec.fps:g}, but {video} plays at {fps:g} fps (they must agree within "
                          f"{FPS_TOLERANCE:.0%}): set the camera's true rate")


def _signal_settings(src: SignalSource) -> dict[str, Any]:
    """What the per-frame reduction depends on (the rest of a source's settings is the sync's)."""
    return {"roi_px": list(src.roi_px) if src.roi_px is not None else None}


def ceiling_stage(sess: Session, take: Take, paths: TakePaths, config: TrackConfig, *, progress: bool = False,
                  plot: bool = True, allow_truncated: bool = False) -> Stage:
    """Track the head board and reduce the ceiling's pulse light, in one decode of the ceiling video."""
    cal = sess.calibration
    missing = [key for key, value in (("calibration.ceiling_intrinsics", cal.ceiling_intrinsics),
                                      ("calibration.room", cal.room)) if value is None]
    if missing:
        raise ConfigError(sess.manifest, missing[0],
                          "needed for tracking: run `rig calibrate intrinsics` / `rig calibrate room` and add it")
    assert cal.ceiling_intrinsics is not None and cal.room is not None
    video = sess.path(take.ceiling)
    inputs = {"ceiling_video": video, "intrinsics": sess.path(cal.ceiling_intrinsics), "room": sess.path(cal.room),
              "head_board": sess.path(sess.boards.head)}
    if take.ceiling_timestamps is not None:  # the camera's frame numbers: the tracker's motion spans dropped frames
        inputs["ceiling_timestamps"] = sess.path(take.ceiling_timestamps)
    src = _signal_source(sess, take, "ceiling")
    if config.exposure_ms is None and sess.cameras.ceiling.settings.exposure_ms is not None:
        # The shutter time the model-based tracking blurs its board by: the session's (part of the settings digest).
        config = replace(config, exposure_ms=sess.cameras.ceiling.settings.exposure_ms)

    def run() -> None:
        from rig.media.video import probe_video

        info = probe_video(video)
        check_roi(src, info.width, info.height)
        reducer = SignalReducer(src)
        run_track(video, inputs["intrinsics"], inputs["room"], inputs["head_board"], paths.track_csv, config=config,
                  progress=progress, plot=plot, allow_truncated=allow_truncated, also=reducer.add,
                  timestamps=inputs.get("ceiling_timestamps"))
        save_signal(paths.ceiling_signal, reducer.rows(), info.fps, (info.width, info.height))

    settings = {"tracking": to_plain(config), "allow_truncated": allow_truncated, "signal": _signal_settings(src)}
    outputs = {"track.csv": paths.track_csv, "track.h5": paths.track_h5, "ceiling_signal": paths.ceiling_signal}
    return Stage("ceiling", paths.folder, inputs, settings, outputs, run)


def ceiling_signal_stage(sess: Session, take: Take, paths: TakePaths, *, progress: bool = False) -> Stage:
    """Only the ceiling's pulse-light reductions (``rig sync SESSION`` of a session not calibrated or tracked).

    Its output is byte for byte the one the ceiling pass writes from the same video, so either may feed sync.
    """
    video = sess.path(take.ceiling)
    src = _signal_source(sess, take, "ceiling")

    def run() -> None:
        rows, info = reduce_video(src, progress=progress, desc=f"{take.name} ceiling")
        save_signal(paths.ceiling_signal, rows, info.fps, (info.width, info.height))

    return Stage("ceiling_signal", paths.folder, {"ceiling_video": video}, {"signal": _signal_settings(src)},
                 {"ceiling_signal": paths.ceiling_signal}, run)


def wall_frames_f16_path(paths: TakePaths) -> Path:
    """Where the wall pass keeps the frames before rounding (float16), for ``--high-precision`` clips."""
    return paths.wall_frames.with_name("wall_frames_f16.npy")


def wall_stage(sess: Session, take: Take, paths: TakePaths, size_px: int, *, high_precision: bool = False,
               progress: bool = False) -> Stage:
    """Reduce the wall's pulse light and every wall frame as clips store it, in one decode of the wall video.

    The frames file holds them rounded to uint8 (:func:`rig.package.frames.quantize_frames`, the clips' own
    rounding, frame by frame: the same bytes as rounding a clip at once); with ``high_precision`` a second file
    holds them before rounding, as float16 (``video_128_f16.npy``'s values). Before, one float32 file held them
    unrounded: four times the bytes to write, hash, send to disk and read back, for the one option that needs them.
    """
    video = sess.path(take.wall)
    src = _signal_source(sess, take, "wall")
    spec = sess.cameras.wall
    f16_path = wall_frames_f16_path(paths)

    def run() -> None:
        from rig.media.video import probe_video

        info = probe_video(video)
        transform = wall_transform(spec, size_px, (info.width, info.height))
        f16_path.unlink(missing_ok=True)  # an earlier run's, with the option on: not a result of this one
        with contextlib.ExitStack() as files:
            rounded = files.enter_context(_FramesFile(paths.wall_frames, info.frames, size_px, np.uint8))
            unrounded = (files.enter_context(_FramesFile(f16_path, info.frames, size_px, np.float16))
                         if high_precision else None)

            def keep(frame: np.ndarray) -> None:
                small = transform(frame)  # (S, S, 3) float32 RGB
                rounded.write(quantize_frames(small))
                if unrounded is not None:
                    unrounded.write(small.astype(np.float16))

            rows, _ = reduce_video(src, info=info, progress=progress, desc=f"{take.name} wall", also=keep)
        save_signal(paths.wall_signal, rows, info.fps, (info.width, info.height))

    settings = {"signal": _signal_settings(src),
                "frames": {"size_px": size_px, "crop": to_plain(spec.crop), "high_precision": high_precision}}
    outputs = {"wall_signal": paths.wall_signal, "wall_frames": paths.wall_frames}
    if high_precision:
        outputs["wall_frames_f16"] = f16_path
    return Stage("wall", paths.folder, {"wall_video": video}, settings, outputs, run)


class _FramesFile:
    """A ``(N, S, S, 3)`` .npy file written a frame at a time (atomically: it appears whole, on a clean exit).

    Hashed as written (hashlib lets go of the GIL), with the header the video header's frame count gives: when that
    many frames are written (almost always), the record need not read the file back to digest it. Sent to disk in
    the background as it grows (:class:`_Flusher`).
    """

    def __init__(self, path: Path, expected_frames: int, size_px: int, dtype: type[np.generic]) -> None:
        self._path, self._expected, self._size, self._dtype = path, expected_frames, size_px, np.dtype(dtype)
        self._digest = hashlib.sha256(_npy_header(expected_frames, size_px, self._dtype))
        self._frames = 0
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> _FramesFile:
        with self._stack as stack:
            tmp = stack.enter_context(atomic_path(self._path))
            self._fh = stack.enter_context(tmp.open("wb"))
            self._flusher = stack.enter_context(_Flusher(self._fh))
            self._fh.write(_npy_header(0, self._size, self._dtype))  # the count is known only at the end
            self._stack = stack.pop_all()
        return self

    def write(self, frame: np.ndarray) -> None:
        """Append one ``(S, S, 3)`` frame of the file's dtype."""
        assert frame.dtype == self._dtype and frame.shape == (self._size, self._size, 3)
        data = np.ascontiguousarray(frame).data.cast("B")
        self._fh.write(data)
        self._digest.update(data)
        self._flusher.wrote(len(data))
        self._frames += 1

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
                 ) -> None:
        if exc_type is not None:  # the partial file is discarded
            self._stack.__exit__(exc_type, exc, tb)
            return
        with self._stack:  # committed unless rewriting the header fails (a full disk)
            self._fh.seek(0)
            self._fh.write(_npy_header(self._frames, self._size, self._dtype))
        if self._frames == self._expected:
            remember_digest(self._path, self._digest.hexdigest())


class _Flusher:
    """Sends a file being written to disk in a background thread, a batch at a time (``fdatasync``, which lets go of
    the GIL), so that the fsync when it is committed finds little left (at most a batch): the frames file of a
    2-minute take is about 150 MB (600 MB when it was float32), which took seconds to flush at the end while nothing
    else ran."""

    def __init__(self, fh: BinaryIO, every_bytes: int = 8 << 20) -> None:
        self._fh, self._every, self._pending = fh, every_bytes, 0
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flush")
        self._future: Future[None] | None = None

    def wrote(self, nbytes: int) -> None:
        self._pending += nbytes
        if self._pending >= self._every and (self._future is None or self._future.done()):
            self._fh.flush()
            self._future = self._pool.submit(os.fdatasync, self._fh.fileno())
            self._pending = 0

    def __enter__(self) -> _Flusher:
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            if self._future is not None:
                self._future.result()  # a disk error (full, EIO) is raised here, as an OSError the writer names
        finally:
            self._pool.shutdown()


_NPY_HEADER_BYTES = 128


def _npy_header(frames: int, size_px: int, dtype: np.dtype[Any]) -> bytes:
    """A .npy (format 1.0) header for ``(frames, S, S, 3)`` of ``dtype``, of a fixed length so it can be rewritten."""
    text = f"{{'descr': '{dtype.str}', 'fortran_order': False, 'shape': ({frames}, {size_px}, {size_px}, 3), }}"
    text = text.ljust(_NPY_HEADER_BYTES - 10 - 1) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode("latin1")


def load_wall_frames(path: Path, size_px: int, dtype: type[np.generic] = np.uint8) -> np.ndarray:
    """The wall pass's reduced frames -> ``(N, S, S, 3)`` RGB (memory-mapped, read-only): uint8 as clips store them,
    or (``dtype=np.float16``, :func:`wall_frames_f16_path`) before rounding."""
    want = np.dtype(dtype)
    try:
        frames = np.load(path, mmap_mode="r")
    except (OSError, ValueError) as exc:
        raise MediaError(f"{path}: not a readable frames file ({exc})") from exc
    if frames.dtype != want or frames.ndim != 4 or frames.shape[1:] != (size_px, size_px, 3):
        raise MediaError(f"{path}: holds {frames.dtype} {frames.shape}, not (N, {size_px}, {size_px}, 3) {want}")
    return frames


def sync_stage(sess: Session, take: Take, paths: TakePaths, *, config: PulseConfig | None = None,
               max_drift_ppm: float = 1000.0, plot: bool = True) -> Stage:
    """Find the pulses in both passes' signals and fit the clock model (no decoding)."""
    cfg = config or PulseConfig()
    wall_src, ceil_src = _signal_source(sess, take, "wall"), _signal_source(sess, take, "ceiling")
    pulse_s = sess.pulse_light.pulse_s
    inputs = {"wall_signal": paths.wall_signal, "ceiling_signal": paths.ceiling_signal}
    for name, ts in (("wall_timestamps", wall_src.timestamps), ("ceiling_timestamps", ceil_src.timestamps)):
        if ts is not None:
            inputs[name] = ts

    def run() -> None:
        datas = []
        for src, path in ((wall_src, paths.wall_signal), (ceil_src, paths.ceiling_signal)):
            rows, fps, size = load_signal(path)
            datas.append(stream_data(src, rows, fps, size, pulse_s))
        try:
            result = sync_signals(wall_src, datas[0], ceil_src, datas[1], pulse_s=pulse_s, config=cfg,
                                  max_drift_ppm=max_drift_ppm, pulse_s_source="pulse_light.pulse_s")
        except SyncError as exc:
            raise plot_refusal(exc, paths.sync_json, plot=plot) from None
        write_sync_outputs(result, paths.sync_json, plot=plot)

    def source_settings(src: SignalSource) -> dict[str, Any]:
        return {"roi_px": list(src.roi_px) if src.roi_px is not None else None, "bands": src.bands,
                "shutter": src.shutter, "readout": src.readout, "surround": src.surround}

    settings = {"pulse_s": pulse_s, "max_drift_ppm": max_drift_ppm, "detector": to_plain(cfg),
                "wall": source_settings(wall_src), "ceiling": source_settings(ceil_src)}
    return Stage("sync", paths.folder, inputs, settings, {"sync.json": paths.sync_json}, run)
