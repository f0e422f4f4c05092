"""Small models in the forms snnTorch users write, none covered by another test: a
BatchNorm on spikes read by Linear / unpadded Conv layers (folded forward into them),
``torch.cat`` along a spatial axis or a flat tensor's features (an index map), and what
the integer targets do with a signed input frame. Each accepted model: the float target is
the module's own snnTorch forward bit for bit, and the loihi2-sim lowering (fast engine ==
reference engine) follows the folded float graph, which follows the traced graph."""

import numpy as np
import pytest
import snntorch as snn
import torch
from public_zoo.common import scale_weights, tune_rates
from helpers.snn import assert_sim_follows
from public_zoo.runner import snntorch_outputs
from torch import nn

from nircompile.backends.loihi2_sim import build_network, simulate
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.pipelines import compile_graph

T = 5


def _leaky(beta=0.85, thr=0.6, **kw):
    return snn.Leaky(beta=beta, threshold=thr, init_hidden=True, **kw)


def _trained_norms(model, seed=1):
    """Running statistics and affine parameters away from the identity (a trained norm)."""
    g = torch.Generator().manual_seed(seed)
    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(0.0, 0.5, generator=g)
            m.running_var.uniform_(0.1, 1.0, generator=g)
            m.weight.data.uniform_(0.5, 2.0, generator=g)
            m.bias.data.uniform_(-0.5, 0.5, generator=g)
    return model


def _deploys(model, shape, min_agreement=0.97, x=None):
    """Float target == snnTorch bit for bit; folded float graph == traced graph on at least
    ``min_agreement`` of every population's spikes; simulator engines equal and following
    the folded graph on more than ``min_agreement`` of all neuron-steps."""
    model = scale_weights(model, 3.0, 0)
    if x is None:
        x = np.random.default_rng(0).random((2,) + shape).astype(np.float32)
    model = tune_rates(model, x, T)
    model = _trained_norms(model)
    ref = snntorch_outputs(model, x, T)
    g = trace(model, shape)
    traced = run_float(g, x, T)
    got = list(traced.outputs.values())
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert np.array_equal(a.reshape(b.shape), b)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    want = run_float(comp.folded_graph, x, T).spikes
    for n, s in traced.spikes.items():
        if n in want:
            assert (want[n].reshape(s.shape) == s).mean() >= min_agreement, n
    assert_sim_follows(comp.graph, x, T, want, min_agreement)
    return g, comp


# --- BatchNorm on spikes -------------------------------------------------------------------

class SpikeNormMLP(nn.Module):
    """An MLP with ``nn.BatchNorm1d`` after each hidden Leaky (``fc -> lif -> bn -> fc``), the
    layer order of many snnTorch MLPs (e.g. LU-research/PPO-for-Beginners snn/network_snn.py
    for the fc/Leaky stack; the norm placed after the neuron)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.lif1, self.bn1 = nn.Linear(16, 24), _leaky(), nn.BatchNorm1d(24)
        self.fc2, self.lif2 = nn.Linear(24, 10), _leaky()

    def forward(self, x):
        return self.lif2(self.fc2(self.bn1(self.lif1(self.fc1(x)))))


class SpikeNormConv(nn.Module):
    """``conv -> lif -> BatchNorm2d -> conv (padding 0)``, then ``BatchNorm2d -> flatten ->
    Linear`` (the norm folded into a Linear through the flatten)."""

    def __init__(self, groups=1):
        super().__init__()
        self.c1, self.l1, self.bn1 = nn.Conv2d(2, 4, 3, padding=1), _leaky(), nn.BatchNorm2d(4)
        self.c2, self.l2 = nn.Conv2d(4, 6, 3, groups=groups), _leaky()
        self.bn2, self.fc, self.l3 = nn.BatchNorm2d(6), nn.Linear(6 * 36, 5), _leaky()

    def forward(self, x):
        h = self.l2(self.c2(self.bn1(self.l1(self.c1(x)))))
        return self.l3(self.fc(self.bn2(h).flatten(1)))


class SpikeNormPaddedConv(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1, self.l1, self.bn = nn.Conv2d(2, 4, 3, padding=1), _leaky(), nn.BatchNorm2d(4)
        self.c2, self.l2 = nn.Conv2d(4, 6, 3, padding=1), _leaky()

    def forward(self, x):
        return self.l2(self.c2(self.bn(self.l1(self.c1(x)))))


@pytest.mark.parametrize("make, shape", [(SpikeNormMLP, (16,)), (SpikeNormConv, (2, 8, 8)),
                                         (lambda: SpikeNormConv(groups=2), (2, 8, 8))])
def test_a_norm_of_spikes_folds_into_the_layers_reading_it(make, shape):
    g, comp = _deploys(make(), shape)
    assert g.of_type(type(g.node("bn1")))                  # traced as a norm
    assert "bn1" not in comp.folded_graph                   # folded forward


def test_a_norm_of_spikes_before_a_zero_padded_conv_folds_into_per_neuron_biases():
    """Refused before (the padded border reads zeros where the norm gives its shift, which
    no per-channel bias reproduces); the shift's contribution ``c2(pad(B))`` is one value
    per output position, the per-neuron bias of ``l2`` (``tests/test_probe_models14.py``,
    found by ``tests/test_torch_fuzz.py``)."""
    g, comp = _deploys(SpikeNormPaddedConv(), (2, 8, 8))
    assert "bn" not in comp.folded_graph and np.shape(comp.folded_graph.node("l2").bias) == (
        6, 8, 8)


# --- torch.cat along a spatial axis --------------------------------------------------------

class WidthCat(nn.Module):
    """Two branches concatenated side by side (``dim=3``, as in stereo / multi-view SNNs),
    read by a padded conv whose windows straddle the seam."""

    def __init__(self, dim=3):
        super().__init__()
        self.dim = dim
        self.a, self.la = nn.Conv2d(2, 3, 3, padding=1), _leaky()
        self.b, self.lb = nn.Conv2d(2, 3, 3, padding=1), _leaky()
        self.c, self.lc = nn.Conv2d(3, 4, 3, padding=1), _leaky()

    def forward(self, x):
        return self.lc(self.c(torch.cat([self.la(self.a(x)), self.lb(self.b(x))], self.dim)))


class HeightCatSlice(nn.Module):
    """A branch concatenated below a slice of itself (``dim=-2``), then a strided conv."""

    def __init__(self):
        super().__init__()
        self.a, self.la = nn.Conv2d(2, 3, 3, padding=1), _leaky()
        self.c, self.lc = nn.Conv2d(3, 4, 3, stride=2), _leaky()

    def forward(self, x):
        h = self.la(self.a(x))
        return self.lc(self.c(torch.cat((h, h[:, :, :4]), -2)))


class FeatureCat(nn.Module):
    """Flat features of two Linear branches concatenated with ``dim=-1``."""

    def __init__(self):
        super().__init__()
        self.f1, self.l1 = nn.Linear(16, 8), _leaky()
        self.f2, self.l2 = nn.Linear(16, 6), _leaky()
        self.fc, self.l3 = nn.Linear(14, 4), _leaky()

    def forward(self, x):
        return self.l3(self.fc(torch.cat([self.l1(self.f1(x)), self.l2(self.f2(x))], -1)))


class LengthCat(nn.Module):
    """Two Conv1d branches of a signal concatenated along its length (``dim=-1``)."""

    def __init__(self, dim=-1):
        super().__init__()
        self.dim = dim
        self.a, self.la = nn.Conv1d(3, 4, 3, padding=1), _leaky()
        self.b, self.lb = nn.Conv1d(3, 4, 5, padding=2), _leaky()
        self.c, self.lc = nn.Conv1d(4, 4, 3), _leaky()

    def forward(self, x):
        return self.lc(self.c(torch.cat([self.la(self.a(x)), self.lb(self.b(x))], self.dim)))


@pytest.mark.parametrize("make, shape", [(WidthCat, (2, 8, 8)), (HeightCatSlice, (2, 8, 8)),
                                         (FeatureCat, (16,)), (LengthCat, (3, 12))])
def test_a_concatenation_along_a_spatial_axis_is_an_index_map_and_deploys(make, shape):
    _deploys(make(), shape)


def test_an_ambiguous_concatenation_axis_of_a_signal_is_refused_in_one_line():
    with pytest.raises(UserError, match=r"torch.cat along dim=2 of \(4, 1, 12\) tensors, which "
                       r"may be signals .*write dim=1 for the channels or dim=-1"):
        trace(LengthCat(dim=2), (3, 12))


# --- signed input frames -------------------------------------------------------------------

class StandardisedFeatures(nn.Module):
    """Standardised (zero-mean) MFCC frames of 40 coefficients into an MLP, the keyword-
    spotting layout of ZhangShimin1/NEAT recipes/KeywordSpotting (40-300-300-14, shrunk)."""

    def __init__(self):
        super().__init__()
        self.fc1, self.l1 = nn.Linear(40, 30), _leaky()
        self.fc2, self.l2 = nn.Linear(30, 14), _leaky()

    def forward(self, x):
        return self.l2(self.fc2(self.l1(self.fc1(x))))


@pytest.mark.parametrize("which", ["x", "calib"])
def test_signed_frames_deploy_as_signed_graded_spikes(which, tmp_path):
    """Frames with negative values (in the input frame or the calibration frames) make the
    compiled Input signed: graded spikes in ``[-255, 255]``. The simulator follows the float
    model; ONNX equals the simulator bit for bit; the loihi2 mapping takes it."""
    import nircompile
    from helpers.onnx_run import run_onnx

    from nircompile.backends.loihi2_sim import simulate
    from nircompile.lowered import build_network
    model = scale_weights(StandardisedFeatures(), 3.0, 0)
    x = np.random.default_rng(0).standard_normal((2, 40)).astype(np.float32) * 0.4
    frames = {"x": x} if which == "x" else {"x": np.abs(x), "calib": x}
    res = nircompile.compile(model, target="loihi2-sim", input_shape=[40], timesteps=4,
                             **frames)
    assert res.report["parity"]["agreement"] > 0.95
    from nircompile.backends.loihi2_sim.bundle import load_bundle
    q = load_bundle(res.path)
    (inp,) = q.input_names()
    assert q.node(inp).signed
    sim = simulate(build_network(q), x, 4)
    slow = simulate(build_network(q), x, 4, engine="reference")
    assert any((sim.spikes[n] != 0).any() for n in sim.spikes)
    for n in sim.spikes:
        assert np.array_equal(sim.spikes[n], slow.spikes[n]), n
    spikes, _, _ = run_onnx(__import__("nircompile.backends.onnx_export",
                                       fromlist=["build_model"]).build_model(q), q, x, 4)
    for n, s in spikes.items():
        assert np.array_equal(s, sim.spikes[n]), n
    nircompile.compile(model, target="loihi2", input_shape=[40], timesteps=4, **frames)


def test_validate_takes_signed_frames(tmp_path):
    """A data set where only a later frame holds negative values: validate compiles the
    Input signed (the first frame alone would not say so, and an unsigned Input would clip
    that frame at 0), and every frame's simulation follows the float model."""
    import json

    import zoo
    from nircompile.cli.validate import main
    from nircompile.validate import FrameSet
    d = tmp_path / "frames"
    d.mkdir()
    x = np.random.default_rng(0).standard_normal((3, 40)).astype(np.float32) * 0.4
    np.save(d / "a.npy", np.abs(x[0]))
    np.save(d / "b.npy", x[1])
    np.save(d / "c.npy", x[2])
    assert FrameSet(d, (40,)).signed
    model = zoo.picklable(scale_weights(StandardisedFeatures(), 3.0, 0).eval())
    torch.save(model, tmp_path / "m.pt")
    out = tmp_path / "o"
    assert main([str(tmp_path / "m.pt"), "--trust-pickle", "--input-shape", "40",
                 "--timesteps", "4", "--data", str(d), "-o", str(out), "--json"]) == 0
    frames = json.loads((out / "validation.json").read_text())["frames"]
    assert [f["name"] for f in frames] == ["a", "b", "c"]
    for f in frames:
        assert f["agreement"] > 0.95, f


class WidthCatMaxPool(nn.Module):
    """Spikes of two branches side by side (``dim=3``), max-pooled, then a conv: the max of
    a rearrangement of spikes is still the OR of spikes (a relay)."""

    def __init__(self):
        super().__init__()
        self.a, self.la = nn.Conv2d(2, 3, 3, padding=1), _leaky()
        self.b, self.lb = nn.Conv2d(2, 3, 3, padding=1), _leaky()
        self.p, self.c, self.lc = nn.MaxPool2d(2), nn.Conv2d(3, 4, 3), _leaky()

    def forward(self, x):
        return self.lc(self.c(self.p(torch.cat([self.la(self.a(x)), self.lb(self.b(x))], 3))))


def test_a_max_pool_of_concatenated_spikes_is_an_exact_relay():
    g, comp = _deploys(WidthCatMaxPool(), (2, 8, 8))
    x = np.random.default_rng(0).random((2, 2, 8, 8)).astype(np.float32)
    net = build_network(comp.graph)
    assert "p" in net.pops                       # the OR population
    got = simulate(net, x, T).spikes["p"]
    want = run_float(comp.folded_graph, x, T).spikes["p"]
    assert want.any() and (got == want.reshape(got.shape)).mean() > 0.99


def test_a_linear_of_concatenated_features_exports_to_nir_and_back():
    """The NIR export splits a Linear of concatenated flat features by column block (NIR
    sums the edges into a node); the file read back runs the same spikes."""
    from nircompile.backends.nir_export import graph_to_nir, nir_float_graph
    from nircompile.frontends.nir_import import nir_to_graph
    model = tune_rates(scale_weights(FeatureCat(), 3.0, 0),
                       np.random.default_rng(0).random((2, 16)).astype(np.float32), T)
    g = nir_float_graph(trace(model, (16,)))
    back = nir_to_graph(graph_to_nir(g, T))
    x = np.random.default_rng(1).random((2, 16)).astype(np.float32)
    a, b = run_float(g, x, T), run_float(back, x, T)
    assert a.spikes["l3"].any()
    for n in ("l1", "l2", "l3"):
        assert np.array_equal(a.spikes[n], b.spikes[n]), n


def test_a_spatial_concatenation_is_refused_by_the_nir_export_naming_it():
    from nircompile.backends.nir_export import graph_to_nir, nir_float_graph
    with pytest.raises(UserError, match=r"NIR export: cat concatenates along a spatial axis "
                       r".* NIR cannot say \(it has no index map\)"):
        graph_to_nir(nir_float_graph(trace(WidthCat(), (2, 8, 8))), T)


class HeightCatRepeated(nn.Module):
    """Maps of two branches stacked along H with one of them twice (``cat([a, b, a], 2)``),
    flattened into a Linear."""

    def __init__(self):
        super().__init__()
        self.a, self.la = nn.Conv2d(2, 3, 3, padding=1), _leaky()
        self.b, self.lb = nn.Conv2d(2, 3, 3, stride=2, padding=1), _leaky()
        self.fc, self.l = nn.Linear(3 * 12 * 4, 4), _leaky()

    def forward(self, x):
        a = nn.functional.avg_pool2d(self.la(self.a(x)), 2)
        return self.l(self.fc(torch.cat([a, self.lb(self.b(x)), a], 2).flatten(1)))


def test_a_source_concatenated_twice_along_a_spatial_axis_deploys():
    _deploys(HeightCatRepeated(), (2, 8, 8))
