"""The authors' model conventions as options: the decoder's output activation, the linear layers' initialisation
and (PAC-Net) which P-Cell takes the last warm-up difference frame.

The paper (Sec. 4, supplement Sec. 2) does not say any of these; the defaults follow the authors' code
(AgainstEntropy/NLOS-Track, models.py):

- ``decoder_activation``: its decoders end in ``Sigmoid`` (positions: PAC-Net, C-Net, the CNN baseline) or
  ``Tanh`` (P-Net's per-frame velocities). ``"none"`` is a bare linear output (this project before issue 16).
- ``linear_init``: ``"normal"`` draws every encoder's last linear layer (``fc``) and the decoder's linear layers
  from N(0, 0.01) with zero biases, as the authors' ``_init_weights``; with a Sigmoid every position then starts
  near the room centre (0.5, 0.5). ``"torch"`` keeps PyTorch's default initialisation (before issue 16).
- ``warmup_routing`` (PAC-Net with a warm-up stage): ``"warmup"`` sends the difference frame
  ``I_W - I_{W-1}`` (last warm-up frame to first tracking frame) through the Warm-up PAC-Cell's P-Cell, as the
  authors' ``warm_up`` does; ``"tracking"`` through the Tracking PAC-Cell's P-Cell (before issue 16).

None of these changes a parameter's name or shape. A checkpoint whose saved options lack one of these keys was
written before they existed: :data:`LEGACY_OPTIONS` gives the behaviour it was trained with.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from torch import nn

ACTIVATIONS = ("sigmoid", "tanh", "none")
LINEAR_INITS = ("normal", "torch")
WARMUP_ROUTINGS = ("warmup", "tracking")

_CHOICES: dict[str, tuple[str, ...]] = {"decoder_activation": ACTIVATIONS, "linear_init": LINEAR_INITS,
                                        "warmup_routing": WARMUP_ROUTINGS}

LEGACY_OPTIONS: dict[str, str] = {"decoder_activation": "none", "linear_init": "torch", "warmup_routing": "tracking"}
"""The behaviour of models built before these options existed (what a checkpoint without the keys was trained as)."""

OFFICIAL_STD = 0.01
"""Standard deviation of the authors' N(0, std) initialisation of the linear layers."""


def check_choice(key: str, value: object) -> str:
    """A convention option's value -> itself; ValueError naming the allowed values otherwise."""
    allowed = _CHOICES[key]
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{key} must be one of {', '.join(allowed)}, got {value!r}")
    return value


def is_convention(key: str) -> bool:
    return key in _CHOICES


def decoder(hidden: int, activation: str = "none") -> nn.Sequential:
    """The paper's two-layer MLP decoder: hidden -> 64 -> ReLU -> 2, then ``activation`` (no parameters, so the
    state dict names stay ``0.*`` and ``2.*`` whatever it is)."""
    layers: list[nn.Module] = [nn.Linear(hidden, 64), nn.ReLU(inplace=True), nn.Linear(64, 2)]
    if check_choice("decoder_activation", activation) == "sigmoid":
        layers.append(nn.Sigmoid())
    elif activation == "tanh":
        layers.append(nn.Tanh())
    return nn.Sequential(*layers)


def init_linears(modules: Iterable[nn.Module], how: str) -> None:
    """``"normal"``: every nn.Linear inside ``modules`` gets N(0, 0.01) weights and zero biases; ``"torch"``:
    left as built. Draws from torch's global generator (seeded runs stay repeatable)."""
    if check_choice("linear_init", how) == "torch":
        return
    for module in modules:
        for m in module.modules():
            if isinstance(m, nn.Linear):
                nn.init.normal_(m.weight, 0.0, OFFICIAL_STD)
                nn.init.zeros_(m.bias)


def with_legacy_options(options: Mapping[str, Any], known: Iterable[str]) -> dict[str, Any]:
    """Saved model options, the option names the model has -> the options with each missing convention key set to
    how models behaved before it existed (:data:`LEGACY_OPTIONS`)."""
    names = set(known)
    out = dict(options)
    for key, value in LEGACY_OPTIONS.items():
        if key in names and key not in out:
            out[key] = value
    return out
