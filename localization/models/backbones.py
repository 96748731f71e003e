"""1-D feature extractors F_e for CSI amplitude vectors (docs/paper.md#the-sis-model: MobileNet, ResNet, Inception).

Every backbone maps (B, C, f) -> (B, f_h). C is 1 when one sensor's amplitudes are read at a time (SiS) and S
when the sensors are stacked as channels (the single-task baseline). The subcarrier axis is short (f ~ 50) and the
amplitude profile is smooth across neighbouring subcarriers, so each net starts with a stride-2 stem (on a CPU the
activation volume, not the FLOPs, bounds the speed), downsamples twice more, and ends with a small adaptive pool +
linear layer instead of a global average: the *shape* of the profile across subcarriers is the fingerprint, and a
global mean would throw most of it away.
They are deliberately small (tens of thousands of weights) so they train in minutes on two CPU cores.
"""

from __future__ import annotations

import torch
from torch import nn

BACKBONES = ("mobilenet", "resnet", "inception")
_POOLED_LENGTH = 4


def _conv_bn(c_in: int, c_out: int, kernel: int, stride: int = 1, groups: int = 1, act: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [
        nn.Conv1d(c_in, c_out, kernel, stride=stride, padding=kernel // 2, groups=groups, bias=False),
        nn.BatchNorm1d(c_out),
    ]
    if act:
        layers.append(nn.ReLU6(inplace=True))
    return nn.Sequential(*layers)


class _Head(nn.Sequential):
    """Pool to a fixed short length, flatten, project to f_h."""

    def __init__(self, channels: int, f_h: int):
        super().__init__(
            nn.AdaptiveAvgPool1d(_POOLED_LENGTH),
            nn.Flatten(),
            nn.Linear(channels * _POOLED_LENGTH, f_h),
            nn.ReLU(inplace=True),
        )


class InvertedResidual(nn.Module):
    """MobileNetV2 block: 1x1 expand, depthwise conv, 1x1 linear projection; residual when shapes match."""

    def __init__(self, c_in: int, c_out: int, stride: int, expand: int = 3, kernel: int = 5):
        super().__init__()
        hidden = c_in * expand
        self.use_residual = stride == 1 and c_in == c_out
        self.block = nn.Sequential(
            _conv_bn(c_in, hidden, 1),
            _conv_bn(hidden, hidden, kernel, stride=stride, groups=hidden),
            _conv_bn(hidden, c_out, 1, act=False),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.block(x)
        return x + out if self.use_residual else out


class MobileNet1D(nn.Module):
    def __init__(self, in_channels: int = 1, f_h: int = 128):
        super().__init__()
        self.features = nn.Sequential(
            _conv_bn(in_channels, 16, 5, stride=2),
            InvertedResidual(16, 16, 1, expand=2),
            InvertedResidual(16, 24, 2, expand=3),
            InvertedResidual(24, 24, 1, expand=3),
            InvertedResidual(24, 32, 2, expand=3),
            _conv_bn(32, 64, 1),
        )
        self.head = _Head(64, f_h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


class BasicBlock1D(nn.Module):
    """ResNet basic block: two 3-tap convs, identity or 1x1-projected shortcut."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.body = nn.Sequential(
            nn.Conv1d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm1d(c_out),
            nn.ReLU(inplace=True),
            nn.Conv1d(c_out, c_out, 3, padding=1, bias=False),
            nn.BatchNorm1d(c_out),
        )
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv1d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm1d(c_out))
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.body(x) + self.shortcut(x))


class ResNet1D(nn.Module):
    def __init__(self, in_channels: int = 1, f_h: int = 128):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv1d(in_channels, 24, 5, stride=2, padding=2, bias=False),
            nn.BatchNorm1d(24),
            nn.ReLU(inplace=True),
            BasicBlock1D(24, 24, 1),
            BasicBlock1D(24, 32, 2),
            BasicBlock1D(32, 48, 2),
        )
        self.head = _Head(48, f_h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


class InceptionModule1D(nn.Module):
    """Parallel 1-, 3-, 5-tap and pooled branches, concatenated (c_out = 4 * branch)."""

    def __init__(self, c_in: int, branch: int):
        super().__init__()
        self.b1 = _conv_bn(c_in, branch, 1)
        self.b3 = nn.Sequential(_conv_bn(c_in, branch, 1), _conv_bn(branch, branch, 3))
        self.b5 = nn.Sequential(_conv_bn(c_in, branch, 1), _conv_bn(branch, branch, 5))
        self.bp = nn.Sequential(nn.MaxPool1d(3, stride=1, padding=1), _conv_bn(c_in, branch, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.b1(x), self.b3(x), self.b5(x), self.bp(x)], dim=1)


class Inception1D(nn.Module):
    def __init__(self, in_channels: int = 1, f_h: int = 128):
        super().__init__()
        self.features = nn.Sequential(
            _conv_bn(in_channels, 16, 5, stride=2),
            InceptionModule1D(16, 8),
            nn.MaxPool1d(2),
            InceptionModule1D(32, 12),
            nn.MaxPool1d(2),
            InceptionModule1D(48, 12),
        )
        self.head = _Head(48, f_h)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


_REGISTRY: dict[str, type[nn.Module]] = {"mobilenet": MobileNet1D, "resnet": ResNet1D, "inception": Inception1D}


def make_backbone(name: str, f_h: int = 128, in_channels: int = 1) -> nn.Module:
    """Build a backbone by name ("mobilenet", "resnet", "inception"): (B, in_channels, f) -> (B, f_h)."""
    if name not in _REGISTRY:
        raise ValueError(f"unknown backbone {name!r}; expected one of {', '.join(BACKBONES)}")
    if f_h < 1 or in_channels < 1:
        raise ValueError(f"backbone {name!r}: f_h and in_channels must be positive, got {f_h}, {in_channels}")
    return _REGISTRY[name](in_channels=in_channels, f_h=f_h)
