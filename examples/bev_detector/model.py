"""The BEV detector: spiking BEV encoder-decoder (U-Net) in snnTorch.

Architecture of ``shared/specs/seed-detector.md`` at ``width=1.0``: stem, four downsampling
blocks DB1..DB4 (Conv5x5|GN|LIF, Conv3x3|GN|LIF, concat with the block input, strided
Conv3x3|GN|LIF), four upsampling blocks UB4_4..UB1_2 (ConvTranspose 2x2 s2|GN|LIF, concat with
the encoder skip, Conv3x3|GN|LIF), and three heads (Conv3x3|LIF, Conv1x1|LIF) for keypoints
(1 channel), box dimensions (3) and rotation bins (31).

Every LIF is ``snn.Leaky`` with subtract reset, learnable scalar beta and threshold, and
``init_hidden=True`` (state lives in the module). ``step(x)`` is one timestep and is what
nircompile traces; ``forward(x)`` runs ``timesteps`` steps and returns spike trains.

``width`` scales every channel count (rounded, at least 1); ``gn_groups`` is the GroupNorm
group count, reduced to ``gcd(channels, gn_groups)`` where it does not divide; ``gn_groups=0``
builds the deployable form without GroupNorm (each norm folded into its convolution by
``nircompile.finetune.deployable``, which the deployment-aware fine-tuned checkpoint holds).
"""

from __future__ import annotations

import math

import snntorch as snn
import torch
from snntorch import surrogate
from torch import nn

#: Paper block of each module path prefix, in network order (used by reports).
BLOCKS = ["Stem", "DB1", "DB2", "DB3", "DB4", "UB4_4", "UB3_4", "UB2_3", "UB1_2",
          "Keypoint", "Box", "Rotation"]
_PREFIX_BLOCK = {"stem": "Stem", "db1": "DB1", "db2": "DB2", "db3": "DB3", "db4": "DB4",
                 "ub4_4": "UB4_4", "ub3_4": "UB3_4", "ub2_3": "UB2_3", "ub1_2": "UB1_2",
                 "kp": "Keypoint", "box": "Box", "rot": "Rotation"}


def block_of(module_path: str) -> str | None:
    """Paper block name of a module path such as ``db1.c1.conv`` (None if not in the map)."""
    return _PREFIX_BLOCK.get(module_path.split(".")[0])


def _lif(beta: float, threshold: float) -> snn.Leaky:
    return snn.Leaky(beta=beta, threshold=threshold, learn_beta=True, learn_threshold=True,
                     reset_mechanism="subtract", init_hidden=True,
                     spike_grad=surrogate.fast_sigmoid(slope=10))


class ConvGNLIF(nn.Module):
    """``conv -> GroupNorm -> LIF`` (``norm=False``: ``conv -> LIF``, as in the heads)."""

    def __init__(self, cin, cout, k, stride=1, gn_groups=8, norm=True, transposed=False,
                 beta=0.9, threshold=1.0):
        super().__init__()
        if transposed:
            self.conv = nn.ConvTranspose2d(cin, cout, k, stride=stride)
        else:
            self.conv = nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2)
        # gn_groups = 0: the deployable form, GroupNorm already folded into the conv
        # (nircompile.finetune), no normalisation module
        use_gn = norm and gn_groups > 0
        self.gn = nn.GroupNorm(math.gcd(cout, gn_groups), cout) if use_gn else nn.Identity()
        self.lif = _lif(beta, threshold)

    def forward(self, x):
        return self.lif(self.gn(self.conv(x)))


class DownBlock(nn.Module):
    """DB: ``c2(c1(x))``, skip = ``cat(c2 out, x)``, pooled = strided conv of the skip."""

    def __init__(self, cin, c, gn_groups):
        super().__init__()
        self.c1 = ConvGNLIF(cin, c, 5, gn_groups=gn_groups)
        self.c2 = ConvGNLIF(c, c, 3, gn_groups=gn_groups)
        self.pool = ConvGNLIF(c + cin, c + cin, 3, stride=2, gn_groups=gn_groups)

    def forward(self, x):
        skip = torch.cat([self.c2(self.c1(x)), x], dim=1)
        return skip, self.pool(skip)


class UpBlock(nn.Module):
    """UB: ``up`` = ConvTranspose 2x2 s2|GN|LIF, then ``conv`` of ``cat(up, skip)``."""

    def __init__(self, cin, cskip, cout, gn_groups):
        super().__init__()
        self.up = ConvGNLIF(cin, cin, 2, stride=2, gn_groups=gn_groups, transposed=True)
        self.conv = ConvGNLIF(cin + cskip, cout, 3, gn_groups=gn_groups)

    def forward(self, x, skip):
        return self.conv(torch.cat([self.up(x), skip], dim=1))


class Head(nn.Module):
    """Conv3x3 -> LIF -> Conv1x1 -> LIF, no normalisation."""

    def __init__(self, cin, hidden, cout):
        super().__init__()
        self.a = ConvGNLIF(cin, hidden, 3, norm=False)
        self.b = ConvGNLIF(hidden, cout, 1, norm=False)

    def forward(self, x):
        return self.b(self.a(x))


class SpikingBEVDetector(nn.Module):
    """The BEV detector. Input ``[B, in_channels, H, W]`` with ``H, W`` divisible by 16.

    ``variant``: ``"spike"`` (outputs decoded from mean firing rates) or ``"vmem"`` (from the
    heads' final membrane potentials). Both run the same network; only decoding differs.
    """

    block_of = staticmethod(block_of)  # paper block of a module path, read by reports
    #: role of each output (keypoint heatmap, box, rotation): the traced graph records it in
    #: ``graph.meta["output_roles"]``; a "heatmap" output gets peak agreement in the reports
    output_roles = ("heatmap", None, None)

    def __init__(self, width: float = 1.0, in_channels: int = 11, input_size: int = 320,
                 timesteps: int = 13, gn_groups: int = 8, variant: str = "spike",
                 rot_bins: int = 31):
        super().__init__()
        if variant not in ("spike", "vmem"):
            raise ValueError(f"variant must be 'spike' or 'vmem', got {variant!r}")
        self.width, self.in_channels, self.input_size = width, in_channels, input_size
        self.timesteps, self.variant = timesteps, variant

        def ch(c):
            return max(1, int(round(c * width)))

        s, c1, c2, c3, c4 = ch(16), ch(32), ch(64), ch(128), ch(256)
        self.stem = ConvGNLIF(in_channels, s, 3, norm=False)
        self.db1 = DownBlock(s, c1, gn_groups)
        k1 = c1 + s
        self.db2 = DownBlock(k1, c2, gn_groups)
        k2 = c2 + k1
        self.db3 = DownBlock(k2, c3, gn_groups)
        k3 = c3 + k2
        self.db4 = DownBlock(k3, c4, gn_groups)
        k4 = c4 + k3
        self.ub4_4 = UpBlock(k4, k4, k4, gn_groups)
        self.ub3_4 = UpBlock(k4, k3, k3, gn_groups)
        self.ub2_3 = UpBlock(k3, k2, k2, gn_groups)
        self.ub1_2 = UpBlock(k2, k1, k1, gn_groups)
        hidden = ch(12)
        self.kp = Head(k1, hidden, 1)
        self.box = Head(k1, hidden, 3)
        self.rot = Head(k1, hidden, rot_bins)

    def step(self, x):
        """One timestep: frame ``x`` -> (keypoint, box, rotation) spikes."""
        x = self.stem(x)
        s1, x = self.db1(x)
        s2, x = self.db2(x)
        s3, x = self.db3(x)
        s4, x = self.db4(x)
        x = self.ub4_4(x, s4)
        x = self.ub3_4(x, s3)
        x = self.ub2_3(x, s2)
        x = self.ub1_2(x, s1)
        return self.kp(x), self.box(x), self.rot(x)

    def head_lifs(self):
        return self.kp.b.lif, self.box.b.lif, self.rot.b.lif

    def reset_state(self):
        for m in self.modules():
            if isinstance(m, snn.SpikingNeuron):
                m.reset_mem()

    def forward(self, x, timesteps: int | None = None):
        """Run ``timesteps`` steps on the same frame (self coding).

        Returns ``(kp, box, rot)`` spike trains ``[T, B, C, H, W]`` and the heads' membrane
        potentials ``[T, B, C, H, W]`` as a second tuple.
        """
        T = timesteps or self.timesteps
        self.reset_state()
        spikes, mems = [[], [], []], [[], [], []]
        for _ in range(T):
            out = self.step(x)
            for k, (spk, lif) in enumerate(zip(out, self.head_lifs())):
                spikes[k].append(spk)
                mems[k].append(lif.mem)
        return (tuple(torch.stack(s) for s in spikes), tuple(torch.stack(m) for m in mems))
