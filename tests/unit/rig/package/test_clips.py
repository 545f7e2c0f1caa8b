"""Cutting a take into clips: never across a gap, only between the marks; the stride's default."""

from __future__ import annotations

import numpy as np
import pytest

from rig.package.clips import clip_ranges, walk_window


def test_clip_cutting_never_straddles_a_gap() -> None:
    usable = np.ones(300, dtype=bool)
    usable[120:131] = False
    clips = clip_ranges(usable, (10, 290), 50, 25)
    assert clips and all(usable[a:b].all() for a, b in clips)
    assert all(b <= 120 or a >= 131 for a, b in clips)
    assert all(a >= 10 and b <= 290 for a, b in clips)
    assert walk_window(np.array([20.3, 280.6]), np.array([25.3, 285.6]), 1, 300, 1) == (27, 279)
    with pytest.raises(ValueError, match="start and a stop mark"):
        walk_window(np.array([20.3]), np.array([25.3]), 1, 300)


def test_stride_defaults_to_the_clip_length() -> None:
    from nlos_core.config import load_dataclass
    from rig.package.take import PackageConfig

    assert PackageConfig().stride == 250
    assert load_dataclass(PackageConfig, {"clip_frames": 64}, "options").stride == 64  # not 250: no gaps
    assert load_dataclass(PackageConfig, {"clip_frames": 64, "stride": 32}, "options").stride == 32
