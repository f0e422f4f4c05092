"""The ``lava`` partitioner (default loihi2 profile) against Lava's published core counts,
and the rules it is built from (``backends/loihi2_map/lava.py``)."""

import importlib.util
from pathlib import Path

import pytest
import snntorch as snn
import torch
from torch import nn

from nircompile.backends.loihi2_map import lava, mapper, profile
from nircompile.frontends.snntorch_fx import trace

from helpers.mapping import lower

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("map_vs_lava",
                                                  ROOT / "benchmarks" / "map_vs_lava.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def prof():
    return profile.load("loihi2")


def test_every_public_network_within_issue_target(bench, prof):
    """The criterion (10 % or 1 core, per network and in total), and per layer the
    core counts measured today (every layer but Oxford's first matches Lava's)."""
    rows = bench.run(prof, None, own=False)
    assert all(bench.passes(r["predicted"], r["lava"]) for r in rows)
    lava_total = sum(r["lava"] for r in rows)
    pred_total = sum(r["predicted"] for r in rows)
    assert bench.passes(pred_total, lava_total) and lava_total == 719
    for r in rows:
        for x in r["layers"]:
            if (r["network"], x["layer"]) != ("Oxford 200-256-200", "dense1"):
                assert x["cores"] == x["lava_cores"], (r["network"], x)


def test_rules(bench, prof):
    lim = lava.budgets(prof)
    net = bench.NETWORKS["PilotNet SDNN"]()
    _, info = lava.partition(net, prof)
    # strict budget: 32 (power-of-two width) x 2 x 64 = 4,096 neurons is split again
    assert info["conv5"]["tile_whc"] == [16, 2, 64] and info["conv5"]["cost"]["neurons"] < 4096
    # dense: 1 -> 6 -> 12 cores, bound by synaptic memory
    assert info["dense1"]["cores"] == 12 and info["dense1"]["binding"] == "synapse_units"
    assert all(c < lim[k] for i in info.values() for k, c in i["cost"].items())
    # conv channels halved for synaptic memory first (YOLO-KP: 64 channels over 256 inputs)
    _, yi = lava.partition(bench.NETWORKS["YOLO-KP SDNN"](), prof)
    assert yi["conv7"]["tile_whc"][2] == 64 and yi["conv8"]["tile_whc"][2] == 256


def _mlp(sizes):
    layers = []
    for a, b in zip(sizes, sizes[1:]):
        layers += [nn.Linear(a, b), snn.Leaky(beta=0.9, init_hidden=True)]
    return nn.Sequential(*layers).eval()


@pytest.mark.parametrize("sizes,lava_cores", [((784, 128, 64, 10), 5), ((200, 256, 200), 5)])
def test_traced_mlp_through_the_mapper(prof, sizes, lava_cores):
    """The new-user case: small dense networks traced from snnTorch. The mapping's
    cores follow the Lava prediction; the own partitioner's best is reported beside it."""
    torch.manual_seed(0)
    net = lower(trace(_mlp(sizes), (sizes[0],)))
    m = mapper.map_network(net, prof, {}, "oheo-gulch", 4)
    assert m.basis == "lava" and m.n_cores == m.lava_cores
    assert abs(m.n_cores - lava_cores) <= 1
    assert 0 < m.own_best_cores < m.n_cores
    opt = mapper.map_network(net, profile.load("loihi2-optimistic"), {}, "oheo-gulch", 4)
    assert opt.basis == "search" and opt.n_cores == m.own_best_cores
    assert opt.lava_cores == m.lava_cores


def test_fan_in_beyond_lavas_budget(prof):
    """A dense layer reading 20,000 inputs exceeds Lava's budgets (16,000 input axons, 12,000
    synapse-memory units per core) even for one neuron: under the default profile the mapping
    says so (one line, for the target's warning) and is this project's partitioner's, with
    fan-in relays, within the profile's limits; the optimistic profile maps it the same way."""
    torch.manual_seed(0)
    net = lower(trace(_mlp((20000, 16)), (20000,)))
    d = mapper.map_network(net, prof, {}, "oheo-gulch", 4)
    msg = d.lava["_unmappable"]["message"]
    assert "predicted not to map" in msg and "20,000" in msg and "\n" not in msg
    assert d.basis == "search" and d.n_cores > 0 and d.lava_cores == 0
    assert any(p.role == "relay" for p in d.net.pops.values())
    assert not mapper.cores_over_limits(d)
    m = mapper.map_network(net, profile.load("loihi2-optimistic"), {}, "oheo-gulch", 4)
    assert m.n_cores > 0 and m.lava_cores == 0 and "_unmappable" in m.lava


def test_target_loihi2_succeeds_where_lava_is_predicted_to_refuse(tmp_path):
    """``--target loihi2`` with the default profile on that layer: exit 0, the own
    partitioner's mapping, and a warning naming the population Lava would refuse."""
    import numpy as np

    import nircompile
    torch.manual_seed(0)
    model = _mlp((20000, 16))
    x = np.random.default_rng(0).random((1, 20000), dtype=np.float32)
    res = nircompile.compile(model, target="loihi2", x=x, outdir=tmp_path / "o",
                             timesteps=2, input_shape=(20000,))
    rep = res.report
    w = [m for m in rep["warnings"] if "Lava's compiler is predicted not to map" in m]
    assert w and "fan-in relays" in w[0]
    assert rep["mapping"]["totals"]["cores"] > 0
    assert rep["mapping"]["totals"]["relay_populations"] > 0
