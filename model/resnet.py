"""ResNet-18/34/50 with torchvision's parameter names and shapes (so its ImageNet weights load unchanged).

The last linear layer ``fc`` maps to ``num_outputs`` features (128 in PAC-Net) instead of 1000 classes.
Input (N, 3, H, W) float -> (N, num_outputs).

``width`` (default 64, torchvision's) is the number of channels of the stem and the first stage; the stages have
``width, 2 width, 4 width, 8 width`` channels (times 4 at the output of a bottleneck block). The parameter names
never change; the shapes are torchvision's only at width 64, so ImageNet weights load only there. A narrow
ResNet (e.g. width 8: roughly 1/64 of the parameters and of the convolution work) lets the models train on a CPU.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, kernel_size=1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, width, stride)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(width, width)
        self.bn2 = nn.BatchNorm2d(width)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, width: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = _conv1x1(cin, width)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = _conv3x3(width, width, stride)  # stride on the 3x3, as torchvision (ResNet v1.5)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = _conv1x1(width, width * self.expansion)
        self.bn3 = nn.BatchNorm2d(width * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet v1.5 as in torchvision: stem, four stages, global average pool, linear layer."""

    def __init__(self, block: type[BasicBlock] | type[Bottleneck], layers: list[int], num_outputs: int = 128,
                 in_channels: int = 3, width: int = 64) -> None:
        super().__init__()
        if len(layers) != 4 or min(layers) < 1:
            raise ValueError(f"layers must be four stage depths >= 1, got {layers}")
        if num_outputs < 1 or in_channels < 1:
            raise ValueError(f"num_outputs and in_channels must be >= 1, got {num_outputs} and {in_channels}")
        check_width(width)
        self.width = width
        self.inplanes = width
        self.conv1 = nn.Conv2d(in_channels, width, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = self._stage(block, width, layers[0], 1)
        self.layer2 = self._stage(block, 2 * width, layers[1], 2)
        self.layer3 = self._stage(block, 4 * width, layers[2], 2)
        self.layer4 = self._stage(block, 8 * width, layers[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(8 * width * block.expansion, num_outputs)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _stage(self, block: type[BasicBlock] | type[Bottleneck], width: int, blocks: int, stride: int
               ) -> nn.Sequential:
        downsample = None
        if stride != 1 or self.inplanes != width * block.expansion:
            downsample = nn.Sequential(_conv1x1(self.inplanes, width * block.expansion, stride),
                                       nn.BatchNorm2d(width * block.expansion))
        layers: list[nn.Module] = [block(self.inplanes, width, stride, downsample)]
        self.inplanes = width * block.expansion
        layers += [block(self.inplanes, width) for _ in range(1, blocks)]
        return nn.Sequential(*layers)

    def last_feature_px(self, height: int, width: int) -> tuple[int, int]:
        """Input size (px) -> (rows, columns) of the smallest feature map (layer4's, which its BatchNorms see)."""
        size = [height, width]
        # The stem's 7x7 stride-2 convolution and 3x3 stride-2 max pool, then each stage's first 3x3 convolution.
        for k, stride, pad in ((7, 2, 3), (3, 2, 1), (3, 1, 1), (3, 2, 1), (3, 2, 1), (3, 2, 1)):
            size = [(n + 2 * pad - k) // stride + 1 for n in size]
        return size[0], size[1]

    def forward(self, x: Tensor) -> Tensor:
        """(N, C, H, W) -> (N, num_outputs)."""
        if x.ndim != 4 or x.shape[1] != self.conv1.in_channels:
            raise ValueError(f"expected input (N, {self.conv1.in_channels}, H, W), got {tuple(x.shape)}")
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def check_width(width: object) -> int:
    """A base width (channels of the stem and first stage) -> itself; ValueError unless a whole number >= 1."""
    if isinstance(width, bool) or not isinstance(width, int) or width < 1:
        raise ValueError(f"backbone width (model option backbone_width) must be a whole number >= 1 (64 for "
                         f"torchvision's ResNets), got {width!r}")
    return width


def resnet18(num_outputs: int = 128, in_channels: int = 3, width: int = 64) -> ResNet:
    """ResNet-18 (basic blocks 2, 2, 2, 2); ``width`` 64 is torchvision's."""
    return ResNet(BasicBlock, [2, 2, 2, 2], num_outputs, in_channels, width)


def resnet34(num_outputs: int = 128, in_channels: int = 3, width: int = 64) -> ResNet:
    """ResNet-34 (basic blocks 3, 4, 6, 3); ``width`` 64 is torchvision's."""
    return ResNet(BasicBlock, [3, 4, 6, 3], num_outputs, in_channels, width)


def resnet50(num_outputs: int = 128, in_channels: int = 3, width: int = 64) -> ResNet:
    """ResNet-50 (bottleneck blocks 3, 4, 6, 3, expansion 4); ``width`` 64 is torchvision's."""
    return ResNet(Bottleneck, [3, 4, 6, 3], num_outputs, in_channels, width)


def load_backbone_weights(net: ResNet, path: Path) -> None:
    """Load a torchvision ResNet state dict file into ``net``: every layer but ``fc``, shapes checked strictly."""
    if net.width != 64:
        raise ValueError(f"{path}: torchvision ResNet weights have base width 64, this backbone has width "
                         f"{net.width} (model option backbone_width); build the model with backbone_width=64 "
                         "to load them")
    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except Exception as exc:
        # weights_only refuses pickled objects (pickle.UnpicklingError); a file that is no torch.save at all fails
        # in the zip reader (RuntimeError) or anywhere in the restricted unpickler (EOFError, IndexError, KeyError,
        # ... for a text file). Whatever the exception, the file is not what the option asks for.
        reason = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{path}: not a file of plain weights (a state_dict saved with torch.save): "
                         f"{reason}") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path}: not a file of plain weights (a state_dict): it holds a {type(state).__name__}"
                         f"{' of other things than tensors' if isinstance(state, dict) else ''}")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    own = {k: v for k, v in net.state_dict().items() if not k.startswith("fc.")}
    missing, unexpected = sorted(set(own) - set(state)), sorted(set(state) - set(own))
    if missing or unexpected:
        raise ValueError(f"{path}: not this ResNet's weights: missing {missing[:3]}, unexpected {unexpected[:3]}")
    bad = [k for k in own if tuple(own[k].shape) != tuple(state[k].shape)]
    if bad:
        k = bad[0]
        raise ValueError(f"{path}: {k} has shape {tuple(state[k].shape)}, expected {tuple(own[k].shape)}")
    net.load_state_dict({**net.state_dict(), **state})
