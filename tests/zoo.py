"""Small snnTorch models covering each supported construct (importable as ``zoo:Name``)."""

import snntorch as snn
import torch
import torch.nn.functional as F
from torch import nn


def leaky(beta=0.8, threshold=0.5, reset="subtract", **kw):
    return snn.Leaky(beta=beta, threshold=threshold, reset_mechanism=reset, init_hidden=True,
                     **kw)


class ConvLinear(nn.Module):
    """conv -> LIF -> avgpool -> flatten -> linear -> LIF; reset mode as a parameter."""

    def __init__(self, reset="subtract", channels=4, size=8):
        super().__init__()
        self.conv = nn.Conv2d(2, channels, 3, padding=1)
        self.lif1 = leaky(reset=reset)
        self.pool = nn.AvgPool2d(2)
        self.flat = nn.Flatten()
        self.fc = nn.Linear(channels * (size // 2) ** 2, 5)
        self.lif2 = leaky(0.9, 0.4, reset=reset)

    def forward(self, x):
        return self.lif2(self.fc(self.flat(self.pool(self.lif1(self.conv(x))))))


class PerChannel(nn.Module):
    """Per-channel beta and threshold, zero reset, BatchNorm, strided and dilated convs."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 6, 3, stride=2, padding=2, dilation=2)
        self.bn = nn.BatchNorm2d(6)
        beta = torch.linspace(0.5, 0.95, 6).reshape(6, 1, 1)
        thr = torch.linspace(0.2, 0.7, 6).reshape(6, 1, 1)
        self.lif = snn.Leaky(beta=beta, threshold=thr, reset_mechanism="zero",
                             init_hidden=True, learn_beta=True)
        self.conv2 = nn.Conv2d(6, 4, 1, groups=2)
        self.lif2 = leaky(reset="zero")

    def step(self, x):
        return self.lif2(self.conv2(self.lif(self.bn(self.conv(x)))))


class ConcatAdd(nn.Module):
    """Concat and add skips, Sequential and Identity, functional conv, ConvTranspose."""

    def __init__(self):
        super().__init__()
        self.a = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), nn.Identity(), leaky())
        self.b = nn.Sequential(nn.Conv2d(4, 4, 3, padding=1), leaky(0.7, 0.3))
        self.c = nn.Conv2d(8, 4, 1)
        self.lif_c = leaky()
        self.w = nn.Parameter(torch.randn(4, 4, 3, 3) * 0.3)
        self.lif_d = leaky(0.6, 0.4)
        self.up = nn.ConvTranspose2d(4, 2, 2, stride=2)
        self.gn = nn.GroupNorm(2, 2)
        self.lif_up = leaky()

    def step(self, x):
        a = self.a(x)
        b = self.b(a)
        c = self.lif_c(self.c(torch.cat([a, b], dim=1)))
        d = self.lif_d(F.conv2d(c, self.w, padding=1) + self.c(torch.cat((b, a), 1)))
        e = self.lif_up(self.gn(self.up(a + d)))
        return d, e


class TupleLeaky(nn.Module):
    """Neurons with init_hidden=False that return (spk, mem) and keep state internally."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(6, 8)
        self.lif1 = snn.Leaky(beta=0.85, threshold=0.3)
        self.fc2 = nn.Linear(8, 3)
        self.lif2 = snn.Leaky(beta=0.9, threshold=0.2, output=True)

    def forward(self, x):
        spk1, _ = self.lif1(self.fc1(x))
        spk2, mem2 = self.lif2(self.fc2(spk1))
        return spk2


class Unsupported(nn.Module):
    """Uses two unsupported operations (bicubic Upsample, torch.sigmoid)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(2, 4, 3)
        self.up = nn.Upsample(scale_factor=2, mode="bicubic")
        self.lif = leaky()

    def forward(self, x):
        return self.lif(torch.sigmoid(self.up(self.conv(x))))


def heaviside(x):
    """Module-level spike function, so a whole model can be pickled (snnTorch's default
    surrogate is a closure)."""
    return (x > 0).float()


def picklable(model):
    for m in model.modules():
        if isinstance(m, snn.SpikingNeuron):
            m.spike_grad = heaviside
    return model
