"""A picture of a sync: both pulse signals on one time axis, and each pulse close up with its fit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # a bare Figure renders to files without pyplot or a GUI backend

from rig.figures import save_png, set_title
from rig.sync.fit import StreamSync, SyncResult
from rig.sync.pulses import overlap_fraction


def _normalized(s: StreamSync) -> np.ndarray:
    """(N,) per-frame signal minus its baseline, over the pulses' mean height (1 = fully lit)."""
    det = s.detection
    height = float(np.mean([p.amplitude for p in det.pulses])) if det.pulses else 1.0
    return (s.data.signal.frame_mean - det.baseline) / max(height, 1e-6)


def plot_sync(result: SyncResult, path: Path) -> None:
    """Write a PNG: top, both signals against wall frames; below, each pulse pair close up."""
    wall, ceil = result.wall, result.ceiling
    n = len(wall.detection.pulses)
    rows = 1 + (n + 1) // 2
    height_in = 3.2 + 2.6 * ((n + 1) // 2)
    # Fixed margins (in inches, so any number of pulse rows keeps them), not a layout engine: constrained layout
    # measured every tick label twice and took about half of the plot's CPU, in the serial tail of `rig process`.
    fig = Figure(figsize=(12, height_in))
    bottom_in, top_in, gap_in = 0.55, 0.3, 0.75  # below the last x label, above the first title, between rows
    axes_in = (height_in - bottom_in - top_in - (rows - 1) * gap_in) / rows
    grid = fig.add_gridspec(rows, 2, left=0.055, right=0.99, bottom=bottom_in / height_in, top=1 - top_in / height_in,
                            wspace=0.1, hspace=gap_in / axes_in)
    ax = fig.add_subplot(grid[0, :])
    sw = wall.data.signal
    # Ceiling frames shown at the wall frame of their mid-exposure.
    c_mid = ceil.data.signal.sensor_frame + 0.5
    c_on_wall = (c_mid - result.offset) / result.scale
    ax.plot(sw.sensor_frame + 0.5, _normalized(wall), lw=1, color="tab:blue", label=f"wall ({wall.fps:g} fps)")
    ax.plot(c_on_wall, _normalized(ceil), lw=1, color="tab:orange", label=f"ceiling ({ceil.fps:g} fps, mapped)")
    for u in wall.onsets_sensor:
        ax.axvline(u, color="tab:blue", lw=0.6, ls="--")
    for v in ceil.onsets_sensor:
        ax.axvline((v - result.offset) / result.scale, color="tab:orange", lw=0.6, ls=":")
    ax.set(xlabel="wall frame", ylabel="brightness (pulse height = 1)")
    set_title(ax, f"ceiling = {result.scale:.6f} x wall + {result.offset:.3f}   "
                  f"(drift {result.relative_drift_ppm:+.0f} ppm, residuals "
                  + ", ".join(f"{r:+.3f}" for r in result.residuals) + " frames)")
    ax.legend(loc="upper right", fontsize=8)
    for i in range(n):
        zoom = fig.add_subplot(grid[1 + i // 2, i % 2])
        _zoom(zoom, result, i)
    save_png(fig, path, dpi=100)


def _zoom(ax: object, result: SyncResult, i: int) -> None:
    """One pulse pair: each frame's exposure as a bar at its level, the fitted edges, on wall frames."""
    from matplotlib.axes import Axes

    assert isinstance(ax, Axes)
    u = result.wall.onsets_sensor[i]
    for s, colour, to_wall in ((result.wall, "tab:blue", lambda f: f),
                               (result.ceiling, "tab:orange", lambda f: (f - result.offset) / result.scale)):
        p = s.detection.pulses[i]
        sig = s.data.signal
        y = _normalized(s)
        near = np.abs(to_wall(sig.sensor_frame + 0.5) - u) < 12
        start = sig.sensor_frame[near] + 0.5 - sig.shutter / 2
        # One collection of bars, not a line per frame: a hundred artists made the layout and drawing slow.
        ax.hlines(y[near], to_wall(start), to_wall(start + sig.shutter), color=colour, lw=2.5, capstyle="projecting")
        fine = np.linspace(p.onset - 3, p.end + 3, 400)
        model = overlap_fraction(p.onset, p.end - p.onset, fine - sig.shutter / 2, sig.shutter)
        ax.plot(to_wall(fine), model, color=colour, lw=0.8, alpha=0.6)
        ax.axvspan(to_wall(p.onset - p.onset_uncertainty), to_wall(p.onset + p.onset_uncertainty), color=colour,
                   alpha=0.15)
    ceiling_pulse = result.ceiling.detection.pulses[i]
    set_title(ax, f"pulse {i + 1}: wall onset {u:.3f}, ceiling {result.ceiling.onsets_sensor[i]:.3f} "
                  f"(±{ceiling_pulse.onset_uncertainty:.3f})")
    ax.set(xlabel="wall frame (bars: each frame's exposure and level)", xlim=(u - 4, u + 12))


def plot_signals(streams: tuple[StreamSync, StreamSync], path: Path, title: str) -> None:
    """Write a PNG of both streams' signals when the sync was refused: each stream over its own time axis,
    its baseline and threshold, the pulses found (green) and the bumps rejected (red)."""
    fig = Figure(figsize=(12, 6.4))
    fig.subplots_adjust(left=0.055, right=0.99, bottom=0.08, top=0.9, hspace=0.45)  # fixed: no layout engine
    for row, (name, s) in enumerate(zip(("wall", "ceiling"), streams, strict=True)):
        ax = fig.add_subplot(2, 1, 1 + row)
        sig, det = s.data.signal, s.detection
        t = (sig.sensor_frame + 0.5) / s.fps
        ax.plot(t, sig.frame_mean - det.baseline, lw=1, color="tab:blue" if row == 0 else "tab:orange")
        ax.axhline(det.threshold, color="grey", lw=0.6, ls="--", label=f"threshold {det.threshold:.1f}")
        for p in det.pulses:
            ax.axvspan(p.onset / s.fps, p.end / s.fps, color="tab:green", alpha=0.25)
        for a, b, _ in det.rejected:
            ax.axvspan(a / s.fps, (b + 1) / s.fps, color="tab:red", alpha=0.25)
        ax.set(xlabel=f"{name} time (s, {s.fps:g} fps sensor frames / fps)", ylabel="grey levels over baseline")
        set_title(ax, f"{name}: {len(det.pulses)} pulses (green), {len(det.rejected)} bumps rejected (red); "
                      f"region {list(s.data.roi_px)}" + (" found automatically" if s.data.roi_found else ""))
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle(title[:160] + ("..." if len(title) > 160 else ""), fontsize=9)
    save_png(fig, path, dpi=100)
