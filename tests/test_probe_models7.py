"""Models in forms other people write, none covered by another test: audio layers in their
functional and transposed forms (``F.conv1d`` as s2net's spiking conv layer calls it,
``nn.ConvTranspose1d`` decoders, ``nn.AdaptiveMaxPool1d`` heads), a 2-d pool applied to a
``[B, C, L]`` signal (PyTorch pools its unbatched ``(C, L)`` plane, over the channels too),
reshape sizes read from the input's shape, the axes of a signal named by the traced step
(``transpose(1, 2)``, ``.mean(2)``, ``squeeze(-1)``), a Linear over the last axis of a
``(1, C)`` row, and ``F.dropout``'s default ``training=True``.
Each accepted model: the float target is the module's own snnTorch forward bit for bit, and
the loihi2-sim lowering (fast engine == reference engine) follows the folded float graph.
"""

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from helpers.snn import deploys_like_snntorch, same_as_snntorch, save_checkpoint
from public_zoo.common import scale_weights
from torch import nn

from nircompile.errors import UserError
from nircompile.frontends import snntorch_signal
from nircompile.frontends.snntorch_fx import trace
from nircompile.frontends.torch_file import load_model
from nircompile.passes.pipelines import compile_graph

T = 5


def _lif(beta=0.9, **kw):
    return snn.Leaky(beta=beta, init_hidden=True, **kw)


def _scaled(model):
    """``scale_weights``, and the transposed 1-d convolutions (which it leaves at PyTorch's
    initialisation) drawn as large."""
    model = scale_weights(model, 3.0, 0)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.ConvTranspose1d):
                bound = 3.0 / m.weight[0].numel() ** 0.5
                m.weight.copy_((torch.rand(m.weight.shape, generator=g) * 2 - 1) * bound)
    return model


def _same_as_snntorch(model, shape, tune=True):
    """The traced graph's float run equals snnTorch's forward bit for bit."""
    _, x, g = same_as_snntorch(_scaled(model), shape, T, tune=tune, scale=False,
                               any_spikes=True)
    return g, x


def _deploys(model, shape, min_agreement=0.95):
    """Float target == snnTorch bit for bit; the simulator follows the folded graph."""
    return deploys_like_snntorch(_scaled(model), shape, T, min_agreement, scale=False,
                                 any_spikes=True)[2]


# --- transposed 1-d convolutions --------------------------------------------------------

class AudioAutoencoder(nn.Module):
    """A 1-d convolutional autoencoder of an audio signal, spiking: two ``nn.Conv1d(k=3,
    stride=2, padding=1)`` encoder layers and two ``nn.ConvTranspose1d(k=3, stride=2,
    padding=1, output_padding=1)`` decoder layers, each doubling the length back (layer
    types, kernel, stride, paddings from cappuch/website posts/post1.md ``Autoencoder``;
    its ReLUs are Leaky neurons here, fewer channels)."""

    def __init__(self):
        super().__init__()
        self.enc1, self.l1 = nn.Conv1d(2, 8, 3, stride=2, padding=1), _lif()
        self.enc2, self.l2 = nn.Conv1d(8, 16, 3, stride=2, padding=1), _lif()
        self.dec1, self.l3 = nn.ConvTranspose1d(16, 8, 3, stride=2, padding=1,
                                                output_padding=1), _lif()
        self.dec2, self.l4 = nn.ConvTranspose1d(8, 2, 3, stride=2, padding=1,
                                                output_padding=1), _lif()

    def forward(self, x):
        h = self.l2(self.enc2(self.l1(self.enc1(x))))
        return self.l4(self.dec2(self.l3(self.dec1(h))))


class GroupedTransposed(nn.Module):
    """``ConvTranspose1d`` with groups, dilation and stride 3 (its every argument)."""

    def __init__(self):
        super().__init__()
        self.c, self.l1 = nn.Conv1d(2, 4, 3, padding=1), _lif()
        self.up, self.l2 = nn.ConvTranspose1d(4, 6, 3, stride=3, padding=2, dilation=2,
                                              groups=2, output_padding=1), _lif()

    def forward(self, x):
        return self.l2(self.up(self.l1(self.c(x))))


def test_transposed_1d_convolutions_deploy():
    """Before: refused ("torch.nn.modules.conv.ConvTranspose1d is not supported"). The 2-d
    transposed convolution of ``(C, 1, L)`` with a ``(1, k)`` kernel: the same numbers."""
    g = _deploys(AudioAutoencoder(), (2, 16))
    assert [tuple(s) for n, s in g.infer_shapes().items() if n in ("l3", "l4")] == [
        (8, 1, 8), (2, 1, 16)]
    _deploys(GroupedTransposed(), (2, 8))


# --- functional 1-d layers ----------------------------------------------------------------

class S2netConv1d(nn.Module):
    """s2net's ``SpikingConv1DLayer`` (romainzimmer/s2net models.py) convolves with
    ``torch.nn.functional.conv1d(x, self.w, padding=(np.ceil((k - 1) * d / 2).astype(int),),
    dilation=(d,), stride=(s,))``: tuple arguments, the padding a numpy integer. One step of
    two such layers (dilation 1 and 2) and a Linear readout."""

    def __init__(self):
        super().__init__()
        self.w1 = nn.Parameter(torch.empty(8, 4, 3))
        self.w2 = nn.Parameter(torch.empty(8, 8, 3))
        nn.init.uniform_(self.w1, -0.5, 0.5)
        nn.init.uniform_(self.w2, -0.35, 0.35)
        self.l1, self.l2 = _lif(), _lif()
        self.fc, self.l3 = nn.Linear(8 * 16, 5), _lif()

    def forward(self, x):
        h = self.l1(F.conv1d(x, self.w1, padding=(np.ceil(2 / 2).astype(int),),
                             dilation=(1,), stride=(1,)))
        h = self.l2(F.conv1d(h, self.w2, padding=(np.ceil(4 / 2).astype(int),),
                             dilation=(2,), stride=(1,)))
        return self.l3(self.fc(h.flatten(1)))


class FunctionalPools(nn.Module):
    """The pools of a keyword-spotting CNN in their functional forms: ``F.avg_pool1d``,
    ``F.max_pool1d`` (keywords), a causal ``F.pad`` before ``F.conv1d``, and global
    ``F.adaptive_avg_pool1d`` / ``F.adaptive_max_pool1d`` heads."""

    def __init__(self, head: str):
        super().__init__()
        self.head = head
        self.c1, self.l1 = nn.Conv1d(4, 8, 3, padding=1), _lif()
        self.c2, self.l2 = nn.Conv1d(8, 8, 3), _lif()
        self.fc, self.l3 = nn.Linear(8 if head != "flat" else 8 * 4, 5), _lif()

    def forward(self, x):
        h = F.avg_pool1d(self.l1(self.c1(x)), 2)                       # (8, 8)
        h = self.l2(F.conv1d(F.pad(h, (2, 0)), self.c2.weight, self.c2.bias))
        if self.head == "avg":
            h = F.adaptive_avg_pool1d(h, 1)
        elif self.head == "max":
            h = F.adaptive_max_pool1d(h, output_size=1)
        else:
            h = F.max_pool1d(h, kernel_size=2, stride=2)
        return self.l3(self.fc(h.flatten(1)))


class FunctionalTransposed(nn.Module):
    """``F.conv_transpose1d`` / ``F.conv_transpose2d`` with the weights of a module."""

    def __init__(self, two_d: bool):
        super().__init__()
        conv, tconv = (nn.Conv2d, nn.ConvTranspose2d) if two_d else (nn.Conv1d,
                                                                     nn.ConvTranspose1d)
        self.fn = F.conv_transpose2d if two_d else F.conv_transpose1d
        self.c, self.l1 = conv(2, 4, 3, padding=1), _lif()
        self.up, self.l2 = tconv(4, 4, 4, stride=2, padding=1), _lif()

    def forward(self, x):
        return self.l2(self.fn(self.l1(self.c(x)), self.up.weight, self.up.bias, 2, 1))


@pytest.mark.parametrize("make, shape", [
    (S2netConv1d, (4, 16)), (lambda: FunctionalPools("avg"), (4, 16)),
    (lambda: FunctionalPools("max"), (4, 16)), (lambda: FunctionalPools("flat"), (4, 16)),
    (lambda: FunctionalTransposed(False), (2, 12)),
    (lambda: FunctionalTransposed(True), (2, 6, 6))])
def test_functional_1d_and_transposed_layers_deploy(make, shape):
    """Before: refused ("function conv1d / avg_pool1d / max_pool1d / adaptive_avg_pool1d /
    conv_transpose1d / conv_transpose2d is not supported"); each is now its module's node."""
    _deploys(make(), shape)


class OneDOfFlat(nn.Module):
    """A 1-d pool of flat features ``[B, N]`` (PyTorch reads the 2-d tensor as one unbatched
    signal)."""

    def __init__(self, module: bool):
        super().__init__()
        self.fc, self.l1 = nn.Linear(16, 20), _lif()
        self.pool = nn.AvgPool1d(2) if module else (lambda h: F.avg_pool1d(h, 2))

    def forward(self, x):
        return self.pool(self.l1(self.fc(x)))


@pytest.mark.parametrize("module", [False, True])
def test_a_1d_layer_of_flat_features_is_refused_in_one_line(module):
    with pytest.raises(UserError, match="1-d layer of a per-sample"):
        trace(OneDOfFlat(module), (16,))


# --- adaptive max pooling of a signal ------------------------------------------------------

class CharCNNHead(nn.Module):
    """A character CNN's head (PabloRR100/NLP Assignments/Assig_5_NMT_CNN_CharLevel/app/cnn.py:
    ``nn.Conv1d(in, out, kernel_size=5)`` then ``nn.AdaptiveMaxPool1d(output_size=1)``), its
    ReLU a Leaky neuron, before a Linear readout; ``size`` 3 pools a length of 12 in thirds."""

    def __init__(self, size=1):
        super().__init__()
        self.conv, self.l1 = nn.Conv1d(6, 12, 5), _lif()
        self.pool = nn.AdaptiveMaxPool1d(output_size=size)
        self.fc, self.l2 = nn.Linear(12 * size, 4), _lif()

    def forward(self, x):
        return self.l2(self.fc(self.pool(self.l1(self.conv(x))).flatten(1)))


def test_adaptive_max_pool_1d_deploys():
    """Before: refused ("torch.nn.modules.pooling.AdaptiveMaxPool1d is not supported")."""
    _deploys(CharCNNHead(), (6, 16))
    _deploys(CharCNNHead(3), (6, 16))
    with pytest.raises(UserError, match="overlapping windows"):
        trace(CharCNNHead(5), (6, 16))


# --- 2-d pools of a signal --------------------------------------------------------------

class SensorCSNN(nn.Module):
    """A public snnTorch CSNN for 6 sensor channels (code index excerpt, no repository
    named): ``input.reshape(input.shape[0], input.shape[1], 1)`` makes each frame a
    length-1 signal, ``nn.Conv1d(6, 200, 2, padding=4)`` -> ``nn.MaxPool2d(2)`` -> Leaky ->
    ``nn.Conv1d(100, 256, 1)`` -> ``nn.MaxPool2d(2)`` -> Leaky -> flatten -> ``Linear(256,
    7)`` -> Leaky(output=True). The 2-d pools of the 3-d ``[B, C, L]`` tensors halve the
    channels as well as the length (PyTorch reads a 3-d tensor as one unbatched image), which
    the model's own sizes rely on (100 = 200 / 2, 256 = 128 * 2). Fewer channels here."""

    def __init__(self, after_neuron=False):
        super().__init__()
        self.after = after_neuron
        self.conv1, self.max1, self.leaky1 = nn.Conv1d(6, 20, 2, padding=4), \
            nn.MaxPool2d(2), _lif(0.4)
        self.conv2, self.max2, self.leaky2 = nn.Conv1d(10, 16, kernel_size=1), \
            nn.MaxPool2d(2), _lif(0.3)
        self.flatten, self.linear = nn.Flatten(), nn.Linear(16, 7)
        self.leaky3 = _lif(0.5, output=True)

    def forward(self, input):
        x = self.conv1(input.reshape(input.shape[0], input.shape[1], 1))
        x = self.leaky1(self.max1(x)) if not self.after else self.max1(self.leaky1(x))
        x = self.conv2(x)
        x = self.leaky2(self.max2(x)) if not self.after else self.max2(self.leaky2(x))
        spk_out, mem_out = self.leaky3(self.linear(self.flatten(x)))
        return spk_out, mem_out


class PlanePools(nn.Module):
    """Overlapping 2-d pools of a ``[B, C, L]`` signal after its neuron: on the ``(C, L)``
    plane, three channels by three positions."""

    def __init__(self, pool):
        super().__init__()
        self.c, self.l1 = nn.Conv1d(4, 8, 3, padding=1), _lif()
        self.pool = pool
        self.fc, self.l2 = nn.Linear(8 * 16, 5), _lif()

    def forward(self, x):
        return self.l2(self.fc(self.pool(self.l1(self.c(x))).flatten(1)))


class FunctionalPlanePool(PlanePools):
    def __init__(self):
        super().__init__(None)

    def forward(self, x):
        return self.l2(self.fc(F.max_pool2d(self.l1(self.c(x)), 3, 1, 1).flatten(1)))


def test_a_2d_pool_of_a_signal_pools_its_plane():
    """Before: ``MaxPool2d(3, 1, 1)`` / ``AvgPool2d(3, 1, 1)`` of a signal were accepted and
    pooled the length alone (float target off by 1.0 from snnTorch); ``MaxPool2d(2)`` and
    the adaptive 2-d pools crashed with a GraphError traceback; the sensor CSNN was refused
    at ``input.shape[1]`` ("reshape sizes must be constants after the batch size")."""
    for pool in (nn.MaxPool2d(3, 1, 1), nn.AvgPool2d(3, 1, 1)):
        _deploys(PlanePools(pool), (4, 16))
    _deploys(FunctionalPlanePool(), (4, 16))
    g = _deploys(SensorCSNN(after_neuron=True), (6,))
    shapes = g.infer_shapes()
    assert (shapes["leaky1"], shapes["conv2"], shapes["leaky2"]) == (
        (20, 1, 8), (16, 1, 4), (16, 1, 4))   # the pools halve channels and length
    _, x = _same_as_snntorch(SensorCSNN(), (6,), tune=False)
    g = trace(SensorCSNN(), (6,))
    with pytest.raises(UserError, match="max of non-binary values"):
        compile_graph(g, calib=None, x_default=x, timesteps=T)


def test_the_sensor_csnn_checkpoint_loads_as_a_user_would(tmp_path):
    model = scale_weights(SensorCSNN(after_neuron=True), 3.0, 0)
    path = save_checkpoint(model, tmp_path / "csnn.pt", (6,), T,
                           arch="test_probe_models7:SensorCSNN",
                           kwargs={"after_neuron": True})
    loaded = load_model(path)
    assert loaded.graph.infer_shapes()["linear"] == (7,)


def test_an_ambiguous_2d_pool_is_refused_where_the_step_cannot_run(monkeypatch):
    """Where the step cannot be run to learn the tensors' ranks, a ``(C, 1, L)`` tensor may
    be a signal or an image of height 1: a pool that reads the two differently is refused by
    name, one that pools the length alone (kernel, stride 1 and no padding along H) is not."""
    monkeypatch.setattr(snntorch_signal, "torch_values", lambda gm, shape: {})
    with pytest.raises(UserError, match="pools over the channels of a"):
        trace(PlanePools(nn.MaxPool2d(3, 1, 1)), (4, 16))
    # the same holds for the axes of test_signal_axes_the_traced_step_names_deploy (the
    # `.sum(dim=2)` of a signal was in test_probe_ops' refusals before the step was run)
    with pytest.raises(UserError, match=r"transpose: a per-sample tensor \(16, 1, 8\) may be "
                                        "a signal"):
        trace(TimeMajorFeatures("sum"), (16, 8))
    _deploys(PlanePools(nn.MaxPool2d((1, 3), 1, (0, 1))), (4, 16))


class ImageRowPool(PlanePools):
    def __init__(self):
        super().__init__(nn.MaxPool2d(3, 1, 1))
        self.c = nn.Conv2d(4, 8, 3, padding=1)


def test_a_2d_pool_of_an_image_of_height_one_is_still_the_image_pool():
    """An image ``(C, 1, W)`` (4-d in torch) padded along its height: the image pool."""
    g = _deploys(ImageRowPool(), (4, 1, 16))
    assert not any(n.endswith(".plane") for n in g.infer_shapes())


# --- axes of a signal the traced step names --------------------------------------------

class MxBlock(nn.Module):
    """Eve-ning/snn_voice snn_voice/model/mx/blocks/mx_snn_block.py ``MxSNNBlock``:
    ``nn.Conv1d(in, out, k, step, padding=int(k // 2 - 1))`` -> ``nn.BatchNorm1d`` -> Leaky
    (``learn_beta=True``) -> ``nn.MaxPool1d(4)`` (its explicit ``mem`` is the neuron's
    hidden state here: one step per call)."""

    def __init__(self, cin, cout, k, step=1):
        super().__init__()
        self.conv = nn.Conv1d(cin, cout, k, step, padding=int(k // 2 - 1))
        self.bn = nn.BatchNorm1d(cout)
        self.lif = snn.Leaky(beta=0.5, learn_beta=True, init_hidden=True)
        self.max_pool = nn.MaxPool1d(4)

    def forward(self, x):
        return self.max_pool(self.lif(self.bn(self.conv(x))))


class M5SNN(nn.Module):
    """snn_voice's M5 SNN on raw audio (snn_voice/model/mx/m5/m5_snn.py, mx/mx_snn.py):
    four blocks (kernel 80 stride 4, then 3), ``nn.AdaptiveAvgPool1d(1)``, and the
    classifier read as ``self.classifier(x.permute(0, 2, 1))``: a Linear over the last axis
    of the ``(1, C)`` pooled features. Three smaller blocks here and a Leaky readout."""

    def __init__(self):
        super().__init__()
        self.conv_blks = nn.Sequential(MxBlock(1, 8, 16, 4), MxBlock(8, 8, 3), MxBlock(8, 16, 3))
        self.avg_pool = nn.AdaptiveAvgPool1d(1)
        self.classifier, self.ro = nn.Linear(16, 5), _lif()

    def forward(self, x):
        x = self.avg_pool(self.conv_blks(x))
        return self.ro(self.classifier(x.permute(0, 2, 1)))


class TimeMajorFeatures(nn.Module):
    """Mel features stored ``[B, T, F]`` (the ``(batch, time, feats)`` input of Idiap's
    spiking KWS encoder, a code index excerpt naming no repository) turned into a signal
    ``[B, F, T]`` for the convolutions with ``x.transpose(1, 2)``, pooled over the length
    with ``.mean(2)`` / ``torch.sum(dim=2)`` / ``adaptive_avg_pool1d`` then ``squeeze(-1)``
    or ``squeeze(2)``; or flattened with ``h.reshape(h.shape[0], h.shape[1] * h.shape[2])``,
    ``h.flatten(1, 2)`` or ``nn.Unflatten(2, (4, 4))`` then ``flatten(1)`` into a Linear."""

    def __init__(self, head: str):
        super().__init__()
        self.head = head
        self.c1, self.l1 = nn.Conv1d(8, 16, 3, padding=1), _lif()
        self.fc, self.l2 = nn.Linear(16 if head in ("mean", "sum", "squeeze", "squeeze2")
                                     else 16 * 16, 5), _lif()
        self.unflatten = nn.Unflatten(2, (4, 4))

    def forward(self, x):
        h = self.l1(self.c1(x.transpose(1, 2)))
        h = {"mean": lambda: h.mean(2), "sum": lambda: torch.sum(h, dim=2),
             "squeeze": lambda: F.adaptive_avg_pool1d(h, 1).squeeze(-1),
             "squeeze2": lambda: F.adaptive_avg_pool1d(h, 1).squeeze(2),
             "sizes": lambda: h.reshape(h.shape[0], h.shape[1] * h.shape[2]),
             "flatten12": lambda: h.flatten(1, 2),
             "unflatten": lambda: self.unflatten(h).flatten(1)}[self.head]()
        return self.l2(self.fc(h))


@pytest.mark.parametrize("head", ["mean", "sum", "squeeze", "squeeze2", "sizes", "flatten12",
                                  "unflatten"])
def test_signal_axes_the_traced_step_names_deploy(head):
    """Before: refused as ambiguous ("a per-sample tensor (16, 1, 8) may be a signal (16, 8)
    or an image of height 1", ".mean(dim=2) of a per-sample (16, 1, 16) tensor is the
    length of a signal ... or the height of an image of height 1", ".squeeze(-1) ... means
    different things", "mul of two activations" for ``x.shape[1] * x.shape[2]``, "reshaping
    (16, 1, 16) to (16, 4, 4, 16) changes the per-sample size" for the Unflatten, "nn.Linear
    reads only the last axis" after ``flatten(1, 2)``): one run of a copy of the step tells
    the tensors' ranks and sizes."""
    _deploys(TimeMajorFeatures(head), (16, 8))


def test_a_linear_over_the_last_axis_of_a_row_deploys():
    """Before: refused ("nn.Linear reads only the last axis of its per-sample (1, 1, 16)
    input"): with every other axis of size 1 it reads the whole sample."""
    g = _deploys(M5SNN(), (1, 1024))
    assert g.infer_shapes()["ro"] == (1, 1, 5)


class LinearPerStep(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv1d(8, 16, 3, padding=1), _lif()
        self.fc, self.l2 = nn.Linear(16, 5), _lif()

    def forward(self, x):
        return self.l2(self.fc(self.l1(self.c1(x)).transpose(1, 2)))


def test_a_linear_over_the_last_axis_of_a_matrix_deploys():
    """Refused until the IR's Linear became PyTorch's (the last axis; the lowering's
    block-diagonal Linear of the flat sample, ``tests/test_known_gaps12.py``): the
    per-step Linear of a transposed signal."""
    g = _deploys(LinearPerStep(), (8, 16), min_agreement=0.9)
    assert g.infer_shapes()["fc"] == (16, 1, 5)


# --- dropout ----------------------------------------------------------------------------

class DefaultDropout(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1, self.l1 = nn.Linear(16, 20), _lif()
        self.fc2, self.l2 = nn.Linear(20, 5), _lif()

    def forward(self, x):
        return self.l2(self.fc2(F.dropout(self.l1(self.fc1(x)), 0.2)))


def test_functional_dropout_with_its_default_training_is_refused_naming_the_fix():
    """``F.dropout(x, p)`` drops at random in eval mode too (``training=True`` is the
    function's default, whatever the module's mode): was "function dropout is not
    supported"."""
    model = DefaultDropout().eval()
    with torch.no_grad():
        a, b = model.fc1(torch.ones(1, 16)), None
        b = F.dropout(a, 0.2)
    assert not torch.equal(a, b)
    with pytest.raises(UserError, match="training=self.training"):
        trace(model, (16,))
