"""NIR files written by other libraries' own exporters (spikingjelly, norse, rockpool):
where the file says what the library computed, nircompile's float run reproduces the
library's own spikes exactly; where it does not, the import says what the file lost.

Sources: spikingjelly ``spikingjelly/activation_based/nir_exchange/to_nir.py``
(fangwei123456/spikingjelly, ``export_to_nir``), norse ``norse/torch/utils/export_nir.py``
(norse/norse, ``to_nir``), rockpool ``rockpool/nn/modules/torch/nir.py`` (synsense/rockpool,
``to_nir``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

import nir
from helpers.norse_nets import iaf_mlp
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load, nir_to_graph

T = 8


def _hooks(mods):
    rec = {i: [] for i in range(len(mods))}
    for i, m in enumerate(mods):
        m.register_forward_hook(lambda mod, inp, out, i=i: rec[i].append(
            (out[0] if isinstance(out, tuple) else out).detach().numpy().copy()))
    return rec


def test_spikingjelly_if_lif_cnn_reproduces_spikingjelly(tmp_path):
    """IFNode (r = 1/dt in the file) and LIFNode (tau * dt, decay_input) in a conv net:
    the same spikes as spikingjelly's own forward, step by step."""
    sj = pytest.importorskip("spikingjelly.activation_based")
    from spikingjelly.activation_based import functional, layer, neuron
    from spikingjelly.activation_based.nir_exchange import export_to_nir
    torch.manual_seed(0)
    net = nn.Sequential(layer.Conv2d(2, 4, 3, padding=1),
                        neuron.IFNode(v_threshold=1.0, v_reset=0.0), layer.AvgPool2d(2),
                        layer.Flatten(), layer.Linear(64, 10),
                        neuron.LIFNode(tau=2.0, v_threshold=0.5, v_reset=0.0))
    with torch.no_grad():
        net[0].weight.mul_(3)
        net[4].weight.mul_(4)
    x = torch.rand(2, 2, 8, 8)
    export_to_nir(net, x, save_path=tmp_path / "sj.nir")
    rec = _hooks([net[1], net[5]])
    functional.reset_net(net)
    with torch.no_grad():
        for _ in range(T):
            net(x)
    lm = load(tmp_path / "sj.nir")
    assert any("carries no dt" in w for w in lm.source["warnings"])
    r = run_float(lm.graph, x.numpy(), T)
    (if_name, lif_name) = lm.graph.lif_names()
    np.testing.assert_array_equal(r.spikes[if_name], np.stack(rec[0]))
    np.testing.assert_array_equal(r.spikes[lif_name], np.stack(rec[1]))
    assert 0 < r.spikes[if_name].mean() < 1 and r.spikes[lif_name].sum() > 0
    del sj


def test_spikingjelly_if_read_before_as_1e4_too_strong(tmp_path):
    """The file's IF has r = 1/dt = 1e4: the input gain is r * dt = 1 (it was read as r)."""
    pytest.importorskip("spikingjelly.activation_based")
    from spikingjelly.activation_based import layer, neuron
    from spikingjelly.activation_based.nir_exchange import export_to_nir
    net = nn.Sequential(layer.Linear(4, 3), neuron.IFNode(v_threshold=1.0, v_reset=0.0))
    export_to_nir(net, torch.zeros(1, 4), save_path=tmp_path / "if.nir")
    ng = nir.read(tmp_path / "if.nir")
    (ifn,) = [n for n in ng.nodes.values() if isinstance(n, nir.IF)]
    assert np.allclose(ifn.r, 1e4)
    lif = load(tmp_path / "if.nir").graph
    (name,) = lif.lif_names()
    assert float(np.asarray(lif.node(name).threshold).reshape(-1)[0]) == pytest.approx(1.0)
    # the same file at another step (--dt): gain r * dt
    lm = load(tmp_path / "if.nir", dt=1e-3)
    assert float(np.asarray(lm.graph.node(name).threshold).reshape(-1)[0]) == \
        pytest.approx(0.1)
    assert any("input gain r * dt = 10" in w for w in lm.source["warnings"])


def test_norse_iaf_reproduces_norse_and_lif_box_tau_refused_naming_the_loss(tmp_path):
    """norse's IAFCell (v += I, exported with r = 1): exact. norse's LIFBoxCell is written
    with tau = dt / tau_mem_inv (dt * tau_mem): below dt, refused saying so."""
    norse = pytest.importorskip("norse.torch")
    net, x = iaf_mlp(norse)
    ng = norse.to_nir(net, x, dt=1e-3)   # nir.write fails on it (a scalar dataset): in memory
    state, outs = None, []
    rec = _hooks([net[1], net[3]])
    with torch.no_grad():
        for _ in range(T):
            out, state = net(x, state)
    g = nir_to_graph(ng, input_shape=(12,))   # its Input type carries the batch axis
    assert any("r = 1: read as v += I" in w for w in g.meta["import_warnings"])
    r = run_float(g, x.numpy(), T)
    a, b = g.lif_names()
    np.testing.assert_array_equal(r.spikes[a], np.stack(rec[0]))
    np.testing.assert_array_equal(r.spikes[b], np.stack(rec[1]))
    assert r.spikes[a].sum() > 0 and r.spikes[b].sum() > 0
    del outs

    box = norse.SequentialState(nn.Linear(12, 5), norse.LIFBoxCell())
    with pytest.raises(UserError, match="norse's exporter writes tau = dt / tau_mem_inv"):
        nir_to_graph(norse.to_nir(box, x, dt=1e-3), dt=1e-3, input_shape=(12,))


def test_rockpool_lif_names_what_the_file_lost(tmp_path):
    """rockpool's LIFTorch (exact exponential decay, several spikes per step) is written as a
    CubaLIF with r = tau exp(-dt/tau) / dt and no dt: the import names that form and dt."""
    pytest.importorskip("rockpool")
    from rockpool.nn.combinators import Sequential
    from rockpool.nn.modules import LIFTorch, LinearTorch
    from rockpool.nn.modules.torch.nir import to_nir
    torch.manual_seed(0)
    net = Sequential(LinearTorch((12, 16)), LIFTorch(16, tau_mem=0.02, tau_syn=0.01, dt=1e-3))
    nir.write(tmp_path / "rp.nir", to_nir(net, torch.zeros(1, 12)))
    lm = load(tmp_path / "rp.nir", input_shape=(12,))   # its Input type has a batch axis
    w = [m for m in lm.source["warnings"] if "rockpool" in m and "d = 0.001" in m]
    assert w and "several spikes per step" in w[0] and "neither dt nor the reset" in w[0]


def _one_lif_file(r, dt=None, tau=1e-2):
    rng = np.random.default_rng(0)
    nodes = {"input": nir.Input(input_type=np.array([20])),
             "fc": nir.Linear(weight=rng.normal(0, 0.5, (6, 20)).astype(np.float32)),
             "lif": nir.LIF(tau=np.full(6, tau), r=np.full(6, r), v_leak=np.zeros(6),
                            v_threshold=np.full(6, 0.2), v_reset=np.zeros(6)),
             "output": nir.Output(output_type=np.array([6]))}
    edges = [("input", "fc"), ("fc", "lif"), ("lif", "output")]
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata={} if dt is None else {"dt": dt})


@pytest.mark.parametrize("r,file_dt,warned", [
    (1.0, None, False), (1.0, 1e-3, False),            # NIR's unit resistance: the plain form
    (1e-2 * np.exp(-0.1) / 1e-3, None, True),          # rockpool's form at d = 1e-3
    (1e-2 * np.exp(-0.1) / 1e-3, 1e-3, True),          # ... and the file's own dt is d
    (1e-2 * np.exp(-0.1) / 1e-3, 1e-4, False)])        # a d that is not the file's dt
def test_rockpool_form_is_named_only_where_r_is_that_form(r, file_dt, warned):
    """r = tau exp(-d/tau) / d is rockpool's form; r = 1 (which some d always solves) and a d
    other than the file's own dt are not. The import itself is NIR's Euler equations either
    way: the float run follows the NIR reference."""
    from nir_reference import simulate_nir
    ng = _one_lif_file(r, file_dt)
    dt = file_dt or 1e-3
    g = nir_to_graph(ng, dt=None if file_dt else dt)
    named = [w for w in g.meta["import_warnings"] if "rockpool's exporter writes" in w]
    assert bool(named) == warned, g.meta["import_warnings"]
    assert not warned or "d = 0.001" in named[0]
    x = np.random.default_rng(1).random((4, 20)).astype(np.float32) * 2
    ref = simulate_nir(ng, x, 8, dt=dt)["lif"]
    ours = run_float(g, x, 8).spikes["lif"]
    assert ref.any() and np.mean(ours == ref) >= 0.99
