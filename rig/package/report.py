"""A quick-look page per packaged take: the route with gaps and fills, the clips, wall frames and differences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # a bare Figure renders to files without pyplot or a GUI backend

from rig.figures import save_png
from rig.package.take import TakeResult
from rig.session.manifest import Session


def take_report(sess: Session, take: str, result: TakeResult, path: Path, clip_frames: np.ndarray
                ) -> None:
    """Write a PNG: route in the room (measured, filled, missing), clips over time, and differences of clip frames.

    ``clip_frames``: the take's wall frames as clips store them, ``(N, S, S, 3)`` RGB, uint8 (the wall pass's output,
    so the report decodes nothing).
    """
    W, D = sess.room_size_m
    fig = Figure(figsize=(13, 8), layout="constrained")
    grid = fig.add_gridspec(2, 4)
    ax = fig.add_subplot(grid[:, :2])
    ax.plot([0, W, W, 0, 0], [0, 0, D, D, 0], color="0.3", lw=1)
    r = result.route
    ok = r.usable & ~r.interpolated
    ax.plot(r.xyz_m[:, 0], r.xyz_m[:, 1], color="0.75", lw=0.8)
    ax.scatter(r.xyz_m[ok, 0], r.xyz_m[ok, 1], s=3, color="tab:blue", label="measured")
    ax.scatter(r.xyz_m[r.interpolated, 0], r.xyz_m[r.interpolated, 1], s=10, color="tab:orange", label="filled")
    for entry in result.entries:
        a, b = entry["wall_frames"]
        ax.plot(r.xyz_m[a:b, 0], r.xyz_m[a:b, 1], lw=2, alpha=0.4)
    ax.set(aspect="equal", xlim=(-0.1, W + 0.1), ylim=(-0.1, D + 0.1), xlabel="x (m)", ylabel="y (m)",
           title=f"{sess.label}/{take}: {len(result.entries)} clip(s), route at wall frames")
    ax.legend(loc="upper right", fontsize=8)

    t_ax = fig.add_subplot(grid[0, 2:])
    frames = np.arange(result.wall_frames)
    t_ax.fill_between(frames, 0, r.usable.astype(float), step="mid", color="tab:blue", alpha=0.3, label="usable")
    t_ax.fill_between(frames, 0, r.interpolated.astype(float), step="mid", color="tab:orange", alpha=0.8,
                      label="filled")
    t_ax.axvspan(*result.window, color="tab:green", alpha=0.1, label="between the marks")
    for entry in result.entries:
        a, b = entry["wall_frames"]
        t_ax.plot([a, b], [1.1, 1.1], lw=4)
    t_ax.set(xlabel="wall frame", yticks=[], ylim=(0, 1.3), title="clips (bars), usable and filled frames")
    t_ax.legend(fontsize=7, loc="lower right", ncol=3)

    a0, a1 = result.window
    picks = [a0 + (a1 - a0) * k // 3 for k in (1, 2)] if a1 > a0 + 4 else []
    for k, p in enumerate(picks):
        if p + 2 < len(clip_frames):
            img_ax = fig.add_subplot(grid[1, 2 + k])
            diff = (np.asarray(clip_frames[p + 2], np.float32).mean(axis=2)
                    - np.asarray(clip_frames[p], np.float32).mean(axis=2))
            lim = max(float(np.percentile(np.abs(diff), 99.5)), 0.05)
            img_ax.imshow(diff, cmap="RdBu_r", vmin=-lim, vmax=lim)
            img_ax.set(xticks=[], yticks=[])
            img_ax.set_title(f"clip frame {p + 2} - {p}\n(±{lim:.2f} grey levels)", fontsize=9)
    save_png(fig, path, dpi=90)
