"""The ``.rawv`` container: lossless raw BGR frames, back to back, that stay readable when cut short.

Layout: a fixed :data:`HEADER_BYTES` header (the magic :data:`MAGIC`, then UTF-8 JSON with ``width``,
``height``, ``channels`` 3, ``dtype`` ``uint8``, ``pixel_order`` ``BGR``, ``fps``, ``created_utc``,
``software``; padded with NUL bytes), then ``(H, W, 3) uint8`` frames of ``W * H * 3`` bytes each.
The frame count follows from the file size, so a recording killed at any moment (SIGKILL, power loss)
reads back every frame that reached the disk; a cut-off last frame is ignored and reported.

Why raw: on a small PC no lossless encoder keeps up with a 1920x1080 25 fps wall camera (FFV1 ~10 fps,
PNG ~4 fps, zlib ~6 fps, and noisy sensor frames barely compress), while appending raw frames runs at
hundreds of fps. The price is disk: ``W * H * 3 * fps`` bytes/s, 155 MB/s at 1080p25.
"""

from __future__ import annotations

import datetime as _dt
import io
import json
import logging
import math
import os
import time
from pathlib import Path
from types import TracebackType
from typing import Any, cast

import cv2
import numpy as np

from nlos_core.atomic import fsync_folder
from nlos_core.errors import MediaError
from nlos_core.version import package_version

log = logging.getLogger(__name__)

MAGIC = b"RIGRAWV1"
HEADER_BYTES = 4096
EXTENSION = ".rawv"
FOURCC = "RAWV"
MAX_SIDE_PX = 65535  # the largest frame side the container formats OpenCV writes can hold
MAX_FPS = 10_000.0  # beyond any camera this rig records from; a header saying more is damaged
_FOURCC_CODE = float(cv2.VideoWriter.fourcc(*FOURCC))
# What read()/retrieve() return at the end. Like cv2.VideoCapture (whose stubs declare a frame there too) the
# frame is None at runtime; callers check the flag first. Typed as an array so the two readers are interchangeable.
_NO_FRAME = cast(np.ndarray, None)
_WARNED: set[tuple[str, int]] = set()  # (path, size) of cut-off files already warned about, to warn once


def encode_header(width: int, height: int, fps: float) -> bytes:
    """-> the :data:`HEADER_BYTES` header of a ``width x height`` BGR uint8 video at ``fps``."""
    meta = {
        "format": "rig raw video",
        "width": int(width),
        "height": int(height),
        "channels": 3,
        "dtype": "uint8",
        "pixel_order": "BGR",
        "fps": float(fps),
        "header_bytes": HEADER_BYTES,
        "frame_bytes": int(width) * int(height) * 3,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
        "software": f"nlos-rig {package_version()}",
    }
    body = MAGIC + json.dumps(meta).encode("utf-8")
    if len(body) >= HEADER_BYTES:
        raise MediaError(f"raw video header of {len(body)} bytes does not fit in {HEADER_BYTES}")
    return body + b"\0" * (HEADER_BYTES - len(body))


def _whole(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def decode_header(path: Path, data: bytes) -> dict[str, Any]:
    """The header bytes of ``path`` -> its metadata; MediaError saying what was expected."""
    if len(data) < len(MAGIC) or data[: len(MAGIC)] != MAGIC:
        raise MediaError(f"{path}: not a rig raw video: expected the magic {MAGIC!r} at its start, "
                         f"got {data[: len(MAGIC)]!r}")
    if len(data) < HEADER_BYTES:
        raise MediaError(f"{path}: raw video header cut short: expected {HEADER_BYTES} bytes, got {len(data)}")
    text = data[len(MAGIC):HEADER_BYTES].split(b"\0", 1)[0]
    try:
        meta = json.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MediaError(f"{path}: raw video header is not valid JSON after the magic ({exc})") from None
    if not isinstance(meta, dict):
        raise MediaError(f"{path}: raw video header: expected a JSON object, got {type(meta).__name__}")
    # Bounds, not only types: JSON reads ``Infinity`` and ``NaN`` as numbers, and every later step computes with these.
    for key, ok, what in (
        ("width", lambda v: _whole(v) and 0 < v <= MAX_SIDE_PX, f"a whole number of pixels in 1..{MAX_SIDE_PX}"),
        ("height", lambda v: _whole(v) and 0 < v <= MAX_SIDE_PX, f"a whole number of pixels in 1..{MAX_SIDE_PX}"),
        ("fps", lambda v: _number(v) and 0 < v <= MAX_FPS, f"a finite frame rate > 0 and <= {MAX_FPS:g}"),
        ("channels", lambda v: v == 3, "3"),
        ("dtype", lambda v: v == "uint8", "'uint8'"),
        ("pixel_order", lambda v: v == "BGR", "'BGR'"),
    ):
        if key not in meta:
            raise MediaError(f"{path}: raw video header lacks {key!r} (expected {what})")
        if not ok(meta[key]):
            raise MediaError(f"{path}: raw video header {key}: expected {what}, got {meta[key]!r}")
    return meta


class RawVideoWriter:
    """Append ``(H, W, 3) uint8`` BGR frames to a ``.rawv`` file that survives being killed.

    The header is written and fsynced when the writer is created; frames are appended unbuffered and
    the data is fsynced at least every ``fsync_every_s`` seconds of writing (and on :meth:`flush` and
    :meth:`close`), so a SIGKILL or power loss keeps all but about the last ``fsync_every_s`` of frames.
    The file is written under its final name (no ``.partial``): it is meant to outlive a crash. An
    existing file at ``path`` is replaced.

    A failed write (e.g. a full disk) raises MediaError with the OSError as its ``__cause__``; the
    frames written before it stay readable.
    """

    def __init__(self, path: Path, fps: float, size_wh: tuple[int, int], *, fsync_every_s: float = 1.0) -> None:
        self.path = Path(path)
        self.fps = float(fps)
        self.size = (int(size_wh[0]), int(size_wh[1]))
        if self.size[0] <= 0 or self.size[1] <= 0:
            raise MediaError(f"{self.path}: frame size must be [width > 0, height > 0], got {list(size_wh)}")
        if not self.fps > 0:
            raise MediaError(f"{self.path}: fps must be > 0, got {fps}")
        self.fsync_every_s = float(fsync_every_s)
        self.frame_bytes = self.size[0] * self.size[1] * 3
        self.frames = 0
        self.bytes_written = 0
        self._closed = False
        self._shape = (self.size[1], self.size[0], 3)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._fh = open(self.path, "wb", buffering=0)  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise MediaError(f"{self.path}: cannot create raw video ({exc.strerror})") from exc
        self._fd = self._fh.fileno()
        self._synced_bytes = 0
        try:
            self._write_all(memoryview(encode_header(self.size[0], self.size[1], self.fps)))
            os.fsync(self._fd)
        except (OSError, MediaError) as exc:
            self._fh.close()
            raise MediaError(f"{self.path}: cannot write the raw video header ({exc})") from exc
        fsync_folder(self.path.parent)  # the new name itself must survive a power loss
        self._synced_bytes = self.bytes_written
        self._last_sync = time.monotonic()

    def _write_all(self, data: memoryview) -> None:
        while len(data):
            n = self._fh.write(data)
            if n is None or n <= 0:
                raise OSError("short write")
            self.bytes_written += n
            data = data[n:]

    def write(self, frame: np.ndarray) -> None:
        """Append one ``(H, W, 3) uint8`` BGR frame; fsync when the last sync is ``fsync_every_s`` old."""
        if self._closed:
            raise MediaError(f"{self.path}: write after close")
        if frame.shape != self._shape or frame.dtype != np.uint8:
            raise ValueError(f"frame must be {self._shape} uint8, got {frame.shape} {frame.dtype}")
        data = np.ascontiguousarray(frame)
        try:
            self._write_all(data.data.cast("B"))
        except OSError as exc:
            raise MediaError(f"{self.path}: cannot write frame {self.frames} ({exc.strerror or exc}); "
                             f"{self.frames} frames before it are kept") from exc
        self.frames += 1
        if time.monotonic() - self._last_sync >= self.fsync_every_s:
            self.flush()

    def flush(self) -> None:
        """Force the frames written so far to the disk (os.fsync), and drop them from the page cache."""
        if self._closed:
            return
        try:
            os.fsync(self._fd)
        except OSError as exc:
            raise MediaError(f"{self.path}: cannot sync to disk ({exc.strerror or exc})") from exc
        if hasattr(os, "posix_fadvise") and self.bytes_written > self._synced_bytes:
            # Written and durable: the page cache need not keep 155 MB/s of frames nobody reads back now.
            os.posix_fadvise(self._fd, self._synced_bytes, self.bytes_written - self._synced_bytes,
                             os.POSIX_FADV_DONTNEED)
        self._synced_bytes = self.bytes_written
        self._last_sync = time.monotonic()

    def close(self) -> None:
        """Sync and close the file (safe to call twice)."""
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            self._fh.close()
        log.debug("wrote %s (%d frames, %d bytes)", self.path, self.frames, self.bytes_written)

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RawVideoWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()  # on an error too: the frames written so far are the point


class RawVideoReader:
    """Read a ``.rawv`` file: random access with :meth:`frame`, or like a ``cv2.VideoCapture``.

    The frame count comes from the file size at opening; a cut-off last frame (a killed recording) is
    ignored, logged as a warning and counted in ``truncated_bytes``. :meth:`frame` / :meth:`read` read each frame
    into an array of its own (valid after :meth:`release`): not through a memory map, whose pages a sequential
    read leaves mapped into the process, so that its resident size grew to the file's (a 2-minute 1080p wall:
    18.7 GB), which a cluster's memory accounting charges to the worker (benchmarks/README.md, issue 18).
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise MediaError(f"{self.path}: video file does not exist")
        size = self.path.stat().st_size
        with self.path.open("rb") as fh:
            head = fh.read(HEADER_BYTES)
        self.header = decode_header(self.path, head)
        self.width = int(self.header["width"])
        self.height = int(self.header["height"])
        self.fps = float(self.header["fps"])
        self.frame_bytes = self.width * self.height * 3
        self.frames, self.truncated_bytes = divmod(size - HEADER_BYTES, self.frame_bytes)
        if self.truncated_bytes and (str(self.path), size) not in _WARNED:
            _WARNED.add((str(self.path), size))
            log.warning("%s: last frame cut short (%d of %d bytes; a recording stopped mid-frame): "
                        "reading the %d complete frames", self.path, self.truncated_bytes, self.frame_bytes,
                        self.frames)
        self._file: io.FileIO | None = io.FileIO(self.path, "r") if self.frames else None
        self._pos = 0
        self._open = True

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` pixels."""
        return (self.width, self.height)

    def __len__(self) -> int:
        return self.frames

    def frame(self, i: int) -> np.ndarray:
        """-> (H, W, 3) uint8 BGR: a copy of frame ``i`` (negative counts from the end); IndexError outside."""
        if not self._open:
            raise MediaError(f"{self.path}: reader was released")
        if not -self.frames <= i < self.frames or self._file is None:
            raise IndexError(f"{self.path}: frame {i} out of range (the video holds {self.frames} frames)")
        out = np.empty((self.height, self.width, 3), dtype=np.uint8)
        view, got = memoryview(out.data).cast("B"), 0
        self._file.seek(HEADER_BYTES + (i % self.frames) * self.frame_bytes)
        while got < self.frame_bytes:  # one read as a rule; a network file system may hand back less
            n = self._file.readinto(view[got:])
            if not n:  # the file shrank since it was opened
                raise MediaError(f"{self.path}: frame {i % self.frames} cut short ({got} of {self.frame_bytes} "
                                 "bytes): the file changed while it was read")
            got += n
        return out

    def frames_array(self) -> np.ndarray:
        """-> (N, H, W, 3) uint8: a read-only memory map of all complete frames (no copy)."""
        if not self.frames:
            return np.empty((0, self.height, self.width, 3), dtype=np.uint8)
        return np.memmap(self.path, dtype=np.uint8, mode="r", offset=HEADER_BYTES,
                         shape=(self.frames, self.height, self.width, 3))

    # --- the part of the cv2.VideoCapture interface the project uses -----------------------------

    def isOpened(self) -> bool:  # cv2's name
        return self._open

    def grab(self) -> bool:
        """Step over the next frame; False at the end."""
        if not self._open or self._pos >= self.frames:
            return False
        self._pos += 1
        return True

    def retrieve(self) -> tuple[bool, np.ndarray]:
        """-> ``(True, frame)`` of the frame last grabbed, ``(False, None)`` when there is none."""
        if not self._open or self._pos == 0:
            return False, _NO_FRAME
        return True, self.frame(self._pos - 1)

    def read(self) -> tuple[bool, np.ndarray]:
        """-> ``(True, (H, W, 3) uint8 frame)`` of the next frame, ``(False, None)`` at the end."""
        if not self.grab():
            return False, _NO_FRAME
        return self.retrieve()

    def get(self, prop: int) -> float:
        """A cv2 ``CAP_PROP_*`` value; 0.0 for properties a raw file does not have (as cv2 does)."""
        values = {
            cv2.CAP_PROP_FRAME_COUNT: float(self.frames),
            cv2.CAP_PROP_FPS: self.fps,
            cv2.CAP_PROP_FRAME_WIDTH: float(self.width),
            cv2.CAP_PROP_FRAME_HEIGHT: float(self.height),
            cv2.CAP_PROP_FOURCC: _FOURCC_CODE,
            cv2.CAP_PROP_POS_FRAMES: float(self._pos),
            cv2.CAP_PROP_POS_MSEC: 1000.0 * max(self._pos - 1, 0) / self.fps,
        }
        return values.get(prop, 0.0)

    def set(self, prop: int, value: float) -> bool:
        """Only ``CAP_PROP_POS_FRAMES`` can be set (clamped to ``[0, frames]``); False for anything else."""
        if prop != cv2.CAP_PROP_POS_FRAMES or not self._open:
            return False
        self._pos = int(min(max(round(value), 0), self.frames))
        return True

    def release(self) -> None:
        self._open = False
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> RawVideoReader:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()


def is_raw_video(path: Path) -> bool:
    """True for a ``.rawv`` file name (by extension; the header is checked on opening)."""
    return Path(path).suffix.lower() == EXTENSION
