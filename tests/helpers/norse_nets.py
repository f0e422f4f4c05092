"""norse networks for the NIR exporter tests (norse/norse ``norse.torch``)."""

import torch
from torch import nn


def iaf_mlp(norse):
    """``Linear(12, 16) -> IAFCell -> Linear(16, 5) -> IAFCell`` with weights scaled to spike,
    torch seed 0, and its frames ``x`` ``[3, 12]``: ``(net, x)``."""
    torch.manual_seed(0)
    net = norse.SequentialState(nn.Linear(12, 16), norse.IAFCell(), nn.Linear(16, 5),
                                norse.IAFCell())
    with torch.no_grad():
        net[0].weight.mul_(2)
        net[2].weight.mul_(3)
    return net, torch.rand(3, 12)
