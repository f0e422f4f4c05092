"""Fan-in splitting with graded relays: bit-identical spikes with and without splitting."""

import json

import numpy as np
import pytest

from nircompile.backends.loihi2_map import fanin, network, partition, profile
from nircompile.ir import LIF, Conv2d, Graph, Input, LIFQuant, Output
from nircompile.lowered import build_network

from helpers.relays import lowered_graph, simulate_relays


def small_profile(tmp_path, in_axons=96):
    from nircompile.passes.limits import load_profile
    raw = json.loads(json.dumps(load_profile("loihi2-optimistic").raw))
    raw["name"] = "tiny-loihi2"
    raw["constants"]["neurons_per_core"] = {"value": 256, "assumption": True}
    raw["constants"]["input_axons_per_core"] = {"value": in_axons, "assumption": True}
    # one input axon per source neuron: the fan-in case relays exist for
    raw["constants"]["population_axons"] = {"value": False, "assumption": True}
    p = tmp_path / "tiny.json"
    p.write_text(json.dumps(raw))
    return profile.load(str(p))


def test_split_is_bit_exact(tmp_path):
    import nircompile.backends.loihi2_sim as sim
    g = lowered_graph()
    prof = small_profile(tmp_path)
    net = network.from_lowered(build_network(g))
    log = []
    tilings = partition.partition(net, prof, relays="needed", log=log)
    plan = fanin.relay_plan(net)
    # 24 x 9 = 216 and 20 x 9 = 180 > 96: b.conv and d's groups must be split
    assert "b.conv" in plan and "d.g0" in plan and "d.g1" in plan, (plan, log)
    assert all(t.n_tiles >= 1 for t in tilings.values())
    split = fanin.split_graph(g, plan)
    x = np.random.default_rng(1).random((2, 3, 8, 8), dtype=np.float32)
    T = 6
    ref = sim.simulate(g, x, T, engine="reference").spikes
    mine = simulate_relays(g, x, T)
    with_relays = simulate_relays(split, x, T)
    assert set(ref) == set(with_relays) == {"a", "b", "c", "d"}
    for n in ref:
        assert np.array_equal(ref[n], mine[n]), n            # same arithmetic as loihi2-sim
        assert np.array_equal(ref[n], with_relays[n]), n     # splitting changes nothing
    assert sum(int(ref[n].sum()) for n in ref) > 0           # the test is not vacuous
    # partial sums really differ from the shifted sum: the exponent is applied after the sum
    assert any(graph_node.weight_exp < 0 for graph_node in
               (g.node("d.g0"), g.node("d.g1")))


def test_ub4_4_needs_relays_on_loihi1():
    """992 input channels x 3 x 3 = 8,928 > 4,096 input axons: only relays make it fit."""
    def z(co, ci, k):   # a quantized conv (the mapping reads its geometry only)
        return Conv2d(weight=np.zeros((co, ci, k, k), np.float32), padding=k // 2,
                      weight_mant=np.zeros((co, ci, k, k), np.int8), weight_exp=0)

    def lif():
        q = LIFQuant(du=4095, dv=410, vth_mant=np.array([30]), bias_mant=np.array([0]),
                     bias_exp=0, scale=np.ones(1))
        return LIF(beta=np.array(0.9), threshold=np.array(1.0), quant=q)

    g = Graph()
    g.add("in", Input(shape=(8, 4, 4), encoding_bits=8))
    g.add("up.conv", z(496, 8, 1), ["in"])
    g.add("up", lif(), ["up.conv"])
    g.add("skip.conv", z(496, 8, 1), ["in"])
    g.add("skip", lif(), ["skip.conv"])
    g.add("conv.g0", z(496, 496, 3), ["up"])
    g.add("conv.g1", z(496, 496, 3), ["skip"])
    g.add("conv", lif(), ["conv.g0", "conv.g1"])
    g.add("out", Output(), ["conv"])
    prof = profile.load("loihi1")
    lowered = build_network(g)
    net = network.from_lowered(lowered)
    with pytest.raises(partition.NoFit):
        partition.partition(network.from_lowered(lowered), prof, relays="off")
    tilings = partition.partition(net, prof, relays="needed")
    relays = [p for p in net.pops.values() if p.role == "relay"]
    assert relays and all(p.relay_of == "conv" for p in relays)
    assert all(sum(gr.c_in for gr in p.groups) * 9 <= 4096 for p in relays)
    assert sum(r.groups[0].c_in for r in relays) == 992
    assert "conv" in tilings
