"""A leaky-integrator readout with a synaptic current (snnTorch ``Synaptic`` with
``reset_mechanism="none"`` whose membrane is returned; NIR ``CubaLI``, what norse writes for
its ``LICell``): the float target is bit for bit snnTorch, the integer targets keep the
current as the neuron's ``u`` (``du`` from alpha), and the simulator's readout follows the
folded float graph's within quantization error."""

import numpy as np
import pytest
import snntorch as snn
import torch
from public_zoo.common import scale_weights, tune_rates
from public_zoo.runner import snntorch_outputs
from torch import nn

from nircompile.backends.loihi2_sim import build_network, output_values, simulate
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import LeakyReadout
from nircompile.passes.pipelines import compile_graph

T = 8


class CubaReadoutHead(nn.Module):
    """Conv -> Leaky -> pool -> Linear -> ``Synaptic(reset_mechanism="none")``; the caller
    takes the readout's membrane (explicit state, as snnTorch's tutorials write it)."""

    def __init__(self, alpha=0.8, beta=0.9):
        super().__init__()
        self.conv = nn.Conv2d(2, 4, 3, padding=1)
        self.lif = snn.Leaky(beta=0.8, threshold=0.5)
        self.pool = nn.MaxPool2d(2)
        self.fc = nn.Linear(4 * 8 * 8, 5)
        self.out = snn.Synaptic(alpha=alpha, beta=beta, reset_mechanism="none")

    def forward(self, x):
        mem1 = self.lif.init_leaky()
        syn2, mem2 = self.out.init_synaptic()
        mems = []
        for _ in range(T):
            spk1, mem1 = self.lif(self.conv(x), mem1)
            spk2, syn2, mem2 = self.out(self.fc(self.pool(spk1).flatten(1)), syn2, mem2)
            mems.append(mem2)
        return torch.stack(mems)


def _built(model, shape, seed=0):
    model = scale_weights(model, 3.0, seed)
    x = np.random.default_rng(seed).random((2,) + shape).astype(np.float32)
    return tune_rates(model, x, T), x


@pytest.mark.parametrize("alpha,beta", [(0.8, 0.9), (0.5, 1.0)])
def test_cuba_readout_is_exact_in_float_and_follows_in_integers(alpha, beta):
    model, x = _built(CubaReadoutHead(alpha, beta), (2, 16, 16))
    g = trace(model, (2, 16, 16))
    ref = snntorch_outputs(model, x, T, loop=True)
    got = list(run_float(g, x, T).outputs.values())
    assert len(got) == len(ref) == 1
    assert np.array_equal(got[0].reshape(ref[0].shape), ref[0])
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    ro = [n for n in comp.graph.lif_names() if isinstance(comp.graph.node(n), LeakyReadout)]
    assert len(ro) == 1 and comp.graph.node(ro[0]).alpha is not None
    q = comp.graph.node(ro[0]).quant
    assert q.du == round(4095 - alpha * 4096) and q.dv == round((1 - beta) * 4096)
    # the folded graph (its LeakyReadout keeps the current) equals the traced one in float
    folded = run_float(comp.folded_graph, x, T).outputs
    assert np.array_equal(list(folded.values())[0].reshape(ref[0].shape), ref[0])
    net = build_network(comp.graph)
    (o, lif), = net.value_outputs().items()
    sim = simulate(net, x, T, record_vmem=True)
    ref = simulate(net, x, T, record_vmem=True, engine="reference")
    assert np.array_equal(sim.vmem[lif], ref.vmem[lif])     # the two engines, bit for bit
    got = output_values(net, o, sim.vmem[lif])
    want = list(folded.values())[0]
    err = np.abs(got - want.reshape(got.shape)).max() / np.abs(want).max()
    assert err < 0.05, err


# -- NIR: CubaLI, the node of a leaky integrator with a synaptic current ----------------------
import nir  # noqa: E402
from test_nir_readouts import T as NT, _lif, _mlp, _round_trip  # noqa: E402

from nircompile.frontends.nir_import import nir_to_graph  # noqa: E402


@pytest.mark.parametrize("readout", [
    _lif(0.8, 1.0, reset="none", alpha=np.array(0.7, np.float32)),
    LeakyReadout(beta=np.array(0.85, np.float32), alpha=np.full(5, 0.6, np.float32)),
])
def test_cuba_readout_is_nir_cubali_and_round_trips_exactly(tmp_path, readout):
    g, x = _mlp(readout, mem_only=True)
    back, ng = _round_trip(g, x, tmp_path)
    assert isinstance(ng.nodes["ro"], nir.CubaLI)
    assert type(back.node("ro")) is type(readout) and back.node("ro").alpha is not None
    assert np.any(run_float(g, x, NT).outputs["mem"])


def _cubali_file(v_leak=0.0, r=2.0, w_in=1.5, dt=1e-4):
    rng = np.random.default_rng(3)
    w = rng.normal(0, 0.5, (4, 6)).astype(np.float32)
    n = 4
    nodes = {"input": nir.Input(input_type={"input": np.array([6])}),
             "fc": nir.Affine(weight=w, bias=np.zeros(n, np.float32)),
             "li": nir.CubaLI(tau_syn=np.full(n, 4 * dt, np.float32),
                              tau_mem=np.full(n, 10 * dt, np.float32),
                              r=np.full(n, r, np.float32), v_leak=np.full(n, v_leak, np.float32),
                              w_in=np.full(n, w_in, np.float32)),
             "output": nir.Output(output_type={"output": np.array([n])})}
    edges = [("input", "fc"), ("fc", "li"), ("li", "output")]
    return nir.NIRGraph(nodes=nodes, edges=edges), w


@pytest.mark.parametrize("v_leak", [0.0, 0.2, -0.3])
def test_foreign_cubali_file_is_forward_euler(v_leak):
    """A CubaLI written by another library (no nircompile metadata, gains r and w_in not 1):
    the float run is forward Euler of NIR's equations, the output the membrane. With
    ``v_leak != 0`` (refused before) v's drive ``(dt/tau_mem) v_leak`` per step goes
    through the current from a start current (found by ``tests/test_nir_fuzz.py``)."""
    ng, w = _cubali_file(v_leak=v_leak)
    g = nir_to_graph(ng, dt=1e-4)
    x = np.random.default_rng(4).random((2, 6)).astype(np.float32)
    got = list(run_float(g, x, 10).outputs.values())[0]
    dt, i, v, want = 1e-4, np.zeros((2, 4)), np.zeros((2, 4)), []
    I = x.astype(np.float64) @ w.T.astype(np.float64)
    for _ in range(10):
        i = i + dt / (4 * dt) * (-i + 1.5 * I)
        v = v + dt / (10 * dt) * (v_leak - v + 2.0 * i)
        want.append(v.copy())
    assert np.allclose(got.reshape(10, 2, 4), np.stack(want), rtol=1e-5,
                       atol=1e-6 if v_leak == 0 else 1e-5)


def test_cuba_readout_onnx_step_equals_the_simulator():
    """The integer ONNX step of a network ending in the current-memory readout: spikes and
    membranes (the readout's included) equal the reference simulator's."""
    from test_onnx_export import _check_against_sim
    model, x = _built(CubaReadoutHead(), (2, 16, 16))
    comp = compile_graph(trace(model, (2, 16, 16)), calib=None, x_default=x, timesteps=T)
    _check_against_sim(comp.graph, x, T)
