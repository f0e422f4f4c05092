"""spikingjelly's model zoo (github.com/fangwei123456/spikingjelly,
``spikingjelly/activation_based/model/``), rebuilt with snnTorch neurons; ``IFNode`` ->
``beta = 1``, ``LIFNode(tau=2)`` -> ``beta = 0.5``."""

from __future__ import annotations

from torch import nn

from .common import if_neuron, leaky


def _voting(n_out: int, n_classes: int) -> nn.Linear:
    """spikingjelly's ``VotingLayer`` (``avg_pool1d`` over groups of ``n_out / n_classes``
    neurons) written as the equal fixed linear map."""
    v = nn.Linear(n_out, n_classes, bias=False)
    k = n_out // n_classes
    v.weight.data.zero_()
    for c in range(n_classes):
        v.weight.data[c, c * k:(c + 1) * k] = 1.0 / k
    v.weight.requires_grad_(False)
    return v


class PLIFMNISTNet(nn.Module):
    """``parametric_lif_net.py`` ``MNISTNet``: ``[conv3x3(bias=False) -> BN -> sn ->
    MaxPool2d(2)] x 2 -> flatten -> Dropout -> fc -> sn -> Dropout -> fc(100) -> sn ->
    voting(10)``; here 8 channels, 16x16 input, fc 128 -> 40 -> 20 -> voting 2x10."""

    def __init__(self, ch=8):
        super().__init__()
        self.conv1, self.bn1, self.sn1 = nn.Conv2d(1, ch, 3, padding=1, bias=False), \
            nn.BatchNorm2d(ch), leaky(0.5)
        self.pool1 = nn.MaxPool2d(2, 2)
        self.conv2, self.bn2, self.sn2 = nn.Conv2d(ch, ch, 3, padding=1, bias=False), \
            nn.BatchNorm2d(ch), leaky(0.5)
        self.pool2 = nn.MaxPool2d(2, 2)
        self.dp3, self.fc3, self.sn3 = nn.Dropout(0.5), nn.Linear(ch * 4 * 4, 40), leaky(0.5)
        self.dp4, self.fc4, self.sn4 = nn.Dropout(0.5), nn.Linear(40, 20), leaky(0.5)
        self.voting = _voting(20, 10)

    def forward(self, x):
        x = self.pool1(self.sn1(self.bn1(self.conv1(x))))
        x = self.pool2(self.sn2(self.bn2(self.conv2(x))))
        x = x.flatten(1)
        x = self.sn3(self.fc3(self.dp3(x)))
        x = self.sn4(self.fc4(self.dp4(x)))
        return self.voting(x)


class PLIFCIFAR10Net(nn.Module):
    """``parametric_lif_net.py`` ``CIFAR10Net``: ``[conv-BN-sn] x 3 -> MaxPool2d(2) ->
    [conv-BN-sn] x 3 -> MaxPool2d(2) -> flatten -> Dropout -> fc(2048) -> sn -> Dropout ->
    fc(100) -> sn -> voting``; here 8 channels, 3x16x16, fc 128 -> 40 -> 20."""

    def __init__(self, ch=8):
        super().__init__()
        layers = []
        for i in range(6):
            layers += [nn.Conv2d(3 if i == 0 else ch, ch, 3, padding=1, bias=False),
                       nn.BatchNorm2d(ch), leaky(0.5)]
            if i in (2, 5):
                layers.append(nn.MaxPool2d(2, 2))
        self.features = nn.Sequential(*layers)
        self.dp7, self.fc7, self.sn7 = nn.Dropout(0.5), nn.Linear(ch * 4 * 4, 40), leaky(0.5)
        self.dp8, self.fc8, self.sn8 = nn.Dropout(0.5), nn.Linear(40, 20), leaky(0.5)
        self.voting = _voting(20, 10)

    def forward(self, x):
        x = self.features(x).flatten(1)
        return self.voting(self.sn8(self.fc8(self.dp8(self.sn7(self.fc7(self.dp7(x)))))))


class PLIFDVSGestureNet(nn.Module):
    """``parametric_lif_net.py`` ``DVSGestureNet``: ``[conv3x3 -> BN -> sn -> MaxPool2d(2)]
    x 5 -> flatten -> Dropout -> fc(512) -> sn -> Dropout -> fc(110) -> sn -> voting(10)`` on
    2x128x128; here 6 channels on 2x32x32, fc 6 -> 22 -> 11."""

    def __init__(self, ch=6):
        super().__init__()
        layers = []
        for i in range(5):
            layers += [nn.Conv2d(2 if i == 0 else ch, ch, 3, padding=1), nn.BatchNorm2d(ch),
                       leaky(0.5), nn.MaxPool2d(2, 2)]
        self.features = nn.Sequential(*layers)
        self.dp6, self.fc6, self.sn6 = nn.Dropout(0.5), nn.Linear(ch, 22), leaky(0.5)
        self.dp7, self.fc7, self.sn7 = nn.Dropout(0.5), nn.Linear(22, 11), leaky(0.5)
        self.voting = _voting(11, 11)

    def forward(self, x):
        x = self.features(x).flatten(1)
        return self.voting(self.sn7(self.fc7(self.dp7(self.sn6(self.fc6(self.dp6(x)))))))


class ConvFashionMNIST(nn.Module):
    """``activation_based/examples/conv_fashion_mnist.py`` ``CSNN``: ``conv(1, C, 3, p1,
    bias=False) -> BN -> IF -> MaxPool2d(2) -> conv(C, C, 3) -> BN -> IF -> MaxPool2d(2) ->
    Flatten -> Linear(C*7*7, C*4*4, bias=False) -> IF -> Linear(C*4*4, 10, bias=False) ->
    IF``; here C = 4 on 1x16x16."""

    def __init__(self, c=4):
        super().__init__()
        self.conv_fc = nn.Sequential(
            nn.Conv2d(1, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), if_neuron(),
            nn.MaxPool2d(2, 2),
            nn.Conv2d(c, c, 3, padding=1, bias=False), nn.BatchNorm2d(c), if_neuron(),
            nn.MaxPool2d(2, 2), nn.Flatten(),
            nn.Linear(c * 4 * 4, c * 4, bias=False), if_neuron(),
            nn.Linear(c * 4, 10, bias=False), if_neuron())

    def forward(self, x):
        return self.conv_fc(x)


class _SpikingBasicBlock(nn.Module):
    """``spiking_resnet.py`` ``BasicBlock``: ``sn2(bn2(conv2(sn1(bn1(conv1(x))))) +
    downsample(x))``: synaptic current plus the input spikes (or a 1x1 conv-BN of them)."""

    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout)
        self.sn1 = leaky(0.5)
        self.conv2, self.bn2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout)
        self.downsample = (nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                         nn.BatchNorm2d(cout))
                           if stride != 1 or cin != cout else None)
        self.sn2 = leaky(0.5)

    def forward(self, x):
        out = self.bn2(self.conv2(self.sn1(self.bn1(self.conv1(x)))))
        identity = x if self.downsample is None else self.downsample(x)
        return self.sn2(out + identity)


class _SEWBasicBlock(nn.Module):
    """``sew_resnet.py`` ``BasicBlock`` with ``cnf='ADD'``: ``sn2(bn2(conv2(sn1(bn1(conv1(x))))))
    + identity`` where identity is ``x`` or ``downsample_sn(bn(conv1x1(x)))``: spikes + spikes."""

    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout)
        self.sn1 = leaky(0.5)
        self.conv2, self.bn2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout)
        self.sn2 = leaky(0.5)
        self.down = stride != 1 or cin != cout
        if self.down:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False),
                                            nn.BatchNorm2d(cout))
            self.downsample_sn = leaky(0.5)

    def forward(self, x):
        out = self.sn2(self.bn2(self.conv2(self.sn1(self.bn1(self.conv1(x))))))
        identity = self.downsample_sn(self.downsample(x)) if self.down else x
        return out + identity


class _ResNet(nn.Module):
    """ResNet-18 layout of ``spiking_resnet.py`` / ``sew_resnet.py``: ``conv7x7 s2 -> BN ->
    sn -> MaxPool2d(3, 2, 1) -> layer1..4 (2 blocks each, strides 1, 2, 2, 2) ->
    AdaptiveAvgPool2d((1, 1)) -> flatten -> fc`` (a non-spiking readout); widths 64..512
    there, 4..32 here, 3x32x32 input."""

    block = None

    def __init__(self, widths=(4, 8, 16, 32), n_classes=10):
        super().__init__()
        self.conv1 = nn.Conv2d(3, widths[0], 7, 2, 3, bias=False)
        self.bn1, self.sn1 = nn.BatchNorm2d(widths[0]), leaky(0.5)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        blocks, cin = [], widths[0]
        for i, w in enumerate(widths):
            for j in range(2):
                blocks.append(self.block(cin, w, 2 if (i > 0 and j == 0) else 1))
                cin = w
        self.layers = nn.Sequential(*blocks)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(widths[-1], n_classes)

    def forward(self, x):
        x = self.maxpool(self.sn1(self.bn1(self.conv1(x))))
        x = self.avgpool(self.layers(x))
        return self.fc(torch_flatten(x))


def torch_flatten(x):
    import torch
    return torch.flatten(x, 1)


class SpikingResNet18(_ResNet):
    """``spiking_resnet.py`` ``spiking_resnet18`` (:class:`_ResNet` of
    :class:`_SpikingBasicBlock`)."""

    block = _SpikingBasicBlock


class SEWResNet18(_ResNet):
    """``sew_resnet.py`` ``sew_resnet18(cnf='ADD')`` (:class:`_ResNet` of
    :class:`_SEWBasicBlock`)."""

    block = _SEWBasicBlock


class SpikingVGG11BN(nn.Module):
    """``spiking_vgg.py`` ``spiking_vgg11_bn``: cfg ``[64, M, 128, M, 256, 256, M, 512, 512, M,
    512, 512, M]`` of ``conv3x3 p1 -> BN -> sn`` and ``MaxPool2d(2, 2)``, then
    ``AdaptiveAvgPool2d((7, 7))``, ``flatten``, ``Linear(512*7*7, 4096) -> sn -> Dropout ->
    Linear(4096, 4096) -> sn -> Dropout -> Linear(4096, classes)`` (non-spiking readout);
    widths / 16 here, 3x32x32 input (the adaptive pool then repeats a 1x1 map 7x7 times),
    classifier 4*49 -> 32 -> 32 -> 10."""

    def __init__(self):
        super().__init__()
        cfg = [4, "M", 8, "M", 16, 16, "M", 32, 32, "M", 32, 32, "M"]
        layers, cin = [], 3
        for v in cfg:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(cin, v, 3, padding=1), nn.BatchNorm2d(v), leaky(0.5)]
                cin = v
        self.features = nn.Sequential(*layers)
        self.avgpool = nn.AdaptiveAvgPool2d((7, 7))
        self.classifier = nn.Sequential(nn.Linear(32 * 7 * 7, 32), leaky(0.5), nn.Dropout(),
                                        nn.Linear(32, 32), leaky(0.5), nn.Dropout(),
                                        nn.Linear(32, 10))

    def forward(self, x):
        x = self.avgpool(self.features(x))
        return self.classifier(torch_flatten(x))
