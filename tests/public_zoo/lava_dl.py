"""lava-dl PilotNet (github.com/lava-nc/lava-dl,
``tutorials/lava/lib/dl/netx/pilotnet_snn/benchmark.ipynb`` and
``tutorials/lava/lib/dl/slayer/pilotnet/train.ipynb``)."""

from __future__ import annotations

from torch import nn

from .common import leaky


class PilotNetLIF(nn.Module):
    """PilotNet LIF: five 3x3 convs (strides 2, 2, 2, (2, 1) with H padding 1, 1), then dense
    -> 100 -> 50 -> 10 -> 1 with a LIF after each (the layer table of the netx notebook, as in
    ``benchmarks/map_pilotnet_vs_lava.py``); channels 24-36-48-64-64 there, / 4 here, input
    3x66x100 instead of 3x66x200."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(3, 6, 3, stride=2), leaky()
        self.c2, self.l2 = nn.Conv2d(6, 9, 3, stride=2), leaky()
        self.c3, self.l3 = nn.Conv2d(9, 12, 3, stride=2), leaky()
        self.c4, self.l4 = nn.Conv2d(12, 16, 3, stride=(2, 1), padding=(1, 0)), leaky()
        self.c5, self.l5 = nn.Conv2d(16, 16, 3), leaky()
        self.f1, self.m1 = nn.Linear(16 * 2 * 7, 25), leaky()
        self.f2, self.m2 = nn.Linear(25, 12), leaky()
        self.f3, self.m3 = nn.Linear(12, 10), leaky()
        self.f4, self.m4 = nn.Linear(10, 1), leaky()

    def forward(self, x):
        x = self.l5(self.c5(self.l4(self.c4(self.l3(self.c3(self.l2(self.c2(self.l1(
            self.c1(x))))))))))
        x = x.flatten(1)
        return self.m4(self.f4(self.m3(self.f3(self.m2(self.f2(self.m1(self.f1(x))))))))
