"""The online tracker computes the offline forward's trajectory, frame by frame or window by window."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from model import build_model
from model.live import OnlineTracker, fold_batchnorm, track_frames

T = 10
SIZE = 32
# Narrow encoders (ResNet channels 8-64) and PyTorch's initialisation with a bare linear output (positions that
# move): the equivalences depend on neither.
W8 = {"backbone_width": 8, "linear_init": "torch", "decoder_activation": "none"}


def spread(net: nn.Module, seed: int = 0) -> nn.Module:
    """Random BatchNorm statistics (so folding them matters) and a decoder scaled so positions move."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.running_mean.shape, generator=g) * 0.4 - 0.2)
                m.running_var.copy_(torch.rand(m.running_var.shape, generator=g) * 1.5 + 0.5)
                m.weight.copy_(torch.rand(m.weight.shape, generator=g) + 0.5)
                m.bias.copy_(torch.rand(m.bias.shape, generator=g) * 0.2 - 0.1)
        net.decoder[2].weight.mul_(20.0)  # type: ignore[index]
    return net.eval()


MODELS = [
    ("pacnet", {"warmup": 3, "hidden": 8, **W8}),
    ("pacnet", {"warmup": 0, "hidden": 8, **W8}),
    ("cnet", {"warmup": 2, "hidden": 8, "backbone": "resnet18", **W8}),
    ("pnet", {"hidden": 8, "backbone": "resnet18", **W8}),
    ("pnet", {"warmup": 2, "hidden": 8, "backbone": "resnet18", **W8}),
    ("cnn", {"hidden": 8, "backbone": "resnet18", **W8}),
]


@pytest.fixture(scope="module")
def clip() -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return torch.rand(T, 3, SIZE, SIZE, generator=g)


@pytest.mark.parametrize(("name", "options"), MODELS, ids=[f"{n}-w{o.get('warmup', 0)}" for n, o in MODELS])
def test_both_modes_give_the_offline_trajectory(name: str, options: dict[str, object], clip: torch.Tensor) -> None:
    torch.manual_seed(3)
    net = spread(build_model(name, **options))
    start = torch.tensor([[0.4, 0.55]])
    with torch.no_grad():
        offline = net(clip[None], start)[0].numpy()
    warmup = int(options.get("warmup", 0))
    assert offline.shape == (T - warmup, 2)
    assert np.ptp(offline, axis=0).min() > 1e-3  # the trajectory moves: a wrong recurrence would show
    for mode, window, fold in (("batch1", 1, True), ("batch1", 1, False), ("windowed", 3, True),
                               ("windowed", 4, False), ("windowed", 16, True)):
        tracker = OnlineTracker(net, mode=mode, window=window, fold_bn=fold, channels_last=fold)
        online = track_frames(tracker, clip, start[0])
        np.testing.assert_allclose(online, offline, rtol=1e-4, atol=2e-5, err_msg=f"{mode} {window} {fold}")


def test_state_carries_over_until_reset(clip: torch.Tensor) -> None:
    net = spread(build_model("pacnet", warmup=3, hidden=8, **W8))
    with torch.no_grad():
        offline = net(clip[None])[0].numpy()
    tracker = OnlineTracker(net, mode="windowed", window=4)
    first = track_frames(tracker, clip)
    # Without a reset the second pass is a continuation (no warm-up), not the same trajectory.
    again = [p for f in clip for p in tracker.push(f)] + tracker.flush()
    assert [k for k, _ in again] == list(range(T, 2 * T))
    assert np.abs(np.stack([p for _, p in again])[3:] - offline).max() > 1e-4
    np.testing.assert_allclose(track_frames(tracker, clip), first, rtol=1e-6, atol=1e-7)


def test_latency_and_warmup() -> None:
    net = build_model("pacnet", warmup=3, hidden=8, **W8)
    frames = torch.rand(12, 3, SIZE, SIZE)
    b1 = OnlineTracker(net, mode="batch1")
    got = [b1.push(f) for f in frames]
    assert got[:3] == [[], [], []]
    assert [[k for k, _ in g] for g in got[3:]] == [[k] for k in range(3, 12)]
    assert b1.latency_frames == 0
    win = OnlineTracker(net, mode="windowed", window=4)
    arrived: dict[int, int] = {}
    for t, f in enumerate(frames):
        for k, pos in win.push(f):
            arrived[k] = t
            assert pos.shape == (2,) and pos.dtype == np.float32
    assert sorted(arrived) == list(range(3, 12))
    assert max(t - k for k, t in arrived.items()) <= win.latency_frames == 3
    assert win.flush() == []


def test_uint8_frames_are_scaled_as_the_loader_does() -> None:
    net = build_model("pacnet", warmup=2, hidden=8, **W8)
    u8 = np.random.default_rng(0).integers(0, 256, (6, 3, SIZE, SIZE), dtype=np.uint8)
    as_float = torch.from_numpy(u8).float().div_(255.0)
    tracker = OnlineTracker(net)
    np.testing.assert_array_equal(track_frames(tracker, u8), track_frames(tracker, as_float))


def test_fold_batchnorm_keeps_the_function_and_the_callers_net() -> None:
    net = spread(build_model("pacnet", warmup=0, hidden=8, **W8))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    OnlineTracker(net, fold_bn=True)
    after = net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # the tracker folded a copy
    enc = net.tracking_cell.c_encoder
    x = torch.rand(2, 3, SIZE, SIZE)
    with torch.no_grad():
        ref = enc(x)
        n = fold_batchnorm(enc)
        folded = enc(x)
    assert n == 20  # ResNet-18: the stem, 16 block convs, 3 downsample convs
    assert not any(isinstance(m, nn.BatchNorm2d) for m in enc.modules())
    torch.testing.assert_close(folded, ref, rtol=1e-4, atol=1e-5)


def test_bad_input() -> None:
    net = build_model("pacnet", warmup=2, hidden=8, **W8)
    with pytest.raises(ValueError, match="mode"):
        OnlineTracker(net, mode="fast")
    with pytest.raises(ValueError, match="window"):
        OnlineTracker(net, mode="windowed", window=0)
    tracker = OnlineTracker(net)
    with pytest.raises(ValueError, match=r"\(3, H, W\)"):
        tracker.push(np.zeros((SIZE, SIZE, 3), np.uint8))
    tracker.push(np.zeros((3, SIZE, SIZE), np.uint8))
    with pytest.raises(ValueError, match="earlier frames"):
        tracker.push(np.zeros((3, 16, 16), np.uint8))
    pnet = build_model("pnet", hidden=8, backbone="resnet18", **W8)
    with pytest.raises(ValueError, match="start_xy"):
        OnlineTracker(pnet).push(torch.zeros(3, SIZE, SIZE))
    with pytest.raises(ValueError, match="supports"):
        OnlineTracker(nn.Linear(2, 2))
