"""``rig preview --model RUN``: live NLOS tracking from the wall camera, next to the head board's measured position.

Every wall frame the camera thread reads is offered to a bounded queue (dropped when the tracker falls behind, so
the camera never waits); a tracker thread crops and resizes it exactly as ``rig live`` does
(:func:`rig.live.frames.clip_preprocessor`: packaging's transform), pushes it to the model's online tracker
(:class:`model.live.OnlineTracker`) and keeps the positions in room metres. The head board's position measured by
the ceiling view (the ground truth) is kept beside it, and the running error is the RMS distance between each
model position and the board's position measured closest in time.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.errors import ConfigError
from rig.capture.camera import Frame
from rig.session.manifest import Session

log = logging.getLogger(__name__)

#: Positions kept for the map (about 12 s at 25 fps).
TRACK_LEN = 300


class LiveTracking:
    """The model's online track from the wall frames and the board's measured track; see the module's text."""

    def __init__(self, tracker: Any, sess: Session, *, size_px: int, prepare: Any = None) -> None:
        from rig.live.frames import clip_preprocessor

        self.tracker = tracker
        self.model_name = str(getattr(tracker, "model_name", "model"))
        self.room_m = (float(sess.room_size_m[0]), float(sess.room_size_m[1]))
        w, h = sess.cameras.wall.resolution
        self._prep = clip_preprocessor(sess.cameras.wall, size_px, (int(w), int(h)))
        self._prepare = prepare
        self.queue: queue.Queue[Frame] = queue.Queue(maxsize=8)
        self.dropped = 0
        self.frames_in = 0
        self.lock = threading.Lock()
        self.model_track: deque[tuple[int, float, float]] = deque(maxlen=TRACK_LEN)  # (t_ns, x_m, y_m)
        self.board_track: deque[tuple[int, float, float]] = deque(maxlen=TRACK_LEN)
        self._sq_err: deque[float] = deque(maxlen=TRACK_LEN)
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="preview-tracking", daemon=True)

    def offer(self, frame: Frame) -> None:
        """A wall frame (camera thread): queued for the tracker, or dropped when it is behind (never waits)."""
        try:
            self.queue.put_nowait(frame)
        except queue.Full:
            self.dropped += 1

    def board_seen(self, t_ns: int, xyz_m: list[float] | None) -> None:
        """The head board's room position measured at ``t_ns`` (the ceiling view's analysis)."""
        if xyz_m is None:
            return
        with self.lock:
            if not self.board_track or self.board_track[-1][0] != t_ns:
                self.board_track.append((t_ns, float(xyz_m[0]), float(xyz_m[1])))

    def start(self) -> LiveTracking:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        import torch

        try:
            with torch.no_grad():
                while not self._stop.is_set():
                    try:
                        frame = self.queue.get(timeout=0.2)
                    except queue.Empty:
                        continue
                    image = self._prep(frame.image)
                    if self._prepare is not None:
                        image = self._prepare(image)
                    self.frames_in += 1
                    for _index, xy in self.tracker.push(image):
                        xy = np.asarray(xy, dtype=np.float64).reshape(2) * np.asarray(self.room_m)
                        self._add(frame.t_host_after_ns, float(xy[0]), float(xy[1]))
        except Exception as exc:  # shown on the page; the rest of the preview goes on
            self.error = f"tracking stopped: {exc}"
            log.exception("preview: live tracking failed")

    def _add(self, t_ns: int, x_m: float, y_m: float) -> None:
        with self.lock:
            self.model_track.append((t_ns, x_m, y_m))
            if self.board_track:
                bt, bx, by = min(self.board_track, key=lambda b: abs(b[0] - t_ns))
                if abs(bt - t_ns) < 0.5e9:  # a board position measured within half a second
                    self._sq_err.append((x_m - bx) ** 2 + (y_m - by) ** 2)

    def state(self) -> dict[str, Any]:
        with self.lock:
            err = math.sqrt(sum(self._sq_err) / len(self._sq_err)) if self._sq_err else None
            return {"model": self.model_name, "room_m": list(self.room_m), "frames_in": self.frames_in,
                    "dropped": self.dropped, "error": self.error, "rms_error_m": err,
                    "model_track": [[round(x, 3), round(y, 3)] for _, x, y in self.model_track],
                    "board_track": [[round(x, 3), round(y, 3)] for _, x, y in self.board_track]}


def load_tracking(run: Path, sess: Session, *, size_px: int = 128) -> LiveTracking:
    """A trained run (or checkpoint file) -> its live tracking on this session's wall camera (batch-1 mode, CPU)."""
    from model.checkpoint import load_model
    from model.evaluate import resolve_checkpoint
    from model.live import OnlineTracker

    path = resolve_checkpoint(Path(run))
    net, ckpt = load_model(path, map_location="cpu")
    if getattr(net, "needs_start", False):
        raise ConfigError("command line", "--model", f"{path}: a {getattr(net, 'model_name', 'P-Net')} model needs "
                                                     "the true start position; use rig live --start-m for it")
    tracker = OnlineTracker(net, mode="batch1", device="cpu")
    image_size = ((ckpt.get("config") or {}).get("data") or {}).get("image_size")
    prepare = None
    if image_size is not None and int(image_size) != size_px:
        from model.data import to_frames

        def prepare(img: np.ndarray) -> Any:  # the trainer's resize of (3, S, S) uint8 frames
            return to_frames(img[:, None], int(image_size))[0]

    log.info("preview: tracking with %s from %s", tracker.model_name, path)
    return LiveTracking(tracker, sess, size_px=size_px, prepare=prepare)


def now_ns() -> int:
    return time.monotonic_ns()
