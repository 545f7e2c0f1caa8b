"""Reading packaged clips: shapes and errors, splits from the manifest (never random), deterministic windows."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
from torch.utils.data import DataLoader, DistributedSampler

from model.data import ClipWindows, load_clip, splits
from model.errors import ModelInputError
from model.train import _EpochKeys
from tests.conftest import SYNTH_FRAMES, SYNTH_SIZE, SYNTH_TAKES

REPO = Path(__file__).resolve().parents[3]


def test_load_clip_gives_the_contract_arrays(synthetic_dataset: Path) -> None:
    folder = synthetic_dataset / "real-shot" / "0002"
    clip = load_clip(folder)
    assert clip.video.dtype == np.uint8 and clip.video.shape == (3, SYNTH_FRAMES, SYNTH_SIZE, SYNTH_SIZE)
    assert clip.route.dtype == np.float32 and clip.route.shape == (SYNTH_FRAMES, 2)
    assert clip.map_size.tolist() == [4.0, 3.0]
    mat = scipy.io.loadmat(folder / "route.mat")
    assert np.allclose(clip.route, mat["route"])
    # The blob is brightest where the route says the person is.
    t = 5
    y, x = np.unravel_index(np.argmax(clip.video[0, t].astype(float)), clip.video.shape[2:])
    assert abs(x / SYNTH_SIZE - clip.route[t, 0]) < 0.06 and abs(y / SYNTH_SIZE - clip.route[t, 1]) < 0.06


def test_load_clip_errors_name_the_file_and_key(synthetic_dataset: Path, tmp_path: Path) -> None:
    folder = tmp_path / "0000"
    shutil.copytree(synthetic_dataset / "real-shot" / "0000", folder)
    route = scipy.io.loadmat(folder / "route.mat")["route"]
    scipy.io.savemat(folder / "route.mat", {"route": route})
    with pytest.raises(ModelInputError, match=r"route\.mat: key 'map_size' is missing"):
        load_clip(folder)
    scipy.io.savemat(folder / "route.mat", {"route": route[:-1], "map_size": np.array([[4.0, 3.0]])})
    with pytest.raises(ModelInputError, match=rf"video_128\.npy: {SYNTH_FRAMES} frames but route\.mat has"):
        load_clip(folder)
    scipy.io.savemat(folder / "route.mat", {"route": route[:, :1], "map_size": np.array([[4.0, 3.0]])})
    with pytest.raises(ModelInputError, match=r"key 'route': expected shape \(T, 2\)"):
        load_clip(folder)
    (folder / "video_128.npy").unlink()
    scipy.io.savemat(folder / "route.mat", {"route": route, "map_size": np.array([[4.0, 3.0]])})
    with pytest.raises(FileNotFoundError, match=r"video_128\.npy: video file not found"):
        load_clip(folder)
    np.save(folder / "video_128.npy", np.zeros((SYNTH_FRAMES, 3, 8, 8), dtype=np.float32))
    with pytest.raises(ModelInputError, match=r"expected uint8 of shape \(3, T, H, W\)"):
        load_clip(folder)


def test_splits_follow_the_manifest_by_take(synthetic_dataset: Path) -> None:
    s = splits(synthetic_dataset)
    assert s == {"train": ["0000", "0001", "0002", "0003"], "val": ["0004"], "test": ["0005"]}
    manifest = json.loads((synthetic_dataset / "manifest.json").read_text())
    take_split: dict[str, set[str]] = {}
    for clip in manifest["clips"]:
        take_split.setdefault(clip["take"], set()).add(next(k for k, v in s.items() if clip["id"] in v))
    assert all(len(v) == 1 for v in take_split.values())  # no take straddles two splits
    assert len(SYNTH_TAKES) == sum(len(v) for v in s.values())


def test_splits_are_the_same_in_another_process(synthetic_dataset: Path, tmp_path: Path) -> None:
    bare = tmp_path / "public"
    shutil.copytree(synthetic_dataset, bare, ignore=shutil.ignore_patterns("manifest.json"))
    code = ("import json, sys; from model.data import splits; "
            "print(json.dumps([splits(sys.argv[1]), splits(sys.argv[2])]))")
    other = subprocess.run([sys.executable, "-c", code, str(synthetic_dataset), str(bare)], cwd=REPO, check=True,
                           capture_output=True, text=True, env={**os.environ, "PYTHONHASHSEED": "random"}).stdout
    assert json.loads(other) == [splits(synthetic_dataset), splits(bare)]


def test_public_layout_without_manifest_splits_by_folder_ranges(synthetic_dataset: Path, tmp_path: Path) -> None:
    bare = tmp_path / "public"
    shutil.copytree(synthetic_dataset, bare, ignore=shutil.ignore_patterns("manifest.json"))
    for i in range(6, 10):  # ten clips: 8 / 1 / 1 in folder order
        shutil.copytree(bare / "real-shot" / "0000", bare / "real-shot" / f"{i:04d}")
    s = splits(bare)
    ids = [f"{i:04d}" for i in range(10)]
    assert s == {"train": ids[:8], "val": ids[8:9], "test": ids[9:]}
    split_file = tmp_path / "split.yaml"
    split_file.write_text("train: ['0000-0006']\nval: ['0007', '0008']\ntest: ['0009']\n")
    assert splits(bare, split_file) == {"train": ids[:7], "val": ids[7:9], "test": ids[9:]}
    split_file.write_text("train: ['0000-0006']\nval: ['0006']\n")
    with pytest.raises(ModelInputError, match=r"split\.yaml: clip 0006 is in both train and val"):
        splits(bare, split_file)
    split_file.write_text("train: ['0000-0010']\n")
    with pytest.raises(FileNotFoundError, match="train clip 0010 has no folder"):
        splits(bare, split_file)
    split_file.write_text("training: ['0000']\n")
    with pytest.raises(ModelInputError, match="training: unknown split"):
        splits(bare, split_file)


def test_windows_are_deterministic_per_seed_and_epoch(synthetic_dataset: Path) -> None:
    ds = ClipWindows(synthetic_dataset, "train", window=10, image_size=32, seed=5)
    assert len(ds) == 4
    frames, route = ds[1]
    assert frames.shape == (10, 3, 32, 32) and frames.dtype == torch.float32 and route.shape == (10, 2)
    assert frames.min().item() >= 0.0 and frames.max().item() <= 1.0
    s = ds.start(1)
    clip = load_clip(synthetic_dataset / "real-shot" / "0001")
    assert torch.equal(route, torch.from_numpy(clip.route[s:s + 10]))
    # Area resize of 64 -> 32 is the mean of 2 x 2 blocks.
    full = torch.from_numpy(clip.video[:, s:s + 10].astype(np.float32) / 255).permute(1, 0, 2, 3)
    assert torch.allclose(frames, torch.nn.functional.avg_pool2d(full, 2), atol=1e-6)
    again = ClipWindows(synthetic_dataset, "train", window=10, image_size=32, seed=5)
    starts = [[ds.start(i, e) for i in range(4)] for e in range(6)]
    assert starts == [[again.start(i, e) for i in range(4)] for e in range(6)]
    assert len({tuple(r) for r in starts}) > 1  # a new window each epoch
    ds.set_epoch(3)
    assert torch.equal(ds[2][1], ds[(3, 2)][1])
    other_seed = ClipWindows(synthetic_dataset, "train", window=10, seed=6)
    assert [[other_seed.start(i, e) for i in range(4)] for e in range(6)] != starts
    val = ClipWindows(synthetic_dataset, "val", window=SYNTH_FRAMES, random=False)
    assert val.start(0, 7) == 0 and val[0][0].shape == (SYNTH_FRAMES, 3, SYNTH_SIZE, SYNTH_SIZE)


def test_worker_processes_load_the_same_windows(synthetic_dataset: Path) -> None:
    ds = ClipWindows(synthetic_dataset, "train", window=8, image_size=16, seed=1, windows_per_clip=2)
    keys = [(4, i) for i in range(len(ds))]
    loader = DataLoader(ds, batch_size=3, sampler=keys, num_workers=2)
    frames = torch.cat([f for f, _ in loader])
    assert torch.equal(frames, torch.stack([ds[k][0] for k in keys]))
    # The trainer's sampler: persistent workers still see each new epoch's windows.
    sampler = DistributedSampler(ds, num_replicas=1, rank=0, shuffle=True, seed=1)
    loader = DataLoader(ds, batch_size=4, sampler=_EpochKeys(sampler), num_workers=1, persistent_workers=True)
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        order = list(sampler)
        routes = torch.cat([r for _, r in loader])
        assert torch.equal(routes, torch.stack([ds[(epoch, i)][1] for i in order]))
    assert ds.clip_index(5) == 1 and torch.equal(ds[(4, 5)][1][0], ds[(4, 5)][1][0])
    assert [ds.start(5, e) for e in range(8)] != [ds.start(1, e) for e in range(8)]  # own windows


def test_a_window_longer_than_a_clip_is_refused(synthetic_dataset: Path) -> None:
    with pytest.raises(ModelInputError, match=rf"0000: {SYNTH_FRAMES} frames, fewer than the window of 40"):
        ClipWindows(synthetic_dataset, "train", window=40)
