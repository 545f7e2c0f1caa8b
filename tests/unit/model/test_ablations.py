"""C-Net, P-Net and the CNN baseline: sizes from their layer definitions, torchvision names, online == offline,
the common interface of build_model."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_models import count, resnet_params, torchvision_keys

from model import MODEL_NAMES, CNet, CNNBaseline, PNet, build_model, load_pretrained_backbones, online, resnet34
from model.errors import ModelInputError
from model.pacnet import TrackingModel
from model.registry import backbones

R34, R50 = ([3, 4, 6, 3], False), ([3, 4, 6, 3], True)


def gru_params(inp: int, hidden: int, layers: int) -> int:
    """nn.GRU: per layer W_ih (3H x in), W_hh (3H x H) and two biases (3H each); layer 0 reads the input."""
    return sum(3 * hidden * (inp if layer == 0 else hidden) + 3 * hidden * hidden + 6 * hidden
               for layer in range(layers))


DECODER = 128 * 64 + 64 + 64 * 2 + 2  # 128 -> 64 -> ReLU -> 2


def test_sizes_match_the_paper_s_layer_definitions() -> None:
    # C-Net: ResNet-34 (fc to 128) + two-layer GRU 128 + decoder; the warm-up adds its own ResNet-34 and GRU.
    cell = resnet_params(*R34, 128) + gru_params(128, 128, 2)
    assert count(build_model("cnet", warmup=0)) == cell + DECODER
    assert count(build_model("cnet", warmup=32)) == 2 * cell + DECODER
    # P-Net: the same structure as C-Net, on difference frames, no warm-up cell.
    assert count(build_model("pnet")) == cell + DECODER
    # CNN baseline: ResNet-50 (fc to 128) + decoder.
    assert count(build_model("cnn")) == resnet_params(*R50, 128) + DECODER
    # "to align the parameter number": every model is within a factor of two of PAC-Net + warm-up.
    pac = count(build_model("pacnet", warmup=32))
    for name in ("cnet", "cnn"):
        assert 0.5 < count(build_model(name)) / pac < 1.5


def test_narrow_backbones_match_their_layer_definitions() -> None:
    # backbone_width 8, hidden 16: every encoder's stages have 8, 16, 32, 64 channels (x4 out of a bottleneck).
    w, h = 8, 16
    decoder = h * 64 + 64 + 64 * 2 + 2
    cell = resnet_params(*R34, h, w) + gru_params(h, h, 2)
    assert count(build_model("cnet", hidden=h, warmup=0, backbone_width=w)) == cell + decoder
    assert count(build_model("cnet", hidden=h, warmup=4, backbone_width=w)) == 2 * cell + decoder
    assert count(build_model("pnet", hidden=h, backbone_width=w)) == cell + decoder
    assert count(build_model("cnn", hidden=h, backbone_width=w)) == resnet_params(*R50, h, w) + decoder
    narrow = build_model("cnn", backbone_width=w)
    assert backbones(narrow)[0].fc.in_features == 8 * w * 4 and narrow.model_options["backbone_width"] == w
    # The options a checkpoint saves rebuild the narrow model (strict load).
    for name in MODEL_NAMES:
        net = build_model(name, hidden=h, backbone_width=w)
        options = json.loads(json.dumps(net.model_options))
        assert options["backbone_width"] == w
        build_model(name, **options).load_state_dict(net.state_dict())
    # A bad width is refused, naming the value.
    with pytest.raises(ValueError, match=r"option 'backbone_width' must be an integer, got 8\.0"):
        build_model("pnet", backbone_width=8.0)
    with pytest.raises(ValueError, match="got -1"):
        build_model("cnn", backbone_width=-1)


def test_training_mode_single_image_batches_give_a_clear_error() -> None:
    # One 16 px image per encoder call (its layer4 map is 1 x 1) is what torch's BatchNorm refuses in training.
    cases = [("cnn", {}, 1, "The CNN baseline's encoder", "batch 1 x 1 frames"),
             ("cnet", {"warmup": 1}, 3, "C-Net's warm-up encoder", "batch 1 x 1 frames"),
             ("pnet", {}, 2, "P-Net's encoder", "batch 1 x 1 difference frames")]
    for name, options, frames, where, what in cases:
        net = build_model(name, hidden=8, backbone_width=8, **options).train()
        x = torch.rand(1, frames, 3, 16, 16)
        with pytest.raises(ModelInputError, match=rf"{where} would get a single 16 x 16 px image in training mode "
                                                  rf"\({what}\)"):
            net(x, torch.zeros(1, 2))
        assert net(torch.cat([x, x]), torch.zeros(2, 2)).shape[0] == 2  # a batch of two trains


def test_backbones_have_torchvision_names_and_load_strictly(tmp_path: Path) -> None:
    net = build_model("cnet", warmup=4)
    encoders = backbones(net)
    assert len(encoders) == 2
    assert all(set(e.state_dict()) == torchvision_keys(*R34) for e in encoders)
    assert set(backbones(build_model("cnn"))[0].state_dict()) == torchvision_keys(*R50)
    source = resnet34(num_outputs=1000)  # an ImageNet-shaped file
    path = tmp_path / "resnet34.pth"
    torch.save(source.state_dict(), path)
    assert load_pretrained_backbones(net, path) == 2
    for e in encoders:
        assert torch.equal(e.state_dict()["layer4.2.conv2.weight"], source.state_dict()["layer4.2.conv2.weight"])
        assert e.fc.weight.shape == (128, 512)
    with pytest.raises(ValueError, match=r"resnet34\.pth: not this ResNet's weights"):
        load_pretrained_backbones(build_model("cnn"), path)
    with pytest.raises(ValueError, match=r"resnet34\.pth: torchvision ResNet weights have base width 64, this "
                                         r"backbone has width 16"):
        load_pretrained_backbones(build_model("cnet", warmup=0, backbone_width=16), path)


def _offline_online(net: TrackingModel, frames: torch.Tensor, start: torch.Tensor | None
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    net.eval()
    with torch.no_grad():
        offline = net(frames, start)
    tracker = online(net)
    tracker.reset(start_xy=start)
    outs = [tracker.step(frames[:, t]) for t in range(frames.shape[1])]
    W = net.warmup
    assert all(o is None for o in outs[:W])
    assert all(o is not None for o in outs[W:])
    return offline, torch.stack([o for o in outs[W:] if o is not None], dim=1)


@pytest.mark.parametrize(("name", "options"), [("cnet", {"warmup": 0}), ("cnet", {"warmup": 3}),
                                               ("pnet", {}), ("pnet", {"warmup": 2}), ("cnn", {}),
                                               ("pacnet", {"warmup": 2})])
def test_online_form_gives_the_offline_trajectory(name: str, options: dict[str, int]) -> None:
    torch.manual_seed(0)
    # The equivalence does not depend on the encoder's depth or width: a narrow ResNet-18 keeps the test fast.
    net = build_model(name, hidden=8, backbone="resnet18", backbone_width=8, **options)
    frames = torch.rand(2, 7, 3, 16, 16)
    start = torch.tensor([[0.2, 0.7], [0.5, 0.4]])
    offline, tracked = _offline_online(net, frames, start)
    assert offline.shape == tracked.shape == (2, 7 - net.warmup, 2)
    assert torch.allclose(tracked, offline, atol=1e-5)
    # Another clip after reset starts from scratch (no state leaks between clips).
    frames2 = torch.rand(2, 7, 3, 16, 16)
    offline2, tracked2 = _offline_online(net, frames2, start.flip(0))
    assert torch.allclose(tracked2, offline2, atol=1e-5)


def test_pnet_accumulates_decoded_velocities_from_the_true_start() -> None:
    torch.manual_seed(1)
    net = PNet(hidden=8, warmup=2, backbone_width=8).eval()
    frames = torch.rand(3, 6, 3, 32, 32)
    start = torch.rand(3, 2)
    with torch.no_grad():
        out = net(frames, start)
        v = net.velocities(frames)
    assert out.shape == (3, 4, 2)
    assert torch.equal(out[:, 0], start)
    assert torch.allclose(out[:, 1:] - out[:, :-1], v[:, 2:], atol=1e-6)
    assert v.abs().sum() > 0
    # The same frames, moved by a constant brightness, give the same difference frames and trajectory.
    with torch.no_grad():
        assert torch.allclose(net(frames + 0.1, start), out, atol=1e-5)
    with pytest.raises(ValueError, match="start_xy"):
        net(frames)
    with pytest.raises(ValueError, match=r"start_xy: expected shape \(3, 2\)"):
        net(frames, torch.zeros(2, 2))
    tracker = online(net)
    tracker.reset()
    with pytest.raises(ValueError, match="reset\\(start_xy"):
        tracker.step(frames[:, 0])


def test_cnet_warmup_state_reaches_the_tracking_stage() -> None:
    torch.manual_seed(2)
    net = CNet(hidden=8, warmup=3, backbone_width=8, linear_init="torch").eval()  # outputs that move
    frames = torch.rand(1, 6, 3, 32, 32)
    other = frames.clone()
    other[:, :3] = torch.rand(1, 3, 3, 32, 32)  # different warm-up frames, same tracking frames
    with torch.no_grad():
        a, b = net(frames), net(other)
    assert a.shape == (1, 3, 2)
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="no tracking stage"):
        net(frames[:, :3])


def test_cnn_locates_each_frame_on_its_own() -> None:
    torch.manual_seed(3)
    net = CNNBaseline(hidden=8, backbone_width=8).eval()
    frames = torch.rand(2, 5, 3, 32, 32)
    with torch.no_grad():
        whole = net(frames)
        alone = torch.cat([net(frames[:, t:t + 1]) for t in range(5)], dim=1)
    assert torch.allclose(whole, alone, atol=1e-5)
    with pytest.raises(ValueError, match=r"\(B, T, 3, H, W\)"):
        net(frames[:, 0])


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_every_model_has_the_common_interface_and_rebuilds_from_its_options(name: str) -> None:
    torch.manual_seed(4)
    net = build_model(name, hidden=8)
    assert net.model_name == name
    options = json.loads(json.dumps(net.model_options))
    assert options["hidden"] == 8
    rebuilt = build_model(net.model_name, **options)
    rebuilt.load_state_dict(net.state_dict())  # strict: the same modules and shapes
    assert isinstance(net.warmup, int) and isinstance(net.needs_start, bool)
    assert net.needs_start == (name == "pnet")
    assert net.warmup == {"pacnet": 32, "cnet": 32, "pnet": 0, "cnn": 0}[name]
    # One training step reaches every encoder (all parameters get a gradient).
    small = build_model(name, hidden=8, backbone_width=8, **({"warmup": 2} if "warmup" in options else {}))
    frames = torch.rand(2, 5, 3, 32, 32)
    out = small(frames, torch.zeros(2, 2))
    assert out.shape == (2, 5 - small.warmup, 2)
    out.square().mean().backward()
    assert all(p.grad is not None for p in small.parameters())


def test_build_model_errors_name_the_bad_value_and_the_allowed_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown model 'rnn' \(expected one of pacnet, cnet, pnet, cnn\)"):
        build_model("rnn")
    with pytest.raises(ValueError, match=r"model 'cnn' has no option 'warmup' \(options: hidden, backbone, "
                                         r"backbone_width, decoder_activation, linear_init\)"):
        build_model("cnn", warmup=3)
    with pytest.raises(ValueError, match=r"'pnet' has no option 'hiden' \(options: hidden, warmup, backbone, layers"):
        build_model("pnet", hiden=8)
    with pytest.raises(ValueError, match="option 'hidden' must be an integer, got '8'"):
        build_model("cnet", hidden="8")
    with pytest.raises(ValueError, match=r"unknown backbone 'vgg' \(expected one of resnet18, resnet34, resnet50\)"):
        build_model("cnet", backbone="vgg")
    with pytest.raises(ValueError, match="warmup >= 0"):
        build_model("cnet", warmup=-1)
    with pytest.raises(ValueError, match="no online form"):
        online(torch.nn.Linear(2, 2))
