"""sinabs / Speck examples (github.com/synsense/sinabs), IAF neurons -> ``beta = 1``."""

from __future__ import annotations

from torch import nn

from .common import if_neuron


class SinabsSynopsSNN(nn.Module):
    """sinabs how-to "synops loss" SNN (sinabs.readthedocs.io ``how_tos/synops_loss_snn``,
    source ``docs/how_tos`` of the repository): ``Conv2d(1, 16, 5, bias=False) -> IAF ->
    SumPool2d(2) -> Conv2d(16, 32, 5) -> IAF -> SumPool2d(2) -> Conv2d(32, 120, 4) -> IAF ->
    Flatten -> Linear(120, 10) -> IAF``; channels / 4 here on 1x28x28. ``SumPool2d`` is
    written as ``nn.LPPool2d(1, 2)`` (snnTorch's NIR import of a sum pool); pools of spikes
    feeding convolutions are composed into them."""

    def __init__(self):
        super().__init__()
        self.seq = nn.Sequential(
            nn.Conv2d(1, 4, 5, bias=False), if_neuron(), nn.LPPool2d(1, 2),
            nn.Conv2d(4, 8, 5, bias=False), if_neuron(2.0), nn.LPPool2d(1, 2),
            nn.Conv2d(8, 30, 4, bias=False), if_neuron(2.0), nn.Flatten(),
            nn.Linear(30, 10, bias=False), if_neuron())

    def forward(self, x):
        return self.seq(x)


class SinabsWeightTransferCNN(nn.Module):
    """sinabs tutorial "Converting an ANN to an SNN"
    (``docs/tutorials/weight_transfer_mnist.ipynb``), the converted model it prints: ``Conv2d(1, 20, 5, bias=False) -> IAF -> AvgPool2d(2, 2) ->
    Conv2d(20, 32, 5) -> IAF -> AvgPool2d(2, 2) -> Conv2d(32, 128, 3) -> IAF -> AvgPool2d(2, 2)
    -> Flatten -> Linear(128, 500) -> IAF -> Linear(500, 10) -> IAF``; here channels 5-8-32 and
    Linear 32 -> 50 -> 10, 1x28x28."""

    def __init__(self):
        super().__init__()
        self.seq = nn.Sequential(
            nn.Conv2d(1, 5, 5, 1, bias=False), if_neuron(), nn.AvgPool2d(2, 2),
            nn.Conv2d(5, 8, 5, 1, bias=False), if_neuron(), nn.AvgPool2d(2, 2),
            nn.Conv2d(8, 32, 3, 1, bias=False), if_neuron(), nn.AvgPool2d(2, 2), nn.Flatten(),
            nn.Linear(32, 50, bias=False), if_neuron(), nn.Linear(50, 10, bias=False),
            if_neuron())

    def forward(self, x):
        return self.seq(x)
