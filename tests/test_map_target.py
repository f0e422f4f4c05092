"""--target loihi2 run(ctx): artifact, report section, PNG, --fit, --strict."""

import json

import numpy as np
import pytest
import torch

from nircompile.api import run_target
from nircompile.backends.loihi2_map import fit as fitmod
from nircompile.context import RunContext
from nircompile.frontends.family import family_of
from nircompile.options import CompileOptions
from nircompile.outputs import OutputDir

from helpers.mapping import lower


def _ctx(tmp_path, name, **kw):
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.frontends.snntorch_fx import trace
    model = SpikingBEVDetector(width=0.125, input_size=32).eval()
    g = trace(model, (11, 32, 32))
    g.meta["source"] = {"kwargs": {"width": 0.125, "input_size": 32}}
    opts = CompileOptions(target="loihi2", profile=kw.get("profile", "loihi2"),
                          fit=kw.get("fit"), strict=True, json=True)
    x = np.random.default_rng(0).random((1, 11, 32, 32), dtype=np.float32)
    return RunContext(options=opts, graph=g, module=model, x=x,
                      timesteps=13, out=OutputDir(tmp_path / name), console=None,
                      family=family_of(model, g))


def test_run_writes_artifacts(tmp_path):
    files = []
    for name in ("r1", "r2"):
        ctx = _ctx(tmp_path, name)
        assert run_target(ctx) == 0
        ctx.out.commit()
        files.append((tmp_path / name / "mapping.json").read_bytes())
        sec = ctx.report["mapping"]
        assert (tmp_path / name / "core_map.png").stat().st_size > 1000
    assert files[0] == files[1]
    # the mapping's populations are those of the lowered network the run compiled
    from nircompile.lowered import build_network
    doc = json.loads(files[1])
    (res,) = ctx.compiled.values()
    lowered = build_network(res.graph)
    assert {p["name"] for p in doc["network"]["populations"] if p["role"] == "lif"} == \
        set(lowered.pops)
    t = sec["totals"]
    assert t["cores"] >= t["lower_bound_cores"] > 0 and t["chips"] >= 1
    assert {"within_core", "between_cores", "between_chips"} <= set(sec["traffic_per_step"])
    p = sec["performance"]
    assert p["fps"] > 0 and p["energy_per_frame_uJ"] > 0 and p["step_time_us"] > 0
    assert sum(r["cores"] for r in sec["layers"]) == t["cores"]
    # default profile: the totals follow Lava's predicted tiles; the own best is beside them
    e = sec["estimates"]
    assert sec["basis"] == e["basis"] == "lava"
    assert e["lava_predicted"]["cores"] == t["cores"] == sum(r["lava_cores"] for r in sec["layers"])
    assert 0 < e["own_best"]["cores"] <= t["cores"] and e["own_best"]["label"] != e["basis_label"]
    json.dumps(sec)  # JSON-serialisable


def test_fit_search(tmp_path, monkeypatch):
    monkeypatch.setattr(fitmod, "WIDTHS", (0.125, 0.25))
    ctx = _ctx(tmp_path, "fit", fit="oheo-gulch")
    monkeypatch.setattr(fitmod.fit, "__defaults__", ((0.125, 0.25), 256, 60.0))
    run_target(ctx)
    f = ctx.report["mapping"]["fit"]
    assert f["system"] == "oheo-gulch" and f["usable_cores"] == 120
    rows = {r["width"]: r for r in f["search"]}
    assert rows[0.125]["max_input_size"] >= rows[0.25]["max_input_size"] >= 16
    assert rows[0.125]["cores"] <= 120
    # the summary says what was found in words, never None
    assert "None" not in f["summary"] and "width 1.0 was not searched" in f["summary"]
    assert ("largest width fitting 64x64: 0.25" in f["summary"]) == (
        rows[0.25]["max_input_size"] >= 64)
    # the next size up does not fit (the same lowered family member at that frame size)
    from nircompile.backends.loihi2_map import profile
    from nircompile.lowered import build_network
    net = build_network(ctx.lower_member(ctx.family.graph(0.25, fitmod.BUILD_SIZE)))
    assert net.input_shape == (11, 64, 64)
    c = fitmod.cores_for(net, profile.load("loihi2"), rows[0.25]["max_input_size"] + 16)
    assert c is None or c > 120


def test_unknown_fit_system(tmp_path):
    from nircompile.errors import UserError
    with pytest.raises(UserError, match="not a system"):
        run_target(_ctx(tmp_path, "bad", fit="no-such-board"))


def test_full_width_detector_within_target_of_bound():
    """The target on the full-width detector (55,417,600 neurons, 320 x 320), compiled by the
    shared pipeline into the lowered network that ``nircompile FULL.pt --target loihi2
    --profile loihi2-optimistic`` maps (calibrated on a small crop: the mapping reads only
    geometry): the project's own partitioner (hardware limits) respects every limit and its
    cores are within 1.25x of the demand-sum lower bound (measured: 6,850 against 6,769,
    docs/mapping.md); Lava's compiler is predicted to need more (21,470 cores, the same
    mapping carries that prediction). Wall time is not asserted."""
    from nircompile.backends.loihi2_map import mapper, profile
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.frontends.snntorch_fx import trace
    torch.manual_seed(0)
    net = lower(trace(SpikingBEVDetector().eval(), (11, 320, 320)), timesteps=13,
                profile="loihi2-optimistic")
    assert sum(int(np.prod(p.shape)) for p in net.pops.values()) == 55_417_600
    m = mapper.map_network(net, profile.load("loihi2-optimistic"), {}, "hala-point", 13)
    assert m.basis == "search" and mapper.cores_over_limits(m) == []
    assert m.lower_bound_cores_unsplit <= m.n_cores <= 1.25 * m.lower_bound_cores_unsplit
    assert m.own_best_cores == m.n_cores < m.lava_cores
    assert (m.n_cores, m.lower_bound_cores_unsplit, m.lava_cores) == (6_850, 6_769, 21_470)


def test_lowered_network_at_another_input_shape():
    """``lowered.at_input_shape`` (what ``--fit`` maps at each size): the same network as
    lowering the graph at that size, simulated bit for bit alike, sharing every array; the
    original is unchanged; a Linear whose flattened input would change size is refused."""
    import copy

    from nircompile.backends.loihi2_sim import simulate
    from nircompile.ir.graph import GraphError
    from nircompile.lowered import at_input_shape, build_network

    from helpers.relays import lowered_graph
    from helpers.synth import random_graph
    g = lowered_graph()
    net = build_network(g)
    big = at_input_shape(net, (3, 16, 12))
    g2 = copy.deepcopy(g)
    g2.node("in").shape = (3, 16, 12)
    ref = build_network(g2)
    assert big.input_shape == (3, 16, 12) and net.input_shape == g.node("in").shape == (3, 8, 8)
    assert {n: p.shape for n, p in big.pops.items()} == {n: p.shape for n, p in ref.pops.items()}
    assert all(big.groups[n].node is net.groups[n].node for n in net.groups)
    x = np.random.default_rng(3).random((2, 3, 16, 12), dtype=np.float32)
    a = simulate(big, x, 5, engine="reference").spikes
    b = simulate(ref, x, 5, engine="reference").spikes
    assert a.keys() == b.keys() and all(np.array_equal(a[n], b[n]) for n in a)
    assert sum(int(v.sum()) for v in a.values()) > 0
    flat = build_network(random_graph(1))          # holds Flatten -> Linear
    with pytest.raises(GraphError):
        at_input_shape(flat, (flat.input_shape[0], 16, 16))
