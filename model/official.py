"""State dicts in the authors' layout (AgainstEntropy/NLOS-Track, ``models.py``) <-> this project's models.

``convert_official(state_dict)`` -> one of our models with those weights; ``to_official(net)`` is its inverse
(a state dict their ``PAC_Net`` / ``C_Net`` / ``P_Net`` / ``NLOS_baseline`` would load). ``official_layout``
is the table of their parameter names and shapes, written from reading their code (it is not imported):

- Every encoder is a torchvision ResNet whose ``fc`` is replaced by ``Linear(in, rnn_hdim)``; ours has the same
  names (``conv1``, ``bn1``, ``layerN.M.*``, ``fc``), so an encoder maps by its prefix alone.
- ``PAC_Net`` (ResNet-18): ``c_encoder``, ``c_cell``, ``p_encoder``, ``p_cell`` (the tracking cell's C and P
  encoders and GRU cells) and, with ``warm_up > 0``, ``warmup_c_encoder``, ``warmup_c_cell``,
  ``warmup_p_encoder``, ``warmup_p_cell``; ``decoder`` = Linear(128, 64), ReLU, Linear(64, 2), Sigmoid.
- ``C_Net`` (ResNet-34): ``encoder``, ``rnn`` (two-layer GRU), ``decoder`` and, with warm-up, ``warmup_encoder``,
  ``warmup_rnn``. ``P_Net`` (ResNet-34): ``encoder``, ``rnn``, ``decoder`` (Tanh: velocities). Their
  ``NLOS_baseline`` builds a ResNet-34 (``model_name='C_Net'``): ``encoder``, ``decoder``.
- Their decoder's middle width is ``rnn_hdim // 2`` (64 at their 128); ours is 64 at any hidden size.

Input scaling: their models take frames as stored, converted to float, so values in [0, 255] (and differences of
those); ours take [0, 1]. The stem convolution of every encoder (``conv1``, no bias) is multiplied by
``input_scale`` (255) on the way in and divided on the way out, which gives equal outputs (to float rounding) on
frames ``x / 255``. (Their code also subtracts uint8 frames before converting them, which wraps negative
differences around; that is not reproduced: a converted P-encoder sees the true differences.)

The number of warm-up frames is not in a state dict: ``warmup`` defaults to 32 (the paper's W and their
constructors' default) where the warm-up modules are present, else 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from model.tracking import TrackingModel

INPUT_SCALE = 255.0
"""Their frames are the stored values as floats ([0, 255]); ours are those / 255."""

DEFAULT_WARMUP = 32

# Their module -> (kind, our module), per model (models.py, in the order their constructors register them).
_MODULES: dict[str, dict[str, tuple[str, str]]] = {
    "pacnet": {
        "decoder": ("decoder", "decoder"),
        "c_encoder": ("resnet", "tracking_cell.c_encoder"), "c_cell": ("gru_cell", "tracking_cell.c_gru"),
        "p_encoder": ("resnet", "tracking_cell.p_encoder"), "p_cell": ("gru_cell", "tracking_cell.p_gru"),
        "warmup_c_encoder": ("resnet", "warmup_cell.c_encoder"), "warmup_c_cell": ("gru_cell", "warmup_cell.c_gru"),
        "warmup_p_encoder": ("resnet", "warmup_cell.p_encoder"), "warmup_p_cell": ("gru_cell", "warmup_cell.p_gru"),
    },
    "cnet": {"decoder": ("decoder", "decoder"), "encoder": ("resnet", "encoder"), "rnn": ("gru", "gru"),
             "warmup_encoder": ("resnet", "warmup_encoder"), "warmup_rnn": ("gru", "warmup_gru")},
    "pnet": {"decoder": ("decoder", "decoder"), "encoder": ("resnet", "encoder"), "rnn": ("gru", "gru")},
    "cnn": {"decoder": ("decoder", "decoder"), "encoder": ("resnet", "encoder")},
}
_WARMUP_MODULES = ("warmup_c_encoder", "warmup_c_cell", "warmup_p_encoder", "warmup_p_cell", "warmup_encoder",
                   "warmup_rnn")
# Their backbones per model (PAC_Cell / PAC_Net_Base.backbone_builder); the baseline is built as 'C_Net'.
OFFICIAL_BACKBONES = {"pacnet": "resnet18", "cnet": "resnet34", "pnet": "resnet34", "cnn": "resnet34"}
_STAGES = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3), "resnet50": (3, 4, 6, 3)}
_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")


def _resnet_layout(backbone: str, outputs: int, width: int = 64) -> dict[str, tuple[int, ...]]:
    """torchvision's ResNet state dict names and shapes (fc with ``outputs`` features, stem of ``width``)."""
    bottleneck = backbone == "resnet50"
    expansion = 4 if bottleneck else 1
    table: dict[str, tuple[int, ...]] = {"conv1.weight": (width, 3, 7, 7)}

    def bn(name: str, channels: int) -> None:
        for s in _BN:
            table[f"{name}.{s}"] = () if s == "num_batches_tracked" else (channels,)

    bn("bn1", width)
    cin = width
    for stage, blocks in enumerate(_STAGES[backbone]):
        w = width * 2**stage
        for b in range(blocks):
            p = f"layer{stage + 1}.{b}"
            convs = [(cin, w, 1), (w, w, 3), (w, w * expansion, 1)] if bottleneck else [(cin, w, 3), (w, w, 3)]
            for k, (ci, co, ks) in enumerate(convs, start=1):
                table[f"{p}.conv{k}.weight"] = (co, ci, ks, ks)
                bn(f"{p}.bn{k}", co)
            if b == 0 and (stage > 0 or cin != w * expansion):
                table[f"{p}.downsample.0.weight"] = (w * expansion, cin, 1, 1)
                bn(f"{p}.downsample.1", w * expansion)
            cin = w * expansion
    table["fc.weight"] = (outputs, cin)
    table["fc.bias"] = (outputs,)
    return table


def _gru_layout(hidden: int, layers: int | None) -> dict[str, tuple[int, ...]]:
    """nn.GRUCell (``layers`` None) or nn.GRU(hidden, hidden, num_layers=layers) names and shapes."""
    suffixes = [""] if layers is None else [f"_l{k}" for k in range(layers)]
    table: dict[str, tuple[int, ...]] = {}
    for s in suffixes:
        table.update({f"weight_ih{s}": (3 * hidden, hidden), f"weight_hh{s}": (3 * hidden, hidden),
                      f"bias_ih{s}": (3 * hidden,), f"bias_hh{s}": (3 * hidden,)})
    return table


def official_layout(name: str, warmup: int = DEFAULT_WARMUP, *, hidden: int = 128, layers: int = 2,
                    width: int = 64, backbone: str | None = None) -> dict[str, tuple[int, ...]]:
    """Model name (pacnet, cnet, pnet, cnn), warm-up frames -> {their parameter name: shape}, as their code
    builds it (``rnn_hdim = hidden``; ``width`` 64 is torchvision's, narrower only for tests; ``backbone``
    defaults to theirs, :data:`OFFICIAL_BACKBONES`)."""
    if name not in _MODULES:
        raise ValueError(f"unknown model {name!r} (expected one of {', '.join(_MODULES)})")
    backbone = backbone or OFFICIAL_BACKBONES[name]
    mlp = hidden // 2
    table: dict[str, tuple[int, ...]] = {}
    for module, (kind, _) in _MODULES[name].items():
        if module in _WARMUP_MODULES and (warmup <= 0 or name == "pnet"):
            continue
        if kind == "decoder":
            part = {"0.weight": (mlp, hidden), "0.bias": (mlp,), "2.weight": (2, mlp), "2.bias": (2,)}
        elif kind == "resnet":
            part = _resnet_layout(backbone, hidden, width)
        else:
            part = _gru_layout(hidden, layers if kind == "gru" else None)
        table.update({f"{module}.{k}": v for k, v in part.items()})
    return table


def _plain(state_dict: Mapping[str, Any]) -> dict[str, Tensor]:
    """Their checkpoint ({'model': state dict, ...}) or a state dict, DistributedDataParallel's ``module.`` prefix
    dropped -> {name: tensor}."""
    sd = state_dict.get("model") if isinstance(state_dict.get("model"), Mapping) else state_dict
    assert isinstance(sd, Mapping)
    out: dict[str, Tensor] = {}
    for k, v in sd.items():
        if not isinstance(k, str) or not isinstance(v, Tensor):
            raise ValueError(f"not a state dict: entry {k!r} is a {type(v).__name__}, expected a tensor")
        out[k.removeprefix("module.")] = v
    return out


def _detect(sd: Mapping[str, Tensor]) -> str:
    if any(k.startswith("c_encoder.") for k in sd):
        return "pacnet"
    if not any(k.startswith("rnn.") for k in sd):
        return "cnn"
    if any(k.startswith("warmup_encoder.") for k in sd):
        return "cnet"
    raise ValueError("their C_Net without warm-up and their P_Net have the same parameter names and shapes: pass "
                     "model='cnet' or model='pnet'")


def _backbone_of(sd: Mapping[str, Tensor], encoder: str) -> tuple[str, int, int]:
    """-> (ResNet name, base width, fc outputs) of the encoder under prefix ``encoder``."""
    if f"{encoder}.conv1.weight" not in sd:
        raise ValueError(f"no {encoder}.conv1.weight: not a state dict of the authors' models")
    width = int(sd[f"{encoder}.conv1.weight"].shape[0])
    if f"{encoder}.layer1.0.conv3.weight" in sd:
        backbone = "resnet50"
    elif f"{encoder}.layer3.5.conv1.weight" in sd:
        backbone = "resnet34"
    else:
        backbone = "resnet18"
    return backbone, width, int(sd[f"{encoder}.fc.weight"].shape[0])


def _options(name: str, sd: Mapping[str, Tensor], warmup: int | None) -> dict[str, Any]:
    """Our build_model options for their state dict (their conventions: Sigmoid / Tanh, warm-up routing)."""
    encoder = "c_encoder" if name == "pacnet" else "encoder"
    backbone, width, hidden = _backbone_of(sd, encoder)
    if tuple(sd["decoder.0.weight"].shape) != (64, hidden):
        raise ValueError(f"decoder.0.weight has shape {tuple(sd['decoder.0.weight'].shape)}: this project's decoder "
                         f"is {hidden} -> 64 -> 2 (theirs is rnn_hdim -> rnn_hdim // 2: equal at rnn_hdim 128)")
    has_warmup = any(k.startswith(("warmup_c_encoder.", "warmup_encoder.")) for k in sd)
    w = (DEFAULT_WARMUP if has_warmup else 0) if warmup is None or name == "pnet" else int(warmup)
    if (w > 0) != has_warmup and name in ("pacnet", "cnet"):
        raise ValueError(f"warmup={w} but the state dict {'has' if has_warmup else 'has no'} warm-up modules")
    options: dict[str, Any] = {"hidden": hidden, "backbone": backbone, "backbone_width": width,
                               "decoder_activation": "tanh" if name == "pnet" else "sigmoid", "linear_init": "normal"}
    if name in ("pacnet", "cnet"):
        options["warmup"] = w
    elif name == "pnet":  # theirs has no warm-up stage; ours can start accumulating later
        options["warmup"] = int(warmup or 0)
    if name == "pacnet":
        options["warmup_routing"] = "warmup"
    if name in ("cnet", "pnet"):
        gru = sd["rnn.weight_ih_l0"]
        if gru.shape[0] != 3 * hidden:
            raise ValueError(f"rnn.weight_ih_l0 has shape {tuple(gru.shape)}: not a GRU (their rnn_type 'rnn' or "
                             "'lstm' has no counterpart here)")
        options["layers"] = sum(1 for k in sd if k.startswith("rnn.weight_ih_l"))
    elif name == "pacnet" and sd["c_cell.weight_ih"].shape[0] != 3 * hidden:
        raise ValueError(f"c_cell.weight_ih has shape {tuple(sd['c_cell.weight_ih'].shape)}: not a GRU cell")
    return options


def _stems(name: str, sd: Mapping[str, Tensor]) -> list[str]:
    """-> the names of the stem convolutions (the layers that see the frames) of every encoder in ``sd``."""
    return [f"{m}.conv1.weight" for m, (kind, _) in _MODULES[name].items()
            if kind == "resnet" and f"{m}.conv1.weight" in sd]


def _rename(sd: Mapping[str, Tensor], mapping: Mapping[str, str]) -> dict[str, Tensor]:
    out = {}
    for k, v in sd.items():
        head, _, rest = k.partition(".")
        if head not in mapping:
            raise ValueError(f"unexpected parameter {k!r} (modules: {', '.join(mapping)})")
        out[f"{mapping[head]}.{rest}"] = v
    return out


def convert_official(state_dict: Mapping[str, Any], model: str | None = None, *, warmup: int | None = None,
                     input_scale: float = INPUT_SCALE) -> TrackingModel:
    """A state dict of the authors' PAC_Net, C_Net, P_Net or NLOS_baseline (or their checkpoint
    ``{'model': ...}``) -> our model (eval mode) computing the same positions on frames / ``input_scale``.

    ``model`` (pacnet, cnet, pnet, cnn) is detected from the names, except that their C_Net without warm-up
    and P_Net look alike. The model's options are their conventions (Sigmoid, or Tanh for P-Net; warm-up
    routing through the warm-up cell); ``warmup`` as in the module's docstring. ValueError naming the parameter
    for a state dict that does not fit.
    """
    from model.registry import build_model

    sd = _plain(state_dict)
    name = model or _detect(sd)
    if name not in _MODULES:
        raise ValueError(f"unknown model {name!r} (expected one of {', '.join(_MODULES)})")
    options = _options(name, sd, warmup)
    expected = official_layout(name, options.get("warmup", 0), hidden=options["hidden"],
                               layers=options.get("layers", 2), width=options["backbone_width"],
                               backbone=options["backbone"])
    missing, extra = sorted(set(expected) - set(sd)), sorted(set(sd) - set(expected))
    if missing or extra:
        raise ValueError(f"the state dict does not fit their {name} layout: missing {missing[:3]}, "
                         f"unexpected {extra[:3]}")
    for k, shape in expected.items():
        if tuple(sd[k].shape) != shape:
            raise ValueError(f"{k}: expected shape {shape}, got {tuple(sd[k].shape)}")
    sd = dict(sd)
    for stem in _stems(name, sd):  # their encoders see frames x input_scale: fold the factor into the stem
        sd[stem] = (sd[stem].double() * input_scale).to(sd[stem].dtype)
    ours = _rename(sd, {theirs: mine for theirs, (_, mine) in _MODULES[name].items()})
    net = build_model(name, **options)
    net.load_state_dict(ours, strict=True)
    return net.eval()


def to_official(net: TrackingModel, *, input_scale: float = INPUT_SCALE) -> dict[str, Tensor]:
    """One of our models -> its state dict in the authors' layout and input scaling (the inverse of
    :func:`convert_official`; ValueError where their code has no such model, e.g. a decoder hidden != 128)."""
    name = net.model_name
    if name not in _MODULES:
        raise ValueError(f"no layout of the authors' for model {name!r}")
    hidden = int(net.model_options["hidden"])
    if hidden // 2 != 64:
        raise ValueError(f"hidden {hidden}: the authors' decoder is hidden -> hidden // 2 -> 2, ours hidden -> 64 -> 2 "
                         "(equal at hidden 128 only)")
    back = {mine: theirs for theirs, (_, mine) in _MODULES[name].items()}
    out: dict[str, Tensor] = {}
    for k, v in net.state_dict().items():
        head = next((m for m in back if k.startswith(m + ".")), None)
        if head is None:
            raise ValueError(f"parameter {k!r} has no counterpart in the authors' {name}")
        out[f"{back[head]}.{k[len(head) + 1:]}"] = v.detach().clone()
    for stem in _stems(name, out):
        out[stem] = (out[stem].double() / input_scale).to(out[stem].dtype)
    return out


def official_parameter_count(table: Mapping[str, tuple[int, ...]]) -> int:
    """-> learnable parameters of a layout (BatchNorm statistics left out, as ``parameters()`` does)."""
    return sum(int(torch.Size(s).numel()) for k, s in table.items()
               if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
