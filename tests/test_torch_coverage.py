"""The snnTorch frontend's tutorial time loop, 1-d layers, constant factors, reset-free
readouts, nearest upsampling, and the passes that compose them (each executed before and
after), plus the refusals that name the non-linear operation."""

import numpy as np
import pytest
import snntorch as snn
import torch
from torch import nn

from nircompile.errors import UserError
from nircompile.executor import frames_view, run_float
from nircompile.frontends.snntorch_fx import UnsupportedModel, trace
from nircompile.ir import (LIF, Conv2d, Graph, Input, LeakyReadout, Linear, MembraneOutput,
                           Output, Scale, Upsample)
from nircompile.ir.nodes import AvgPool2d
from nircompile.passes.compose_linear import (ComposeConvs, ComposeUpsample, FoldScale,
                                               LowerResetNone)
from public_zoo import CASES, REFUSALS
from public_zoo.common import reset_neurons
from public_zoo.runner import TARGETS, build, run_case, snntorch_outputs

T = 5


def _gain(model, g=3.0, seed=0):
    """Weights drawn again from a seeded generator (independent of the test order):
    uniform with bound ``g / sqrt(fan_in)``, BatchNorm statistics random."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.Linear, nn.Conv1d, nn.Conv2d)):
                bound = g / m.weight[0].numel() ** 0.5
                m.weight.uniform_(-bound, bound, generator=gen)
                if m.bias is not None:
                    m.bias.uniform_(-0.1, 0.1, generator=gen)
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d)):
                m.running_mean.uniform_(-0.2, 0.2, generator=gen)
                m.running_var.uniform_(0.5, 2.0, generator=gen)
    return model.eval()


def _x(shape, seed=0):
    return np.random.default_rng(seed).random((2,) + tuple(shape)).astype(np.float32)


class _Loop(nn.Module):
    """Tutorial form; ``mode`` selects a variant that must be refused."""

    def __init__(self, mode="ok", time_major=False):
        super().__init__()
        self.mode, self.time_major = mode, time_major
        self.fc1, self.lif1 = nn.Linear(12, 10), snn.Leaky(beta=0.9)
        self.fc2, self.lif2 = nn.Linear(10, 4), snn.Leaky(beta=0.8)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
        if self.mode == "nonzero":
            mem1 = torch.ones(1)
        spk_rec, mem_rec = [], []
        for step in range(T):
            xin = x[step] if self.time_major else x
            spk1, m = self.lif1(self.fc1(xin), mem1)
            mem1 = mem2 if self.mode == "swap" else m
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            spk_rec.append(spk2)
            mem_rec.append(mem2)
        if self.mode == "last":
            return spk2
        return torch.stack(spk_rec, dim=0), torch.stack(mem_rec, dim=0)


def test_tutorial_loop_is_one_step_and_bit_exact():
    m = _gain(_Loop())
    x = _x((12,))
    g = trace(m, (12,))
    assert g.meta["time_loop"] == {"steps": T, "time_major": False}
    assert [type(g.node(n)).__name__ for n in g.output_names()] == ["Output", "MembraneOutput"]
    got = list(run_float(g, x, T).outputs.values())
    with torch.no_grad():
        ref = [r.numpy() for r in m(torch.as_tensor(x))]
    assert ref[0].sum() > 0
    assert all(np.array_equal(a, b) for a, b in zip(got, ref))


def test_loop_with_a_current_computed_once_before_it():
    class Hoisted(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1, self.lif1 = nn.Linear(12, 10), snn.Leaky(beta=0.9)
            self.w2 = nn.Parameter(torch.rand(4, 10, generator=torch.Generator().manual_seed(1)))
            self.lif2 = snn.Leaky(beta=0.8)

        def forward(self, x):
            cur1 = self.fc1(x)                 # the same current every step
            mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
            rec = []
            for _ in range(T):
                spk1, mem1 = self.lif1(cur1, mem1)
                spk2, mem2 = self.lif2(nn.functional.linear(spk1, self.w2), mem2)
                rec.append(spk2)
            return torch.stack(rec)
    m = _gain(Hoisted())
    x = _x((12,))
    g = trace(m, (12,))
    with torch.no_grad():
        ref = m(torch.as_tensor(x)).numpy()
    assert ref.sum() > 0
    assert np.array_equal(list(run_float(g, x, T).outputs.values())[0], ref)


def test_time_major_loop_reads_one_frame_per_step():
    m = _gain(_Loop(time_major=True))
    x = _x((12,))
    g = trace(m, (12,))
    assert g.meta["time_loop"]["time_major"]
    with torch.no_grad():
        ref = m(torch.as_tensor(np.stack([x] * T)))[0].numpy()
    assert np.array_equal(list(run_float(g, x, T).outputs.values())[0], ref)


@pytest.mark.parametrize("mode, words", [
    ("swap", "not passed its own state"),
    ("nonzero", "starts from a state other than zero"),
    ("last", r"returns a value of its last step only .*; return torch.stack"),
])
def test_loops_that_are_not_one_repeated_step_are_refused(mode, words):
    with pytest.raises(UnsupportedModel, match=words):
        trace(_gain(_Loop(mode)), (12,))


class _OneD(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1, self.b1 = nn.Conv1d(4, 6, 5, stride=2, padding=2), nn.BatchNorm1d(6)
        self.l1 = snn.Leaky(beta=0.9, init_hidden=True)
        self.c2 = nn.Conv1d(6, 6, 3, padding="same", dilation=2, groups=2)
        self.l2 = snn.Leaky(beta=0.9, init_hidden=True)
        self.mp, self.ap = nn.MaxPool1d(2), nn.AvgPool1d(2)
        self.fc, self.bn = nn.Linear(6 * 2, 5), nn.BatchNorm1d(5)
        self.l3 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        s = self.l2(self.c2(self.l1(self.b1(self.c1(x)))))
        return self.l3(self.bn(self.fc(self.ap(self.mp(s)).flatten(1))))


def test_conv1d_batchnorm1d_pools_bit_exact_and_compile():
    from nircompile.backends.loihi2_sim import build_network, simulate
    from nircompile.passes.pipelines import compile_graph
    m = _gain(_OneD())
    x = _x((4, 16))
    g = trace(m, (4, 16))
    assert g.node("input").shape == (4, 1, 16)
    ref = snntorch_outputs(m, x, T)[0]
    assert ref.sum() > 0
    assert np.array_equal(list(run_float(g, x, T).outputs.values())[0], ref)
    q = compile_graph(g, calib=None, x_default=x, timesteps=T).graph
    net = build_network(q)
    a, b = simulate(net, x, T), simulate(net, x, T, engine="reference")
    assert all(np.array_equal(a.spikes[n], b.spikes[n]) for n in net.pops)


def test_frames_view_only_reinterprets_unit_axes():
    x = np.arange(24, dtype=np.float32).reshape(2, 3, 4)
    assert frames_view(x, (3, 1, 4)).shape == (2, 3, 1, 4)
    assert frames_view(x[0], (3, 1, 4)).shape == (1, 3, 1, 4)
    assert frames_view(x, (4, 1, 3)).shape == (2, 3, 4)   # not a view: left for the check


def _two_runs(before: Graph, after: Graph, x, names):
    a = run_float(before, x, T, record_mem=names)
    b = run_float(after, x, T, record_mem=names)
    for n in names:   # float32 rounding of sums whose terms reach max|m| (a value near
        # zero after cancellation keeps the absolute error of its terms: CPU dependent)
        scale = max(1.0, float(np.abs(a.mems[n]).max()))
        np.testing.assert_allclose(a.mems[n], b.mems[n], rtol=1e-5, atol=2e-6 * scale)
    return a, b


def _chain(shape, *nodes):
    g = Graph()
    prev = g.add("input", Input(shape=shape))
    for k, node in enumerate(nodes):
        prev = g.add(f"n{k}", node, [prev])
    g.add("out", Output(), [prev])
    return g


def _lif(thr=1.0):
    return LIF(beta=np.asarray(0.9, np.float32), threshold=np.asarray(thr, np.float32))


def _w(*shape, seed=0):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def test_fold_scale_into_the_synapse_before_and_the_synapses_after():
    per_c = np.linspace(0.5, 2, 4, dtype=np.float32).reshape(4, 1, 1)
    g = _chain((2, 6, 6), Conv2d(weight=_w(4, 2, 3, 3), bias=_w(4), padding=1),
               Scale(value=np.asarray(0.7, np.float32)), Scale(value=per_c), _lif(),
               Scale(value=per_c), AvgPool2d(kernel_size=2, stride=2),
               Conv2d(weight=_w(3, 4, 3, 3, seed=1), padding=1), _lif(0.5),
               Scale(value=np.asarray(0.5, np.float32)), Conv2d(weight=_w(2, 3, 1, 1)), _lif())
    x = _x((2, 6, 6))
    after, changed = FoldScale()(g.copy())
    assert changed and not after.of_type(Scale)
    assert isinstance(after.node("n5"), AvgPool2d)   # the pool keeps its form
    a, _ = _two_runs(g, after, x, ["n3", "n7", "n10"])
    assert a.spikes["n3"].sum() > 0


def test_graded_spikes_of_an_image_into_a_flatten_linear():
    per_c = np.asarray([0.5, 2.0], np.float32).reshape(2, 1, 1)
    g = Graph()
    g.add("input", Input(shape=(2, 3, 3)))
    g.add("conv", Conv2d(weight=_w(2, 2, 3, 3), padding=1), ["input"])
    g.add("lif", _lif(0.3), ["conv"])
    g.add("graded", Scale(value=per_c), ["lif"])
    from nircompile.ir import Flatten
    g.add("flat", Flatten(), ["graded"])
    g.add("fc", Linear(weight=_w(4, 18, seed=2)), ["flat"])
    g.add("out_lif", _lif(), ["fc"])
    g.add("out", Output(), ["out_lif"])
    after, _ = FoldScale()(g.copy())
    a, _ = _two_runs(g, after, _x((2, 3, 3)), ["out_lif"])
    assert a.spikes["lif"].sum() > 0


def test_fold_scale_refuses_a_factor_that_varies_within_a_channel_and_graded_outputs():
    g = _chain((2, 4, 4), Conv2d(weight=_w(2, 2, 1, 1)), Scale(value=_w(2, 4, 4)), _lif())
    with pytest.raises(UserError, match="varies within a channel"):
        FoldScale()(g)
    g = _chain((3,), Linear(weight=_w(3, 3)), _lif(), Scale(value=np.asarray(2.0, np.float32)))
    with pytest.raises(UserError, match="binary spikes or membranes"):
        FoldScale()(g)


def test_lower_reset_none_keeps_the_membrane_and_refuses_read_spikes():
    g = Graph()
    g.add("input", Input(shape=(5,)))
    g.add("fc", Linear(weight=_w(4, 5) * 2), ["input"])
    lif = _lif(0.3)
    lif.reset = "none"
    g.add("ro", lif, ["fc"])
    g.add("mem", MembraneOutput(), ["ro"])
    after, _ = LowerResetNone()(g.copy())
    assert isinstance(after.node("ro"), LeakyReadout)
    x = _x((5,))
    a, b = run_float(g, x, T), run_float(after, x, T)
    assert a.spikes["ro"].sum() > 0   # it fires (no reset) in the source
    np.testing.assert_array_equal(a.outputs["mem"], b.outputs["mem"])
    g.add("spk", Output(), ["ro"])
    with pytest.raises(UserError, match="always resets"):
        LowerResetNone()(g)


@pytest.mark.parametrize("k, pad, groups, scale, stride", [
    (3, 1, 1, (2, 2), 1), (1, 0, 1, (2, 2), 1), (5, 2, 2, (2, 2), 1), (3, 0, 1, (3, 3), 1),
    ((1, 3), (0, 1), 1, (1, 2), 1), (4, 1, 1, (2, 2), 1), (2, 0, 1, (2, 2), 2),
    (4, 1, 2, (2, 2), 2), (3, 0, 1, (3, 3), 3)])
def test_compose_upsample_into_the_conv(k, pad, groups, scale, stride):
    kh, kw = (k, k) if isinstance(k, int) else k
    h = 1 if scale[0] == 1 else 4
    g = _chain((4, h, 5), _lif(0.2), Upsample(scale=scale),
               Conv2d(weight=_w(6, 4 // groups, kh, kw), bias=_w(6), padding=pad,
                      stride=stride, groups=groups), _lif())
    x = _x((4, h, 5))
    after, changed = ComposeUpsample()(g.copy())
    assert changed and not after.of_type(Upsample)
    a, _ = _two_runs(g, after, x, ["n3"])
    assert a.spikes["n0"].sum() > 0


@pytest.mark.parametrize("conv", [
    Conv2d(weight=_w(2, 2, 3, 3), padding=1, dilation=2),
    Conv2d(weight=_w(2, 2, 3, 3), padding=1, stride=2),   # one more row than the composite
    Conv2d(weight=_w(2, 2, 3, 3), padding=1, stride=3)])
def test_compose_upsample_leaves_what_has_no_structured_form_to_the_dense_group(conv):
    from nircompile.passes.compose_dense import ComposeDense
    g = _chain((2, 4, 4), _lif(0.2), Upsample(scale=(2, 2)), conv, _lif())
    left, changed = ComposeUpsample()(g.copy())
    assert not changed and left.of_type(Upsample)
    dense, changed = ComposeDense()(left)
    assert changed and not dense.of_type(Upsample) and dense.of_type(Linear)
    x = _x((2, 4, 4))
    a = run_float(g, x, T, record_mem=["n3"])
    b = run_float(dense, x, T, record_mem=["n3"])
    assert a.spikes["n0"].sum() > 0
    np.testing.assert_allclose(a.mems["n3"].reshape(b.mems["n3"].shape), b.mems["n3"],
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("inner, outer", [
    (Conv2d(weight=_w(4, 1, 3, 3), bias=_w(4), padding=1, groups=4),     # depthwise ...
     Conv2d(weight=_w(6, 4, 1, 1, seed=1), bias=_w(6))),                  # ... pointwise
    (Conv2d(weight=_w(4, 4, 1, 1)), Conv2d(weight=_w(6, 2, 3, 3, seed=1), padding=1,
                                           stride=2, groups=2)),
    (Conv2d(weight=_w(4, 4, 3, 3), bias=_w(4), padding=1),
     Conv2d(weight=_w(6, 4, 3, 3, seed=1), stride=2))])
def test_compose_convs_with_no_neuron_between(inner, outer):
    g = _chain((4, 7, 7), _lif(0.2), inner, outer, _lif())
    after, changed = ComposeConvs()(g.copy())
    assert changed and len(after.of_type(Conv2d)) == 1
    a, _ = _two_runs(g, after, _x((4, 7, 7)), ["n3"])
    assert a.spikes["n0"].sum() > 0


def test_compose_convs_over_a_sum_and_refusal_of_a_padded_pair():
    g = Graph()
    g.add("input", Input(shape=(3, 6, 6)))
    g.add("la", _lif(0.2), ["input"])
    g.add("ca", Conv2d(weight=_w(4, 3, 1, 1)), ["la"])
    g.add("cb", Conv2d(weight=_w(4, 3, 3, 3, seed=3), bias=_w(4), padding=1), ["input"])
    from nircompile.ir import Add
    g.add("sum", Add(), ["ca", "cb"])
    g.add("c", Conv2d(weight=_w(5, 4, 3, 3, seed=4), bias=_w(5)), ["sum"])
    g.add("lif", _lif(), ["c"])
    g.add("out", Output(), ["lif"])
    after, _ = ComposeConvs()(g.copy())
    _two_runs(g, after, _x((3, 6, 6)), ["lif"])
    bad = _chain((3, 6, 6), _lif(0.2), Conv2d(weight=_w(4, 3, 3, 3), padding=1),
                 Conv2d(weight=_w(4, 4, 3, 3), padding=1), _lif())
    left, changed = ComposeConvs()(bad.copy())  # no single conv: left to compose-dense
    assert not changed and len(left.of_type(Conv2d)) == 2


def test_lapicque_graded_spikes_and_immediate_zero_bit_exact():
    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1 = nn.Linear(12, 10)
            self.lif1 = snn.Lapicque(R=5.1, C=5e-3, time_step=1e-3, init_hidden=True)
            self.fc2 = nn.Linear(10, 8)
            self.lif2 = snn.Leaky(beta=0.9, init_hidden=True, graded_spikes_factor=0.25)
            self.fc3 = nn.Linear(8, 6)
            self.lif3 = snn.Synaptic(alpha=0.8, beta=0.9, init_hidden=True,
                                     reset_mechanism="zero", reset_delay=False)
            self.fc4 = nn.Linear(6, 4)
            self.lif4 = snn.Leaky(beta=0.9, init_hidden=True, reset_mechanism="zero",
                                  reset_delay=False)

        def forward(self, x):
            s = self.lif3(self.fc3(self.lif2(self.fc2(self.lif1(self.fc1(x * 2.0))))))
            return self.lif4(self.fc4(s))
    m = _gain(Net(), 6.0)
    x = _x((12,))
    g = trace(m, (12,))
    ref = snntorch_outputs(m, x, T)[0]
    assert np.array_equal(list(run_float(g, x, T).outputs.values())[0], ref)


def test_non_linear_operations_are_named_first():
    case, words = REFUSALS[0]
    model, _ = build(case)
    with pytest.raises(UnsupportedModel) as e:
        trace(model, case.input_shape)
    first = str(e.value).split(": ", 1)[1]
    assert first.startswith("not linear: matmul") and words in first.split(";")[0]

    class Act(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc, self.ln, self.lif = nn.Linear(4, 4), nn.LayerNorm(4), snn.Leaky(
                beta=0.9, init_hidden=True)

        def forward(self, x):
            return self.lif(torch.sigmoid(self.ln(self.fc(x)).view(-1, 2, 2).flatten(1)))
    with pytest.raises(UnsupportedModel, match=r"not linear: .*LayerNorm.*not linear: .*sigmoid"):
        trace(Act(), (4,))


NEW = ["snntorch-tutorial5-loop", "snntorch-synaptic-loop", "snn-delays-mlp-bn1d-readout",
       "ems-yolo-upsample-concat-neck", "snntorch-graded-spikes-csnn"]


@pytest.mark.parametrize("name", NEW)
def test_new_zoo_cases_through_the_integer_targets(name):
    case = next(c for c in CASES if c.name == name)
    res = run_case(case, targets=tuple(t for t in TARGETS if t != "nir"))
    for t, (ok, text) in res.items():
        assert ok, (t, text)
    reset_neurons(case.cls())
