"""Plots written when a take fails, so a person can see why: its pulse signals, or its tracking coverage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # a bare Figure renders to files without pyplot or a GUI backend

from rig.figures import save_png
from rig.sync.signals import load_signal


def _brightness(rows: np.ndarray) -> np.ndarray:
    """(N, ...) per-frame reductions -> (N,) mean level (a region's grey mean, or the brightest grid cells)."""
    flat = rows.reshape(len(rows), -1).astype(np.float32)
    if rows.ndim == 2:  # grid cells without a region: the cells that change most hold the light
        spread = flat.max(axis=0) - np.median(flat, axis=0)
        cells = np.argsort(spread)[-4:]
        return flat[:, cells].mean(axis=1)
    return flat.mean(axis=1)


def signal_plot(signals: dict[str, Path], path: Path, title: str = "") -> Path:
    """Each stream's saved pulse-light reductions -> a PNG of its brightness over time (frames)."""
    fig = Figure(figsize=(11, 2.6 * max(len(signals), 1)), layout="constrained")
    for k, (cam, file) in enumerate(sorted(signals.items())):
        rows, fps, _ = load_signal(file)
        ax = fig.add_subplot(len(signals), 1, k + 1)
        ax.plot(np.arange(len(rows)), _brightness(rows), lw=0.8)
        ax.set_title(f"{cam}: pulse-light region brightness ({fps:g} fps)")
        ax.set_xlabel("video frame")
        ax.set_ylabel("grey level")
    if title:
        fig.suptitle(f"{title}: failed (pulse signals)")
    save_png(fig, path, dpi=90)
    return path


def track_coverage_plot(track_csv: Path, path: Path) -> Path:
    """A track CSV -> a PNG of which frames were measured (and how well) over time."""
    from rig.groundtruth.io import load_track_csv

    t = load_track_csv(track_csv)
    fig = Figure(figsize=(11, 3), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    ax.fill_between(t.frame, 0, t.valid.astype(float), step="mid", alpha=0.5, label="measured")
    ax.plot(t.frame, t.markers / max(int(t.markers.max()), 1), lw=0.6, label="markers used (share)")
    ax.set_xlabel("ceiling frame")
    ax.set_title(f"{track_csv}: {int(t.valid.sum())} of {len(t.frame)} frames measured")
    ax.legend(loc="upper right")
    save_png(fig, path, dpi=90)
    return path
