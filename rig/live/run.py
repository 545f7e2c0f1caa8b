"""Live tracking loop: preprocessed frames -> an online tracker -> positions printed and streamed to a CSV.

The track CSV has a header and one row per tracked frame (the warm-up frames have no row):
``frame,t_s,x_m,y_m,x_route,y_route``: the source frame number, its time from the source's frame 0, the position
in metres (empty without a room size) and in route units (x / W, y / D, what the model outputs).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nlos_core.atomic import commit_partial, discard_partial, partial_path
from nlos_core.errors import MediaError
from rig.figures import save_png
from rig.live.frames import LiveFrame

log = logging.getLogger(__name__)

CSV_HEADER = "frame,t_s,x_m,y_m,x_route,y_route"


@dataclass(frozen=True)
class LiveResult:
    """What a live run produced: ``track`` (N, 6) rows as in the CSV (NaN where no metres), counts and time."""

    track: np.ndarray
    frames_in: int
    seconds: float
    interrupted: bool

    @property
    def fps(self) -> float:
        return self.frames_in / self.seconds if self.seconds > 0 else 0.0


class TrackCsv:
    """Streams track rows to ``path`` under its partial name, moved to ``path`` (durably) by :meth:`close`.

    Rows are visible in the partial file as they arrive; only a closed track appears under the final name.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._tmp = partial_path(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self._tmp, "w", encoding="utf-8", newline="\n")  # noqa: SIM115 (closed in close())
            self._f.write(CSV_HEADER + "\n")
        except OSError as exc:
            discard_partial(self._tmp)
            raise MediaError(f"{self.path}: cannot be written ({exc.strerror or exc})") from exc

    def write(self, row: np.ndarray) -> None:
        frame, t_s, x_m, y_m, xr, yr = row
        metres = "," if np.isnan(x_m) else f"{x_m:.4f},{y_m:.4f}"
        try:
            self._f.write(f"{int(frame)},{t_s:.4f},{metres},{xr:.6f},{yr:.6f}\n")
        except OSError as exc:
            raise MediaError(f"{self.path}: cannot be written ({exc.strerror or exc})") from exc

    def close(self) -> None:
        """Complete the file (also after an interrupt: the rows so far are a valid track)."""
        if self._f.closed:
            return
        try:
            self._f.close()
        except OSError as exc:
            discard_partial(self._tmp)
            raise MediaError(f"{self.path}: cannot be written ({exc.strerror or exc})") from exc
        commit_partial(self._tmp, self.path)


def run_live(tracker: Any, frames: Iterator[LiveFrame], *, room_size_m: tuple[float, float] | None = None,
             csv_path: Path | None = None, prepare: Callable[[np.ndarray], Any] | None = None,
             echo: Callable[[str], None] | None = print, every: int = 1, progress: bool = True) -> LiveResult:
    """Push every frame through ``tracker`` (:class:`model.live.OnlineTracker`) -> the track; Ctrl-C ends it cleanly.

    ``prepare`` maps each (3, S, S) uint8 image to what the tracker takes (default: itself); ``echo`` gets a line
    per ``every``-th position (None: silent). The CSV is written as positions arrive and completed at the end,
    after an interrupt too (no file when the source gave no frame).
    """
    from tqdm import tqdm

    scale = None if room_size_m is None else np.asarray(room_size_m, dtype=np.float64)
    writer: TrackCsv | None = None  # created at the first frame: a source that fails to open leaves no file
    source: dict[int, tuple[int, float]] = {}  # tracker frame index -> (source frame, t_s), until its position
    rows: list[np.ndarray] = []
    bar = tqdm(desc="live", unit="frame", disable=not progress, dynamic_ncols=True)
    say = tqdm.write if progress else echo

    def emit(ready: list[tuple[int, np.ndarray]]) -> None:
        for k, pos in ready:
            frame, t_s = source.pop(k)
            xy = pos.astype(np.float64)
            m = xy * scale if scale is not None else np.full(2, np.nan)
            row = np.array([frame, t_s, m[0], m[1], xy[0], xy[1]])
            rows.append(row)
            if writer is not None:
                writer.write(row)
            if echo is not None and say is not None and every > 0 and len(rows) % every == 0:
                where = f"x {m[0]:7.3f} m  y {m[1]:7.3f} m" if scale is not None else \
                    f"x {xy[0]:.4f}  y {xy[1]:.4f} (route units)"
                say(f"frame {frame:6d}  t {t_s:8.3f} s  {where}")

    t0 = time.perf_counter()
    n = 0
    interrupted = False
    try:
        for lf in frames:
            if writer is None and csv_path is not None:
                writer = TrackCsv(csv_path)
            if n >= tracker.warmup:  # warm-up frames get no position
                source[n] = (lf.frame, lf.t_s)
            n += 1
            emit(tracker.push(prepare(lf.image) if prepare is not None else lf.image))
            bar.update(1)
            if n % 25 == 0:
                elapsed = time.perf_counter() - t0
                bar.set_postfix_str(f"{n / elapsed:.1f} fps, {len(rows)} positions"
                                    + (" (warming up)" if n <= tracker.warmup else ""))
    except KeyboardInterrupt:
        interrupted = True
        log.warning("interrupted after %d frames: writing the %d positions so far", n, len(rows))
    finally:
        close = getattr(frames, "close", None)
        if close is not None:
            close()  # release the camera / decoder
        try:
            emit(tracker.flush())
        finally:
            bar.close()
            if writer is not None:
                writer.close()
    seconds = time.perf_counter() - t0
    track = np.stack(rows) if rows else np.zeros((0, 6))
    return LiveResult(track, n, seconds, interrupted)


def plot_track(track: np.ndarray, path: Path, room_size_m: tuple[float, float] | None, title: str = "") -> None:
    """(N, 6) track rows -> PNG: the trajectory in the room (metres, or route units), coloured by time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    if room_size_m is not None:
        W, D = room_size_m
        xy = track[:, 2:4]
        unit = "m"
    else:
        W, D = 1.0, 1.0
        xy = track[:, 4:6]
        unit = "route units"
    ax.add_patch(plt.Rectangle((0, 0), W, D, fill=False, ec="0.3", lw=0.8))
    if len(xy) > 1:
        seg = np.stack([xy[:-1], xy[1:]], axis=1)
        lc = LineCollection(list(seg), cmap="viridis", linewidths=2.0)
        lc.set_array(track[1:, 1])
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="t (s)", shrink=0.8)
    if len(xy):
        ax.plot(*xy[0], marker="*", ms=12, color="black", ls="none", label="first position")
        ax.legend(loc="upper right", fontsize=8)
        lo = np.minimum(xy.min(axis=0), 0.0)
        hi = np.maximum(xy.max(axis=0), [W, D])
    else:
        lo, hi = np.zeros(2), np.array([W, D])
    pad = 0.03 * (hi - lo)
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
    ax.set_aspect("equal")
    ax.set_xlabel(f"x ({unit})")
    ax.set_ylabel(f"y ({unit})")
    ax.set_title(title or f"live track: {len(track)} positions", fontsize=10)
    fig.tight_layout()
    try:
        save_png(fig, path, dpi=110)
    finally:
        plt.close(fig)
