"""Datasets in the packaged layout for the trainer's tests.

- ``synthetic_dataset``: six short clips written here with numpy/scipy in the contract layout: a bright blob
  on the wall at the walker's (smoothly wandering) position, so the frames carry the route. Splits by take
  in manifest.json: takes A, B (clips 0000-0003) train, take C (0004) val, take D (0005) test.
- ``example_dataset``: the committed (simulator-recorded) example session packaged by ``rig process`` into
  clips of 50 frames (five clips, one take, so all in train).
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch

SYNTH_FRAMES = 24
SYNTH_SIZE = 64
SYNTH_TAKES = (("A", "train"), ("A", "train"), ("B", "train"), ("B", "train"), ("C", "val"), ("D", "test"))


@pytest.fixture(autouse=True)
def _one_thread() -> Iterator[None]:
    """Two shared cores: one torch thread per test process keeps the steps fast and repeatable."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def synthetic_route(rng: np.random.Generator, frames: int) -> np.ndarray:
    """(T, 2) route in (0.15, 0.85): a smooth wander (velocity random walk, reflected at the edges)."""
    p = rng.uniform(0.3, 0.7, 2)
    v = rng.normal(0, 0.02, 2)
    out = np.empty((frames, 2))
    for t in range(frames):
        v = 0.8 * v + rng.normal(0, 0.01, 2)
        p = p + v
        for k in range(2):
            if not 0.15 < p[k] < 0.85:
                v[k] = -v[k]
                p[k] = np.clip(p[k], 0.15, 0.85)
        out[t] = p
    return out


def write_clip(folder: Path, route: np.ndarray, size: int, rng: np.random.Generator,
               map_size: tuple[float, float] = (4.0, 3.0)) -> None:
    """Clip folder in the contract layout: video_128.npy (3, T, S, S) uint8 and route.mat (route, map_size)."""
    folder.mkdir(parents=True)
    T = route.shape[0]
    yy, xx = np.mgrid[0:size, 0:size] / size
    video = np.empty((3, T, size, size), dtype=np.uint8)
    for t, (x, y) in enumerate(route):
        blob = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * 0.08**2))
        img = 30 + 180 * blob + rng.normal(0, 2, (size, size))
        for c, gain in enumerate((1.0, 0.9, 0.8)):
            video[c, t] = np.clip(img * gain, 0, 255).astype(np.uint8)
    np.save(folder / "video_128.npy", video)
    scipy.io.savemat(folder / "route.mat", {"route": route, "map_size": np.array([map_size], dtype=np.float64)})


def write_synthetic_dataset(root: Path, seed: int = 3, frames: int = SYNTH_FRAMES, size: int = SYNTH_SIZE) -> Path:
    rng = np.random.default_rng(seed)
    clips = []
    for i, (take, split) in enumerate(SYNTH_TAKES):
        cid = f"{i:04d}"
        write_clip(root / "real-shot" / cid, synthetic_route(rng, frames), size, rng)
        clips.append({"id": cid, "split": split, "session": "synthetic", "take": take, "frames": frames})
    manifest = {"format": "NLOS-Track real-shot", "clips": clips,
                "splits": {s: [c["id"] for c in clips if c["split"] == s] for s in ("train", "val", "test")}}
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return root


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Six clips of 24 frames at 64 x 64 (read-only: copy before changing)."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("synthetic") / "dataset")


@pytest.fixture(scope="session")
def example_dataset(example_session: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The example session packaged by `rig process` into 50-frame clips (read-only)."""
    from rig.cli import main

    root = tmp_path_factory.mktemp("example")
    session = root / "example"
    shutil.copytree(example_session, session)  # with processed/: tracking and sync are reused
    dataset = root / "dataset"
    code = main(["process", "-q", "--no-report", str(session), "--out", str(dataset), "--min-markers", "3",
                 "--clip-frames", "50"])
    assert code == 0
    return dataset
