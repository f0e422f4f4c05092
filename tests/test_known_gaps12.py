"""Generalisation gaps the previous round left open, each closed by the rule it belongs to
and executed before and after:

* a NIR ``CubaLI`` readout with ``v_leak != 0`` (norse's ``LICell``, github:norse/norse
  ``norse/torch/utils/export_nir.py`` ``_map_leaky_integrator``): the importer reads the
  leak's drive as a start current (``syn_init``); the readout lowering
  (``passes.compose_linear.LowerResetNone``) refused any start state. Rule: a readout never
  spikes, so it starts where the reset-free LIF it replaces starts; the integer targets
  carry start states already (``LIFQuant.u_init``). Before: loihi2-sim, onnx and loihi2
  refused ``has no readout form``; after: the simulator's readout follows the folded float
  graph (Lava, which starts every neuron at 0, refuses in one line naming ``CubaLI``).
"""

from __future__ import annotations

import nir
import numpy as np
import pytest
from helpers.nir_nodes import normal_weights as _w
from nir_reference import simulate_nir

from nircompile.backends.loihi2_sim import build_network, output_values, simulate
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import nir_to_graph
from nircompile.ir import LeakyReadout
from nircompile.passes.pipelines import compile_graph

T = 16


def _readout_runs(g, x, timesteps):
    """The loihi2-sim lowering of ``g``: both engines agree bit for bit on every membrane;
    ``(compiled, {output: (simulator value, folded float value)})`` of every Output read
    from a membrane."""
    comp = compile_graph(g, calib=None, x_default=x, timesteps=timesteps)
    folded = run_float(comp.folded_graph, x, timesteps).outputs
    net = build_network(comp.graph)
    fast = simulate(net, x, timesteps, record_vmem=True)
    ref = simulate(net, x, timesteps, record_vmem=True, engine="reference")
    assert net.value_outputs()
    vals = {}
    for o, pop in net.value_outputs().items():
        assert np.array_equal(fast.vmem[pop], ref.vmem[pop]), pop
        got = output_values(net, o, fast.vmem[pop])
        vals[o] = (got, folded[o].reshape(got.shape).astype(np.float64))
    return comp, vals


def _rel(a, b):
    return float(np.abs(a - b).max() / np.abs(b).max())


# --- CubaLI readout with v_leak ----------------------------------------------------------------

def _cubali_net(v_leak, cuba=True):
    """Affine -> LIF -> Linear -> CubaLI (or LI) readout, ``r = w_in = 1`` (norse's form)."""
    rng = np.random.default_rng(6)
    n = 4
    v_leak = np.asarray(v_leak, np.float32)
    if cuba:
        li = nir.CubaLI(tau_mem=np.full(n, 4e-3, np.float32),
                        tau_syn=np.full(n, 2e-3, np.float32), r=np.ones(n, np.float32),
                        v_leak=v_leak, w_in=np.ones(n, np.float32))
    else:
        li = nir.LI(tau=np.full(n, 4e-3, np.float32), r=np.ones(n, np.float32), v_leak=v_leak)
    tau = np.full(8, 5e-3, np.float32)
    ng = nir.NIRGraph.from_list(
        nir.Input(np.array([6])), nir.Affine(_w(rng, 8, 6, scale=2.0), _w(rng, 8, scale=0.1)),
        nir.LIF(tau=tau, r=tau / 1e-3, v_leak=np.zeros(8, np.float32),
                v_threshold=np.full(8, 0.5, np.float32), v_reset=np.zeros(8, np.float32)),
        nir.Linear(_w(rng, n, 8, scale=3.0)), li, nir.Output(np.array([n])), type_check=False)
    ng.metadata = {"dt": 1e-3}
    return ng


@pytest.mark.parametrize("cuba", [True, False], ids=["CubaLI", "LI"])
def test_leaky_readout_with_v_leak_deploys_on_loihi2_sim(cuba):
    ng = _cubali_net([0.2, -0.1, 0.0, 0.5], cuba)
    g = nir_to_graph(ng)
    x = np.random.default_rng(7).random((2, 6)).astype(np.float32)
    spikes, outs = simulate_nir(ng, x, T, dt=1e-3, outputs=True)
    r = run_float(g, x, T)
    (lif,) = [k for k in spikes]
    np.testing.assert_array_equal(r.spikes[lif], spikes[lif])
    assert spikes[lif].any()
    np.testing.assert_allclose(r.outputs["output"], outs["output"], rtol=1e-5, atol=1e-6)
    comp, vals = _readout_runs(g, x, T)
    got, want = vals["output"]
    # against the same net without the leak (the readout is linear in its drive, the hidden
    # spikes are the same): the simulator's response to the drive is the float graph's
    _, vals0 = _readout_runs(nir_to_graph(_cubali_net([0, 0, 0, 0], cuba)), x, T)
    got0, want0 = vals0["output"]
    # (the hidden population's few flipped spikes dominate both: the leak adds no error)
    assert _rel(got, want) < _rel(got0, want0) + 0.01 < 0.15
    assert _rel(got - got0, want - want0) < 1e-3
    np.testing.assert_allclose(want[0, 0] - want0[0, 0],
                               0.25 * np.array([0.2, -0.1, 0.0, 0.5]), atol=1e-6)  # dt/tau
    ro = [n for n in comp.graph.lif_names() if isinstance(comp.graph.node(n), LeakyReadout)]
    assert len(ro) == 1
    q = comp.graph.node(ro[0]).quant
    # the CubaLI's drive is its start current; an LI's v_leak is a plain bias
    assert (q.u_init is not None and np.any(q.u_init)) == cuba


def test_cubali_v_leak_on_lava_is_refused_in_one_line_naming_the_form():
    from nircompile.backends.lava.codegen import refuse_start_states
    g = nir_to_graph(_cubali_net([0.2, -0.1, 0.0, 0.5]))
    x = np.random.default_rng(7).random((2, 6)).astype(np.float32)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    with pytest.raises(UserError) as e:
        refuse_start_states(build_network(comp.graph), "lava")
    assert "\n" not in str(e.value) and "CubaLI" in str(e.value)
