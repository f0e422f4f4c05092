"""Public networks whose linear maps between two neuron layers have no structured form
(conv, pool, dense) and deploy as one explicit matrix (``passes/compose_dense.py``): a
``Linear -> Leaky -> Unflatten -> Leaky -> ConvTranspose2d`` decoder and an overlapping
average pool feeding a padded convolution. Sizes are reduced; layer types, order and
kernel/stride/padding follow the cited sources."""

from __future__ import annotations

import snntorch as snn
from torch import nn

from .common import leaky
from .torch_coverage import SpikeDeepLab


class SAEFull(nn.Module):
    """snnTorch's spiking autoencoder (``docs/tutorials/tutorial_sae.rst``, class ``SAE``)
    one step at a time: the encoder (``Conv2d(3, padding 1, stride 2) -> BatchNorm2d ->
    Leaky`` three times, ``Flatten``, ``Linear -> Leaky(output=True)``), ``linearNet``
    (``Linear(latent, C*4*4) -> Leaky(output=True)``) and the decoder (``Unflatten`` of the
    spikes, a ``Leaky`` on the unflattened spikes, ``ConvTranspose2d(3, stride 2, padding 1,
    output_padding 1) -> BatchNorm2d -> Leaky`` twice, a last ``ConvTranspose2d ->
    Leaky(output=True, threshold=20000)`` whose ``(spk, mem)`` is returned); 1 -> 32 -> 64
    -> 128 channels on 32x32 and latent 32 there, 1 -> 4 -> 8 -> 8 on 16x16, latent 8
    here."""

    def __init__(self):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(1, 4, 3, padding=1, stride=2), nn.BatchNorm2d(4), leaky(0.9),
            nn.Conv2d(4, 8, 3, padding=1, stride=2), nn.BatchNorm2d(8), leaky(0.9),
            nn.Conv2d(8, 8, 3, padding=1, stride=2), nn.BatchNorm2d(8), leaky(0.9),
            nn.Flatten(start_dim=1, end_dim=3), nn.Linear(8 * 2 * 2, 8),
            leaky(0.9, output=True))
        self.linearNet = nn.Sequential(nn.Linear(8, 8 * 2 * 2), leaky(0.9, output=True))
        self.decoder = nn.Sequential(
            nn.Unflatten(1, (8, 2, 2)), leaky(0.9),
            nn.ConvTranspose2d(8, 8, 3, padding=1, stride=(2, 2), output_padding=1),
            nn.BatchNorm2d(8), leaky(0.9),
            nn.ConvTranspose2d(8, 4, 3, padding=1, stride=(2, 2), output_padding=1),
            nn.BatchNorm2d(4), leaky(0.9),
            nn.ConvTranspose2d(4, 1, 3, padding=1, stride=(2, 2), output_padding=1),
            snn.Leaky(beta=0.9, init_hidden=True, output=True, threshold=20000))

    def forward(self, x):
        spk, _ = self.encoder(x)
        spk, _ = self.linearNet(spk)
        return self.decoder(spk)


class SpikeDeepLabPool3(SpikeDeepLab):
    """Spike-DeepLab (``jjd1123/snntorch-implement4spike-deeplab models/snn-deeplab.py``)
    with its own overlapping ``AvgPool2d(3, 2, 1)`` between the stages, feeding the padded
    dilated conv ``c6`` (no single convolution equals the pair: one explicit matrix); the
    rest as :class:`~.torch_coverage.SpikeDeepLab`."""

    def __init__(self):
        super().__init__()
        self.a1 = nn.AvgPool2d(3, 2, 1)

