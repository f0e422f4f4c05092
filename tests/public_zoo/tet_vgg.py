"""TET's VGGSNN (github.com/brain-intelligence-lab/temporal_efficient_training,
``models/VGG_models.py``)."""

from __future__ import annotations

import torch
from torch import nn

from .common import leaky


class TETVGGSNN(nn.Module):
    """``VGGSNN``: ``Layer(2, 64), Layer(64, 128), AvgPool2d(2), Layer(128, 256), Layer(256,
    256), AvgPool2d(2), Layer(256, 512), Layer(512, 512), AvgPool2d(2), Layer(512, 512),
    Layer(512, 512), AvgPool2d(2)``, ``flatten``, ``Linear(512*3*3, 10)`` (non-spiking
    readout), where ``Layer = conv3x3 s1 p1 -> BN -> LIFSpike`` (tau 0.5 -> beta 0.5) on 48x48
    DVS frames; widths / 16 here on 2x32x32 (a 2x2 map before the classifier). The average
    pools of spikes feed convolutions: composed into them."""

    def __init__(self):
        super().__init__()
        def layer(cin, cout):
            return [nn.Conv2d(cin, cout, 3, 1, 1), nn.BatchNorm2d(cout), leaky(0.5)]
        pool = nn.AvgPool2d(2)
        self.features = nn.Sequential(*layer(2, 4), *layer(4, 8), pool, *layer(8, 16),
                                      *layer(16, 16), pool, *layer(16, 32), *layer(32, 32),
                                      pool, *layer(32, 32), *layer(32, 32), pool)
        self.classifier = nn.Linear(32 * 2 * 2, 10)

    def forward(self, x):
        return self.classifier(torch.flatten(self.features(x), 1))
