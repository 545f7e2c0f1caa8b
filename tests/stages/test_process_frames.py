"""The clip frames `rig process` writes equal those of the plain path (every wall frame decoded one by one with
cv2, cropped, area-averaged and rounded), byte for byte; the wall pass's digest taken while writing is the file's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from nlos_core.digest import hash_bytes_of
from nlos_core.provenance import read_record
from rig.media.video import iter_frames, probe_video
from rig.package.dataset import SUBSET
from rig.package.frames import quantize_frames, wall_transform
from rig.session.manifest import load_session


def test_clip_frames_equal_the_plain_decode_byte_for_byte(processed_example: tuple[Path, Path]) -> None:
    session, dataset = processed_example
    sess = load_session(session)
    video = sess.path(sess.takes[0].wall)
    info = probe_video(video)
    transform = wall_transform(sess.cameras.wall, 128, (info.width, info.height))
    clips = json.loads((dataset / "manifest.json").read_text())["clips"]
    assert clips
    for clip in clips:
        a, b = clip["wall_frames"]
        plain = np.stack([quantize_frames(transform(f)) for _, f in iter_frames(video, a, b)])  # (T, S, S, 3)
        want = np.ascontiguousarray(np.transpose(plain, (3, 0, 1, 2)))
        got = np.load(dataset / SUBSET / clip["id"] / "video_128.npy")
        assert got.dtype == np.uint8 and got.shape == want.shape
        assert got.tobytes() == want.tobytes()


def test_the_wall_frames_digest_taken_while_writing_is_the_files(processed_example: tuple[Path, Path]) -> None:
    session, _ = processed_example
    folder = session / "processed" / "take01"
    rec = read_record(folder, "wall")
    assert rec is not None
    assert rec.outputs["wall_frames"] == "sha256:" + hash_bytes_of(folder / "wall_frames.npy")
