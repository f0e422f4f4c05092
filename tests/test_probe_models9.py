"""Models in forms other people write, none covered by another test: UNet decoders that size
their upsampling and padding from the skip connection (``F.interpolate(x, size=skip.shape[2:])``,
``F.pad`` by the size difference), pixel and channel shuffles, PyTorch's other names of
its arithmetic (``torch.multiply(input=x, other=w)``), snnTorch neuron options and classes
with no exact form, spike encoders called in the forward and a value accumulated over the
time loop. Each accepted model: the float target is the module's own snnTorch forward bit
for bit, and the loihi2-sim lowering (fast engine == reference engine) follows the folded
float graph; each refused one is refused in one line naming the layer and the fix.
"""

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from helpers.snn import (assert_sim_follows, deploys_like_snntorch, refused_at_trace,
                         same_as_snntorch)
from snntorch import spikegen
from torch import nn

from nircompile.errors import UserError
from nircompile.ir import Conv2d, IndexMap
from nircompile.passes.pipelines import compile_graph

T = 5


def _lif(beta=0.9, **kw):
    return snn.Leaky(beta=beta, init_hidden=True, **kw)


def _deploys(model, shape, min_agreement=0.95):
    """Float target == snnTorch bit for bit; the simulator follows the folded graph."""
    return deploys_like_snntorch(model, shape, T, min_agreement, any_spikes=True)[2]


def _refused(model, shape, *match):
    return refused_at_trace(model, shape, *match)


# --- sizes of a skip connection -----------------------------------------------------------

class SkipSizedDecoder(nn.Module):
    """A UNet decoder stage that upsamples to its skip's size, as YOLO/FPN necks and UNets
    write it (``F.interpolate(x, size=skip.shape[2:])``, e.g. torchvision's
    ``FeaturePyramidNetwork``, ``ops/feature_pyramid_network.py``: ``F.interpolate(
    last_inner, size=feat_shape, mode="nearest")`` with ``feat_shape = inner_lateral.shape[
    -2:]``), then concatenates the skip (``torch.cat``). ``how`` picks the size form."""

    def __init__(self, how):
        super().__init__()
        self.how = how
        self.e1 = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), _lif())
        self.e2 = nn.Sequential(nn.Conv2d(4, 8, 3, padding=1), _lif())
        self.d1 = nn.Sequential(nn.Conv2d(12, 4, 3, padding=1), _lif())

    def forward(self, x):
        a = self.e1(x)
        b = self.e2(F.max_pool2d(a, 2))
        if self.how == "slice":
            u = F.interpolate(b, size=a.shape[2:], mode="nearest")
        elif self.how == "negative slice of size()":
            u = F.interpolate(b, size=a.size()[-2:])
        elif self.how == "tuple":
            u = F.interpolate(b, size=(a.shape[2], a.size(3)))
        elif self.how == "arithmetic":
            u = F.interpolate(b, size=[b.shape[2] * 2, b.shape[3] * 2])
        else:
            u = F.interpolate(b, size=a.shape[2])
        return self.d1(torch.cat((a, u), 1))


def test_upsampling_to_the_size_of_a_skip_deploys():
    """Before: every form crashed with a TypeError traceback (``int()`` of a slice or of an
    fx node). After: the sizes of non-batch axes are the traced numbers."""
    _deploys(SkipSizedDecoder("slice"), (2, 8, 8))
    for how in ("negative slice of size()", "tuple", "arithmetic", "int"):
        same_as_snntorch(SkipSizedDecoder(how), (2, 8, 8), T, any_spikes=True)


def test_bilinear_upsampling_to_the_size_of_a_skip_deploys():
    """Before: refused at the trace (``mode='bilinear'``). Now the float target runs it as
    PyTorch does (bit for bit), and the integer lowering composes the resampling with the
    conv after the concatenation into a dense group; the population it makes flat reads the
    skip's group densely too (``tests/test_target_agreement2.py``: every target)."""
    class Bilinear(SkipSizedDecoder):
        def forward(self, x):
            a = self.e1(x)
            b = self.e2(F.max_pool2d(a, 2))
            return self.d1(torch.cat((a, F.interpolate(b, size=a.shape[2:], mode="bilinear")),
                                     1))
    _deploys(Bilinear("slice"), (2, 8, 8))


class UNetUp(nn.Module):
    """``Up`` of milesial/Pytorch-UNet (``unet/unet_parts.py``, ``bilinear=False``): a
    ``ConvTranspose2d(k=2, s=2)`` upsampling, ``F.pad`` of the result by the size
    difference to the skip (``diffY = x2.size()[2] - x1.size()[2]``, ``[diffX // 2, diffX -
    diffX // 2, diffY // 2, diffY - diffY // 2]``), ``torch.cat([x2, x1], dim=1)`` and a
    conv; spiking (a Leaky after each conv), fewer channels. An odd input (9 x 9) makes the
    difference 1."""

    def __init__(self):
        super().__init__()
        self.e1 = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), _lif())
        self.e2 = nn.Sequential(nn.Conv2d(4, 8, 3, padding=1), _lif())
        self.up, self.lu = nn.ConvTranspose2d(8, 4, 2, stride=2), _lif()
        self.conv = nn.Sequential(nn.Conv2d(8, 4, 3, padding=1), _lif())

    def forward(self, x):
        x2 = self.e1(x)
        x1 = self.lu(self.up(self.e2(F.max_pool2d(x2, 2))))
        diff_y = x2.size()[2] - x1.size()[2]
        diff_x = x2.size()[3] - x1.size()[3]
        x1 = F.pad(x1, [diff_x // 2, diff_x - diff_x // 2, diff_y // 2, diff_y - diff_y // 2])
        return self.conv(torch.cat([x2, x1], dim=1))


def test_unet_padding_by_the_skip_size_difference():
    """Before: refused ('padding [floordiv, ...] must be constant integers'). After: the
    amounts are the traced numbers; a padding of nothing (an even map) is the identity and
    deploys; a real one read by the concatenation (an odd map) is the identity depthwise
    convolution with that padding, bit for bit in float."""
    g = _deploys(UNetUp(), (2, 8, 8))
    assert not any(isinstance(g.node(n), Conv2d) and g.node(n).groups > 1 for n in g.names())
    _, _, g = same_as_snntorch(UNetUp(), (2, 9, 9), T, any_spikes=True)
    pads = [g.node(n) for n in g.names()
            if isinstance(g.node(n), Conv2d) and g.node(n).groups == 4]
    assert len(pads) == 1 and np.all(pads[0].weight[:, 0, -1:, -1:] == 1)


def test_a_zero_padding_read_by_a_pool_is_exact_and_its_lowering_names_the_pool():
    """``max_pool2d(F.pad(conv(x)))``: before, refused at the trace ('a zero padding read by
    an operation other than a convolution'); now the float target is PyTorch's bit for bit,
    and loihi2-sim refuses the max of currents in one line naming the pool (as without the
    padding)."""
    class PaddedPool(nn.Module):
        def __init__(self):
            super().__init__()
            self.c, self.lif = nn.Conv2d(2, 4, 3), _lif()

        def forward(self, x):
            return self.lif(F.max_pool2d(F.pad(self.c(x), (1, 1, 1, 1)), 2))
    _, x, g = same_as_snntorch(PaddedPool(), (2, 8, 8), T, any_spikes=True)
    with pytest.raises(UserError, match="a max of non-binary values") as e:
        compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert "\n" not in str(e.value)


def test_unet_padding_by_a_tensor_of_sizes_names_the_fix():
    """The older form of the same ``Up`` (``diffY = torch.tensor([x2.size()[2] -
    x1.size()[2]])``) cannot be traced: the refusal says to use the numbers."""
    class TensorSizes(UNetUp):
        def forward(self, x):
            x2 = self.e1(x)
            x1 = self.lu(self.up(self.e2(F.max_pool2d(x2, 2))))
            d = torch.tensor([x2.size()[2] - x1.size()[2]])
            return self.conv(torch.cat([x2, F.pad(x1, [d // 2, d - d // 2] * 2)], dim=1))
    _refused(TensorSizes(), (2, 8, 8), "torch.tensor([x2.size(2) - x1.size(2)])")


class SizedTransposedUp(nn.Module):
    """A decoder that sizes its transposed convolution to the skip, ``up(x,
    output_size=skip.size())`` (``nn.ConvTranspose2d.forward``'s ``output_size``, the form
    PyTorch documents for a stride-2 layer to invert an odd map, e.g. 9 -> 5 -> 9)."""

    def __init__(self, how="size()"):
        super().__init__()
        self.how = how
        self.e1 = nn.Sequential(nn.Conv2d(2, 4, 3, padding=1), _lif())
        self.e2 = nn.Sequential(nn.Conv2d(4, 8, 3, stride=2, padding=1), _lif())
        self.up, self.lu = nn.ConvTranspose2d(8, 4, 3, stride=2, padding=1), _lif()
        self.d = nn.Sequential(nn.Conv2d(8, 4, 3, padding=1), _lif())

    def forward(self, x):
        a = self.e1(x)
        b = self.e2(a)
        size = a.size() if self.how == "size()" else [a.size(2), a.size(3)]
        return self.d(torch.cat([a, self.lu(self.up(b, output_size=size))], 1))


def test_a_transposed_convolution_sized_to_its_skip_deploys():
    """Before: refused as 'called with extra arguments (neuron state must live in the
    module ...)'. After: the output_padding PyTorch computes for that size."""
    g = _deploys(SizedTransposedUp(), (2, 9, 9))
    (up,) = [g.node(n) for n in g.names() if n.startswith("up")]
    assert tuple(up.output_padding) == (0, 0)
    g = _deploys(SizedTransposedUp("list"), (2, 8, 8))
    (up,) = [g.node(n) for n in g.names() if n.startswith("up")]
    assert tuple(up.output_padding) == (1, 1)


class Resampled(nn.Module):
    """Nearest resampling at factors and sizes that are no integer upsampling (a 0.5 or 1.5
    factor, a size that is not a multiple), of spikes and of a conv's currents."""

    def __init__(self, up, spikes=True, conv=nn.Conv2d):
        super().__init__()
        self.c1, self.l1 = conv(2, 4, 3, padding=1), _lif()
        self.c2, self.l2 = conv(4, 4, 3, padding=1), _lif()
        self.up, self.spikes = up, spikes

    def forward(self, x):
        if self.spikes:
            return self.l2(self.c2(self.up(self.l1(self.c1(x)))))
        return self.l2(self.c2(self.l1(self.up(self.c1(x)))))


class _Interpolate(nn.Module):
    def __init__(self, **kw):
        super().__init__()
        self.kw = kw

    def forward(self, x):
        return F.interpolate(x, **self.kw)


def test_nearest_resampling_at_any_factor_or_size_deploys():
    """Before: refused ('nearest upsampling by 0.5 (supported: integer factors)', 'to size
    (5, 11) (supported: integer multiples of the input size)'). After: the gather PyTorch's
    nearest resampling is, read from PyTorch itself."""
    for up, spikes in ((nn.Upsample(scale_factor=1.5), True),
                       (nn.Upsample(size=(5, 11), mode="nearest-exact"), True),
                       (_Interpolate(scale_factor=(0.5, 2.0)), True),
                       (_Interpolate(scale_factor=0.75, recompute_scale_factor=True), False)):
        _deploys(Resampled(up, spikes), (2, 8, 8))
    _deploys(Resampled(nn.Upsample(scale_factor=0.5), conv=nn.Conv1d), (2, 16))
    same_as_snntorch(Resampled(_Interpolate(scale_factor=0.5, mode="nearest-exact")),
                     (2, 8, 8), T, any_spikes=True)


# --- augmented assignment -----------------------------------------------------------------

class SharedUpdate(nn.Module):
    """``a += b`` (``*=``, ``-=``) on a tensor another name still reads (``keep = a``
    before it): PyTorch updates the tensor itself, so ``keep`` reads the update too. As
    SEW-style blocks write a residual in place (``out += identity``) on a value kept for a
    second branch."""

    def __init__(self, op):
        super().__init__()
        self.op = op
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), _lif()
        self.c2, self.l2 = nn.Conv2d(2, 4, 3, padding=1), _lif()
        self.c3, self.l3 = nn.Conv2d(4, 4, 3, padding=1), _lif()
        self.c4, self.l4 = nn.Conv2d(4, 4, 3, padding=1), _lif()

    def forward(self, x):
        a = self.c1(x)
        keep = a
        if self.op == "+=":
            a += self.c2(x)
        elif self.op == "*=":
            a *= 0.5
        elif self.op == "-=":
            a -= 0.1
        else:   # on spikes
            s = self.l1(a)
            kept = s
            s += self.l2(self.c2(x))
            return self.l3(self.c3(s)), self.l4(self.c4(kept))
        return self.l3(self.c3(self.l1(a))), self.l4(self.c4(self.l2(keep)))


def test_an_augmented_assignment_updates_every_name_of_the_tensor():
    """Before: accepted and silently wrong (the float target read ``keep`` before the
    update: torch.fx records ``a += b`` as ``a = a + b``). After: the update is traced as
    such and every later read of the tensor reads it; bit for bit, and deployed."""
    for op in ("*=", "-=", "spikes"):
        same_as_snntorch(SharedUpdate(op), (2, 8, 8), T, any_spikes=True)
    _deploys(SharedUpdate("+="), (2, 8, 8))

    class SizeUpdate(SharedUpdate):   # a size is a number: h *= 2 rebinds it
        def forward(self, x):
            y = self.l1(self.c1(x))
            h, w = y.shape[2], y.size(3)
            h *= 2
            w += w
            return self.l3(self.c3(F.interpolate(y, size=(h, w))))
    same_as_snntorch(SizeUpdate("size"), (2, 8, 8), T, any_spikes=True)


class TwoTimescales(nn.Module):
    """One conv's current driving two neuron layers of different leaks (a fast and a slow
    population reading the same synapse, as multi-timescale SNNs write it), and a sum of
    two convs read by two neurons."""

    def __init__(self):
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(2, 4, 3, padding=1), nn.Conv2d(2, 4, 3, padding=1)
        self.fast, self.slow = _lif(beta=0.5), _lif(beta=0.95)
        self.a, self.b = _lif(), _lif(beta=0.8)
        self.fc = nn.Conv2d(16, 4, 1)
        self.out = _lif()

    def forward(self, x):
        cur, both = self.c1(x), self.c1(x) + self.c2(x)
        s = torch.cat([self.fast(cur), self.slow(cur), self.a(both), self.b(both)], 1)
        return self.out(self.fc(s))


def test_a_synapse_read_by_two_neuron_layers_deploys():
    """Before: float exact, but loihi2-sim refused ('graph is not lowered for loihi2-sim: c1
    (Conv2d): must feed exactly one LIF, feeds [...]'). After: each neuron layer gets its own
    copy of the synapse group (SplitSharedSynapses)."""
    _deploys(TwoTimescales(), (2, 8, 8))


def test_an_augmented_assignment_the_graph_cannot_follow_is_refused_in_one_line():
    """An update through a view (it changes the viewed tensor too), of the model's input
    (the caller's frame, fed again next step) or of a neuron's membrane (its state)."""
    class ThroughView(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc, self.lif = nn.Linear(16, 24), _lif()

        def forward(self, x):
            c = self.fc(x)
            v = c.view(c.size(0), 4, 6)
            v += 1.0
            return self.lif(c)

    class OfInput(ThroughView):
        def forward(self, x):
            x += 0.5
            return self.lif(self.fc(x))

    class OfMembrane(ThroughView):
        def __init__(self):
            super().__init__()
            self.lif = _lif(output=True)

        def forward(self, x):
            spk, mem = self.lif(self.fc(x))
            mem *= 0.5
            return spk, mem
    _refused(ThroughView(), (16,), "an in-place update (+=) of view", "out of place")
    _refused(OfInput(), (16,), "of the model's input")
    _refused(OfMembrane(), (16,), "an output of neuron lif, which it keeps as its state")


# --- YOLO necks --------------------------------------------------------------------------

class C2f(nn.Module):
    """ultralytics' C2f (``ultralytics/nn/modules/block.py``): ``y = list(self.cv1(x).chunk(2,
    1))``, ``y.extend(m(y[-1]) for m in self.m)``, ``self.cv2(torch.cat(y, 1))`` (``split``
    with the sizes in its ``forward_split``), then its SPPF (``cv1``, three chained
    ``MaxPool2d(5, 1, 2)``, ``cat``, ``cv2``); spiking (a Leaky after each conv + BN), fewer
    channels."""

    def __init__(self, split=False, c=2, n=2):
        super().__init__()
        self.split, self.c = split, c
        self.stem = nn.Sequential(nn.Conv2d(2, 2 * c, 3, padding=1), _lif())
        self.cv1 = nn.Sequential(nn.Conv2d(2 * c, 2 * c, 1, bias=False), nn.BatchNorm2d(2 * c),
                                 _lif())
        self.m = nn.ModuleList(nn.Sequential(nn.Conv2d(c, c, 3, padding=1), _lif())
                               for _ in range(n))
        self.cv2 = nn.Sequential(nn.Conv2d((2 + n) * c, 2 * c, 1), _lif())
        self.pool = nn.MaxPool2d(kernel_size=5, stride=1, padding=2)
        self.sppf = nn.Sequential(nn.Conv2d(8 * c, 2 * c, 1), _lif())

    def forward(self, x):
        h = self.cv1(self.stem(x))
        y = list(h.split((self.c, self.c), 1) if self.split else h.chunk(2, 1))
        y.extend(m(y[-1]) for m in self.m)
        z = [self.cv2(torch.cat(y, 1))]
        z.extend(self.pool(z[-1]) for _ in range(3))
        return self.sppf(torch.cat(z, 1))


def test_yolo_c2f_and_sppf_deploy():
    """Before: torch.fx could not iterate ``list(x.chunk(2, 1))`` (a 'Proxy object cannot
    be iterated' refusal); with that traced, loihi2-sim refused the channel slice read by a
    conv ('... is composed into one dense synapse group, so the population becomes flat').
    After: the parts of a chunk/split of known count iterate; a conv reading whole channels
    reads the tensor with zero kernel taps on the others (select-channels)."""
    _deploys(C2f(), (2, 8, 8))
    _deploys(C2f(split=True), (2, 8, 8))


# --- pixel and channel shuffles -----------------------------------------------------------

class Shuffles(nn.Module):
    """Sub-pixel upsampling (ESPCN's ``nn.PixelShuffle`` after a conv), its inverse
    ``nn.PixelUnshuffle`` (space-to-depth stems) and ShuffleNet's ``nn.ChannelShuffle``
    before a grouped conv, of spikes; ``F.pixel_shuffle`` of a conv's currents."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 8, 3, padding=1), _lif()
        self.c2, self.l2 = nn.Conv2d(8, 8, 3, padding=1), _lif()   # after PixelUnshuffle(2)
        self.c3, self.l3 = nn.Conv2d(8, 16, 1, groups=2), _lif()
        self.c4, self.l4 = nn.Conv2d(4, 4, 3, padding=1), _lif()
        self.shuffle = nn.PixelShuffle(2)
        self.unshuffle = nn.PixelUnshuffle(2)
        self.channels = nn.ChannelShuffle(2)

    def forward(self, x):
        s = self.shuffle(self.l1(self.c1(x)))                  # (2, 16, 16)
        s = self.l2(self.c2(self.unshuffle(s)))                # (8, 8, 8)
        s = self.l3(F.pixel_shuffle(self.c3(self.channels(s)), 2))   # (4, 16, 16)
        return self.l4(self.c4(s))


def test_pixel_and_channel_shuffles_deploy():
    """Before: refused ('nn.PixelShuffle is not supported'). After: index maps read from
    PyTorch's own data movement."""
    g = _deploys(Shuffles(), (2, 8, 8))
    assert sum(isinstance(g.node(n), IndexMap) for n in g.names()) >= 4


# --- aliases ------------------------------------------------------------------------------

class Aliases(nn.Module):
    """PyTorch's other names of ``mul``/``sub``/``div``/``neg`` and the operands by keyword,
    as snnTorch's own ``GradedSpikes`` layer writes its product
    (``snntorch/_layers/graded_spikes.py``: ``torch.multiply(input=x, other=self.weights)``)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.l1 = nn.Linear(16, 24), _lif()
        self.fc2, self.l2 = nn.Linear(24, 8), _lif()
        self.register_buffer("w", torch.linspace(0.5, 2.0, 24))
        self.register_buffer("b", torch.linspace(-0.2, 0.2, 24))

    def forward(self, x):
        c = torch.subtract(torch.divide(self.fc1(x), 2.0), self.b).multiply(self.w)
        c = torch.negative(torch.mul(input=c, other=-1.0))
        s = torch.multiply(input=self.l1(c), other=self.w)   # graded spikes per neuron
        return self.l2(self.fc2(s))


def test_aliases_of_arithmetic_deploy():
    """Before: refused ('function multiply is not supported', ...), and ``torch.mul(input=,
    other=)`` crashed with a ValueError traceback. After: the aliases are their functions."""
    _deploys(Aliases(), (16,))


# --- snnTorch neurons and options with no exact form --------------------------------------

def _on_linear(neuron, n=24):
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc, self.lif = nn.Linear(16, n), neuron

        def forward(self, x):
            out = self.lif(self.fc(x))
            return out[0] if isinstance(out, tuple) else out
    return Net()


def _on_conv(neuron):
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv, self.lif = nn.Conv2d(2, 4, 3, padding=1), neuron

        def forward(self, x):
            out = self.lif(self.conv(x))
            return out[0] if isinstance(out, tuple) else out
    return Net()


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_neurons_and_options_with_no_exact_form_are_refused_naming_the_fix():
    """Before: 'snntorch._neurons.slstm.SLSTM is not supported' (no reason, no fix),
    LeakyParallel by its inner nn.RNN and a ``gt`` function, ``state_quant=True`` for a
    quantizer function. After: one line naming the layer, what it computes and the fix."""
    from snntorch.functional import quant
    before = list(snn.SpikingNeuron.instances)
    try:
        _refuse_other_neurons(quant)
    finally:   # snnTorch's reset of a class visits every instance ever built (DeltaLeaky's
        # mem is None): leave the registry as it was for the tests after this one
        snn.SpikingNeuron.instances[:] = before


def _refuse_other_neurons(quant):
    cases = [
        (_on_linear(snn.SLSTM(24, 24, init_hidden=True)), (16,), "snn.SLSTM", "snn.RLeaky"),
        (_on_conv(snn.SConv2dLSTM(4, 4, 3, init_hidden=True)), (2, 6, 6), "snn.SConv2dLSTM",
         "conv2d_channels"),
        (_on_linear(snn.LeakyParallel(24, 24)), (16,), "lif: snn.LeakyParallel", "snn.Leaky"),
        (_on_linear(snn.StateLeaky(beta=0.9, channels=24)), (16,), "snn.StateLeaky",
         "reset_mechanism='none'"),
        (_on_linear(snn.LinearLeaky(beta=0.9, in_features=24, out_features=24)), (16,),
         "snn.LinearLeaky", "nn.Linear + snn.Leaky"),
        (_on_linear(snn.DeltaLeaky(beta=0.9)), (16,), "snn.DeltaLeaky",
         "delta_threshold"),
        (_on_linear(_lif(inhibition=True)), (16,), "lif: snn.Leaky inhibition=True",
         "winner-take-all", "remove it"),
        (_on_linear(snn.RSynaptic(alpha=0.8, beta=0.9, linear_features=24, init_hidden=True,
                                  inhibition=True)), (16,), "snn.RSynaptic inhibition=True"),
        (_on_linear(_lif(state_quant=quant.state_quant(num_bits=4))), (16,),
         "snn.Leaky state_quant", "without it"),
        (_on_linear(snn.Lapicque(beta=0.9, init_hidden=True,
                                 state_quant=quant.state_quant(num_bits=4))), (16,),
         "snn.Lapicque state_quant"),
        (_on_linear(nn.LSTMCell(24, 24)), (16,), "lif: nn.LSTMCell", "snn.RLeaky"),
    ]
    for model, shape, *match in cases:
        _refused(model, shape, *match)

    class Sequence(nn.Module):
        def __init__(self):
            super().__init__()
            self.rnn, self.lif = nn.GRU(16, 24, batch_first=True), _lif()

        def forward(self, x):
            return self.lif(self.rnn(x)[0])
    _refused(Sequence(), (4, 16), "rnn: nn.GRU")


def test_neuron_parameters_outside_the_unit_interval_deploy_as_snntorch_clamps_them():
    """``beta`` > 1 and < 0 (snnTorch clamps the Leaky's to [0, 1], not the Synaptic's
    ``alpha``), per-neuron learnable ``beta`` / ``threshold`` tensors: exact and deployed."""
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1 = nn.Linear(16, 24)
            self.l1 = _lif(beta=torch.linspace(-0.5, 1.5, 24), threshold=torch.linspace(
                0.5, 1.5, 24), learn_beta=True, learn_threshold=True)
            self.fc2 = nn.Linear(24, 12)
            self.l2 = snn.Synaptic(alpha=1.2, beta=-0.3, init_hidden=True)
            self.fc3 = nn.Linear(12, 8)
            self.l3 = _lif(beta=1.2, reset_delay=False)

        def forward(self, x):
            return self.l3(self.fc3(self.l2(self.fc2(self.l1(self.fc1(x))))))
    _deploys(Net(), (16,))


# --- encoders and accumulators in the forward ---------------------------------------------

class Encoded(nn.Module):
    """snnTorch's tutorial 1 encoders (``snntorch/spikegen.py``) called in the forward."""

    def __init__(self, how):
        super().__init__()
        self.how = how
        self.fc, self.lif = nn.Linear(16, 8), snn.Leaky(beta=0.9)

    def forward(self, x):
        if self.how == "rate":
            data = spikegen.rate(x, num_steps=T)
        elif self.how == "latency":
            data = spikegen.latency(x, num_steps=T, normalize=True, linear=True)
        elif self.how == "delta":
            data = spikegen.delta(x.unsqueeze(0).repeat(T, 1, 1))
        else:
            data = torch.bernoulli(x.unsqueeze(0).repeat(T, 1, 1))
        mem, rec = self.lif.init_leaky(), []
        for step in range(T):
            spk, mem = self.lif(self.fc(data[step]), mem)
            rec.append(spk)
        return torch.stack(rec)


def test_spike_encoders_in_the_forward_are_refused_naming_the_fix():
    """Before: rate and latency failed torch.fx with 'len' / control-flow messages about
    data-dependent Python control flow, delta with six unrelated operations. After: one
    line naming the encoder and saying to encode outside the model."""
    for how in ("rate", "latency", "delta"):
        _refused(Encoded(how), (16,), f"snntorch.spikegen.{how}", "encode outside the model")
    _refused(Encoded("bernoulli"), (16,), "torch.bernoulli is a random draw",
             "encode the data outside the model")


def test_batch_norm_through_time_is_refused_naming_the_per_step_layer():
    """snnTorch's ``BatchNormTT1d`` (``snntorch/_layers/bntt.py``: one ``BatchNorm1d`` per
    step, called as ``self.bn[step](cur)`` in the loop): a layer that changes with the step.
    Before: only 'step 1 differs from step 0 at model_bn_1'. After: names why."""
    class BNTT(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc, self.bn, self.lif = nn.Linear(16, 8), snn.BatchNormTT1d(8, T), snn.Leaky(
                beta=0.9)

        def forward(self, x):
            mem, rec = self.lif.init_leaky(), []
            for step in range(T):
                spk, mem = self.lif(self.bn[step](self.fc(x)), mem)
                rec.append(spk)
            return torch.stack(rec)
    _refused(BNTT(), (16,), "model.bn.1 instead of model.bn.0", "a layer chosen by the step")


def test_membranes_accumulated_over_the_loop_are_refused_naming_the_fix():
    """A readout summing the output membranes over time (``acc = acc + mem2``). Before: 'step
    1 has 8 operations and step 0 has 9: the steps differ'. After: names the accumulator
    and the fix."""
    class MemSum(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1, self.lif1 = nn.Linear(16, 24), snn.Leaky(beta=0.9)
            self.fc2, self.lif2 = nn.Linear(24, 10), snn.Leaky(beta=0.9)

        def forward(self, x):
            m1, m2, acc = self.lif1.init_leaky(), self.lif2.init_leaky(), 0
            for _ in range(T):
                s1, m1 = self.lif1(self.fc1(x), m1)
                _, m2 = self.lif2(self.fc2(s1), m2)
                acc = acc + m2
            return acc
    _refused(MemSum(), (16,), "combines values of different steps", "torch.stack")


def test_the_padded_skip_of_an_odd_map_deploys_or_is_refused_in_one_line():
    """The odd-map ``Up`` (its padding the identity convolution before the concatenation):
    the loihi2-sim lowering follows the folded graph, or refuses it in one line."""
    from nircompile.executor import run_float
    _, x, g = same_as_snntorch(UNetUp(), (2, 9, 9), T, any_spikes=True)
    try:
        comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
        assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.95)
    except UserError as e:
        assert "\n" not in str(e) and "conv" in str(e)
