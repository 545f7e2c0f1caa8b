"""The project's figures (PNG): one way to write them and to title their panels, each chosen for its cost (the track
and sync plots are most of the serial tail's CPU of `rig process` after the sync itself)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nlos_core.atomic import atomic_path

#: zlib level 1, not 6: the same picture, ~10 % larger, encoded ~4x faster.
FAST_PNG = {"compress_level": 1}


def save_png(fig: Any, path: Path, dpi: int) -> None:
    """Write a matplotlib Figure to ``path`` as a PNG, atomically (a partial file never has the name)."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png", pil_kwargs=FAST_PNG)


def set_title(ax: Any, text: str, **kwargs: Any) -> None:
    """Title an Axes just above its top edge, where matplotlib puts it when nothing is drawn above the axes (as in
    these plots): given the place, matplotlib does not measure every tick label to look for one, a fifth of the
    sync plot's CPU."""
    ax.set_title(text, y=1.0, **kwargs)
