"""snnTorch's own tutorials and quickstart (github.com/jeshraghian/snntorch)."""

from __future__ import annotations

from torch import nn

from .common import leaky


class Tutorial5FCN(nn.Module):
    """snnTorch tutorial 5 (``docs/tutorials/tutorial_5.rst``): ``fc1 -> lif1 -> fc2 -> lif2``
    (784-1000-10 there, beta 0.95); here 64-32-10. The tutorial loops over time with explicit
    ``mem``; this is its one-step form."""

    def __init__(self, n_in=64, hidden=32, n_out=10):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(n_in, hidden), leaky(0.95)
        self.fc2, self.lif2 = nn.Linear(hidden, n_out), leaky(0.95)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


class Tutorial6CSNN(nn.Module):
    """snnTorch tutorial 6 (``docs/tutorials/tutorial_6.rst``): ``conv1(1->12, 5) ->
    MaxPool2d(2) -> lif1 -> conv2(12->64, 5) -> MaxPool2d(2) -> lif2 -> fc(64*4*4 -> 10) ->
    lif3``, beta 0.5, 28x28 input; here 1->4->8 channels on 16x16. The max pools read
    synaptic currents (no exact form on the chip: refused)."""

    def __init__(self):
        super().__init__()
        self.conv1, self.lif1 = nn.Conv2d(1, 4, 5), leaky(0.5)
        self.conv2, self.lif2 = nn.Conv2d(4, 8, 5), leaky(0.5)
        self.fc1, self.lif3 = nn.Linear(8 * 1 * 1, 10), leaky(0.5)

    def forward(self, x):
        c1 = nn.functional.max_pool2d(self.conv1(x), 2)
        s1 = self.lif1(c1)
        s2 = self.lif2(nn.functional.max_pool2d(self.conv2(s1), 2))
        return self.lif3(self.fc1(s2.flatten(1)))


class Tutorial7NMNIST(nn.Module):
    """snnTorch tutorial 7 (``docs/tutorials/tutorial_7.rst``), an ``nn.Sequential``:
    ``Conv2d(2, 12, 5), MaxPool2d(2), Leaky, Conv2d(12, 32, 5), MaxPool2d(2), Leaky, Flatten,
    Linear(32*5*5, 10), Leaky(output=True)`` on 34x34 N-MNIST frames; here 2->4->8 channels on
    16x16. Max pools of currents: refused."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Conv2d(2, 4, 5), nn.MaxPool2d(2), leaky(0.5),
                                 nn.Conv2d(4, 8, 5), nn.MaxPool2d(2), leaky(0.5), nn.Flatten(),
                                 nn.Linear(8, 10), leaky(0.5, output=True))

    def forward(self, x):
        spk, mem = self.net(x)
        return spk


class Quickstart(nn.Module):
    """snnTorch quickstart (``docs/quickstart.rst``): ``nn.Sequential(Flatten, Linear(784,
    500), Leaky, Linear(500, 10), Leaky(output=True))``; here 1x8x8 -> 32 -> 10. The last
    neuron returns ``(spk, mem)``, indexed by the caller."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(64, 32), leaky(0.9),
                                 nn.Linear(32, 10), leaky(0.9, output=True))

    def forward(self, x):
        return self.net(x)[0]
