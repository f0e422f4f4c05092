"""``scale-input`` (nircompile/passes/input_scale.py): non-negative frames beyond 1 (event
counts, raw pixel values) keep their range on the graded input instead of saturating. The
folded float graph equals the traced one bit for bit (powers of two), the engines and the
bundle carry the scale, and the simulator follows the float model where it saturated
before."""

import numpy as np
import pytest
import snntorch as snn
import torch
from torch import nn

import nircompile
from nircompile.backends.loihi2_sim import build_network, load_bundle, simulate, write_bundle
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.intsem import encode_input
from nircompile.passes.input_scale import scale_for
from nircompile.passes.pipelines import compile_graph

T = 8


@pytest.mark.parametrize("lo,hi,want", [(0, 1, 1.0), (0, 0.5, 1.0), (0, 7, 8.0), (0, 8, 8.0),
                                        (0, 8.5, 16.0), (-0.1, 7, 8.0), (-3, 1, 4.0),
                                        (0, 300, 512.0)])
def test_scale_is_the_power_of_two_at_or_above_the_largest_magnitude(lo, hi, want):
    assert scale_for(np.array([lo, hi], np.float32)) == want


class Counts(nn.Module):
    """conv -> Leaky -> flatten -> Linear -> Leaky, for frames of event counts."""

    def __init__(self, flat=False):
        super().__init__()
        self.flat = flat
        self.c = nn.Linear(2 * 8 * 8, 64) if flat else nn.Conv2d(2, 8, 3, padding=1)
        self.l = snn.Leaky(beta=0.9, init_hidden=True)
        self.fc = nn.Linear(8 * 8 * 8 if not flat else 64, 5)
        self.l2 = snn.Leaky(beta=0.9, init_hidden=True)

    def forward(self, x):
        h = self.c(x.flatten(1)) if self.flat else self.c(x)
        return self.l2(self.fc(self.l(h).flatten(1)))


class Pooled(Counts):
    def forward(self, x):
        return self.l2(self.fc(self.l(self.c(nn.functional.avg_pool2d(x, 1))).flatten(1)))


def _model(cls=Counts, **kw):
    torch.manual_seed(0)
    m = cls(**kw)
    with torch.no_grad():
        m.c.weight.mul_(0.2)
    return m.eval()


def _counts(seed=0):
    return np.random.default_rng(seed).poisson(2.0, (2, 2, 8, 8)).astype(np.float32)


def _agreement(comp, x):
    net = build_network(comp.graph)
    sim = simulate(net, x, T).spikes
    want = run_float(comp.folded_graph, x, T).spikes
    return float(np.mean([(sim[n] == want[n].reshape(sim[n].shape)).mean() for n in sim])), \
        sim, net


@pytest.mark.parametrize("flat", [False, True])
def test_count_frames_are_scaled_exactly_and_simulated(flat):
    x = _counts()
    g = trace(_model(flat=flat), (2, 8, 8))
    comp = compile_graph(g, calib=x, x_default=x, timesteps=T)
    (inp,) = comp.graph.input_names()
    assert comp.graph.node(inp).scale == 8.0
    assert comp.report["lowering"]["scale-input"]["readers"] == ["c"]
    a, b = run_float(g, x, T), run_float(comp.folded_graph, x, T)     # the same float function
    for n in a.spikes:
        assert np.array_equal(a.spikes[n], b.spikes[n]), n
    agree, sim, net = _agreement(comp, x)
    ref = simulate(net, x, T, engine="reference").spikes
    assert all(np.array_equal(sim[n], ref[n]) for n in sim)        # both engines, bit for bit
    # before: the same frames clipped to [0, 1] by the encoding
    before = compile_graph(g, calib=np.clip(x, 0, 1), x_default=np.clip(x, 0, 1), timesteps=T)
    assert before.graph.node(inp).scale == 1.0
    net1 = build_network(before.graph)
    s1 = simulate(net1, x, T).spikes
    agree_before = float(np.mean([(s1[n] == a.spikes[n].reshape(s1[n].shape)).mean()
                                  for n in s1]))
    assert agree >= 0.97 and agree > agree_before, (agree, agree_before)


def test_bundle_keeps_the_scale(tmp_path):
    x = _counts()
    comp = compile_graph(trace(_model(), (2, 8, 8)), calib=x, x_default=x, timesteps=T)
    write_bundle(comp.graph, tmp_path)
    back = load_bundle(tmp_path)
    (inp,) = back.input_names()
    assert back.node(inp).scale == 8.0
    a = simulate(build_network(comp.graph), x, T).spikes
    b = simulate(build_network(back), x, T).spikes
    assert all(np.array_equal(a[n], b[n]) for n in a)
    assert np.array_equal(encode_input(x, 8, scale=8.0), np.clip(np.rint(x / 8 * 255), 0, 255))


def test_a_reader_that_cannot_carry_the_factor_leaves_the_scale_and_the_warning():
    x = _counts()
    res = nircompile.compile(_model(Pooled), "loihi2-sim", x=x[:1], input_shape=[2, 8, 8],
                             timesteps=4)
    low = res.report["passes"]["lowering"]["scale-input"]
    assert low["scale"] == 1.0 and "not only by convolutions or Linear" in low["not_applied"]
    assert [w for w in res.report["warnings"] if "graded input encodes [0, 1]" in w]


def test_cli_run_on_count_frames_has_no_saturation_warning():
    x = _counts()
    res = nircompile.compile(_model(), "loihi2-sim", x=x[:1], input_shape=[2, 8, 8],
                             timesteps=4)
    assert not [w for w in res.report["warnings"] if "saturate" in w]
    assert res.report["parity"]["agreement"] >= 0.99
