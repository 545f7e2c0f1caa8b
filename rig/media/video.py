"""Reading and writing videos through OpenCV's FFmpeg backend (and the raw ``.rawv`` container), with clear errors.

Frames are ``(H, W, 3) uint8`` BGR, OpenCV's order. Writers write to a partial name
(:func:`nlos_core.atomic.partial_path`) and rename on a clean close, so an interrupted write never leaves a
file that looks complete.
``.rawv`` files (:mod:`rig.media.rawvideo`, codec ``RAW``) are read wherever videos are read: :func:`open_video`
returns a :class:`~rig.media.rawvideo.RawVideoReader` for them, which offers the ``cv2.VideoCapture`` methods used here.
"""

from __future__ import annotations

import contextlib
import contextvars
import io
import logging
import os
import queue
import sys
import threading
from collections.abc import Generator, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from threadpoolctl import ThreadpoolController

from nlos_core.atomic import commit_partial, discard_partial, partial_path
from nlos_core.cpus import usable_cpus
from nlos_core.digest import stat_key
from nlos_core.errors import MediaError, UserError
from nlos_core.memo import Memo
from nlos_core.waiting import joined
from rig.media.rawvideo import RawVideoReader, RawVideoWriter, is_raw_video

log = logging.getLogger(__name__)

#: Codec name (session.yaml ``codec``) -> (FourCC, container extension, lossless).
CODECS: dict[str, tuple[str, str, bool]] = {
    "FFV1": ("FFV1", ".mkv", True),
    "MJPG": ("MJPG", ".avi", False),
    "mp4v": ("mp4v", ".mp4", False),
    "RAW": ("RAWV", ".rawv", True),
}

VideoCapture = cv2.VideoCapture | RawVideoReader
"""What :func:`open_video` returns: both offer isOpened, read, grab, get, set and release."""


def codec_extension(codec: str) -> str:
    """The container extension used for ``codec`` (e.g. ``.mkv`` for FFV1)."""
    try:
        return CODECS[codec][1]
    except KeyError:
        raise MediaError(f"unknown video codec {codec!r} (expected one of {', '.join(CODECS)})") from None


@dataclass(frozen=True)
class VideoInfo:
    """What a video file says about itself."""

    path: Path
    frames: int
    fps: float
    width: int
    height: int
    fourcc: str
    listed_frames: int = 0
    """The frame count the container's header gives (0: it gives none); with ``count_frames``, ``frames`` is
    the number that decoded, which is fewer in a file cut short."""


#: Frames of at least this many pixels are decoded by a pass with :func:`pass_decoder_threads` threads; smaller
#: ones with OpenCV's default (one per core), which decodes them faster (below).
MANY_DECODER_THREADS_MIN_PX = 640 * 480


def pass_decoder_threads(width: int, height: int) -> int | None:
    """FFmpeg decoder threads for a ``width`` x ``height`` video decoded by a pass (:func:`decoded_frames`): twice
    the cores this process may run on (its CPU affinity: a cluster job's cores), 2 to 16, for frames of at least
    :data:`MANY_DECODER_THREADS_MIN_PX`; None (OpenCV's default, one per core) for smaller ones.

    With as many frame threads as cores, a core waits whenever its thread's next frame depends on one still being
    decoded, and while the pass's own Python work holds the GIL: decoding the benchmark's 960x720 FFV1 ceiling
    alone through a pass's decode thread took 7.48 s with 2 threads and 7.15 s with 4 (1.87-1.91 against 1.96-1.99
    of 2 cores busy), and `rig process` from scratch ran 0.759 -> 0.787 (4) / 0.816 (8) of decoding both videos
    (interleaved, medians of 6). The 320x240 FFV1 wall went the other way, 0.942 -> 0.996 s (the threads'
    hand-offs cost more than a small frame's decode), its packaging 0.897 -> 0.85 of decoding it (benchmarks/
    README.md, issue 18). A decoder's output does not depend on its threads.
    """
    if width * height < MANY_DECODER_THREADS_MIN_PX:
        return None
    return max(2, min(16, 2 * usable_cpus()))


def open_video(path: Path, *, decoder_threads: int | None = None) -> VideoCapture:
    """A cv2.VideoCapture (FFmpeg backend) of ``path``, a RawVideoReader for ``.rawv``; MediaError when unreadable.

    ``decoder_threads``: FFmpeg's decoder threads (None: OpenCV's default, one per core)."""
    path = Path(path)
    if not path.is_file():
        raise MediaError(f"{path}: video file does not exist")
    if is_raw_video(path):
        return RawVideoReader(path)
    params = [] if decoder_threads is None else [cv2.CAP_PROP_N_THREADS, int(decoder_threads)]
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, params)
    if not cap.isOpened():
        raise MediaError(f"{path}: cannot be opened as a video (unknown container or codec, or a damaged file)")
    return cap


def probe_video(path: Path, *, count_frames: bool = False, progress: bool = False, desc: str | None = None
                ) -> VideoInfo:
    """Open a video and read its header; with ``count_frames`` decode it all to count frames exactly.

    ``progress`` shows a bar on stderr while counting (decoding a real take takes minutes).
    Raises MediaError for a missing, unreadable or empty file. A header read before in this process is not read
    again while the file is provably unchanged (:data:`HEADERS`; a take's run read each video's two or three
    times, ~0.6 ms each).
    """
    if count_frames:
        return _probe(path, True, progress, desc)
    try:
        st = os.stat(path)
        key = (os.path.realpath(path), *stat_key(st))
    except OSError:
        return _probe(path, False, progress, desc)  # which says what is wrong with it
    known = HEADERS.get(key)
    if known is not None:
        return replace(known, path=Path(path))
    info = _probe(path, False, progress, desc)
    HEADERS.put(key, info)
    return info


#: Video headers read in this process (:func:`probe_video`), by the file's path and what any rewrite of it changes
#: (:func:`nlos_core.digest.stat_key`, the digest cache's key).
HEADERS: Memo[tuple[object, ...], VideoInfo] = Memo(256)


def _probe(path: Path, count_frames: bool, progress: bool, desc: str | None) -> VideoInfo:
    cap = open_video(path)
    try:
        code = int(cap.get(cv2.CAP_PROP_FOURCC))
        fourcc = "".join(chr((code >> (8 * i)) & 0xFF) for i in range(4)).strip("\x00")
        fps = float(cap.get(cv2.CAP_PROP_FPS))
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        listed = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
        frames = listed
        if count_frames:
            from tqdm import tqdm

            frames = 0
            with tqdm(total=listed or None, unit="frame", desc=desc or Path(path).name, disable=not progress,
                      leave=False) as bar:
                while cap.grab():
                    frames += 1
                    bar.update()
    finally:
        cap.release()
    if frames <= 0 or width <= 0:
        raise MediaError(f"{path}: video holds no frames")
    return VideoInfo(Path(path), frames, fps, width, height, fourcc, listed)


CUT_SHORT = "the file is cut short (copied before the recording finished?)"

FRAME_COUNT_SLACK = 1
"""Frames a container's count may exceed what decodes without the file being cut: Matroska lists none, so
OpenCV estimates the count from the duration, which can round up by one."""


def missing_frames_problem(decoded: int, listed: int) -> str | None:
    """Frames decoded vs the container's count (0: it gives none) -> what is wrong, or None."""
    if listed <= 0 or decoded >= listed - FRAME_COUNT_SLACK:
        return None
    return f"decoded {decoded} of the {listed} frames the container lists: {CUT_SHORT}"


_RIFF_UNFINISHED = 0xFFFFFFFF  # the size FFmpeg writes first and fills in when the file is closed
_EBML_ID = b"\x1a\x45\xdf\xa3"
_SEGMENT_ID = b"\x18\x53\x80\x67"


def container_size_problem(path: Path) -> str | None:
    """Compare a file's length with the one its container's header declares (AVI, Matroska) -> what is wrong, or None.

    Catches a cut the frame count misses: one inside the index at the end, or inside the last frame.
    Other containers, and Matroska written to a pipe (no size in its header), are not judged.
    """
    path = Path(path)
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(64)
        if head[:4] == b"RIFF":
            return _riff_problem(fh, size)
    if head[:4] == _EBML_ID:
        declared = _matroska_size(head)
        if declared is not None and declared > size:
            return f"holds {size} bytes, but its Matroska header declares {declared}: {CUT_SHORT}"
    return None


def _riff_problem(fh: io.BufferedReader, size: int) -> str | None:
    """Walk the top-level RIFF chunks (an AVI over 1 GB has several: RIFF AVI, RIFF AVIX, ...)."""
    offset = 0
    while offset + 8 <= size:
        fh.seek(offset)
        head = fh.read(8)
        if head[:4] != b"RIFF":
            break
        length = int.from_bytes(head[4:8], "little")
        if length == _RIFF_UNFINISHED:
            return f"its AVI header was never completed (the writer did not close the file): {CUT_SHORT}"
        end = offset + 8 + length
        if end > size:
            return f"holds {size} bytes, but its AVI header declares {end}: {CUT_SHORT}"
        offset = end + (length & 1)
    return None


def _vint(data: bytes, at: int) -> tuple[int, int, bool] | None:
    """An EBML variable-length size at ``data[at:]`` -> (value, bytes used, unknown size), None if unreadable."""
    if at >= len(data) or data[at] == 0:
        return None
    width = 8 - data[at].bit_length() + 1
    if at + width > len(data):
        return None
    value = int.from_bytes(data[at:at + width], "big") & ((1 << (7 * width)) - 1)
    return value, width, value == (1 << (7 * width)) - 1


def _matroska_size(head: bytes) -> int | None:
    """-> the end of the first Segment as the header declares it (bytes), None where unknown or unreadable."""
    ebml = _vint(head, 4)
    if ebml is None or ebml[2]:
        return None
    at = 4 + ebml[1] + ebml[0]
    if head[at:at + 4] != _SEGMENT_ID:
        return None
    seg = _vint(head, at + 4)
    if seg is None or seg[2]:
        return None
    return at + 4 + seg[1] + seg[0]


def iter_frames(path: Path, start: int = 0, stop: int | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(index, (H, W, 3) uint8 BGR frame)`` for frames ``start <= index < stop``, decoding once."""
    cap = open_video(path)
    try:
        index = 0
        while stop is None or index < stop:
            if index < start:
                if not cap.grab():
                    return
            else:
                ok, frame = cap.read()
                if not ok:
                    return
                yield index, frame
            index += 1
    finally:
        cap.release()


def read_all_frames(path: Path) -> np.ndarray:
    """-> (N, H, W, 3) uint8 BGR: every frame of a (short) video."""
    if is_raw_video(Path(path)):
        reader = RawVideoReader(Path(path))
        try:
            if reader.frames == 0:
                raise MediaError(f"{path}: video holds no frames")
            return np.array(reader.frames_array())
        finally:
            reader.release()
    frames = [f for _, f in iter_frames(path)]
    if not frames:
        raise MediaError(f"{path}: video holds no frames")
    return np.stack(frames)


class VideoWriter:
    """Write ``(H, W, 3) uint8`` BGR frames with a named codec; the file appears only on :meth:`close`.

    Use as a context manager: on an exception the partial file is deleted. With ``threaded`` the
    frames are encoded on a background thread through a bounded queue. Codec ``RAW`` writes a ``.rawv``
    file (:class:`rig.media.rawvideo.RawVideoWriter`) under the same partial-then-rename rule; the recorder,
    whose files must survive a crash, uses RawVideoWriter directly under the final name.
    """

    def __init__(self, path: Path, codec: str, fps: float, size: tuple[int, int], *, threaded: bool = False) -> None:
        if codec not in CODECS:
            raise MediaError(f"{path}: unknown video codec {codec!r} (expected one of {', '.join(CODECS)})")
        fourcc, ext, _ = CODECS[codec]
        self.path = Path(path)
        if self.path.suffix != ext:
            raise MediaError(f"{path}: codec {codec} is written in a {ext} container, not {self.path.suffix or 'none'}")
        self.size = (int(size[0]), int(size[1]))
        self.frames = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._partial = partial_path(self.path)
        self._writer: cv2.VideoWriter | RawVideoWriter
        if codec == "RAW":
            self._writer = RawVideoWriter(self._partial, fps, self.size)
        else:
            self._writer = cv2.VideoWriter(str(self._partial), cv2.CAP_FFMPEG, cv2.VideoWriter.fourcc(*fourcc),
                                           float(fps), self.size)
            if not self._writer.isOpened():
                discard_partial(self._partial)  # in case the backend created the file before giving up
                raise MediaError(f"{path}: OpenCV cannot write {codec} video at {self.size[0]}x{self.size[1]}")
        # Encoding releases the GIL: on its own thread it overlaps with producing the next frame.
        self._queue: queue.Queue[np.ndarray | None] | None = queue.Queue(maxsize=8) if threaded else None
        self._error: Exception | None = None
        self._thread: threading.Thread | None = None
        if self._queue is not None:
            self._thread = threading.Thread(target=self._encode_loop, name=f"encode {self.path.name}", daemon=True)
            self._thread.start()

    def write(self, frame_bgr: np.ndarray) -> None:
        """Append one ``(H, W, 3) uint8`` frame (encoded on the writer's thread when ``threaded``)."""
        if frame_bgr.shape != (self.size[1], self.size[0], 3) or frame_bgr.dtype != np.uint8:
            raise ValueError(f"frame must be ({self.size[1]}, {self.size[0]}, 3) uint8, "
                             f"got {frame_bgr.shape} {frame_bgr.dtype}")
        if self._queue is None:
            self._writer.write(frame_bgr)
        else:
            self._raise_thread_error()
            self._queue.put(frame_bgr)
        self.frames += 1

    def _encode_loop(self) -> None:
        assert self._queue is not None
        while (frame := self._queue.get()) is not None:
            try:
                self._writer.write(frame)
            except (cv2.error, MediaError) as exc:  # keep draining so the producer never blocks forever
                self._error = exc

    def _raise_thread_error(self) -> None:
        if self._error is not None:
            raise MediaError(f"{self.path}: encoding failed ({self._error})") from self._error

    def _stop_thread(self) -> None:
        if self._thread is not None and self._queue is not None:
            self._queue.put(None)
            joined(self._thread)  # the encoder drains its queue first: Ctrl-C meanwhile is not put off till then
            self._thread = None

    def close(self) -> None:
        """Finish the file and move it to its final name durably (the partial file is removed on an error)."""
        try:
            self._stop_thread()
            self._release_writer()
            self._raise_thread_error()
        except BaseException:
            discard_partial(self._partial)
            raise
        commit_partial(self._partial, self.path)
        log.debug("wrote %s (%d frames)", self.path, self.frames)

    def _release_writer(self) -> None:
        if isinstance(self._writer, RawVideoWriter):
            self._writer.close()
        else:
            self._writer.release()

    def abort(self) -> None:
        self._stop_thread()
        self._release_writer()
        discard_partial(self._partial)

    def __enter__(self) -> VideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


#: GIL switch interval (s) while a decode thread runs. A thread returning from a decode (which lets go of the GIL)
#: waits for the GIL until the thread holding it gives it up, at the latest after the switch interval (5 ms by
#: default): next to a Python-heavy consumer (the tracker) that is up to 5 ms a frame, a few seconds a take, in
#: which the decoder sits idle. The recorder's grab threads use the same interval.
DECODE_SWITCH_INTERVAL_S = 0.001

_switch_lock = threading.Lock()
_switch_users = 0
_switch_saved = 0.005


@contextlib.contextmanager
def _short_gil_switch() -> Iterator[None]:
    """Shorten the GIL switch interval while any decode thread runs (counted: passes run side by side)."""
    global _switch_users, _switch_saved
    with _switch_lock:
        if _switch_users == 0:
            _switch_saved = sys.getswitchinterval()
            sys.setswitchinterval(min(_switch_saved, DECODE_SWITCH_INTERVAL_S))
        _switch_users += 1
    try:
        yield
    finally:
        with _switch_lock:
            _switch_users -= 1
            if _switch_users == 0 and sys.getswitchinterval() == min(_switch_saved, DECODE_SWITCH_INTERVAL_S):
                sys.setswitchinterval(_switch_saved)  # unless someone else (the recorder) set another since


#: Threads per compute pool (OpenBLAS's, OpenCV's) while a take's passes decode. FFmpeg's decoder threads already
#: keep ~1.9 of two cores busy; both pools spin waiting for work between their short jobs (an ArUco detection, a
#: 960x720 remap, the model fit's tall products) and take that time from the decode: OpenCV's own pool took the
#: tracker from 2.6 to 4.4 CPU s for the same wall time on the benchmark take, `rig process` from scratch 20.5
#: -> 23.5 CPU s (benchmarks/README.md, issue 18). Results do not depend on it (OpenCV's and OpenBLAS's kernels
#: split the work the same way whatever the count; tested: the same poses either way).
COMPUTE_THREADS_BESIDE_DECODE = 1

_pools_lock = threading.Lock()
_pools_users = 0
_pools_saved: tuple[int, Any] = (-1, None)  # OpenCV's count, threadpoolctl's limiter (None: none held)


_blas_seen: tuple[int, ThreadpoolController] | None = None


def _blas_controller() -> ThreadpoolController:
    """threadpoolctl's controller of the BLAS libraries loaded, found again only after a module was imported.

    Finding them reads /proc/self/maps (2.5 ms, a take's packaging paid it twice); a BLAS comes with an extension
    module's import. One loaded otherwise (ctypes) keeps its own thread count: a matter of speed, not results.
    """
    global _blas_seen
    modules = len(sys.modules)
    if _blas_seen is None or _blas_seen[0] != modules:
        _blas_seen = (modules, ThreadpoolController())
    return _blas_seen[1]


@contextlib.contextmanager
def compute_threads_beside_decode() -> Iterator[None]:
    """Keep OpenBLAS and OpenCV to :data:`COMPUTE_THREADS_BESIDE_DECODE` thread(s) in this block, restored after.

    Counted, so that passes, ``--jobs`` workers' and Dask workers' takes running side by side in one process share
    one setting (both libraries' counts are per process)."""
    global _pools_users, _pools_saved
    with _pools_lock:
        if _pools_users == 0:
            blas = _blas_controller().limit(limits=COMPUTE_THREADS_BESIDE_DECODE, user_api="blas")
            _pools_saved = (cv2.getNumThreads(), blas)
            cv2.setNumThreads(COMPUTE_THREADS_BESIDE_DECODE)
        _pools_users += 1
    try:
        yield
    finally:
        with _pools_lock:
            _pools_users -= 1
            if _pools_users == 0:
                cv_threads, blas_limits = _pools_saved
                cv2.setNumThreads(cv_threads)
                if blas_limits is not None:
                    blas_limits.restore_original_limits()
                _pools_saved = (-1, None)


class DecodeStoppedError(Exception):
    """A decode stopped because the run that started it is ending (Ctrl-C, SIGTERM)."""


_stop_decodes: contextvars.ContextVar[threading.Event | None] = contextvars.ContextVar("stop_decodes", default=None)


@contextlib.contextmanager
def decodes_stopped_on_error() -> Iterator[contextvars.Context]:
    """-> a context to run threads in: their decodes (:func:`decoded_frames`) stop at their next frame, raising
    :class:`DecodeStoppedError`, once this block is left by an exception.

    Ctrl-C (and SIGTERM turned into it) reaches only the main thread; without this, threads decoding a pass go on
    to the end of their video (minutes for a real take) before the interpreter can exit. Give each thread its
    own copy of the context it yields: ``pool.submit(ctx.copy().run, fn, ...)``.
    """
    event = threading.Event()
    token = _stop_decodes.set(event)
    try:
        yield contextvars.copy_context()
    except BaseException:
        event.set()
        raise
    finally:
        _stop_decodes.reset(token)


def _reader_error(path: Path, exc: BaseException) -> BaseException:
    """An error the decode thread met -> what the consumer raises: the same MediaError (or other UserError),
    an OS or OpenCV error as a MediaError naming the file; anything else (a bug) unchanged, with its traceback."""
    if isinstance(exc, UserError):
        return exc
    if isinstance(exc, OSError):
        return MediaError(f"{path}: cannot be read ({exc.strerror or exc})")
    if isinstance(exc, cv2.error):
        return MediaError(f"{path}: cannot be decoded ({str(exc).strip().splitlines()[-1]})")
    return exc


def decoded_frames(path: Path, buffer: int = 8) -> Generator[np.ndarray, None, None]:
    """Yield a video's frames (BGR uint8), decoded in a background thread that stays ``buffer`` frames ahead.

    OpenCV releases the GIL while decoding, so decoding overlaps the caller's work on the previous frames. An
    error in the decode thread is raised here, in the caller's thread (:func:`_reader_error`), after the frames
    decoded before it; when the caller stops early (an error, Ctrl-C, SIGTERM as KeyboardInterrupt, or simply
    not reading on), the thread is stopped and joined before the generator closes: no thread is left behind.
    Inside :func:`decodes_stopped_on_error` the decode also stops when that block is left by an exception.
    FFmpeg decodes with :func:`pass_decoder_threads` threads.
    """
    info = probe_video(path)  # the caller's probe, remembered: FFmpeg takes the thread count only when it opens
    cap = open_video(path, decoder_threads=pass_decoder_threads(info.width, info.height))
    q: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=buffer)
    stop = threading.Event()
    ending = _stop_decodes.get()  # set when the run that started this decode is being stopped
    failure: list[BaseException] = []

    def run() -> None:
        try:
            while not stop.is_set():
                ok, frame = cap.read()
                if not ok:
                    break
                while not stop.is_set():
                    try:
                        q.put(frame, timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as exc:  # handed to the consumer, which raises it in its own thread
            failure.append(exc)
        finally:
            cap.release()
            while True:  # the end marker must arrive, even into a full queue the consumer no longer drains
                try:
                    q.put(None, timeout=0.1)
                    break
                except queue.Full:
                    if stop.is_set():
                        break

    thread = threading.Thread(target=run, name=f"decode {Path(path).name}", daemon=True)
    with _short_gil_switch():
        thread.start()
        try:
            while (frame := q.get()) is not None:
                if ending is not None and ending.is_set():
                    raise DecodeStoppedError(f"{path}: decoding stopped (the run is ending)")
                yield frame
            joined(thread)
            if failure:
                raise _reader_error(Path(path), failure[0]) from failure[0]
        finally:
            stop.set()
            while thread.is_alive():  # unblock a producer waiting on a full queue
                try:
                    q.get_nowait()
                except queue.Empty:
                    thread.join(0.05)
