"""The authors' conventions as build_model options: what each changes, what none changes (the parameters), and
checkpoints written before they existed keeping the behaviour they were trained with."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from model import MODEL_NAMES, build_model
from model.checkpoint import load_model, save_checkpoint
from model.conventions import LEGACY_OPTIONS

SMALL = {"hidden": 8, "backbone": "resnet18", "backbone_width": 8}
FRAMES = torch.rand(2, 4, 3, 16, 16, generator=torch.Generator().manual_seed(0))  # eval mode: 16 px will do
START = torch.full((2, 2), 0.3)


def small(name: str, **options: object) -> nn.Module:
    torch.manual_seed(1)
    extra = {"warmup": 2} if name in ("pacnet", "cnet") else {}
    if name == "pacnet":
        extra["backbone"] = "resnet18"
    return build_model(name, **{**SMALL, **extra, **options}).eval()


def count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


@torch.no_grad()
def test_sigmoid_keeps_positions_in_the_room_and_tanh_bounds_p_net_s_velocities() -> None:
    for name in ("pacnet", "cnet", "cnn"):
        nets = {act: small(name, decoder_activation=act, linear_init="torch") for act in ("sigmoid", "none")}
        for net in nets.values():
            net.decoder[2].weight.mul_(300.0)  # large outputs: the activation has to act
        bounded, bare = (nets[a](FRAMES) for a in ("sigmoid", "none"))
        assert bounded.min() >= 0 and bounded.max() <= 1, name
        assert bare.abs().max() > 1, name
        torch.testing.assert_close(bounded, torch.sigmoid(bare))  # the same weights, the activation only
    pnet = {act: small("pnet", decoder_activation=act, linear_init="torch") for act in ("tanh", "none")}
    for net in pnet.values():
        net.decoder[2].weight.mul_(300.0)
    v_tanh, v_bare = pnet["tanh"].velocities(FRAMES), pnet["none"].velocities(FRAMES)
    assert v_tanh.abs().max() <= 1 < v_bare.abs().max()
    torch.testing.assert_close(v_tanh, torch.tanh(v_bare))
    assert build_model("pnet", **SMALL).model_options["decoder_activation"] == "tanh"  # the authors' defaults
    assert all(build_model(n, **SMALL).model_options["decoder_activation"] == "sigmoid" for n in ("cnet", "cnn"))


@torch.no_grad()
def test_the_authors_initialisation_starts_every_prediction_at_the_room_centre() -> None:
    for name in MODEL_NAMES:
        net = small(name)  # the defaults: N(0, 0.01) linears, Sigmoid (Tanh for P-Net)
        linears = [m for m in (*net.decoder, *(e.fc for e in net.modules() if hasattr(e, "layer4")))
                   if isinstance(m, nn.Linear)]
        assert all(torch.all(m.bias == 0) and m.weight.std() < 0.02 for m in linears), name
        out = net(FRAMES, START)
        if name == "pnet":  # velocities near 0: the positions stay at the true start
            assert (out - START[:, None]).abs().max() < 0.01
        else:
            assert (out - 0.5).abs().max() < 0.01, name
        plain = small(name, linear_init="torch", decoder_activation="none")(FRAMES, START)
        assert (plain - (START[:, None] if name == "pnet" else 0.5)).abs().max() > 0.01, name


def test_parameter_counts_do_not_depend_on_the_conventions() -> None:
    # Full size with the new defaults: test_models.py (45,373,378 with warm-up 32, 22,690,882 without) and the
    # authors' layouts in test_official.py; here every model with and without the conventions.
    for name in MODEL_NAMES:
        legacy = {k: v for k, v in LEGACY_OPTIONS.items() if k in small(name).model_options}
        a, b = small(name), small(name, **legacy)
        assert count(a) == count(b) and a.state_dict().keys() == b.state_dict().keys(), name
    with pytest.raises(ValueError, match="model 'cnet' option decoder_activation must be one of sigmoid, tanh, none, "
                                         "got 'relu'"):
        build_model("cnet", decoder_activation="relu")
    with pytest.raises(ValueError, match="model 'cnn' has no option 'warmup_routing'"):
        build_model("cnn", warmup_routing="warmup")


@torch.no_grad()
def test_warm_up_routing_sends_the_first_tracking_difference_through_the_chosen_cell() -> None:
    """W + 1 frames: the one tracking frame's difference (with frame W - 1) is the tracking P-Cell's only input
    under the tracking routing, and never reaches it under the authors' (the warm-up P-Cell takes it)."""
    frames = FRAMES[:, :3]  # W = 2, one tracking frame
    for routing, uses_tracking_p in (("warmup", False), ("tracking", True)):
        net = small("pacnet", linear_init="torch", decoder_activation="none", warmup_routing=routing)
        before = net(frames)
        net.tracking_cell.p_gru.weight_ih.normal_()
        net.tracking_cell.p_gru.bias_hh.normal_()
        changed = not torch.allclose(net(frames), before, atol=1e-6)
        assert changed == uses_tracking_p, routing
    assert build_model("pacnet", **SMALL).model_options["warmup_routing"] == "warmup"  # the authors' default


def test_a_checkpoint_written_before_the_options_keeps_its_behaviour(tmp_path: Path) -> None:
    """The checkpoint format of before issue 16: the model's options without the convention keys (PAC-Net: all
    three; P-Net: Tanh; C-Net and the CNN take the registry's same path as these two)."""
    for name in ("pacnet", "pnet"):
        legacy = {k: v for k, v in LEGACY_OPTIONS.items() if k in small(name).model_options}
        old = small(name, **legacy)  # how every model was built then: bare output, tracking-cell routing
        with torch.no_grad():
            old.decoder[2].weight.mul_(50.0)  # outputs beyond [0, 1], where a Sigmoid would show
            expected = old(FRAMES, START)
        old.model_options = {k: v for k, v in old.model_options.items() if k not in LEGACY_OPTIONS}
        path = save_checkpoint(tmp_path / f"{name}.pt", model=old, optimizer=None, scheduler=None, epoch=1, step=1,
                               config={"model": {"name": name, "options": {}}}, metrics={}, best={})
        assert set(torch.load(path, weights_only=True)["model"]["options"]).isdisjoint(LEGACY_OPTIONS)
        net, _ = load_model(path)
        assert {k: net.model_options[k] for k in legacy} == legacy, name
        with torch.no_grad():
            torch.testing.assert_close(net(FRAMES, START), expected, rtol=0, atol=1e-6)
            today = build_model(name, **old.model_options).eval()  # today's defaults: another function
            today.load_state_dict(net.state_dict())
            assert not torch.allclose(today(FRAMES, START), expected, atol=1e-3), name
