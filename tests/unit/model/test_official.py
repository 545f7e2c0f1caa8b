"""State dicts in the authors' layout load into our models and compute what their forward computes.

Their code is not imported: the state dicts are built from the names and shapes of :func:`official_layout`, and
``their_*`` below recompute their forward passes (models.py of AgainstEntropy/NLOS-Track, read, not copied) from
those state dicts with plain torch modules. Frames are in [0, 255] for theirs and / 255 for ours.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor, nn

from model import build_model, convert_official, to_official
from model.official import official_layout, official_parameter_count
from model.resnet import ResNet, resnet18, resnet34

HIDDEN, WIDTH, B, T, SIZE = 128, 8, 2, 7, 32  # their decoder is hidden -> hidden // 2: equal to ours at 128 only
NARROW = {"width": WIDTH}


def random_state(table: dict[str, tuple[int, ...]], seed: int) -> dict[str, Tensor]:
    """Their layout -> fixed random weights of a plausible scale (stems scaled for inputs in [0, 255])."""
    g = torch.Generator().manual_seed(seed)
    sd: dict[str, Tensor] = {}
    for k, shape in table.items():
        if k.endswith("num_batches_tracked"):
            sd[k] = torch.tensor(7)
        elif k.endswith("running_var") or ((".bn" in k or "downsample.1" in k) and k.endswith("weight")):
            sd[k] = torch.rand(shape, generator=g) + 0.5
        elif k.endswith(("running_mean", "bias")):
            sd[k] = torch.rand(shape, generator=g) * 0.2 - 0.1
        else:
            fan_in = math.prod(shape[1:])
            sd[k] = torch.randn(shape, generator=g) * math.sqrt(2.0 / fan_in)
            if k.endswith(".conv1.weight") and k.count(".") == 2:
                sd[k] /= 255.0  # a stem trained on frames in [0, 255]
    return sd


def encoder(sd: dict[str, Tensor], prefix: str, build: type[ResNet] | object = resnet18) -> ResNet:
    net = build(num_outputs=HIDDEN, width=WIDTH)  # type: ignore[operator]  # torchvision's names and shapes
    net.load_state_dict({k[len(prefix) + 1:]: v for k, v in sd.items() if k.startswith(prefix + ".")})
    return net.eval()


def loaded(module: nn.Module, sd: dict[str, Tensor], prefix: str) -> nn.Module:
    module.load_state_dict({k[len(prefix) + 1:]: v for k, v in sd.items() if k.startswith(prefix + ".")})
    return module.eval()


def their_decoder(sd: dict[str, Tensor], act: nn.Module) -> nn.Module:
    return loaded(nn.Sequential(nn.Linear(HIDDEN, HIDDEN // 2), nn.ReLU(), nn.Linear(HIDDEN // 2, 2), act), sd,
                  "decoder")


def frames_of(video: Tensor) -> Tensor:
    """Their (B, C, t, H, W) -> (B * t, C, H, W) for an encoder."""
    return video.permute(0, 2, 1, 3, 4).flatten(0, 1)


@torch.no_grad()
def their_pacnet(sd: dict[str, Tensor], video: Tensor, warmup: int) -> Tensor:
    """Their PAC_Net.forward: (B, C, T, H, W) in [0, 255] -> (B, T - warmup, 2)."""
    delta = video[:, :, 1:] - video[:, :, :-1]
    cell = {n: loaded(nn.GRUCell(HIDDEN, HIDDEN), sd, n)
            for n in ("c_cell", "p_cell", "warmup_c_cell", "warmup_p_cell") if f"{n}.weight_ih" in sd}
    hv = torch.zeros(B, HIDDEN)
    if warmup:
        fx = encoder(sd, "warmup_c_encoder")(frames_of(video[:, :, :warmup])).view(B, warmup, -1)
        fv = encoder(sd, "warmup_p_encoder")(frames_of(delta[:, :, :warmup])).view(B, warmup, -1)
        for t in range(warmup):  # calibrate with frame t, then propagate with frame t + 1 minus frame t
            hv = cell["warmup_p_cell"](fv[:, t], cell["warmup_c_cell"](fx[:, t], hv))
    n = T - warmup
    fx = encoder(sd, "c_encoder")(frames_of(video[:, :, warmup:])).view(B, n, -1)
    fv = encoder(sd, "p_encoder")(frames_of(delta[:, :, warmup:])).view(B, n - 1, -1)
    states = []
    for t in range(n):
        hx = cell["c_cell"](fx[:, t], hv)
        states.append(hx)
        if t < n - 1:
            hv = cell["p_cell"](fv[:, t], hx)
    return their_decoder(sd, nn.Sigmoid())(torch.stack(states, dim=1))


@torch.no_grad()
def their_cnet(sd: dict[str, Tensor], video: Tensor, warmup: int) -> Tensor:
    """Their C_Net.forward (a warm-up ResNet-34 and GRU hand their final state to the tracking GRU)."""
    hx = None
    if warmup:
        f = encoder(sd, "warmup_encoder", resnet34)(frames_of(video[:, :, :warmup])).view(B, warmup, -1)
        hx = loaded(nn.GRU(HIDDEN, HIDDEN, 2, batch_first=True), sd, "warmup_rnn")(f)[1]
    f = encoder(sd, "encoder", resnet34)(frames_of(video[:, :, warmup:])).view(B, T - warmup, -1)
    out = loaded(nn.GRU(HIDDEN, HIDDEN, 2, batch_first=True), sd, "rnn")(f, hx)[0]
    return their_decoder(sd, nn.Sigmoid())(out)


@torch.no_grad()
def their_pnet(sd: dict[str, Tensor], video: Tensor, start: Tensor) -> Tensor:
    """Their P_Net.forward: Tanh velocities from difference frames, added up from the true first position."""
    delta = video[:, :, 1:] - video[:, :, :-1]
    f = encoder(sd, "encoder", resnet34)(frames_of(delta)).view(B, T - 1, -1)
    v = their_decoder(sd, nn.Tanh())(loaded(nn.GRU(HIDDEN, HIDDEN, 2, batch_first=True), sd, "rnn")(f)[0])
    x = [start]
    for t in range(T - 1):
        x.append(x[-1] + v[:, t])
    return torch.stack(x, dim=1)


@pytest.fixture(scope="module")
def video() -> Tensor:
    """(B, C, T, H, W): whole numbers in [0, 255] as floats, as their loader's uint8 frames become."""
    return torch.randint(0, 256, (B, 3, T, SIZE, SIZE), generator=torch.Generator().manual_seed(3)).float()


def ours(video: Tensor) -> Tensor:
    """Their (B, C, T, H, W) in [0, 255] -> our (B, T, C, H, W) in [0, 1]."""
    return video.permute(0, 2, 1, 3, 4) / 255.0


def test_their_full_size_layouts_have_the_published_parameter_counts() -> None:
    counts = {(n, w): official_parameter_count(official_layout(n, w))
              for n, w in (("pacnet", 32), ("pacnet", 0), ("cnet", 32), ("pnet", 0), ("cnn", 0))}
    assert counts == {("pacnet", 32): 45_373_378, ("pacnet", 0): 22_690_882, ("cnet", 32): 43_105_346,
                      ("pnet", 0): 21_556_866, ("cnn", 0): 21_358_722}  # their baseline: a ResNet-34
    table = official_layout("pacnet", 32)
    assert table["warmup_p_cell.weight_ih"] == (384, 128) and table["c_encoder.fc.weight"] == (128, 512)
    assert table["decoder.0.weight"] == (64, 128) and table["p_encoder.layer4.1.bn2.running_var"] == (512,)


@pytest.mark.parametrize("warmup", [3, 0])
def test_pacnet_gives_their_outputs_and_round_trips(video: Tensor, warmup: int) -> None:
    sd = random_state(official_layout("pacnet", warmup, **NARROW), seed=warmup)
    net = convert_official({"model": {f"module.{k}": v for k, v in sd.items()}}, warmup=warmup)  # DDP checkpoint
    assert net.model_options["warmup_routing"] == "warmup" and net.model_options["decoder_activation"] == "sigmoid"
    with torch.no_grad():
        mine = net(ours(video))
    theirs = their_pacnet(sd, video, warmup)
    assert mine.shape == theirs.shape == (B, T - warmup, 2)
    assert (theirs.amax(dim=1) - theirs.amin(dim=1)).min() > 1e-3  # positions that move: the check has teeth
    torch.testing.assert_close(mine, theirs, rtol=0, atol=1e-5)
    if warmup:  # routing the last warm-up difference through the tracking cell is another function
        tracking = build_model("pacnet", **{**net.model_options, "warmup_routing": "tracking"})
        tracking.load_state_dict(net.state_dict())
        with torch.no_grad():
            assert not torch.allclose(tracking.eval()(ours(video)), theirs, atol=1e-4)
    back = to_official(net)
    assert set(back) == set(sd)
    for k, v in sd.items():
        if k.endswith(".conv1.weight") and k.count(".") == 2:  # the stems: x 255 and / 255 again
            torch.testing.assert_close(back[k], v, rtol=1e-6, atol=0)
        else:
            assert torch.equal(back[k], v), k


def test_cnet_and_pnet_give_their_outputs(video: Tensor) -> None:
    sd = random_state(official_layout("cnet", 3, **NARROW), seed=11)
    net = convert_official(sd, warmup=3)
    assert net.model_name == "cnet" and net.warmup == 3
    with torch.no_grad():
        torch.testing.assert_close(net(ours(video)), their_cnet(sd, video, 3), rtol=0, atol=1e-5)
    sd = random_state(official_layout("pnet", 0, **NARROW), seed=12)
    with pytest.raises(ValueError, match="same parameter names and shapes: pass model='cnet' or model='pnet'"):
        convert_official(sd)
    net = convert_official(sd, "pnet")
    assert net.model_options["decoder_activation"] == "tanh"
    start = torch.rand(B, 2)
    with torch.no_grad():
        mine = net(ours(video), start)
    theirs = their_pnet(sd, video, start)
    assert (theirs[:, -1] - theirs[:, 0]).abs().min() > 1e-3
    torch.testing.assert_close(mine, theirs, rtol=0, atol=1e-5)
    assert set(to_official(net)) == set(sd)
    # Their NLOS_baseline: a ResNet-34 (not the paper's ResNet-50) and the Sigmoid decoder, frame by frame.
    sd = random_state(official_layout("cnn", 0, **NARROW), seed=13)
    net = convert_official(sd)
    assert net.model_name == "cnn" and net.model_options["backbone"] == "resnet34"
    with torch.no_grad():
        theirs = their_decoder(sd, nn.Sigmoid())(encoder(sd, "encoder", resnet34)(frames_of(video)).view(B, T, -1))
        # 1e-4: a ResNet-34 in float32 with the x255 input scaling folded into its first convolution rounds
        # differently by up to ~2e-5 on some CPUs' kernels; without the folding it is 0.42 off.
        torch.testing.assert_close(net(ours(video)), theirs, rtol=0, atol=1e-4)


def test_layouts_that_do_not_fit_are_refused_by_name() -> None:
    sd = random_state(official_layout("pacnet", 0, **NARROW), seed=1)
    with pytest.raises(ValueError, match=r"c_cell\.weight_hh: expected shape \(384, 128\), got \(384, 127\)"):
        convert_official({**sd, "c_cell.weight_hh": torch.zeros(384, 127)})
    with pytest.raises(ValueError, match=r"missing \['p_cell\.bias_hh'\]"):
        convert_official({k: v for k, v in sd.items() if k != "p_cell.bias_hh"})
    with pytest.raises(ValueError, match="warmup=32 but the state dict has no warm-up modules"):
        convert_official(sd, warmup=32)
    with pytest.raises(ValueError, match="hidden 16: the authors' decoder"):
        to_official(build_model("pacnet", hidden=16, warmup=0, backbone_width=8))


def test_their_trainer_s_metric_arithmetic_is_batch_size_times_ours_with_pcm_swapped() -> None:
    """Their trainer (utils/trainer.py, utils/metric.py) on a batch: per clip compute_track_metrics(gt, pred),
    whose parameters are (pred, gt), so PCM runs as pcm(pred, true); the batch's values are summed, and the sum is
    averaged with weight batch_size. Ours: pcm(true, pred) per clip, then the mean over clips (the README's
    numbers)."""
    import numpy as np
    import similaritymeasures as sm

    from model.metrics import aggregate, clip_metrics

    rng = np.random.default_rng(0)
    frames, size = 96, np.array([4.0, 3.0])
    t = np.linspace(0, 1, frames)[:, None]
    true = [np.hstack([0.5 + 0.3 * np.cos(2 * np.pi * t + b), 0.5 + 0.3 * np.sin(2.6 * np.pi * t + b)])
            for b in range(4)]
    pred = [q + np.cumsum(rng.normal(0, 0.004, q.shape), 0) + [0.02, -0.015] for q in true]
    ours = aggregate([clip_metrics(p, q, size) for p, q in zip(pred, true, strict=True)])
    sums = np.zeros(3)
    for p, q in zip(pred, true, strict=True):
        a, b = p * size, q * size  # their compute_track_metrics(pred=b, gt=a): every call with (a, b)
        sums += [sm.pcm(a, b) / frames, sm.area_between_two_curves(a, b) / frames, sm.dtw(a, b)[0] / frames]
    # AverageMeter.update(sum, n=4) once: avg = 4 * sum / 4 = the batch's sum, i.e. 4 x the mean per clip.
    theirs = dict(zip(("pcm", "area", "dtw"), sums, strict=True))
    assert theirs["area"] == pytest.approx(4 * ours["area"], rel=1e-9)
    assert theirs["dtw"] == pytest.approx(4 * ours["dtw"], rel=1e-9)
    swapped = np.mean([sm.pcm(p * size, q * size) / frames for p, q in zip(pred, true, strict=True)])
    assert theirs["pcm"] == pytest.approx(4 * swapped) and swapped != pytest.approx(ours["pcm"], rel=1e-3)
    assert (round(ours["area"], 5), round(ours["dtw"], 5), round(ours["pcm"], 5)) == (0.00458, 0.07478, 0.02912)
    assert (round(theirs["area"], 4), round(theirs["dtw"], 4), round(theirs["pcm"], 4)) == (0.0183, 0.2991, 0.1158)
