"""ResNets with torchvision's names and sizes; PAC-Net's offline and online forms agree."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from model import OnlinePACNet, PACNet, PACNetConfig, build_model, resnet18, resnet34, resnet50
from model.errors import ModelInputError
from model.resnet import load_backbone_weights


def resnet_params(blocks: list[int], bottleneck: bool, outputs: int, width: int = 64) -> int:
    """Parameter count of a ResNet v1.5 from its layer definitions (convs without bias, BN weight + bias): a 7x7
    stem to ``width`` channels, stages of width, 2, 4 and 8 times width (times 4 out of a bottleneck), fc."""
    exp = 4 if bottleneck else 1
    n = 3 * width * 7 * 7 + 2 * width
    cin = width
    for stage, count in enumerate(blocks):
        w = width * 2**stage
        for b in range(count):
            if bottleneck:
                n += cin * w + 2 * w + w * w * 9 + 2 * w + w * w * exp + 2 * w * exp
            else:
                n += cin * w * 9 + 2 * w + w * w * 9 + 2 * w
            if b == 0 and (stage > 0 or cin != w * exp):  # a 1x1 projection where the shape changes
                n += cin * w * exp + 2 * w * exp
            cin = w * exp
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
        for width in (8, 16):  # narrow backbones: every stage's channels scale with the width
            assert count(build(num_outputs=128, width=width)) == resnet_params(blocks, bottleneck, 128, width)
    # Width 8 has about 1/64 of the convolution parameters (they scale with width^2; fc and BN do not).
    assert 1 / 70 < resnet_params([2, 2, 2, 2], False, 128, 8) / resnet_params([2, 2, 2, 2], False, 128) < 1 / 50


def test_backbone_width_is_validated_and_only_64_loads_torchvision_weights(tmp_path: Path) -> None:
    narrow = resnet50(width=8)
    shapes = {k: tuple(v.shape) for k, v in narrow.state_dict().items()}
    assert narrow.width == 8 and shapes["conv1.weight"] == (8, 3, 7, 7)
    assert shapes["layer1.0.conv1.weight"] == (8, 8, 1, 1)
    assert shapes["layer4.2.conv3.weight"] == (8 * 8 * 4, 8 * 8, 1, 1) and shapes["fc.weight"] == (128, 256)
    # The names stay torchvision's (only the shapes change), and the narrow net runs.
    assert set(narrow.state_dict()) == torchvision_keys([3, 4, 6, 3], True)
    assert narrow.eval()(torch.rand(2, 3, 32, 32)).shape == (2, 128)
    for bad in (0, -8, 2.5, True, "8"):
        with pytest.raises(ValueError, match=rf"backbone_width\) must be a whole number >= 1 .*got {bad!r}"):
            resnet18(width=bad)  # type: ignore[arg-type]
    path = tmp_path / "resnet18.pth"
    torch.save(resnet18(num_outputs=1000).state_dict(), path)
    with pytest.raises(ValueError, match=r"resnet18\.pth: torchvision ResNet weights have base width 64, this "
                                         r"backbone has width 8 \(model option backbone_width\)"):
        load_backbone_weights(resnet18(width=8), path)
    with pytest.raises(ValueError, match="got 0"):
        PACNetConfig(backbone_width=0)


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
    assert torch.equal(target.state_dict()["layer3.1.conv2.weight"], source.state_dict()["layer3.1.conv2.weight"])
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
    # A narrow PAC-Net: ResNet-18s of width 8 and hidden 16; rebuilt from the options a checkpoint saves.
    narrow = build_model("pacnet", warmup=4, hidden=16, backbone_width=8)
    cell = 2 * resnet_params([2, 2, 2, 2], False, 16, 8) + 2 * gru_cell_params(16, 16)
    assert count(narrow) == 2 * cell + (16 * 64 + 64) + (64 * 2 + 2)
    assert narrow.model_options == {"hidden": 16, "warmup": 4, "backbone": "resnet18", "backbone_width": 8,
                                    "decoder_activation": "sigmoid", "linear_init": "normal",
                                    "warmup_routing": "warmup"}
    build_model("pacnet", **narrow.model_options).load_state_dict(narrow.state_dict())  # strict
    assert count(narrow) < count(net) / 40


def test_training_mode_refuses_a_single_image_per_batchnorm_with_a_clear_error() -> None:
    torch.manual_seed(5)
    # Tracking-cell routing: the warm-up P-encoder sees only the warm-up stage's own W - 1 differences.
    net = build_model("pacnet", warmup=2, hidden=8, backbone_width=8, warmup_routing="tracking").train()
    # Batch 1 x (W - 1) = 1 warm-up difference frame at 16 px (1 x 1 after layer4): torch would raise its own
    # "Expected more than 1 value per channel when training"; the model says what to change instead.
    with pytest.raises(ModelInputError, match=r"PAC-Net's Warm-up PAC-Cell P-encoder would get a single 16 x 16 px "
                                              r"image in training mode \(batch 1 x 1 difference frames\)"):
        net(torch.rand(1, 6, 3, 16, 16))
    with pytest.raises(ModelInputError, match=r"Tracking PAC-Cell C-encoder .* \(batch 1 x 1 frames\)"):
        build_model("pacnet", warmup=0, hidden=8, backbone_width=8).train()(torch.rand(1, 1, 3, 32, 32))
    # The same shapes that do have more than one value per channel train: batch 2, larger images, or eval mode.
    assert net(torch.rand(2, 6, 3, 16, 16)).shape == (2, 4, 2)
    assert net(torch.rand(1, 6, 3, 48, 48)).shape == (1, 4, 2)
    with torch.no_grad():
        assert net.eval()(torch.rand(1, 6, 3, 16, 16)).shape == (1, 4, 2)


@pytest.mark.parametrize("warmup", [0, 3])
def test_online_form_gives_the_offline_trajectory(warmup: int) -> None:
    torch.manual_seed(0)
    # The equivalence does not depend on the encoders' width: narrow ResNet-18s keep the test fast.
    net = PACNet(PACNetConfig(warmup=warmup, hidden=16, backbone_width=8)).eval()
    frames = torch.rand(2, 9, 3, 48, 48)
    with torch.no_grad():
        offline = net(frames)
    online = OnlinePACNet(net)
    outs = [online.step(frames[:, t]) for t in range(9)]
    assert all(o is None for o in outs[:warmup])
    tracked = torch.stack([o for o in outs[warmup:] if o is not None], dim=1)
    assert tracked.shape == offline.shape == (2, 9 - warmup, 2)
    assert torch.allclose(tracked, offline, atol=1e-5)
