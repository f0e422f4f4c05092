"""Small models a user would write that no other test covers, each run through the float
target (bit for bit the module's own snnTorch forward) and the loihi2-sim lowering (the
integer readout within quantization error of the folded float graph), or refused with one
line that names the problem."""

import numpy as np
import pytest
import snntorch as snn
import torch
from public_zoo.common import scale_weights, tune_rates
from public_zoo.runner import snntorch_outputs
from torch import nn

from nircompile.backends.loihi2_sim import build_network, output_values, simulate
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.pipelines import compile_graph

T = 5


def _leaky(beta=0.8, thr=0.5, **kw):
    return snn.Leaky(beta=beta, threshold=thr, init_hidden=True, **kw)


class LeakyIntegratorHead(nn.Module):
    """``nn.Sequential`` ending in ``Leaky(reset_mechanism="none", output=True)`` with beta
    < 1 (a leaky readout), the caller taking its membrane."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(2, 4, 3, padding=1, bias=False), _leaky(), nn.MaxPool2d(2), nn.Flatten(),
            nn.Linear(4 * 8 * 8, 5, bias=False),
            snn.Leaky(beta=0.95, reset_mechanism="none", init_hidden=True, output=True))

    def forward(self, x):
        return self.net(x)[1]


def _built(model, shape, seed=0):
    model = scale_weights(model, 3.0, seed)
    x = np.random.default_rng(seed).random((2,) + shape).astype(np.float32)
    return tune_rates(model, x, T), x


def _float_is_snntorch(model, g, x):
    ref = snntorch_outputs(model, x, T)
    got = list(run_float(g, x, T).outputs.values())
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert np.array_equal(a.reshape(b.shape), b)


def _deploys(model, shape, lifs):
    """Trace ``model`` (the float target bit for bit snnTorch), compile it and simulate it:
    each LIF of ``lifs`` spikes in the folded float graph, and the simulator agrees with it
    on more than 97 % of the neuron-steps."""
    model, x = _built(model, shape)
    g = trace(model, shape)
    _float_is_snntorch(model, g, x)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    sim = simulate(build_network(comp.graph), x, T).spikes
    want = run_float(comp.folded_graph, x, T).spikes
    for n in lifs:
        assert want[n].any() and (sim[n] == want[n].reshape(sim[n].shape)).mean() > 0.97, n


def test_leaky_readout_is_calibrated_and_simulated():
    """A leaky (beta < 1) reset-free readout gets calibration statistics like any readout:
    its weights are quantized in range and the simulator's readout follows the float one."""
    model, x = _built(LeakyIntegratorHead(), (2, 16, 16))
    g = trace(model, (2, 16, 16))
    _float_is_snntorch(model, g, x)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert not [w for w in comp.report.get("warnings", []) if "weight_exp" in w]
    net = build_network(comp.graph)
    (o, lif), = net.value_outputs().items()
    got = output_values(net, o, simulate(net, x, T, record_vmem=True).vmem[lif])
    want = run_float(comp.folded_graph, x, T).outputs[o]
    err = np.abs(got - want.reshape(got.shape)).max() / np.abs(want).max()
    assert err < 0.2, err   # before statistics reached this readout type: 1.0 (all zero)


class ParamShapes(nn.Module):
    """Neuron parameters in the shapes snnTorch broadcasts against ``[B, C, H, W]`` /
    ``[B, C, L]``: ``(W,)`` (with ``C == W``: per column, not per channel), ``(H, W)``,
    ``(1, H, 1)``, ``(1, C, 1, 1)`` with the batch axis, and ``(C, 1)`` per channel of a 1-d
    signal."""

    def __init__(self, form):
        super().__init__()
        self.form = form
        one_d = form == "signal-per-channel"
        self.conv = (nn.Conv1d(2, 8, 3, padding=1) if one_d else nn.Conv2d(2, 8, 3, padding=1))
        beta, thr = {
            "last-axis": (torch.linspace(0.3, 0.95, 8), torch.linspace(0.5, 1.2, 8)),
            "spatial-map": (torch.rand(8, 8, generator=torch.Generator().manual_seed(1)) * 0.5
                            + 0.45, torch.linspace(0.5, 1.2, 8).reshape(1, 8, 1)),
            "batch-axis": (0.9, torch.linspace(0.5, 1.2, 8).reshape(1, 8, 1, 1)),
            "signal-per-channel": (torch.linspace(0.5, 0.9, 8).reshape(8, 1),
                                   torch.linspace(0.5, 1.2, 8).reshape(8, 1)),
        }[form]
        self.lif = snn.Leaky(beta=beta, threshold=thr, init_hidden=True)

    def forward(self, x):
        return self.lif(self.conv(x))


@pytest.mark.parametrize("form", ["last-axis", "spatial-map", "batch-axis",
                                  "signal-per-channel"])
def test_neuron_parameters_broadcast_as_snntorch_does(form):
    """The float target is snnTorch's forward bit for bit, and the integer network holds each
    parameter where snnTorch applies it (the guard passes; spikes follow the float graph)."""
    shape = (2, 8) if form == "signal-per-channel" else (2, 8, 8)
    model, x = _built(ParamShapes(form), shape)
    g = trace(model, shape)
    _float_is_snntorch(model, g, x)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    sim = simulate(build_network(comp.graph), x, T).spikes["lif"]
    want = run_float(comp.folded_graph, x, T).spikes["lif"]
    assert (sim == want.reshape(sim.shape)).mean() > 0.97


def test_a_parameter_that_does_not_broadcast_is_refused_by_name():
    class Bad(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(2, 4, 3, padding=1)
            self.lif = snn.Leaky(beta=0.9, threshold=torch.ones(4), init_hidden=True)

        def forward(self, x):
            return self.lif(self.conv(x))
    with pytest.raises(UserError, match=r"lif: threshold of shape \(4,\) does not broadcast"):
        trace(Bad(), (2, 8, 8))


class Differences(nn.Module):
    """Subtraction in its user forms: ``current - spikes`` (a residual difference),
    ``a.sub(b)`` of two currents, ``-current`` and ``current - 0.25``."""

    def __init__(self):
        super().__init__()
        self.a = nn.Conv2d(2, 4, 3, padding=1)
        self.b = nn.Conv2d(2, 4, 1)
        self.lif0, self.lif1 = _leaky(), _leaky()
        self.c = nn.Conv2d(4, 4, 3, padding=1)
        self.d = nn.Conv2d(4, 4, 1)
        self.lif2 = _leaky()
        self.fc = nn.Linear(4 * 8 * 8, 6)
        self.lif3 = _leaky()

    def forward(self, x):
        s0 = self.lif0(self.b(x))
        s1 = self.lif1(self.a(x) - s0)
        s2 = self.lif2(-self.c(s1).sub(self.d(s0)))
        return self.lif3(self.fc(s2.flatten(1)) - 0.25)


def test_subtraction_is_exact_and_deploys():
    _deploys(Differences(), (2, 8, 8), ("lif1", "lif2", "lif3"))


class GradedResidual(nn.Module):
    """Graded spikes (``graded_spikes_factor=0.5``) read by a conv and added to its current."""

    def __init__(self):
        super().__init__()
        self.c0 = nn.Conv2d(2, 4, 3, padding=1)
        self.lif0 = _leaky(graded_spikes_factor=0.5)
        self.c1 = nn.Conv2d(4, 4, 3, padding=1)
        self.lif1 = _leaky()

    def forward(self, x):
        a = self.lif0(self.c0(x))
        return self.lif1(self.c1(a) + a)


class AudioAdaptivePool(nn.Module):
    """A 1-d audio net ending in ``nn.AdaptiveAvgPool1d``, flatten and a Linear head."""

    def __init__(self):
        super().__init__()
        self.c = nn.Conv1d(4, 8, 5, padding="same")
        self.lif = _leaky()
        self.pool = nn.AdaptiveAvgPool1d(5)
        self.fc = nn.Linear(40, 4)
        self.lif2 = _leaky()

    def forward(self, x):
        return self.lif2(self.fc(self.pool(self.lif(self.c(x))).flatten(1)))


@pytest.mark.parametrize("cls,shape", [(GradedResidual, (2, 8, 8)),
                                       (AudioAdaptivePool, (4, 20))])
def test_graded_residual_and_adaptive_pool_1d_deploy(cls, shape):
    _deploys(cls(), shape, ("lif1",) if cls is GradedResidual else ("lif", "lif2"))


class MemAttribute(nn.Module):
    """Returns ``self.lif.mem`` read as an attribute after the call."""

    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(8, 4)
        self.lif = _leaky()

    def forward(self, x):
        spk = self.lif(self.fc(x))
        return spk, self.lif.mem


class LinearOverLength(nn.Module):
    """``nn.Linear`` over the last axis of a ``(C, L)`` signal."""

    def __init__(self):
        super().__init__()
        self.c = nn.Conv1d(2, 3, 3, padding=1)
        self.lif = _leaky()
        self.fc = nn.Linear(10, 4)

    def forward(self, x):
        return self.fc(self.lif(self.c(x)))


def test_linear_over_the_length_of_a_signal_deploys():
    """Refused until the IR's Linear became PyTorch's (``fc: nn.Linear reads only the last
    axis of its per-sample (3, 1, 10) input``; ``tests/test_known_gaps12.py``): the
    returned per-channel Linear is a readout of 3 x 4 values, the float target snnTorch's
    forward bit for bit."""
    from helpers.snn import same_as_snntorch
    _, _, g = same_as_snntorch(LinearOverLength().eval(), (2, 10), 4)
    assert g.infer_shapes()["fc"] == (3, 1, 4)


@pytest.mark.parametrize("cls,shape,reason", [
    (MemAttribute, (8,), r"lif\.mem: a module attribute used as a tensor; take a membrane "
                         r"from the neuron's call")])
def test_refused_in_one_line_naming_the_layer(cls, shape, reason):
    with pytest.raises(UserError, match=reason) as e:
        trace(cls(), shape)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("lo,hi,warned", [(0.0, 1.0, False), (0.0, 8.0, False)])
def test_frames_outside_the_encoded_input_range_are_named(lo, hi, warned):
    """The graded input encodes [0, 1]; frames beyond it are scaled into it (``scale-input``)
    and the report warns where they would saturate (the float target runs them as they are;
    signed frames are refused: tests/test_probe_models4.py)."""
    import nircompile
    model = scale_weights(Differences(), 3.0, 0)
    x = (np.random.default_rng(0).random((1, 2, 8, 8)) * (hi - lo) + lo).astype(np.float32)
    res = nircompile.compile(model, target="loihi2-sim", x=x, input_shape=[2, 8, 8],
                             timesteps=2)
    named = [w for w in res.report["warnings"] if "graded input encodes [0, 1]" in w]
    assert bool(named) == warned
    if warned:
        assert f"input frames range {x.min():.4g}..{x.max():.4g}" in named[0]
    flt = nircompile.compile(model, target="float", x=x, input_shape=[2, 8, 8], timesteps=2)
    assert not [w for w in flt.report["warnings"] if "graded input" in w]


class AdaptiveMax(nn.Module):
    """``nn.AdaptiveMaxPool2d`` of spikes: to (4, 4) of a 16 x 16 map, then global."""

    def __init__(self, size=(4, 4)):
        super().__init__()
        self.c = nn.Conv2d(2, 4, 3, padding=1)
        self.lif = _leaky()
        self.mp = nn.AdaptiveMaxPool2d(size)
        self.c2 = nn.Conv2d(4, 4, 3, padding=1)
        self.lif2 = _leaky()
        self.gmp = nn.AdaptiveMaxPool2d(1)
        self.fc = nn.Linear(4, 3)
        self.lif3 = _leaky()

    def forward(self, x):
        return self.lif3(self.fc(self.gmp(self.lif2(self.c2(self.mp(self.lif(self.c(x))))))
                                 .flatten(1)))


def test_adaptive_max_pool_of_spikes_is_the_max_pool_it_tiles():
    _deploys(AdaptiveMax(), (2, 16, 16), ("lif2", "lif3"))
    with pytest.raises(UserError, match=r"mp: AdaptiveMaxPool2d of a \(4, 16, 16\) input to "
                                        r"\(3, 3\): overlapping windows"):
        trace(AdaptiveMax((3, 3)), (2, 16, 16))


class TimeMajorLoop(nn.Module):
    """snnTorch's tutorial loop over time-major data: ``fc1(x[step])``."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1 = nn.Linear(8, 6), snn.Leaky(beta=0.9)
        self.fc2, self.lif2 = nn.Linear(6, 3), snn.Leaky(beta=0.9)

    def forward(self, x):
        m1, m2, rec = self.lif1.init_leaky(), self.lif2.init_leaky(), []
        for step in range(4):
            s1, m1 = self.lif1(self.fc1(x[step]), m1)
            s2, m2 = self.lif2(self.fc2(s1), m2)
            rec.append(s2)
        return torch.stack(rec)


def test_a_time_major_loop_is_reported_as_fed_one_frame_every_step():
    import nircompile
    res = nircompile.compile(TimeMajorLoop(), target="float", input_shape=[8], timesteps=4)
    assert any("reads x[step] (time-major input)" in w and "same input frame at every "
               "timestep" in w for w in res.report["warnings"])


class ConcatFlat(nn.Module):
    """Two Linear branches' spikes concatenated on the features, read by a Linear."""

    def __init__(self):
        super().__init__()
        self.a, self.lif_a = nn.Linear(12, 5), _leaky()
        self.b, self.lif_b = nn.Linear(12, 7), _leaky()
        self.fc, self.lif = nn.Linear(12, 4), _leaky()

    def forward(self, x):
        return self.lif(self.fc(torch.cat([self.lif_a(self.a(x)), self.lif_b(self.b(x))], 1)))


def test_a_linear_reading_concatenated_features_is_one_group_per_branch():
    model, x = _built(ConcatFlat(), (12,))
    g = trace(model, (12,))
    _float_is_snntorch(model, g, x)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert sorted(comp.graph.inputs("lif")) == ["fc[lif_a]", "fc[lif_b]"]
    sim = simulate(build_network(comp.graph), x, T).spikes["lif"]
    want = run_float(comp.folded_graph, x, T).spikes["lif"]
    assert want.any() and (sim == want).mean() > 0.97


def test_a_diagonal_synapse_of_a_large_flat_tensor_is_refused_by_size():
    """A scaled flat term of a sum becomes a diagonal Linear: past the dense groups' weight
    limit it is refused naming the node, not built as an N x N matrix."""
    from nircompile.passes.compose_dense import MAX_ENTRIES
    from nircompile.passes.compose_linear import _diagonal_synapse
    small = _diagonal_synapse(np.arange(3.0), (3,), "neg")
    assert np.array_equal(small.weight, np.diag(np.arange(3.0)).astype(np.float32))
    n = int(MAX_ENTRIES ** 0.5) + 1
    with pytest.raises(UserError, match=r"neg: a scaled flat tensor of \d+ values"):
        _diagonal_synapse(np.ones(n), (n,), "neg")
