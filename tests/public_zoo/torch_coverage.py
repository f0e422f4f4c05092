"""Public networks in the forms their authors write them: the snnTorch tutorials' time loop
with explicit state, 1-d convolutions with BatchNorm1d (audio), reset-free readouts,
snn.Lapicque, graded spikes, nearest upsampling with concatenation (detection necks),
dilated convolutions (segmentation). Sizes are reduced; layer types, order and
kernel/stride/padding/dilation follow the cited sources."""

from __future__ import annotations

import snntorch as snn
import torch
from torch import nn

from .common import leaky

#: steps of the time-loop cases (their forward loops this many times)
NUM_STEPS = 6


class Tutorial5Loop(nn.Module):
    """snnTorch tutorial 5 (``docs/tutorials/tutorial_5.rst``) as written there: ``fc1 ->
    lif1 -> fc2 -> lif2``, beta 0.95, ``mem1 = self.lif1.init_leaky()`` and a loop over
    ``num_steps`` passing ``mem`` back, returning ``torch.stack`` of the output spikes and
    membranes; 784-1000-10 there, 64-48-10 here."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(64, 48), snn.Leaky(beta=0.95)
        self.fc2, self.lif2 = nn.Linear(48, 10), snn.Leaky(beta=0.95)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
        spk2_rec, mem2_rec = [], []
        for _ in range(NUM_STEPS):
            spk1, mem1 = self.lif1(self.fc1(x), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            spk2_rec.append(spk2)
            mem2_rec.append(mem2)
        return torch.stack(spk2_rec, dim=0), torch.stack(mem2_rec, dim=0)


class LapicqueDocNet(nn.Module):
    """``snn.Lapicque``'s docstring example (``snntorch/_neurons/lapicque.py``): ``fc1 ->
    Lapicque(beta) -> fc2 -> Lapicque(beta)`` with ``mem`` passed explicitly; here in the
    tutorials' loop, 32-24-8, beta 0.9 (R = 1, C derived: snnTorch's own resolution)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(32, 24), snn.Lapicque(beta=0.9)
        self.fc2, self.lif2 = nn.Linear(24, 8), snn.Lapicque(beta=0.9)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_lapicque(), self.lif2.init_lapicque()
        rec = []
        for _ in range(NUM_STEPS):
            spk1, mem1 = self.lif1(self.fc1(x), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec, dim=0)


class SynapticLoop(nn.Module):
    """``snn.Synaptic``'s docstring example (``snntorch/_neurons/synaptic.py``) with ``syn,
    mem`` passed explicitly (``spk1, syn1, mem1 = self.lif1(cur1, syn1, mem1)``), alpha 0.9,
    beta 0.5, in the tutorials' loop; 32-48-10."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(32, 48), snn.Synaptic(alpha=0.9, beta=0.5)
        self.fc2, self.lif2 = nn.Linear(48, 10), snn.Synaptic(alpha=0.9, beta=0.5)

    def forward(self, x):
        syn1, mem1 = self.lif1.init_synaptic()
        syn2, mem2 = self.lif2.init_synaptic()
        rec = []
        for _ in range(NUM_STEPS):
            spk1, syn1, mem1 = self.lif1(self.fc1(x), syn1, mem1)
            spk2, syn2, mem2 = self.lif2(self.fc2(spk1), syn2, mem2)
            rec.append(spk2)
        return torch.stack(rec, dim=0)


class AlphaDocNet(nn.Module):
    """``snn.Alpha``'s docstring example (``snntorch/_neurons/alpha.py``): ``fc1 ->
    Alpha(alpha=0.9, beta=0.8) -> fc2 -> Alpha``; 32-24-8. Two synaptic currents: no
    single-current neuron computes it (refused, named)."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(32, 24)
        self.lif1 = snn.Alpha(alpha=0.9, beta=0.8, init_hidden=True)
        self.fc2 = nn.Linear(24, 8)
        self.lif2 = snn.Alpha(alpha=0.9, beta=0.8, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


class SHDConv1dBN(nn.Module):
    """A keyword-spotting / SHD 1-d convolutional SNN after ``romainzimmer/s2net``
    (``models.py``: 1-d spiking conv layers with BatchNorm and dilation, then a readout):
    channels are the frequency bins, the signal axis is time-delay taps. ``Conv1d(16, 24,
    5, padding=2) -> BatchNorm1d -> LIF -> Conv1d(24, 24, 3, dilation=2, padding=2) ->
    BatchNorm1d -> LIF -> AvgPool1d(2) -> flatten -> Linear(24*8, 10) -> LIF``, in the
    tutorials' loop over ``num_steps`` with ``mem`` passed."""

    def __init__(self):
        super().__init__()
        self.c1, self.b1, self.l1 = nn.Conv1d(16, 24, 5, padding=2), nn.BatchNorm1d(24), \
            snn.Leaky(beta=0.9)
        self.c2, self.b2, self.l2 = (nn.Conv1d(24, 24, 3, dilation=2, padding=2),
                                     nn.BatchNorm1d(24), snn.Leaky(beta=0.9))
        self.pool = nn.AvgPool1d(2)
        self.fc, self.l3 = nn.Linear(24 * 8, 10), snn.Leaky(beta=0.9)

    def forward(self, x):
        m1, m2, m3 = self.l1.init_leaky(), self.l2.init_leaky(), self.l3.init_leaky()
        rec = []
        for _ in range(NUM_STEPS):
            s1, m1 = self.l1(self.b1(self.c1(x)), m1)
            s2, m2 = self.l2(self.b2(self.c2(s1)), m2)
            s3, m3 = self.l3(self.fc(self.pool(s2).flatten(1)), m3)
            rec.append(s3)
        return torch.stack(rec, dim=0)


class DelaysMLPReadout(nn.Module):
    """The SHD/SSC MLP of ``Thvnvtos/SNN-delays`` (``snn.py``): ``Linear -> BatchNorm1d ->
    LIF -> Dropout`` twice, then ``Linear -> LIF`` whose membrane ``v_seq`` is the output (a
    leaky integrator that is read, never reset); 64-48-48-10 here, the readout as snnTorch
    ``Leaky(reset_mechanism="none", output=True)`` returning ``mem``."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(64, 48), nn.BatchNorm1d(48), leaky(0.9), nn.Dropout(0.1),
            nn.Linear(48, 48), nn.BatchNorm1d(48), leaky(0.9), nn.Dropout(0.1),
            nn.Linear(48, 10))
        self.readout = leaky(0.9, reset_mechanism="none", output=True)

    def forward(self, x):
        spk, mem = self.readout(self.net(x))
        return mem


class GradedSpikesCSNN(nn.Module):
    """snnTorch's graded spikes (``snntorch/_neurons/neurons.py``, ``graded_spikes_factor``:
    each spike carries that constant) in tutorial 6's conv layout with average pooling:
    ``Conv2d(2, 8, 3, padding=1) -> Leaky(graded 0.5) -> AvgPool2d(2) -> Conv2d(8, 8, 3,
    padding=1) -> Leaky -> flatten -> Linear -> Leaky``."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(2, 8, 3, padding=1)
        self.lif1 = leaky(0.9, graded_spikes_factor=0.5)
        self.pool = nn.AvgPool2d(2)
        self.conv2, self.lif2 = nn.Conv2d(8, 8, 3, padding=1), leaky(0.9)
        self.fc, self.lif3 = nn.Linear(8 * 4 * 4, 10), leaky(0.9)

    def forward(self, x):
        s = self.lif2(self.conv2(self.pool(self.lif1(self.conv1(x)))))
        return self.lif3(self.fc(s.flatten(1)))


class EMSYoloNeck(nn.Module):
    """The head of EMS-YOLO's ResNet34 config (``BICLab/EMS-YOLO models/resnet34.yaml``):
    the P5 feature through a 1x1 block, ``Sample(None, 2, 'nearest')``, ``Concat`` with the
    P4 backbone feature, a 3x3 block; a two-level backbone in front (3x3 stride-2 conv +
    BatchNorm + LIF blocks). Channels 2 -> 8 (P4) -> 16 (P5); 16x16 input."""

    def __init__(self):
        super().__init__()
        self.p4 = nn.Sequential(nn.Conv2d(2, 8, 3, 2, 1), nn.BatchNorm2d(8), leaky(0.9))
        self.p5 = nn.Sequential(nn.Conv2d(8, 16, 3, 2, 1), nn.BatchNorm2d(16), leaky(0.9))
        self.lat = nn.Sequential(nn.Conv2d(16, 8, 1), nn.BatchNorm2d(8), leaky(0.9))
        self.up = nn.Upsample(None, 2, "nearest")
        self.fuse = nn.Sequential(nn.Conv2d(16, 8, 3, 1, 1), nn.BatchNorm2d(8), leaky(0.9))

    def forward(self, x):
        p4 = self.p4(x)
        p5 = self.p5(p4)
        return self.fuse(torch.cat([self.up(self.lat(p5)), p4], 1))


class SpikeDeepLab(nn.Module):
    """Spike-DeepLab (``jjd1123/snntorch-implement4spike-deeplab models/snn-deeplab.py``,
    after Kim et al. 2022) in its own form: a loop over ``num_steps`` passing ``mem``,
    ``Conv2d(3x3, pad 1) -> BatchNorm2d -> Leaky`` pairs, an average pool between stages,
    3x3 convolutions with dilation 2 (padding 2) and a wide one (dilation 12 there, 4 here),
    a 1x1 classifier whose per-step currents are the output. Differences, each refused by
    the compiler in the source's form: its ``AvgPool2d(3, 2, 1)`` feeding a padded conv has
    no structured composite and is a 2x2 pool here (the source's pool, one explicit matrix:
    :class:`.dense_fallback.SpikeDeepLabPool3`); its per-step BatchNorm (``b1[step]``, a different network every step) is one
    BatchNorm; its bilinear output resize is left out. 2 -> 8 -> 8 channels, 4 classes,
    16x16."""

    def __init__(self):
        super().__init__()
        self.c1, self.b1, self.lif1 = nn.Conv2d(2, 8, 3, 1, 1), nn.BatchNorm2d(8), \
            snn.Leaky(beta=0.99)
        self.c2, self.b2, self.lif2 = nn.Conv2d(8, 8, 3, 1, 1), nn.BatchNorm2d(8), \
            snn.Leaky(beta=0.99)
        self.a1 = nn.AvgPool2d(2)
        self.c6, self.b6, self.lif6 = nn.Conv2d(8, 8, 3, 1, 2, 2), nn.BatchNorm2d(8), \
            snn.Leaky(beta=0.99)
        self.c7, self.b7, self.lif7 = nn.Conv2d(8, 8, 3, 1, 2, 2), nn.BatchNorm2d(8), \
            snn.Leaky(beta=0.99)
        self.c8, self.b8, self.lif8 = nn.Conv2d(8, 8, 3, 1, 4, 4), nn.BatchNorm2d(8), \
            snn.Leaky(beta=0.99)
        self.c9 = nn.Conv2d(8, 4, 1)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
        mem6, mem7, mem8 = (self.lif6.init_leaky(), self.lif7.init_leaky(),
                            self.lif8.init_leaky())
        out = []
        for _ in range(NUM_STEPS):
            spk1, mem1 = self.lif1(self.b1(self.c1(x)), mem1)
            spk2, mem2 = self.lif2(self.b2(self.c2(spk1)), mem2)
            spk2 = self.a1(spk2)
            spk6, mem6 = self.lif6(self.b6(self.c6(spk2)), mem6)
            spk7, mem7 = self.lif7(self.b7(self.c7(spk6)), mem7)
            spk8, mem8 = self.lif8(self.b8(self.c8(spk7)), mem8)
            out.append(self.c9(spk8))
        return torch.stack(out)


class QuickstartPair(nn.Module):
    """snnTorch quickstart (``docs/quickstart.rst``): the ``nn.Sequential`` whose last
    ``Leaky(output=True)`` returns ``(spk, mem)``, returned whole (both outputs kept);
    1x8x8 -> 32 -> 10."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(64, 32), leaky(0.9),
                                 nn.Linear(32, 10), leaky(0.9, output=True))

    def forward(self, x):
        return self.net(x)


class ImmediateZeroSynaptic(nn.Module):
    """``snn.Synaptic(reset_mechanism="zero", reset_delay=False)`` (``snntorch/_neurons/
    synaptic.py``: the membrane is zeroed in the step it spikes) in the docstring's
    ``fc1 -> Synaptic -> fc2 -> Synaptic`` layout, 32-48-10."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(32, 48)
        self.lif1 = snn.Synaptic(alpha=0.9, beta=0.5, init_hidden=True,
                                 reset_mechanism="zero", reset_delay=False)
        self.fc2 = nn.Linear(48, 10)
        self.lif2 = snn.Synaptic(alpha=0.9, beta=0.5, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


class SAEEncoder(nn.Module):
    """The encoder of snnTorch's spiking autoencoder tutorial
    (``docs/tutorials/tutorial_sae.rst``): ``Conv2d(3, padding 1, stride 2) -> BatchNorm2d ->
    Leaky`` three times, ``Flatten``, ``Linear -> Leaky(output=True)`` returned whole
    (``spk, mem``: the tutorial reads the membranes); 1 -> 32 -> 64 -> 128 channels on 32x32
    there, 1 -> 4 -> 8 -> 8 on 16x16 here, latent 8. (The whole autoencoder, whose decoder
    applies a neuron to unflattened spikes, is :class:`.dense_fallback.SAEFull`.)"""

    def __init__(self):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(1, 4, 3, padding=1, stride=2), nn.BatchNorm2d(4), leaky(0.9),
            nn.Conv2d(4, 8, 3, padding=1, stride=2), nn.BatchNorm2d(8), leaky(0.9),
            nn.Conv2d(8, 8, 3, padding=1, stride=2), nn.BatchNorm2d(8), leaky(0.9),
            nn.Flatten(start_dim=1, end_dim=3), nn.Linear(8 * 2 * 2, 8),
            leaky(0.9, output=True))

    def forward(self, x):
        return self.encoder(x)


class SpikformerSSA(nn.Module):
    """Spikformer's spiking self-attention (``fangwei123456/spikingjelly
    docs/source/tutorials/en/spikformer.rst``, class ``SSA``): ``q, k, v`` each ``Linear ->
    BatchNorm1d -> LIF``, ``attn = q @ k^T * 0.125``, ``attn @ v``. A product of two
    activations: refused, naming the product."""

    def __init__(self, n=4, dim=8):
        super().__init__()
        self.n, self.dim = n, dim
        self.q, self.ql = nn.Linear(dim * n, dim * n), leaky(0.9)
        self.k, self.kl = nn.Linear(dim * n, dim * n), leaky(0.9)
        self.v, self.vl = nn.Linear(dim * n, dim * n), leaky(0.9)
        self.out = leaky(0.9)

    def forward(self, x):
        q = self.ql(self.q(x)).view(-1, self.n, self.dim)
        k = self.kl(self.k(x)).view(-1, self.n, self.dim)
        v = self.vl(self.v(x)).view(-1, self.n, self.dim)
        attn = q @ k.transpose(-2, -1) * 0.125
        return self.out((attn @ v).flatten(1))
