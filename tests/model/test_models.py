"""ResNets with torchvision's names and sizes; PAC-Net's offline and online forms agree."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from model import OnlinePACNet, PACNet, PACNetConfig, build_model, resnet18, resnet34, resnet50
from model.resnet import load_backbone_weights


def resnet_params(blocks: list[int], bottleneck: bool, outputs: int) -> int:
    """Parameter count of a ResNet v1.5 from its layer definitions (convs without bias, BN weight + bias)."""
    exp = 4 if bottleneck else 1
    n = 3 * 64 * 7 * 7 + 2 * 64
    cin = 64
    for width, count in zip((64, 128, 256, 512), blocks, strict=True):
        for b in range(count):
            if bottleneck:
                n += cin * width + 2 * width + width * width * 9 + 2 * width + width * width * exp + 2 * width * exp
            else:
                n += cin * width * 9 + 2 * width + width * width * 9 + 2 * width
            if b == 0 and (width != 64 or cin != width * exp):
                n += cin * width * exp + 2 * width * exp
            cin = width * exp
    return n + cin * outputs + outputs


def gru_cell_params(inp: int, hidden: int) -> int:
    return 3 * hidden * inp + 3 * hidden * hidden + 6 * hidden


def count(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def test_resnet_sizes_match_their_definition() -> None:
    # Cross-check of the formula with the published ImageNet sizes (1000 classes).
    assert resnet_params([2, 2, 2, 2], False, 1000) == 11_689_512
    assert resnet_params([3, 4, 6, 3], True, 1000) == 25_557_032
    for build, blocks, bottleneck in ((resnet18, [2, 2, 2, 2], False), (resnet34, [3, 4, 6, 3], False),
                                      (resnet50, [3, 4, 6, 3], True)):
        assert count(build(num_outputs=128)) == resnet_params(blocks, bottleneck, 128)


def torchvision_keys(blocks: list[int], bottleneck: bool) -> set[str]:
    """The state-dict names torchvision gives a ResNet (weights, BN statistics)."""
    keys = {"conv1.weight", "fc.weight", "fc.bias"}
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    keys |= {f"bn1.{s}" for s in bn}
    for stage, n in enumerate(blocks, start=1):
        for b in range(n):
            p = f"layer{stage}.{b}"
            for i in range(1, 4 if bottleneck else 3):
                keys.add(f"{p}.conv{i}.weight")
                keys |= {f"{p}.bn{i}.{s}" for s in bn}
            if b == 0 and (stage > 1 or bottleneck):
                keys.add(f"{p}.downsample.0.weight")
                keys |= {f"{p}.downsample.1.{s}" for s in bn}
    return keys


def test_state_dict_names_are_torchvision_s(tmp_path: Path) -> None:
    assert set(resnet18().state_dict()) == torchvision_keys([2, 2, 2, 2], False)
    assert set(resnet50().state_dict()) == torchvision_keys([3, 4, 6, 3], True)
    # An ImageNet-shaped file (1000-class fc) loads into a 128-output backbone; the fc is left as it was.
    source = resnet18(num_outputs=1000)
    path = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), path)
    target = resnet18(num_outputs=128)
    fc_before = target.fc.weight.clone()
    load_backbone_weights(target, path)
    assert torch.equal(target.layer3[1].conv2.weight, source.layer3[1].conv2.weight)
    assert torch.equal(target.fc.weight, fc_before)
    with pytest.raises(ValueError, match="not this ResNet's weights"):
        load_backbone_weights(resnet34(), path)


def test_pacnet_size_and_shapes() -> None:
    net = build_model("pacnet", warmup=32)
    cell = 2 * resnet_params([2, 2, 2, 2], False, 128) + 2 * gru_cell_params(128, 128)
    assert count(net) == 2 * cell + (128 * 64 + 64) + (64 * 2 + 2)
    assert count(build_model("pacnet", warmup=0)) == cell + 128 * 64 + 64 + 64 * 2 + 2
    with pytest.raises(ValueError, match="no tracking stage"):
        net(torch.zeros(1, 32, 3, 32, 32))
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        net(torch.zeros(1, 40, 32, 32))
    with pytest.raises(ValueError, match="unknown backbone"):
        PACNetConfig(backbone="vgg")


@pytest.mark.parametrize("warmup", [0, 3])
def test_online_form_gives_the_offline_trajectory(warmup: int) -> None:
    torch.manual_seed(0)
    net = PACNet(PACNetConfig(warmup=warmup)).eval()
    frames = torch.rand(2, 9, 3, 48, 48)
    with torch.no_grad():
        offline = net(frames)
    online = OnlinePACNet(net)
    outs = [online.step(frames[:, t]) for t in range(9)]
    assert all(o is None for o in outs[:warmup])
    tracked = torch.stack([o for o in outs[warmup:] if o is not None], dim=1)
    assert tracked.shape == offline.shape == (2, 9 - warmup, 2)
    assert torch.allclose(tracked, offline, atol=1e-5)
