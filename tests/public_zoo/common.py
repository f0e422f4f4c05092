"""Shared pieces of the public zoo: the neuron factory and weight scaling.

Sources are spiking networks written in snnTorch, spikingjelly, sinabs, lava-dl or TET's own
layers; each is rebuilt here with ``snn.Leaky`` neurons (``init_hidden=True``, one timestep
per ``forward``), the source's layer types, order and kernel/stride/padding, and fewer
channels and smaller inputs so the tests stay fast. spikingjelly ``IFNode`` and sinabs
``IAF`` are integrate-and-fire: ``beta = 1``.
"""

from __future__ import annotations

import snntorch as snn
import torch
from torch import nn


def leaky(beta: float = 0.9, threshold: float = 1.0, **kw) -> snn.Leaky:
    return snn.Leaky(beta=beta, threshold=threshold, init_hidden=True, **kw)


def if_neuron(threshold: float = 1.0, **kw) -> snn.Leaky:
    """Integrate-and-fire (spikingjelly ``IFNode``, sinabs ``IAF``): no leak."""
    return snn.Leaky(beta=1.0, threshold=threshold, init_hidden=True, **kw)


def scale_weights(model: nn.Module, gain: float, seed: int) -> nn.Module:
    """Random weights with plausible firing rates: PyTorch's default initialisation (uniform,
    std ~ 0.58 / sqrt(fan_in)) times ``gain``; BatchNorm gets random eval statistics.
    Deterministic in ``seed``."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                fan_in = m.weight[0].numel()
                bound = gain / fan_in ** 0.5
                m.weight.copy_((torch.rand(m.weight.shape, generator=g) * 2 - 1) * bound)
                if m.bias is not None:
                    m.bias.copy_((torch.rand(m.bias.shape, generator=g) * 2 - 1) * 0.1)
            elif isinstance(m, nn.BatchNorm2d):
                c = m.num_features
                m.running_mean.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(c, generator=g) * 0.5 + 0.75)
                m.weight.copy_(torch.rand(c, generator=g) * 0.5 + 0.75)
                m.bias.copy_(torch.rand(c, generator=g) * 0.2)
    return model.eval()
