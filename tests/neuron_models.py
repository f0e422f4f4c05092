"""Small snnTorch models with each neuron type nircompile supports (test fixtures)."""

import snntorch as snn
import torch
from torch import nn


class Net(nn.Module):
    """``Linear -> neuron -> Linear -> neuron`` (or the conv form) around one neuron kind."""

    def __init__(self, make, conv: bool = False, c: int = 4, hw: int = 6, n_in: int = 12,
                 hidden: int = 16, n_out: int = 5):
        super().__init__()
        self.conv = conv
        if conv:
            self.fc1 = nn.Conv2d(2, c, 3, padding=1)
            self.lif1 = make(c, True)
            self.flat = nn.Flatten()
            self.fc2 = nn.Linear(c * hw * hw, n_out)
        else:
            self.fc1 = nn.Linear(n_in, hidden)
            self.lif1 = make(hidden, False)
            self.flat = nn.Identity()
            self.fc2 = nn.Linear(hidden, n_out)
        self.lif2 = snn.Leaky(beta=0.9, threshold=0.5, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.flat(self.lif1(self.fc1(x)))))


def synaptic(n, conv):
    return snn.Synaptic(alpha=0.7, beta=0.85, threshold=0.5, init_hidden=True)


def rleaky_linear(n, conv):
    return snn.RLeaky(beta=0.8, threshold=0.5, linear_features=n, init_hidden=True)


def rleaky_conv(n, conv):
    return snn.RLeaky(beta=0.8, threshold=0.5, conv2d_channels=n, kernel_size=3,
                      init_hidden=True)


def rleaky_one_to_one(n, conv):
    return snn.RLeaky(beta=0.8, threshold=0.5, all_to_all=False, V=0.4, init_hidden=True)


def rleaky_one_to_one_per_neuron(n, conv):
    return snn.RLeaky(beta=0.8, threshold=0.5, all_to_all=False,
                      V=torch.linspace(-0.5, 0.5, n), init_hidden=True)


def rsynaptic_linear(n, conv):
    return snn.RSynaptic(alpha=0.6, beta=0.8, threshold=0.5, linear_features=n,
                         init_hidden=True)


def rsynaptic_conv(n, conv):
    return snn.RSynaptic(alpha=0.6, beta=0.8, threshold=0.5, conv2d_channels=n, kernel_size=3,
                         init_hidden=True)


def integrate_and_fire(n, conv):
    return snn.Leaky(beta=1.0, threshold=0.5, init_hidden=True)


def no_reset_delay(n, conv):
    return snn.Leaky(beta=0.9, threshold=0.5, reset_delay=False, init_hidden=True)


def synaptic_no_reset_delay(n, conv):
    return snn.Synaptic(alpha=0.5, beta=0.9, threshold=0.5, reset_delay=False, init_hidden=True)


def per_channel_beta(n, conv):
    beta = torch.tensor([0.5, 0.5, 0.9, 0.75][:n] + [0.9] * max(0, n - 4))
    return snn.Leaky(beta=beta.reshape(-1, 1, 1) if conv else beta.repeat(n // len(beta) + 1)[:n],
                     threshold=0.5, init_hidden=True)


def synaptic_zero(n, conv):
    return snn.Synaptic(alpha=0.7, beta=0.85, threshold=0.5, reset_mechanism="zero",
                        init_hidden=True)


def rleaky_zero(n, conv):
    return snn.RLeaky(beta=0.8, threshold=0.5, linear_features=n, reset_mechanism="zero",
                      init_hidden=True)


def rsynaptic_conv_zero(n, conv):
    return snn.RSynaptic(alpha=0.6, beta=0.8, threshold=0.5, conv2d_channels=n, kernel_size=3,
                         reset_mechanism="zero", init_hidden=True)


def synaptic_per_channel(n, conv):
    alpha = torch.tensor([0.3, 0.6, 0.6, 0.9][:n]).reshape(-1, 1, 1)
    beta = torch.tensor([0.9, 0.7, 0.5, 0.7][:n]).reshape(-1, 1, 1)
    return snn.Synaptic(alpha=alpha, beta=beta, threshold=0.5, init_hidden=True)


def per_neuron_threshold(n, conv):
    """Learned thresholds of shape ``[C, H, W]`` (each pixel its own threshold)."""
    g = torch.Generator().manual_seed(3)
    return snn.Leaky(beta=0.9, threshold=0.3 + 0.5 * torch.rand(n, 6, 6, generator=g),
                     learn_threshold=True, init_hidden=True)


def per_neuron_decays(n, conv):
    """``beta``, ``alpha`` and threshold per neuron ``[C, H, W]`` (a synaptic current)."""
    g = torch.Generator().manual_seed(4)
    return snn.Synaptic(alpha=0.3 + 0.6 * torch.rand(n, 6, 6, generator=g),
                        beta=0.5 + 0.45 * torch.rand(n, 6, 6, generator=g),
                        threshold=0.3 + 0.4 * torch.rand(n, 6, 6, generator=g),
                        init_hidden=True)


#: name -> (neuron factory, conv form)
CASES = {
    "synaptic": (synaptic, False),
    "synaptic_conv": (synaptic, True),
    "rleaky_linear": (rleaky_linear, False),
    "rleaky_conv": (rleaky_conv, True),
    "rleaky_one_to_one": (rleaky_one_to_one, False),
    "rleaky_one_to_one_conv": (rleaky_one_to_one, True),
    "rleaky_one_to_one_per_neuron": (rleaky_one_to_one_per_neuron, False),
    "rsynaptic_linear": (rsynaptic_linear, False),
    "rsynaptic_conv": (rsynaptic_conv, True),
    "integrate_and_fire": (integrate_and_fire, False),
    "no_reset_delay": (no_reset_delay, False),
    "synaptic_no_reset_delay": (synaptic_no_reset_delay, True),
    "per_channel_beta": (per_channel_beta, True),
    "per_neuron_beta": (per_channel_beta, False),
    "synaptic_zero": (synaptic_zero, False),
    "rleaky_zero": (rleaky_zero, False),
    "rsynaptic_conv_zero": (rsynaptic_conv_zero, True),
    "synaptic_per_channel": (synaptic_per_channel, True),
    "per_neuron_threshold_conv": (per_neuron_threshold, True),
    "per_neuron_decays_conv": (per_neuron_decays, True),
}


def build(case: str, seed: int = 0) -> tuple[nn.Module, torch.Tensor]:
    """The model of ``case`` (random weights, seed) and a frame batch that makes it fire."""
    make, conv = CASES[case]
    torch.manual_seed(seed)
    m = Net(make, conv=conv).eval()
    x = torch.rand(3, 2, 6, 6) * 1.5 if conv else torch.rand(3, 12) * 1.5
    return m, x
