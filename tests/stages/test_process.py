"""What `rig process` made of the committed example session (run once per test run: ``processed_example``): clips
to the contract, routes against the simulator's truth, the manifest and report, clips a public loader and PAC-Net
read."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from rig.package.dataset import SUBSET, read_clip, verify


def test_clips_follow_the_contract(processed_example: tuple[Path, Path]) -> None:
    _, dataset = processed_example
    folders = sorted((dataset / SUBSET).iterdir())
    assert [f.name for f in folders] == ["0000"]
    video, mat = read_clip(folders[0])
    assert video.dtype == np.uint8 and video.shape == (3, 250, 128, 128)
    assert mat["route"].shape == (250, 2) and mat["map_size"].tolist() == [[3.0, 2.5]]
    assert np.all((mat["route"] >= 0) & (mat["route"] <= 1))
    assert np.allclose(mat["route"] * mat["map_size"], mat["route_m"])
    # The public loader's slicing: channels first, then time.
    start = 17
    window = video[:, start:start + 64]
    assert window.shape == (3, 64, 128, 128) and window.std() > 0
    assert verify(dataset) == []


def test_routes_match_ground_truth(processed_example: tuple[Path, Path]) -> None:
    session, dataset = processed_example
    mat = scipy.io.loadmat(dataset / SUBSET / "0000" / "route.mat")
    source = json.loads(str(mat["source"][0]))
    a, b = source["wall_frames"]
    with (session / "truth" / "take01" / "wall.csv").open(newline="") as fh:
        truth = np.array([[float(r["x_m"]), float(r["y_m"])] for r in csv.DictReader(fh)])[a:b]
    err_mm = 1000 * np.linalg.norm(mat["route_m"] - truth, axis=1)
    # Within the tracking target (RMS 2 mm, max 6 mm); measured 0.9 mm RMS, 5.5 mm max. The example fires
    # trains of three pulses at each mark: with single pulses the ceiling's 0.35 shutter would leave the
    # sync +-0.3 frames uncertain, about 3 mm RMS here.
    assert np.sqrt(np.mean(err_mm ** 2)) <= 2.0 and err_mm.max() <= 6.0, (err_mm.mean(), err_mm.max())
    # Only frames strictly between the start and stop marks (three pulses each).
    sync = json.loads((session / "processed" / "take01" / "sync.json").read_text())
    assert len(sync["wall"]["pulse_onsets"]) == 6
    assert a >= sync["wall"]["pulse_ends"][2] + 1 and b <= sync["wall"]["pulse_onsets"][3] - 1


def test_manifest_and_report(processed_example: tuple[Path, Path]) -> None:
    _, dataset = processed_example
    manifest = json.loads((dataset / "manifest.json").read_text())
    clip = manifest["clips"][0]
    assert clip["session"] == "example" and clip["take"] == "take01" and clip["frames"] == 250
    assert set(clip["sha256"]) == {"video_128.npy", "route.mat"}
    assert manifest["config"]["clip_frames"] == 250 and manifest["config"]["tracking"]["min_markers"] == 3
    assert manifest["splits"][clip["split"]] == ["0000"]
    assert clip["tracking"]["measured"] > 300 and "nlos-rig" in manifest["software"]
    assert (dataset / "reports" / "example_take01.png").stat().st_size > 20_000


@pytest.mark.usefixtures("one_torch_thread")  # two shared cores: one torch thread keeps the steps fast
def test_clips_load_like_the_public_loader_and_train_pacnet(processed_example: tuple[Path, Path]) -> None:
    import torch

    from model import build_model

    _, dataset = processed_example
    folder = dataset / SUBSET / "0000"
    # What the public NLOS-Track loader does: np.load the video, loadmat the route, a random T' window.
    video = np.load(folder / "video_128.npy")
    mat = scipy.io.loadmat(folder / "route.mat")
    route, map_size = mat["route"], mat["map_size"]
    assert route.shape[0] == video.shape[1] and map_size.shape == (1, 2)
    rng = np.random.default_rng(3)
    T, W = 12, 4
    starts = rng.integers(0, video.shape[1] - T, 2)  # two windows: a batch of 2
    frames = torch.stack([torch.from_numpy(video[:, s:s + T]).permute(1, 0, 2, 3) for s in starts]).float() / 255.0
    target = torch.stack([torch.from_numpy(route[s + W:s + T]) for s in starts]).float()
    torch.manual_seed(0)
    # Narrow encoders: the same code, 1/64 the work. PyTorch's initialisation and a bare linear output: from the
    # authors' N(0, 0.01) start at the room centre five steps barely move the loss (0.5 % instead of > 10 %).
    net = build_model("pacnet", warmup=W, backbone_width=8, linear_init="torch", decoder_activation="none")
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4, weight_decay=2e-3)
    losses = []
    for _ in range(5):
        pred = net(frames)
        loss = torch.nn.functional.mse_loss(pred, target) + 500 * torch.nn.functional.mse_loss(
            pred.diff(dim=1), target.diff(dim=1))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.9 * losses[0], losses
