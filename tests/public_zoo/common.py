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
            if isinstance(m, (nn.Conv1d, nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
                fan_in = m.weight[0].numel()
                bound = gain / fan_in ** 0.5
                m.weight.copy_((torch.rand(m.weight.shape, generator=g) * 2 - 1) * bound)
                if m.bias is not None:
                    m.bias.copy_((torch.rand(m.bias.shape, generator=g) * 2 - 1) * 0.1)
            elif isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                c = m.num_features
                m.running_mean.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)
                m.running_var.copy_(torch.rand(c, generator=g) * 0.5 + 0.75)
                m.weight.copy_(torch.rand(c, generator=g) * 0.5 + 0.75)
                m.bias.copy_(torch.rand(c, generator=g) * 0.2)
    return model.eval()


def reset_neurons(model: nn.Module) -> None:
    """Zero the hidden state of every snnTorch neuron in ``model``, however deeply nested
    (``snntorch.utils.reset`` only looks at the direct children of the module)."""
    for m in model.modules():
        if isinstance(m, snn.SpikingNeuron):
            for name in ("mem", "syn", "spk"):  # the hidden states of the snnTorch neurons
                v = getattr(m, name, None)
                if isinstance(v, torch.Tensor):
                    setattr(m, name, torch.zeros_like(v))


def tune_rates(model: nn.Module, x, timesteps: int, target: float = 0.15,
               rounds: int = 4) -> nn.Module:
    """Scale each neuron's input layer so that the neuron fires near ``target`` spikes per
    neuron per step on ``x`` (the input layer of a neuron is the last Conv2d/Linear
    registered before it). Each round measures every neuron's rate in one run and rescales
    the layers whose neuron is off by more than 2x. Weights only change by positive factors,
    so the architecture and the signs of the random weights are kept."""
    pairs, last = [], None
    for m in model.modules():
        if isinstance(m, (nn.Conv1d, nn.Conv2d, nn.ConvTranspose2d, nn.Linear)) and \
                m.weight.requires_grad:
            last = m
        elif isinstance(m, snn.SpikingNeuron) and last is not None:
            pairs.append((m, last))
            last = None
    rates: dict[int, list] = {}

    def hook(mod, inp, out):
        spk = out[0] if isinstance(out, tuple) else out
        rates.setdefault(id(mod), []).append(float(spk.float().mean()))
    handles = [n.register_forward_hook(hook) for n, _ in pairs]
    xt = torch.as_tensor(x)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.no_grad():
            for _ in range(rounds):
                rates.clear()
                reset_neurons(model)
                for _ in range(timesteps):
                    model(xt)
                done = True
                for neuron, syn in pairs:
                    seen = rates.get(id(neuron), [0.0])
                    r = sum(seen) / len(seen)
                    if 0.5 * target <= r <= 2 * target:
                        continue
                    done = False
                    syn.weight.mul_(min(4.0, max(0.25, (target / r) ** 0.7)) if r > 0 else 4.0)
                if done:
                    break
    finally:
        torch.set_num_threads(threads)
        for h in handles:
            h.remove()
        reset_neurons(model)
    return model
