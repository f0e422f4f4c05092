"""NIR round trips of every neuron kind, and interoperation with the other NIR producers
(snnTorch, norse; sinabs' convention hand-built: sinabs pins nir<=1.0.4). Float spikes of
graphs from other producers are checked against an independent float64 simulation of NIR's
equations (tests/nir_reference.py)."""

from __future__ import annotations

import nir
import numpy as np
import pytest
import snntorch as snn
import torch
from neuron_models import CASES, build
from nir_reference import simulate_nir
from torch import nn

from nircompile.backends.nir_export import graph_to_nir
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load, nir_to_graph
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import LIF, Graph, Input, Linear, Output

T = 10


def _roundtrip(graph: Graph, tmp_path) -> Graph:
    path = tmp_path / "m.nir"
    nir.write(str(path), graph_to_nir(graph, T))
    return load(path).graph


@pytest.mark.parametrize("case", sorted(CASES))
def test_nircompile_roundtrip_is_exact(case, tmp_path):
    model, x = build(case)
    g = trace(model, tuple(x.shape[1:]))
    back = _roundtrip(g, tmp_path)
    a, b = run_float(g, x.numpy(), T).spikes, run_float(back, x.numpy(), T).spikes
    assert set(a) == set(b)
    for n in a:
        np.testing.assert_array_equal(a[n], b[n], err_msg=n)
    assert sum(int(v.sum()) for v in a.values()) > 0
    lif = back.node("lif1")
    src = g.node("lif1")
    assert (lif.recurrent is None) == (src.recurrent is None)
    assert (lif.alpha is None) == (src.alpha is None)
    assert lif.reset_delay == src.reset_delay


def _agree_with_reference(ng, graph, x, dt, min_agree=1.0):
    ref = simulate_nir(ng, x, T, dt=dt)
    ours = run_float(graph, x, T).spikes
    fired = 0
    for n, s in ref.items():
        fired += int(s.sum())
        agree = float(np.mean(ours[n] == s))
        assert agree >= min_agree, (n, agree)
    assert fired > 0
    return ref


class _SnnTorchMLP(nn.Module):
    """Linear -> neuron -> Linear -> Leaky, the layer stack of snnTorch tutorial 5
    (github:jeshraghian/snntorch, docs/tutorials/tutorial_5.rst) with the neuron swapped."""

    def __init__(self, neuron, hidden=16):
        super().__init__()
        self.fc1 = nn.Linear(8, hidden)
        self.lif1 = neuron
        self.fc2 = nn.Linear(hidden, 4)
        self.lif2 = snn.Leaky(beta=_v(0.9, 4), threshold=_v(0.5, 4), init_hidden=True)

    def forward(self, x):
        return self.lif2(self.fc2(self.lif1(self.fc1(x))))


def _v(value, n=16):
    # snnTorch 1.0's exporter fails nir 1.0.8's type inference on scalar parameters
    # (LIF input type [] vs [n]); per-neuron tensors export cleanly
    return torch.full((n,), value)


SNNTORCH_NEURONS = {
    "Leaky": lambda: snn.Leaky(beta=_v(0.8), threshold=_v(0.5), init_hidden=True,
                               reset_mechanism="zero"),
    "Synaptic": lambda: snn.Synaptic(alpha=_v(0.6), beta=_v(0.8), threshold=_v(0.5),
                                     init_hidden=True),
    "RLeaky": lambda: snn.RLeaky(beta=_v(0.8), threshold=_v(0.5), linear_features=16,
                                 init_hidden=True),
    "RSynaptic": lambda: snn.RSynaptic(alpha=_v(0.6), beta=_v(0.8), threshold=_v(0.5),
                                       linear_features=16, init_hidden=True),
}


@pytest.mark.parametrize("kind", sorted(SNNTORCH_NEURONS))
def test_snntorch_export_imports_and_matches_nir_equations(kind, tmp_path):
    from snntorch.export_nir import export_to_nir
    torch.manual_seed(0)
    model = _SnnTorchMLP(SNNTORCH_NEURONS[kind]()).eval()
    x = torch.rand(3, 8) * 2
    ng = export_to_nir(model, x[:1], ignore_dims=[0])
    path = tmp_path / "snntorch.nir"
    nir.write(str(path), ng)
    loaded = load(path)
    g = loaded.graph
    assert any("snnTorch's export convention" in w for w in loaded.source["warnings"])
    lif = g.node([n for n in g.lif_names() if "lif1" in n][0])
    assert lif.kind == kind
    _agree_with_reference(nir.read(str(path)), g, x.numpy(), 1e-4)


def test_nircompile_export_runs_in_snntorch_import():
    """snnTorch's import_from_nir of our file reproduces our spikes (zero reset, which both
    read NIR's LIF as)."""
    from snntorch.import_nir import import_from_nir
    torch.manual_seed(1)
    model = _SnnTorchMLP(SNNTORCH_NEURONS["Leaky"]()).eval()
    model.lif2 = snn.Leaky(beta=_v(0.9, 4), threshold=_v(0.5, 4), init_hidden=True,
                           reset_mechanism="zero")
    x = torch.rand(3, 8) * 2
    g = trace(model, (8,))
    ng = graph_to_nir(g, T)
    net = import_from_nir(ng)
    ours = run_float(g, x.numpy(), T).outputs
    out = []
    for mod in net.modules():
        if hasattr(mod, "reset_mem"):
            mod.reset_mem()
    with torch.no_grad():
        for _ in range(T):
            y = net(x)
            out.append((y[0] if isinstance(y, tuple) else y).numpy())
    np.testing.assert_array_equal(np.stack(out), next(iter(ours.values())))


def test_nir_recurrent_cubalif_graph_against_reference():
    """A NIR paper-style recurrent CubaLIF layer (github:neuromorphs/NIR, paper/ reference
    graphs use Affine -> CubaLIF with a recurrent Linear) built directly in NIR."""
    rng = np.random.default_rng(0)
    n, m = 12, 6
    dt = 1e-4
    ng = nir.NIRGraph(nodes={
        "input": nir.Input(input_type=np.array([m])),
        "fc": nir.Affine(weight=rng.normal(0, 1, (n, m)).astype(np.float32),
                         bias=np.zeros(n, np.float32)),
        "lif": nir.CubaLIF(tau_syn=np.full(n, 4e-4), tau_mem=np.full(n, 8e-4),
                           r=np.full(n, 8.0), v_leak=np.zeros(n), v_threshold=np.full(n, 0.7),
                           v_reset=np.zeros(n), w_in=np.full(n, 4.0)),
        "rec": nir.Linear(weight=rng.normal(0, 0.4, (n, n)).astype(np.float32)),
        "sc": nir.Scale(scale=np.full(n, 1.5, np.float32)),
        "out_lif": nir.IF(r=np.ones(n), v_threshold=np.full(n, 2.0), v_reset=np.zeros(n)),
        "output": nir.Output(output_type=np.array([n]))},
        edges=[("input", "fc"), ("fc", "lif"), ("lif", "rec"), ("rec", "lif"),
               ("lif", "sc"), ("sc", "out_lif"), ("out_lif", "output")])
    g = nir_to_graph(ng, dt=dt)
    assert g.node("lif").recurrent is not None and g.node("lif").alpha is not None
    x = rng.uniform(0, 1, (4, m))
    _agree_with_reference(ng, g, x, dt)


def test_nir_sum_avg_pool_and_conv_graph_against_reference():
    """sinabs' export convention (github:synsense/sinabs, sinabs/nir.py: IAF -> nir.IF with
    r = 1 and v_reset = 0, SumPool2d -> nir.SumPool2d, Linear -> nir.Affine), hand-built:
    sinabs 3.1 pins nir<=1.0.4, older than this project's nir>=1.0.8."""
    rng = np.random.default_rng(2)
    ng = nir.NIRGraph(nodes={
        "input": nir.Input(input_type=np.array([2, 8, 8])),
        "conv": nir.Conv2d(input_shape=(8, 8), weight=rng.normal(0, 0.6, (4, 2, 3, 3))
                           .astype(np.float32), stride=1, padding=1, dilation=1, groups=1,
                           bias=np.zeros(4, np.float32)),
        "iaf1": nir.IF(r=np.ones((4, 8, 8)), v_threshold=np.ones((4, 8, 8)),
                       v_reset=np.zeros((4, 8, 8))),
        "pool": nir.SumPool2d(kernel_size=np.array([2, 2]), stride=np.array([2, 2]),
                              padding=np.array([0, 0])),
        "conv2": nir.Conv2d(input_shape=(4, 4), weight=rng.normal(0, 0.5, (4, 4, 3, 3))
                            .astype(np.float32), stride=1, padding=1, dilation=1, groups=1,
                            bias=np.zeros(4, np.float32)),
        "iaf2": nir.IF(r=np.ones((4, 4, 4)), v_threshold=np.ones((4, 4, 4)),
                       v_reset=np.zeros((4, 4, 4))),
        "avg": nir.AvgPool2d(kernel_size=np.array([2, 2]), stride=np.array([2, 2]),
                             padding=np.array([0, 0])),
        "flat": nir.Flatten(input_type={"input": np.array([4, 2, 2])}, start_dim=0),
        "fc": nir.Affine(weight=rng.normal(0, 1, (3, 16)).astype(np.float32),
                         bias=np.full(3, 0.1, np.float32)),
        "iaf3": nir.IF(r=np.ones(3), v_threshold=np.ones(3), v_reset=np.zeros(3)),
        "output": nir.Output(output_type=np.array([3]))},
        edges=[("input", "conv"), ("conv", "iaf1"), ("iaf1", "pool"), ("pool", "conv2"),
               ("conv2", "iaf2"), ("iaf2", "avg"), ("avg", "flat"), ("flat", "fc"),
               ("fc", "iaf3"), ("iaf3", "output")], type_check=False)
    g = nir_to_graph(ng)
    x = rng.uniform(0, 1, (3, 2, 8, 8))
    _agree_with_reference(ng, g, x, 1e-4)


def test_norse_export_imports_and_matches_norse_and_nir_equations(tmp_path):
    """norse (github:norse/norse, norse/torch/utils/export_nir.py) writes LIFBoxCell as
    ``nir.LIF(tau = dt / tau_mem_inv, r = 1)`` and IAFCell as ``nir.IF``; read per NIR's
    equations that file is norse's own dynamics at ``dt = dt_norse**2`` (its ``tau`` carries
    one extra factor dt). Imported at that dt, our spikes equal norse's and the reference."""
    norse = pytest.importorskip("norse.torch", reason="norse is in the test extra")
    from norse.torch import LIFBoxCell, LIFBoxParameters, SequentialState
    torch.manual_seed(0)
    model = SequentialState(
        nn.Linear(6, 10),
        LIFBoxCell(LIFBoxParameters(tau_mem_inv=torch.tensor(400.0),
                                    v_th=torch.tensor(0.2))),
        nn.Linear(10, 4),
        LIFBoxCell(LIFBoxParameters(tau_mem_inv=torch.tensor(300.0),
                                    v_th=torch.tensor(0.1))))
    x = torch.rand(3, 6) * 3
    ng = norse.to_nir(model, x[0])   # scalar parameters: nir.write cannot store them (h5py)
    dt = 1e-3 ** 2
    g = nir_to_graph(ng, dt=dt)
    ref = _agree_with_reference(ng, g, x.numpy(), dt)
    state, outs = None, []
    with torch.no_grad():
        for _ in range(T):
            y, state = model(x, state)
            outs.append(y.numpy().astype(np.uint8))
    last = [n for n in ref if isinstance(ng.nodes[n], nir.LIF)][-1]
    agree = float(np.mean(np.stack(outs) == ref[last]))
    assert agree >= 0.98, agree
    assert np.stack(outs).sum() > 0


def test_unsupported_loop_is_one_line():
    n = 4
    ng = nir.NIRGraph(nodes={
        "input": nir.Input(input_type=np.array([n])),
        "a": nir.Linear(weight=np.eye(n, dtype=np.float32)),
        "l1": nir.IF(r=np.ones(n), v_threshold=np.ones(n), v_reset=np.zeros(n)),
        "b": nir.Linear(weight=np.eye(n, dtype=np.float32)),
        "l2": nir.IF(r=np.ones(n), v_threshold=np.ones(n), v_reset=np.zeros(n)),
        "c": nir.Linear(weight=np.eye(n, dtype=np.float32)),
        "output": nir.Output(output_type=np.array([n]))},
        edges=[("input", "a"), ("a", "l1"), ("l1", "b"), ("b", "l2"), ("l2", "c"), ("c", "l1"),
               ("l2", "output")])
    with pytest.raises(Exception) as err:
        nir_to_graph(ng)
    assert "\n" not in str(err.value) and "loop" in str(err.value)


def test_synaptic_zero_reset_graph_exports_as_cubalif_and_matches_reference():
    rng = np.random.default_rng(3)
    g = Graph()
    g.add("input", Input(shape=(5,)))
    g.add("fc", Linear(weight=rng.normal(0, 1, (7, 5)).astype(np.float32)), ["input"])
    g.add("lif", LIF(beta=np.array(0.8, np.float32), threshold=np.array(0.6, np.float32),
                     reset="zero", alpha=np.array(0.5, np.float32)), ["fc"])
    g.add("output", Output(), ["lif"])
    ng = graph_to_nir(g, T)
    assert type(ng.nodes["lif"]).__name__ == "CubaLIF"
    _agree_with_reference(ng, g, rng.uniform(0, 1, (4, 5)), 1e-4, min_agree=0.99)


def test_cli_report_warns_about_snntorch_reset_convention(tmp_path):
    import json

    from snntorch.export_nir import export_to_nir

    from nircompile.cli import main
    torch.manual_seed(0)
    model = _SnnTorchMLP(SNNTORCH_NEURONS["Synaptic"]()).eval()   # subtract reset in torch
    path = tmp_path / "snntorch.nir"
    nir.write(str(path), export_to_nir(model, torch.rand(1, 8), ignore_dims=[0]))
    out = tmp_path / "out"
    assert main([str(path), "--target", "float", "--timesteps", "4", "-o", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert any("file disagrees" in w for w in rep["warnings"])


def test_nir_delay_imports_runs_in_float_and_roundtrips():
    """A NIR ``Delay`` of 3 steps between two neuron layers: the float executor equals the
    NIR-equation reference, the export writes the same delay back, the integer targets
    refuse it with one line naming it."""
    from nircompile.errors import UserError
    from nircompile.passes.pipelines import compile_graph
    rng = np.random.default_rng(4)
    n, m, dt = 6, 5, 1e-4
    ng = nir.NIRGraph(nodes={
        "input": nir.Input(input_type=np.array([m])),
        "fc": nir.Affine(weight=rng.normal(0, 1, (n, m)).astype(np.float32),
                         bias=np.zeros(n, np.float32)),
        "l1": nir.IF(r=np.ones(n), v_threshold=np.full(n, 0.8), v_reset=np.zeros(n)),
        "d": nir.Delay(delay=np.full(n, 3 * dt)),
        "fc2": nir.Linear(weight=rng.normal(0, 1, (n, n)).astype(np.float32)),
        "l2": nir.IF(r=np.ones(n), v_threshold=np.full(n, 0.8), v_reset=np.zeros(n)),
        "output": nir.Output(output_type=np.array([n]))},
        edges=[("input", "fc"), ("fc", "l1"), ("l1", "d"), ("d", "fc2"), ("fc2", "l2"),
               ("l2", "output")])
    g = nir_to_graph(ng, dt=dt)
    assert g.node("d").steps == 3
    x = rng.uniform(0, 1, (3, m))
    ref = _agree_with_reference(ng, g, x, dt)
    assert not ref["l2"][:3].any() and ref["l2"].any()    # nothing arrives before step 3
    back = nir_to_graph(graph_to_nir(g, T), dt=dt)
    assert back.node("d").steps == 3
    a, b = run_float(g, x, T).spikes, run_float(back, x, T).spikes
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    with pytest.raises(UserError) as err:
        compile_graph(g, calib=None, x_default=x.astype(np.float32), timesteps=T)
    assert "\n" not in str(err.value) and "d (Delay)" in str(err.value)
