"""Tensor operations users write in spiking nets, traced as the IR's pools, convolution
padding and reshapes: each model runs through the float target (bit for bit its own
snnTorch forward, or within a measured float32 bound where the float32 summation order
differs) and through loihi2-sim (fast engine == reference engine, spike agreement with the
folded float graph), or is refused in one line naming the operation and the fix."""

import warnings

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from public_zoo.common import scale_weights, tune_rates
from public_zoo.runner import snntorch_outputs
from torch import nn

from nircompile.backends.loihi2_sim import build_network, simulate
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import AddConstant, Conv2d, Graph, Input, Output, Scale, SumPool2d
from nircompile.passes.pipelines import compile_graph
from nircompile.passes.structure import Canonicalize

T = 5


def _leaky(beta=0.8, thr=0.5, **kw):
    return snn.Leaky(beta=beta, threshold=thr, init_hidden=True, **kw)


def _built(model, shape, seed=0):
    model = scale_weights(model, 3.0, seed)
    x = np.random.default_rng(seed).random((2,) + shape).astype(np.float32)
    return tune_rates(model, x, T), x


def _float_agreement(model, g, x) -> float:
    """Fraction of equal output values, float target vs the module's own forward."""
    ref = snntorch_outputs(model, x, T)
    got = list(run_float(g, x, T).outputs.values())
    assert len(got) == len(ref)
    return float(np.mean([np.mean(a.reshape(b.shape) == b) for a, b in zip(got, ref)]))


def _deploys(g, x, lifs):
    """Fast engine == reference engine, bit for bit; spikes follow the folded float graph."""
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    net = build_network(comp.graph)
    fast = simulate(net, x, T).spikes
    ref = simulate(net, x, T, engine="reference").spikes
    want = run_float(comp.folded_graph, x, T).spikes
    agree = {}
    for n in lifs:
        assert np.array_equal(fast[n], ref[n]), n
        assert want[n].any(), n
        agree[n] = float((fast[n] == want[n].reshape(fast[n].shape)).mean())
        assert agree[n] > 0.97, (n, agree[n])
    return agree


class MeanHead(nn.Module):
    """Global averages: ``x.mean((2, 3))`` of spikes into a Linear, and
    ``x.mean(dim=(-2, -1), keepdim=True)`` into a 1x1 convolution."""

    def __init__(self):
        super().__init__()
        self.c = nn.Conv2d(2, 8, 3, padding=1)
        self.lif = _leaky()
        self.fc = nn.Linear(8, 5)
        self.lif2 = _leaky()
        self.pw = nn.Conv2d(8, 4, 1)
        self.lif3 = _leaky()

    def forward(self, x):
        s = self.lif(self.c(x))
        return (self.lif2(self.fc(s.mean((2, 3)))),
                self.lif3(self.pw(s.mean(dim=(-2, -1), keepdim=True))))


class SumHead(nn.Module):
    """Global sums of spikes: ``torch.sum(x, (3, 2))`` of an image and ``x.sum(-1)`` of a
    1-d signal (a ``Conv1d`` of ``F.pad(x, (1, 1))``)."""

    def __init__(self, signal=False):
        super().__init__()
        self.signal = signal
        self.c = nn.Conv1d(4, 6, 3) if signal else nn.Conv2d(2, 6, 3, padding=1)
        self.lif = _leaky()
        self.fc = nn.Linear(6, 4)
        self.lif2 = _leaky()

    def forward(self, x):
        if self.signal:
            return self.lif2(self.fc(self.lif(self.c(F.pad(x, (1, 1)))).sum(-1)))
        return self.lif2(self.fc(torch.sum(self.lif(self.c(x)), (3, 2))))


class ChannelSum(nn.Module):
    """``x.sum(dim=1, keepdim=True)`` of spikes (a one-channel map) into a conv."""

    def __init__(self):
        super().__init__()
        self.c = nn.Conv2d(2, 4, 3, padding=1)
        self.lif = _leaky()
        self.c2 = nn.Conv2d(1, 2, 3, padding=1)
        self.lif2 = _leaky()

    def forward(self, x):
        return self.lif2(self.c2(self.lif(self.c(x)).sum(dim=1, keepdim=True)))


@pytest.mark.parametrize("cls,shape,lifs", [
    (MeanHead, (2, 8, 8), ("lif", "lif2", "lif3")),
    (ChannelSum, (2, 8, 8), ("lif", "lif2")),
    (SumHead, (2, 8, 8), ("lif", "lif2")),
    (lambda: SumHead(signal=True), (4, 12), ("lif", "lif2"))])
def test_global_mean_and_sum_are_exact_pools(cls, shape, lifs):
    """mean: PyTorch computes adaptive_avg_pool2d(x, 1) as this same mean (bit for bit on
    any input); sums of spikes (a global SumPool2d, a channel sum's 1x1 convolution of
    weight 1): integer sums are exact in any order (bit for bit)."""
    model, x = _built(cls(), shape)
    g = trace(model, shape)
    assert _float_agreement(model, g, x) == 1.0
    _deploys(g, x, lifs)


def test_a_sum_of_float_values_is_within_float32_rounding():
    """A global SumPool2d adds float32 values in another order than torch.sum: not bit for
    bit on non-integer values. Measured on N(0, 1) values: the difference stays within a
    few ulp of the summed magnitude (bound asserted: 8 * eps * sum |x|)."""
    rng = np.random.default_rng(0)
    for shape in [(8, 16, 16), (4, 5, 9), (16, 32, 32)]:
        g = Graph()
        g.add("input", Input(shape=shape))
        g.add("pool", SumPool2d(kernel_size=shape[1:], stride=shape[1:]), ["input"])
        g.add("output.0", Output(), ["pool"])
        x = rng.standard_normal((2,) + shape).astype(np.float32)
        got = run_float(g, x, 1).outputs["output.0"].reshape(2, -1)
        want = torch.from_numpy(x).sum((2, 3)).numpy()
        bound = 8 * np.finfo(np.float32).eps * np.abs(x).sum((2, 3))
        assert np.all(np.abs(got - want) <= bound)


class PaddedConvs(nn.Module):
    """``nn.ZeroPad2d(1)`` before an unpadded conv, ``F.pad(x, (2, 2, 1, 1))`` before a
    conv with ``padding=1``, ``nn.ConstantPad1d(2, 0.0)`` before a ``Conv1d``."""

    def __init__(self):
        super().__init__()
        self.pad = nn.ZeroPad2d(1)
        self.c = nn.Conv2d(2, 4, 3)
        self.lif = _leaky()
        self.c2 = nn.Conv2d(4, 4, 3, padding=1)
        self.lif2 = _leaky()

    def forward(self, x):
        return self.lif2(self.c2(F.pad(self.lif(self.c(self.pad(x))), (2, 2, 1, 1))))


def test_zero_padding_folds_into_the_convolution():
    """The same function; the convolution kernel may order its float32 sums differently on
    the larger padded input (measured: the float target's spikes agree with snnTorch's to
    >= 0.999, the convolution currents within 1e-5 relative)."""
    model, x = _built(PaddedConvs(), (2, 8, 8))
    g = trace(model, (2, 8, 8))
    c, c2 = g.node("c"), g.node("c2")
    assert (c.padding, c2.padding) == ((1, 1), (2, 3))
    assert _float_agreement(model, g, x) >= 0.999
    xt = torch.from_numpy(x)
    want = model.c(model.pad(xt)).detach().numpy()
    got = F.conv2d(xt, torch.from_numpy(c.weight), torch.from_numpy(c.bias),
                   padding=c.padding).numpy()
    assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max()
    _deploys(g, x, ("lif", "lif2"))


class AsymmetricPads(nn.Module):
    """TensorFlow's "same" padding before a strided convolution (``F.pad(x, (0, 1, 0, 1))``
    then stride 2, as ported Keras models write it), and ``nn.ZeroPad2d((1, 0, 2, 1))``
    before a convolution with ``padding=1``."""

    def __init__(self):
        super().__init__()
        self.c = nn.Conv2d(2, 4, 3, stride=2)
        self.lif = _leaky()
        self.pad = nn.ZeroPad2d((1, 0, 2, 1))
        self.c2 = nn.Conv2d(4, 4, 3, padding=1)
        self.lif2 = _leaky()

    def forward(self, x):
        return self.lif2(self.c2(self.pad(self.lif(self.c(F.pad(x, (0, 1, 0, 1)))))))


def test_asymmetric_zero_padding_is_a_symmetric_one_with_zero_taps():
    """The convolution pads max(lo, hi) on both sides, its kernel grows by the difference in
    zero taps on the side of the smaller padding: the same windows, the same output size
    (before: refused, the IR's padding being symmetric)."""
    model, x = _built(AsymmetricPads(), (2, 9, 9))
    g = trace(model, (2, 9, 9))
    c, c2 = g.node("c"), g.node("c2")
    assert c.padding == (1, 1) and c.weight.shape[2:] == (4, 4)
    assert not c.weight[:, :, 0, :].any() and not c.weight[:, :, :, 0].any()
    assert c2.padding == (3, 2) and c2.weight.shape[2:] == (4, 4)
    assert _float_agreement(model, g, x) >= 0.999
    xt = torch.from_numpy(x)
    want = model.c(F.pad(xt, (0, 1, 0, 1))).detach().numpy()
    got = F.conv2d(xt, torch.from_numpy(c.weight), torch.from_numpy(c.bias), stride=2,
                   padding=c.padding).numpy()
    assert got.shape == want.shape and np.abs(got - want).max() <= 1e-5 * np.abs(want).max()
    _deploys(g, x, ("lif", "lif2"))


class DilatedOddPad(nn.Module):
    def __init__(self):
        super().__init__()
        self.c = nn.Conv2d(2, 4, 3, dilation=2)
        self.lif = _leaky()

    def forward(self, x):
        return self.lif(self.c(F.pad(x, (1, 0, 0, 0))))


def test_asymmetric_padding_off_the_dilation_grid_is_refused_in_one_line():
    with pytest.raises(UserError, match=r"pad: zero padding \(left=1, right=0, top=0, "
                       r"bottom=0\) before c differs between the two sides of the width axis "
                       r"by 1, not a multiple of the convolution's dilation 2") as e:
        trace(DilatedOddPad(), (2, 8, 8))
    assert "\n" not in str(e.value)


class Unsqueezed(nn.Module):
    """Flat spikes ``unsqueeze(1)``-ed to a one-channel signal for a ``Conv1d``, then
    ``unsqueeze(2)`` / ``squeeze(2)`` round trips and ``view`` of the same data."""

    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(40, 32)
        self.lif = _leaky()
        self.c1 = nn.Conv1d(1, 4, 5, padding=2)
        self.lif2 = _leaky()
        self.fc2 = nn.Linear(128, 6)
        self.lif3 = _leaky()

    def forward(self, x):
        s = self.lif2(self.c1(self.lif(self.fc(x)).unsqueeze(1)))
        s = torch.squeeze(s.unsqueeze(2), 2).reshape(-1, 128)
        return self.lif3(self.fc2(s))


def test_unsqueeze_and_squeeze_are_reshapes():
    model, x = _built(Unsqueezed(), (40,))
    g = trace(model, (40,))
    assert _float_agreement(model, g, x) == 1.0
    _deploys(g, x, ("lif", "lif2", "lif3"))


def _one_op(op, shape):
    class OneOp(nn.Module):
        def __init__(self):
            super().__init__()
            self.c = nn.Conv2d(shape[0], 4, 3) if len(shape) == 3 else nn.Conv1d(shape[0], 4, 3)
            self.lif = _leaky()

        def forward(self, x):
            return op(self, x)
    return OneOp()


@pytest.mark.parametrize("op,shape,reason", [
    # (mode="reflect" of the spatial axes is an index map now: test_probe_models8)
    (lambda m, x: m.lif(m.c(F.pad(x, (1, 1, 1, 1), mode="reflect"))), (2, 8),
     r"pad: reflect padding of the second-to-last axis of a per-sample \(2, 1, 8\)"),
    (lambda m, x: m.lif(m.c(F.pad(x, (1, 1), value=0.5))), (2, 8),
     r"pad: padding with mode='constant' value=0.5"),
    # (a zero padding of an image read by another operation is the identity depthwise
    # convolution with that padding now: test_probe_models9)
    (lambda m, x: m.lif(F.pad(m.c(x).flatten(1), (1, 1))), (2, 8, 8),
     r"pad: a zero padding of a \(144,\) tensor"),
    (lambda m, x: m.lif(m.c(x)).mean(dim=1, keepdim=True), (2, 8, 8),
     r"mean: \.mean\(dim=1\) over the channels \(supported: x\.sum\(1, keepdim=True\)"),
    (lambda m, x: m.lif(m.c(x)).sum(1), (2, 8, 8), r"sum_1: \.sum\(dim=1\) over the channels"),
    (lambda m, x: m.lif(m.c(x)).sum((1, 2, 3)), (2, 8, 8),
     r"sum_1: \.sum\(dim=\(1, 2, 3\)\) of a per-sample \(4, 6, 6\) tensor \(supported: all "
     r"the spatial axes\)"),
    (lambda m, x: m.lif(m.c(x)).mean(2), (2, 8, 8), r"mean: \.mean\(dim=\(2,\)\)"),
    (lambda m, x: m.lif(m.c(x)).mean(), (2, 8, 8), r"mean: \.mean\(\) over dim=None"),
    (lambda m, x: m.lif(m.c(x)).unsqueeze(1), (2, 8, 8),
     r"unsqueeze: \.unsqueeze\(1\) of a per-sample \(4, 6, 6\) tensor has more than three"),
])
def test_inexact_forms_are_refused_in_one_line(op, shape, reason):
    with pytest.raises(UserError, match=reason) as e:
        trace(_one_op(op, shape), shape)
    assert "\n" not in str(e.value)


class NegatedPlusConstant(nn.Module):
    """``-conv(h) + 0.5`` and ``0.25 - conv(h)``: a negated synapse output plus a constant."""

    def __init__(self):
        super().__init__()
        self.c0 = nn.Conv2d(2, 4, 3, padding=1)
        self.lif0 = _leaky()
        self.c = nn.Conv2d(4, 4, 3, padding=1)
        self.lif = _leaky()
        self.fc = nn.Linear(4 * 8 * 8, 5)
        self.lif2 = _leaky()

    def forward(self, x):
        s = self.lif(-self.c(self.lif0(self.c0(x))) + 0.5)
        return self.lif2(0.25 - self.fc(s.flatten(1)))


def test_a_negated_synapse_plus_a_constant_folds_its_sign_into_the_weights():
    """The sign goes into the synapse's weights and bias (IEEE negation: exact), then the
    constant into its bias; it was refused as a constant after a Scale."""
    model, x = _built(NegatedPlusConstant(), (2, 8, 8))
    g = trace(model, (2, 8, 8))
    assert _float_agreement(model, g, x) == 1.0
    _deploys(g, x, ("lif", "lif2"))


def test_the_sign_fold_is_bit_for_bit():
    """``-conv(x) + 0`` before and after canonicalize: the same float32 values (only the
    constant's own fold into the bias may round differently, so it is 0 here)."""
    rng = np.random.default_rng(1)
    g = Graph()
    g.add("input", Input(shape=(3, 9, 9)))
    g.add("c", Conv2d(weight=rng.standard_normal((5, 3, 3, 3)).astype(np.float32),
                      bias=rng.standard_normal(5).astype(np.float32), padding=1), ["input"])
    g.add("neg", Scale(value=np.asarray(-1, np.float32)), ["c"])
    g.add("add", AddConstant(value=np.asarray(0.0, np.float32)), ["neg"])
    g.add("output.0", Output(), ["add"])
    x = rng.standard_normal((2, 3, 9, 9)).astype(np.float32)
    before = run_float(g, x, 1).outputs["output.0"]
    after_g, _ = Canonicalize()(g)
    assert not after_g.of_type(Scale) and not after_g.of_type(AddConstant)
    assert np.array_equal(run_float(after_g, x, 1).outputs["output.0"], before)


class WarnsWhenBuilt(nn.Module):
    """A model whose constructor and step raise Python warnings, as a library does for a
    deprecated option (snnTorch's ``inhibition=True``)."""

    def __init__(self):
        super().__init__()
        warnings.warn("option X is deprecated", UserWarning)
        self.fc = nn.Linear(8, 4)
        self.lif = _leaky()

    def forward(self, x):
        warnings.warn("traced with a deprecated call", FutureWarning)
        return self.lif(self.fc(x))


def test_library_warnings_while_building_and_tracing_go_into_the_report(tmp_path, capfd):
    import nircompile
    path = tmp_path / "warns.pt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sd = WarnsWhenBuilt().state_dict()
    torch.save({"arch": "test_probe_ops:WarnsWhenBuilt", "kwargs": {}, "state_dict": sd,
                "input_shape": [8]}, path)
    capfd.readouterr()
    with warnings.catch_warnings(record=True) as escaped:
        warnings.simplefilter("always")
        res = nircompile.compile(str(path), target="float", timesteps=2)
    assert not escaped and not capfd.readouterr().err
    got = [w for w in res.report["warnings"] if w.startswith("while the model was built")]
    assert any("UserWarning" in w and "option X is deprecated" in w for w in got), got
    assert any("FutureWarning" in w and "traced with a deprecated call" in w for w in got)
    assert len(got) == len(set(got)) == 2   # the counting build's repeat is listed once


def test_the_report_names_where_the_float_reference_sums_in_another_order(tmp_path):
    """A folded zero padding and a sum pool of non-spike values are the same functions in
    another float32 order: each is named in the report's warnings; a sum of spikes (exact)
    is not."""
    import nircompile
    for cls, shape, expect in ((PaddedConvs, [2, 8, 8], ["as c's own padding",
                                                         "as c2's own padding"]),
                               (SumHead, [2, 8, 8], [])):
        path = tmp_path / f"{cls.__name__}.pt"
        torch.save({"arch": f"test_probe_ops:{cls.__name__}", "kwargs": {},
                    "state_dict": cls().state_dict(), "input_shape": shape}, path)
        res = nircompile.compile(str(path), target="float", timesteps=2)
        notes = [w for w in res.report["warnings"] if w.startswith("float reference:")]
        assert len(notes) == len(expect) and all(
            any(e in n for n in notes) for e in expect), notes
