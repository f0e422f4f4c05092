"""Every supported neuron on the integer targets: loihi2-sim reference == fast (both
schedules), onnxruntime == simulator, loihi2 maps, and the quantized spikes track float."""

import numpy as np
import pytest
from neuron_models import CASES, build

from nircompile.backends.loihi2_map import profile as profmod
from nircompile.backends.loihi2_map.mapper import cores_over_limits, map_network
from nircompile.backends.loihi2_sim import balance_delays, build_network, simulate
from helpers.onnx_run import run_onnx

from nircompile.backends.onnx_export import build_model
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.pipelines import compile_graph

T = 8


def _compiled(case):
    model, x = build(case)
    graph = trace(model, tuple(x.shape[1:]))
    x = np.clip(x.numpy() / 1.5, 0, 1)           # the graded input encodes [0, 1]
    res = compile_graph(graph, calib=x, x_default=x, timesteps=T)
    return graph, res, x


def _same(a, b):
    for n in a.spikes:
        np.testing.assert_array_equal(a.spikes[n], b.spikes[n], err_msg=n)
    for n in a.vmem:
        np.testing.assert_array_equal(a.vmem[n], b.vmem[n], err_msg=n)
    assert a.counts == b.counts


@pytest.mark.parametrize("case", sorted(CASES))
def test_integer_targets(case):
    graph, res, x = _compiled(case)
    q = res.graph
    lif1 = q.node("lif1")
    if lif1.recurrent is not None:
        assert lif1.recurrent.weight_mant is not None
        assert "lif1.recurrent" in build_network(q).groups
    if lif1.alpha is not None:
        assert np.all(np.asarray(lif1.quant.du) < 4095)
    if np.size(graph.node("lif1").beta) > 1:    # per channel / per neuron: one dv each
        dv = np.asarray(lif1.quant.dv)
        vth = np.asarray(lif1.quant.vth_mant)
        assert dv.shape == (vth.shape if vth.size > 1 else (dv.size,))
        assert len(np.unique(dv)) > 1
    ref = simulate(q, x, T, engine="reference", record_vmem=True)
    fast = simulate(q, x, T, record_vmem=True)
    _same(ref, fast)
    assert sum(int(v.sum()) for v in ref.spikes.values()) > 0
    # pipelined schedule: step t + depth(P) equals aligned step t
    p = q.copy()
    info = balance_delays(p)
    pipe_ref = simulate(p, x, T, schedule="pipelined", engine="reference")
    pipe = simulate(p, x, T, schedule="pipelined")
    _same(pipe_ref, pipe)
    for n, d in info["latency"].items():
        np.testing.assert_array_equal(pipe.spikes[n][d:d + T], ref.spikes[n], err_msg=n)
    # onnxruntime equals the simulator
    spk, _, _ = run_onnx(build_model(q), q, x, T)
    for n in spk:
        np.testing.assert_array_equal(spk[n], ref.spikes[n], err_msg=n)
    # the compiled bundle rebuilds a graph that simulates bit for bit like this one
    import tempfile

    from nircompile.backends.loihi2_sim import load_bundle, write_bundle
    with tempfile.TemporaryDirectory() as d:
        write_bundle(q, d)
        _same(ref, simulate(load_bundle(d), x, T, engine="reference", record_vmem=True))
    # loihi2 maps (the recurrent group is one more group into its population)
    net = build_network(q)
    m = map_network(net, profmod.load("loihi2"), {p: 0.1 for p in net.pops}, "hala-point", T)
    assert m.n_cores >= 1 and not cores_over_limits(m)
    if lif1.recurrent is not None:
        assert any(g.src == "lif1" for g in m.net.pops["lif1"].groups)


@pytest.mark.parametrize("case", ["synaptic", "rleaky_linear", "rsynaptic_conv",
                                  "no_reset_delay", "per_neuron_threshold_conv",
                                  "per_neuron_decays_conv"])
def test_quantized_spikes_track_float(case):
    graph, res, x = _compiled(case)
    f = run_float(graph, x, T).spikes
    s = simulate(res.graph, x, T).spikes
    agree = np.mean([np.mean(f[n] == s[n]) for n in f])
    assert agree > 0.9, agree


@pytest.mark.parametrize("case", ["per_neuron_threshold_conv", "per_neuron_decays_conv"])
def test_per_neuron_parameters_held_per_neuron(case):
    """A ``[C, H, W]`` threshold / beta / alpha is held neuron by neuron (not the value of
    pixel (0, 0), not a channel mean): the integer values divided by the scale give back
    every neuron's float parameter."""
    graph, res, x = _compiled(case)
    f, q = graph.node("lif1"), res.graph.node("lif1").quant
    S = np.asarray(q.scale, np.float64).reshape(-1, 1, 1)
    thr = np.broadcast_to(np.asarray(f.threshold, np.float64), (4, 6, 6))
    assert np.shape(q.vth_mant) == (4, 6, 6)
    np.testing.assert_allclose(np.asarray(q.vth_mant) / S, thr, rtol=0, atol=0.51 / S.min())
    if np.size(f.beta) > 1:
        beta = np.broadcast_to(np.asarray(f.beta, np.float64), (4, 6, 6))
        np.testing.assert_allclose(1 - np.asarray(q.dv) / 4096, beta, atol=0.6 / 4096)
    assert "vth_mant" in res.report["quantization"]["populations"]["lif1"]["per_neuron"]


@pytest.mark.parametrize("target", ["loihi2-sim", "loihi2", "onnx", "nir"])
def test_cli_every_target_on_a_recurrent_synaptic_model(target, tmp_path):
    import json

    import torch
    from helpers.snn import save_checkpoint

    from nircompile.cli import main
    from public_zoo.snntorch_neurons import RSynapticDocNet
    torch.manual_seed(0)
    ck = save_checkpoint(RSynapticDocNet().eval(), tmp_path / "m.pt", (32,), 6,
                         arch="public_zoo.snntorch_neurons:RSynapticDocNet")
    out = tmp_path / "out"
    assert main([str(ck), "--target", target, "-o", str(out)]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["target"] == target
