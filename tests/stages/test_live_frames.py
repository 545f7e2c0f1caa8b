"""`rig live` preprocesses the wall frames exactly as `rig process` packaged them (``example_dataset``, made once per
run)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rig.live.frames import video_frames
from rig.session.manifest import load_session


def test_frames_are_the_packaged_clip_frames(example_session: Path, example_dataset: Path) -> None:
    # example_dataset: `rig process --min-markers 3 --clip-frames 50` of the example session.
    dataset = example_dataset
    clip = json.loads((dataset / "manifest.json").read_text())["clips"][-1]
    a, b = clip["wall_frames"]
    video = np.load(dataset / "real-shot" / str(clip["id"]) / "video_128.npy")
    sess = load_session(example_session)
    live = [f.image for f in video_frames(sess.path(sess.take("take01").wall), spec=sess.cameras.wall)]
    assert video.shape == (3, b - a, 128, 128)
    np.testing.assert_array_equal(np.stack(live[a:b], axis=1), video)
