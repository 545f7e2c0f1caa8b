"""A one-page picture of a tracked take: the path in the room and, frame by frame, what was measured."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # a bare Figure renders to files without pyplot or a GUI backend
from matplotlib.ticker import LogFormatter, LogLocator

from rig.figures import save_png, set_title
from rig.groundtruth.io import REASONS, TrackResult


class _PlainLogFormatter(LogFormatter):
    """A log axis's labels as plain numbers (0.01, 0.2, 5), on the ticks matplotlib's default labels."""

    def _num_to_string(self, x: float, vmin: float, vmax: float) -> str:
        return f"{x:g}"


def plot_track(track: TrackResult, room_size_m: tuple[float, float], path: Path, title: str = "") -> None:
    """Write a PNG: the x-y path over the room outline, and per frame markers used, error and validity."""
    W, D = room_size_m
    frames = np.arange(len(track))
    # Fixed margins, not a layout engine: constrained layout measured every tick label (twice) and took about half
    # of the plot's CPU, in the serial tail of `rig process`; these margins leave the same room round the text.
    fig = Figure(figsize=(11, 7))
    grid = fig.add_gridspec(3, 2, width_ratios=[1.1, 1.0], left=0.065, right=0.985, bottom=0.075, top=0.955,
                            wspace=0.16, hspace=0.22)
    ax = fig.add_subplot(grid[:, 0])
    ax.plot([0, W, W, 0, 0], [0, 0, D, D, 0], color="0.3", lw=1)
    xy = track.position_room_m[:, :2]
    ok = track.valid
    ax.plot(xy[:, 0], xy[:, 1], color="0.8", lw=0.8, zorder=1)
    points = ax.scatter(xy[ok, 0], xy[ok, 1], c=frames[ok], s=4, cmap="viridis", zorder=2)
    has_pose = np.isfinite(xy[:, 0]) & ~ok
    ax.scatter(xy[has_pose, 0], xy[has_pose, 1], marker="x", s=14, color="tab:red", zorder=3,
               label="pose not accepted")
    fig.colorbar(points, ax=ax, label="frame", shrink=0.7)
    ax.set(xlabel="x (m, along the relay wall)", ylabel="y (m, into the room)", aspect="equal",
           xlim=(-0.1, W + 0.1), ylim=(-0.1, D + 0.1))
    set_title(ax, f"{title}: {int(ok.sum())}/{len(track)} frames measured")
    if has_pose.any():
        ax.legend(loc="upper right", fontsize=8)

    a1 = fig.add_subplot(grid[0, 1])
    a1.step(frames, track.detected.sum(axis=1), where="mid", color="0.5", lw=0.8, label="detected")
    a1.step(frames, track.markers, where="mid", color="tab:blue", lw=1, label="used")
    a1.set(ylabel="markers", ylim=(-0.2, track.detected.shape[1] + 0.5))
    a1.legend(fontsize=8, loc="lower right")
    a2 = fig.add_subplot(grid[1, 1], sharex=a1)
    a2.plot(frames, track.reproj_px, ".", ms=2, color="tab:orange")
    a2.set(ylabel="reprojection (px)", yscale="log")
    # Plain-text labels (0.01, 0.1, minor ones where a decade has too few): the default's 10^x mathtext made the
    # plot build a mathtext parser, a fifth of its CPU.
    a2.yaxis.set_major_formatter(_PlainLogFormatter(labelOnlyBase=False))
    a2.yaxis.set_minor_formatter(_PlainLogFormatter(labelOnlyBase=False))
    # Minor ticks at 2 and 5 of each decade, not at all eight: each tick is a few artists to build and lay out,
    # and the plot is drawn in the serial tail of `rig process` (23 of the plot's ~100 ticks were these).
    a2.yaxis.set_minor_locator(LogLocator(subs=(2.0, 5.0)))
    a3 = fig.add_subplot(grid[2, 1], sharex=a1)
    for upper in (a1, a2):  # the shared frame axis labelled once, under the lowest panel (fewer labels to lay out)
        upper.tick_params(labelbottom=False)
    for code, name in enumerate(REASONS):
        if name and np.any(track.reason == code):
            a3.plot(frames[track.reason == code], np.full(int(np.sum(track.reason == code)), code), "|", ms=10,
                    label=name)
    a3.plot(frames[ok], np.zeros(int(ok.sum())), "|", ms=10, color="tab:green", label="measured")
    shown = [code for code, name in enumerate(REASONS) if name and np.any(track.reason == code)]
    # Headroom above the highest row for the legend's rows, which would otherwise hide the frames of that reason.
    legend_rows = (len(shown) + 1 + 2) // 3  # the reasons and "measured", three to a row
    a3.set(xlabel="frame", yticks=[], ylabel="status", ylim=(-1.0, max(shown, default=0) + 1.0 + 1.2 * legend_rows))
    a3.legend(fontsize=7, loc="upper right", ncol=3)
    save_png(fig, path, dpi=110)
