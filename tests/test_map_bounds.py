"""The coupled lower bound is a lower bound: every tiling whose tiles fit (neurons, synapse
memory, input axons) needs at least its demand of each resource, summed over the tiles."""

import json

import numpy as np
import pytest

from nircompile.backends.loihi2_map import cost, mapper, network, partition, profile
from nircompile.ir import LIF, Conv2d, ConvTranspose2d, Graph, Input, LIFQuant, Output
from nircompile.lowered import build_network


def _lif(c):
    q = LIFQuant(du=4095, dv=410, vth_mant=np.full(c, 30, np.int64),
                 bias_mant=np.zeros(c, np.int64), bias_exp=0, scale=np.ones(c))
    return LIF(beta=np.array(0.9, np.float32), threshold=np.array(1.0, np.float32), quant=q)


def _conv(co, ci, k, stride=1, transposed=False, groups=1):
    wm = np.ones((ci, co, k, k) if transposed else (co, ci // groups, k, k), np.int8)
    if transposed:
        return ConvTranspose2d(weight=wm.astype(np.float32), stride=stride, weight_mant=wm,
                               weight_exp=0)
    return Conv2d(weight=wm.astype(np.float32), stride=stride, padding=k // 2, groups=groups,
                  weight_mant=wm, weight_exp=0)


def _graph():
    """a (12 ch) -> b (3x3 s2, 16 ch) -> c (2x2 transposed, 16 ch); d reads a and c (concat
    lowered to two dense groups, 20 ch), e is depthwise over d."""
    g = Graph()
    g.add("in", Input(shape=(3, 12, 12), encoding_bits=8))
    g.add("a.conv", _conv(12, 3, 3), ["in"])
    g.add("a", _lif(12), ["a.conv"])
    g.add("b.conv", _conv(16, 12, 3, stride=2), ["a"])
    g.add("b", _lif(16), ["b.conv"])
    g.add("c.conv", _conv(16, 16, 2, stride=2, transposed=True), ["b"])
    g.add("c", _lif(16), ["c.conv"])
    g.add("d.g0", _conv(20, 12, 3), ["a"])
    g.add("d.g1", _conv(20, 16, 3), ["c"])
    g.add("d", _lif(20), ["d.g0", "d.g1"])
    g.add("e.conv", _conv(20, 20, 3, groups=20), ["d"])
    g.add("e", _lif(20), ["e.conv"])
    g.add("out", Output(), ["e"])
    g.check()
    return g


def _view():
    """The mapper's tiling view of the lowered network of :func:`_graph`."""
    return network.from_lowered(build_network(_graph()))


@pytest.fixture(scope="module", params=["discrete", "population"])
def tiny(tmp_path_factory, request):
    """Small limits that make the coupling real on :func:`_graph`, with one axon per source
    neuron (discrete) or per source pixel (population axons, smaller axon limits)."""
    from nircompile.passes.limits import load_profile
    raw = json.loads(json.dumps(load_profile("loihi2-optimistic").raw))
    raw["name"] = "tiny"
    pop = request.param == "population"
    for k, v in {"neurons_per_core": 400, "input_axons_per_core": 60 if pop else 700,
                 "output_axons_per_core": 80 if pop else 800, "population_axons": pop,
                 "synapse_memory_bits_per_core": 6 * 28 * 9 * 8}.items():
        raw["constants"][k] = {"value": v, "assumption": True}
    p = tmp_path_factory.mktemp("prof") / "tiny.json"
    p.write_text(json.dumps(raw))
    return profile.load(str(p))


def _fits(u, lim):
    return all(not lim[r] or int(u[r].max()) <= lim[r]
               for r in ("neurons", "synapse_bits", "input_axons"))


def test_coupled_demand_is_met_by_every_fitting_tiling(tiny):
    net = _view()
    lim = tiny.limits()
    cons = net.consumers()
    ncmax = {p.name: cost.max_channel_block(p, tiny) for p in net.mapped()}
    bounds = {p.name: cost.coupled_lower_bound(p, cons[p.name], ncmax, tiny)
              for p in net.mapped()}
    naive = {p.name: cost.lower_bound(p, cons[p.name], tiny) for p in net.mapped()}
    # the coupling is real on this network: some bound is above the demand-sum bound
    assert any(bounds[n]["cores"] > naive[n]["cores"] for n in bounds)
    rng = np.random.default_rng(0)
    tried = 0
    while tried < 60:
        tl = {}
        for p in net.mapped():
            C, H, W = p.shape
            tl[p.name] = cost.Tiling(p, rng.integers(1, C + 1), rng.integers(1, H + 1),
                                     rng.integers(1, W + 1))
        usage = {n: cost.tile_usage(t, cost.consumer_fanout(net.pops[n], cons[n], tl, tiny),
                                    tiny) for n, t in tl.items()}
        if not all(_fits(u, lim) for u in usage.values()):
            continue
        tried += 1
        for n, u in usage.items():
            d = bounds[n]["demand"]
            for r in ("neurons", "input_axons", "output_axons", "synapse_bits"):
                assert int(u[r].sum()) >= d[r], (n, r, int(u[r].sum()), d[r])
            if all(not lim[r] or int(u[r].max()) <= lim[r] for r in lim if r != "memory_bits"):
                assert tl[n].n_tiles >= bounds[n]["cores"]


def test_mapper_respects_both_bounds(tiny):
    net = _view()
    m = mapper.map_network(net, tiny, {}, "hala-point", 4, relays="off")
    assert mapper.cores_over_limits(m) == []
    for name, t in m.tilings.items():
        assert t.n_tiles >= m.coupled[name]["cores"] >= m.bounds[name]["cores"]
    assert m.coupled_lower_bound_cores >= m.lower_bound_cores


def test_producer_weight_lowers_total_cores(tiny):
    """Counting the producers' output axons when cutting a consumer never costs cores here
    (the detector: 19,785 -> 17,194 cores, docs/mapping.md)."""
    tot = {}
    for lam in (0.0, 2.0):
        net = _view()
        tot[lam] = sum(t.n_tiles for t in partition.partition(net, tiny, relays="off",
                                                                lam=lam).values())
    assert tot[2.0] <= tot[0.0]


def _structures(net0, prof, rng, n=12):
    """The network with random fan-in splits (any chunk per population), as the mapper's
    relays would make it."""
    import copy as _copy

    from nircompile.backends.loihi2_map import fanin
    for _ in range(n):
        net = _copy.deepcopy(net0)
        for p in [p for p in net.mapped() if p.role == "lif"]:
            cmax = max((g.c_in for g in p.groups if g.conv_groups == 1), default=0)
            if cmax >= 2 and rng.random() < 0.6:
                fanin.split_population(net, p.name, int(rng.integers(1, cmax)))
        yield net


@pytest.mark.parametrize("prof_name", ["tiny", "loihi1", "loihi2", "loihi2-optimistic"])
def test_relay_free_bound_holds_for_every_relay_structure(tiny, prof_name):
    """The bound of the network as given is below the coupled bound of every relay
    structure (random splits, and the mapper's own), hence below any mapping of them."""
    from nircompile.backends.loihi2_map.bounds import relay_free_bound
    prof = tiny if prof_name == "tiny" else profile.load(prof_name)
    net0 = _view()
    bound = relay_free_bound(net0, prof)["cores"]
    assert bound > 0
    rng = np.random.default_rng(1)
    for net in _structures(net0, prof, rng):
        assert bound <= sum(b["cores"] for b in mapper.coupled_bounds(net, prof).values())
    for relays in ("off", "auto"):
        try:
            m = mapper.map_network(_view(), prof, {}, "hala-point", 4,
                                   relays=relays)
        except partition.NoFit:
            continue
        assert bound <= m.coupled_lower_bound_cores <= m.n_cores


def test_population_axons_never_exceed_discrete():
    """Per tile, population axons (one per source pixel) never need more input or output
    axons than discrete ones (one per source neuron); other resources are the same. The
    shipped discrete-axon profile differs from loihi2 in that one constant only."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    pop = profile.load("loihi2-optimistic")
    disc = profile.load(str(root / "examples/profiles/loihi2_discrete_axons.json"))
    assert pop.population_axons and not disc.population_axons
    assert {k: v["value"] for k, v in pop.constants.items() if k != "population_axons"} == \
        {k: v["value"] for k, v in disc.constants.items() if k != "population_axons"}
    net = _view()
    cons = net.consumers()
    rng = np.random.default_rng(2)
    for _ in range(20):
        tl = {p.name: cost.Tiling(p, rng.integers(1, p.shape[0] + 1),
                                  rng.integers(1, p.shape[1] + 1),
                                  rng.integers(1, p.shape[2] + 1)) for p in net.mapped()}
        for n, t in tl.items():
            up = cost.tile_usage(t, cost.consumer_fanout(net.pops[n], cons[n], tl, pop), pop)
            ud = cost.tile_usage(t, cost.consumer_fanout(net.pops[n], cons[n], tl, disc), disc)
            for r in ("input_axons", "output_axons"):
                assert (up[r] <= ud[r]).all(), (n, r)
            assert up["input_axons"].min() > 0 and (up["output_axons"].min() > 0) == bool(cons[n])
            for r in ("neurons", "synapse_bits"):
                assert (up[r] == ud[r]).all()
