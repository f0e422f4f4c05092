"""A depthwise-separable spiking MobileNet-V1 with learned per-neuron thresholds and decays.

Source: a public snnTorch MobileNetV1 (classes ``DepthwiseSeparableConv`` and ``MobileNetV1``;
the code index that found it names no repository): ``conv3x3 s2 (bias=False) -> BN -> Leaky``,
then blocks of ``depthwise conv3x3 (groups = channels, bias=False) -> BN -> Leaky -> pointwise
conv1x1 (bias=False) -> BN -> Leaky`` with strides 1 and 2, ``Flatten -> Linear -> Leaky``;
every ``snn.Leaky`` has ``learn_beta=True, learn_threshold=True`` with a tensor threshold and
beta broadcast over the feature map. Here the thresholds and betas are full per-neuron
``[C, H, W]`` tensors (a learned map per neuron), input 2x16x16, channels 8-16-32 in place of
32-64-...-1024, two blocks, a 4-class head.
"""

from __future__ import annotations

import torch
from torch import nn

from .common import leaky


def _learned(shape, gen: torch.Generator, lo: float, hi: float) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(shape, generator=gen)


def _lif(shape, gen):
    return leaky(beta=_learned(shape, gen, 0.5, 0.95), threshold=_learned(shape, gen, 0.5, 1.5),
                 learn_beta=True, learn_threshold=True)


class _DepthwiseSeparable(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int, side: int, gen: torch.Generator):
        super().__init__()
        out = side // stride
        self.depthwise = nn.Conv2d(cin, cin, 3, stride=stride, padding=1, groups=cin, bias=False)
        self.bn1, self.lif1 = nn.BatchNorm2d(cin), _lif((cin, out, out), gen)
        self.pointwise = nn.Conv2d(cin, cout, 1, bias=False)
        self.bn2, self.lif2 = nn.BatchNorm2d(cout), _lif((cout, out, out), gen)

    def forward(self, x):
        x = self.lif1(self.bn1(self.depthwise(x)))
        return self.lif2(self.bn2(self.pointwise(x)))


class MobileNetLearnedThresholds(nn.Module):
    """conv s2 (2 -> 8, 16x16 -> 8x8), DS(8 -> 16, s1), DS(16 -> 32, s2, 4x4), fc 512 -> 4."""

    def __init__(self):
        super().__init__()
        gen = torch.Generator().manual_seed(7)
        self.conv1 = nn.Conv2d(2, 8, 3, stride=2, padding=1, bias=False)
        self.bn1, self.lif1 = nn.BatchNorm2d(8), _lif((8, 8, 8), gen)
        self.ds1 = _DepthwiseSeparable(8, 16, 1, 8, gen)
        self.ds2 = _DepthwiseSeparable(16, 32, 2, 8, gen)
        self.flt = nn.Flatten()
        self.fc, self.lif_out = nn.Linear(32 * 4 * 4, 4), _lif((4,), gen)

    def forward(self, x):
        x = self.lif1(self.bn1(self.conv1(x)))
        x = self.ds2(self.ds1(x))
        return self.lif_out(self.fc(self.flt(x)))
