"""snnTorch's own neuron examples with Synaptic, RLeaky and RSynaptic, and the NIR paper's
reference networks (github.com/jeshraghian/snntorch, github.com/neuromorphs/NIR).

Each is the source's layer stack and neuron parameters, one timestep per ``forward``
(``init_hidden=True``; the sources loop over time with explicit state), with fewer units
where noted so the tests stay fast.
"""

from __future__ import annotations

import snntorch as snn
import torch
from torch import nn


class SynapticDocNet(nn.Module):
    """``snn.Synaptic``'s docstring example (``snntorch/_neurons/synaptic.py``):
    ``fc1 -> Synaptic(alpha=0.9, beta=0.5) -> fc2 -> Synaptic(alpha=0.9, beta=0.5)``; sizes
    are free there (``num_inputs/num_hidden/num_outputs``): 32-48-10 here."""

    def __init__(self, n_in=32, hidden=48, n_out=10):
        super().__init__()
        self.fc1 = nn.Linear(n_in, hidden)
        self.lif1 = snn.Synaptic(alpha=0.9, beta=0.5, init_hidden=True)
        self.fc2 = nn.Linear(hidden, n_out)
        self.lif2 = snn.Synaptic(alpha=0.9, beta=0.5, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


class RLeakyDocNet(nn.Module):
    """``snn.RLeaky``'s docstring example (``snntorch/_neurons/rleaky.py``):
    ``fc1 -> RLeaky(beta=0.5, linear_features=hidden)`` (all-to-all ``nn.Linear``
    recurrence) ``-> fc2 -> RLeaky(beta=0.5, all_to_all=False, V=0.5)`` (one-to-one);
    32-48-10 here."""

    def __init__(self, n_in=32, hidden=48, n_out=10):
        super().__init__()
        self.fc1 = nn.Linear(n_in, hidden)
        self.lif1 = snn.RLeaky(beta=0.5, linear_features=hidden, init_hidden=True)
        self.fc2 = nn.Linear(hidden, n_out)
        self.lif2 = snn.RLeaky(beta=0.5, all_to_all=False, V=0.5, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


class RSynapticDocNet(nn.Module):
    """``snn.RSynaptic``'s docstring example (``snntorch/_neurons/rsynaptic.py``):
    ``fc1 -> RSynaptic(alpha=0.9, beta=0.5, linear_features=hidden) -> fc2 ->
    RSynaptic(alpha=0.9, beta=0.5, all_to_all=False, V=V2)`` with per-neuron ``V2``;
    32-48-10 here."""

    def __init__(self, n_in=32, hidden=48, n_out=10):
        super().__init__()
        self.fc1 = nn.Linear(n_in, hidden)
        self.lif1 = snn.RSynaptic(alpha=0.9, beta=0.5, linear_features=hidden,
                                  init_hidden=True)
        self.fc2 = nn.Linear(hidden, n_out)
        v2 = torch.linspace(0.1, 0.9, n_out)
        self.lif2 = snn.RSynaptic(alpha=0.9, beta=0.5, all_to_all=False, V=v2,
                                  init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


class ConvRLeakyNet(nn.Module):
    """Convolutional recurrence as in snnTorch's ``RLeaky(conv2d_channels, kernel_size)``
    (``snntorch/_neurons/rleaky.py``, ``_init_recurrent_conv2d``: ``nn.Conv2d(C, C, k,
    padding=k//2)``): ``conv(2->8, 3) -> RLeaky(conv2d_channels=8, kernel_size=3) ->
    flatten -> fc -> Leaky``."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(2, 8, 3, padding=1)
        self.lif1 = snn.RLeaky(beta=0.8, conv2d_channels=8, kernel_size=3, init_hidden=True)
        self.fc = nn.Linear(8 * 8 * 8, 10)
        self.lif2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc(self.lif1(self.conv(x)).flatten(1)))


class NIRPaperBrailleRSNN(nn.Module):
    """The NIR paper's recurrent network (``neuromorphs/NIR paper/03_rnn/
    export_snntorch.py``): ``fc1(12 -> 50) -> RSynaptic(alpha=0.5, beta=0.85,
    linear_features=50) -> fc2(50 -> 27) -> Synaptic(alpha=0.2, beta=0.95)``, both with
    ``reset_mechanism="zero"`` as there (for these neurons: the step after a spike has
    membrane 0, nircompile's ``refractory`` reset)."""

    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(12, 50)
        self.lif1 = snn.RSynaptic(alpha=0.5, beta=0.85, linear_features=50,
                                  reset_mechanism="zero", init_hidden=True)
        self.fc2 = nn.Linear(50, 27)
        self.lif2 = snn.Synaptic(alpha=0.2, beta=0.95, reset_mechanism="zero",
                                 init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


class NIRPaperSCNN(nn.Module):
    """The NIR paper's convolutional network (``neuromorphs/NIR paper/02_cnn/
    mnist_sinabs_to_nir.py``, shapes of its ``scnn_mnist.nir``): ``Conv(2->16, 5, s2, p1)
    -> IAF -> Conv(16->16, 3, p1) -> IAF -> SumPool(2) -> Conv(16->8, 3, p1) -> IAF ->
    SumPool(2) -> Flatten -> Linear(128 -> 256) -> IAF -> Linear(256 -> 10) -> IAF``, no
    biases, 2x34x34 N-MNIST frames. sinabs' IAF (threshold 1) is integrate-and-fire; NIR's
    IF resets to zero, so ``Leaky(beta=1, reset_mechanism="zero")``; sum pooling is
    ``nn.LPPool2d(1, 2)`` (snnTorch's form of NIR's SumPool2d). sinabs' ``min_v_mem=-1``
    floor has no NIR form and is not reproduced."""

    def __init__(self):
        super().__init__()

        def iaf():
            return snn.Leaky(beta=1.0, threshold=1.0, reset_mechanism="zero", init_hidden=True)

        self.net = nn.Sequential(
            nn.Conv2d(2, 16, 5, stride=2, padding=1, bias=False), iaf(),
            nn.Conv2d(16, 16, 3, padding=1, bias=False), iaf(),
            nn.LPPool2d(1, 2),
            nn.Conv2d(16, 8, 3, padding=1, bias=False), iaf(),
            nn.LPPool2d(1, 2),
            nn.Flatten(),
            nn.Linear(4 * 4 * 8, 256, bias=False), iaf(),
            nn.Linear(256, 10, bias=False), iaf())

    def forward(self, x):
        return self.net(x)
