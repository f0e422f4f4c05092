"""mapping.json: every core within every limit, recomputed from the artifact alone by an
independent brute-force checker; byte-identical across runs; lower bounds hold."""

import json

import pytest

from nircompile.backends.loihi2_map import artifact, mapper, profile
from nircompile.lowered import build_network

from helpers.mapping import lower
from helpers.relays import lowered_graph


def _axis_inputs(a, o0, o1):
    """Input indices read by outputs o0..o1-1 and the tap count (explicit loops)."""
    seen, taps = set(), 0
    for o in range(o0, o1):
        for m in range(a["k"]):
            if not a["transposed"]:
                i = a["s"] * o + a["d"] * m - a["p"]
                if 0 <= i < a["n_in"]:
                    seen.add(i); taps += 1  # noqa: E702
            else:
                for i in range(a["n_in"]):
                    if a["s"] * i + a["d"] * m - a["p"] == o:
                        seen.add(i); taps += 1  # noqa: E702
    return seen, taps


def brute_usage(doc):
    K = {k: v["value"] for k, v in doc["profile"]["constants"].items()}
    groups = {p["name"]: p["groups"] for p in doc["network"]["populations"]}
    cores = doc["cores"]
    out = {}
    for c in cores:
        (c0, c1), (y0, y1), (x0, x1) = c["channels"], c["rows"], c["cols"]
        n = (c1 - c0) * (y1 - y0) * (x1 - x0)
        ax_in = syn = 0
        for g in groups[c["population"]]:
            G, cin = g["conv_groups"], g["src_c1"] - g["src_c0"]
            opg, ipg = g["c_out"] // G, cin // G
            chans = {co // opg for co in range(c0, c1)}
            sy, ty = _axis_inputs(g["ay"], y0, y1)
            sx, tx = _axis_inputs(g["ax"], x0, x1)
            pop = K.get("population_axons") and g["kind"] in ("conv", "convt", "pool")
            ax_in += (1 if pop else len(chans) * ipg) * len(sy) * len(sx)
            bits = K["weight_bits"] + (K["delay_bits"] if g["delay"] else 0)
            stored = ((c1 - c0) * ipg * g["ay"]["k"] * g["ax"]["k"]
                      if K["conv_weight_sharing"] else (c1 - c0) * ipg * ty * tx)
            syn += stored * bits
        ax_out = 0
        for d in cores:
            for g in groups[d["population"]]:
                if g["src"] != c["population"]:
                    continue
                G, cin = g["conv_groups"], g["src_c1"] - g["src_c0"]
                opg, ipg = g["c_out"] // G, cin // G
                read = {g["src_c0"] + j * ipg + q for co in range(*d["channels"])
                        for j in [co // opg] for q in range(ipg)}
                sy, _ = _axis_inputs(g["ay"], *d["rows"])
                sx, _ = _axis_inputs(g["ax"], *d["cols"])
                nch = len(read & set(range(c0, c1)))
                if K.get("population_axons") and g["kind"] in ("conv", "convt", "pool"):
                    nch = min(nch, 1)   # one axon per source pixel, the channel as atom
                ax_out += nch * len(sy & set(range(y0, y1))) * len(sx & set(range(x0, x1)))
        out[c["core"]] = {"neurons": n, "input_axons": ax_in, "output_axons": ax_out,
                          "synapse_bits": syn}
    return out


@pytest.fixture(scope="module")
def small_net():
    """The lowered network of a small detector, compiled as ``--target loihi2`` does."""
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.frontends.snntorch_fx import trace
    return lower(trace(SpikingBEVDetector(width=0.125, input_size=32), (11, 32, 32)), 13)


def _map(net, prof, tmp_path, name):
    m = mapper.map_network(net, prof, {}, "hala-point", 13)
    p = tmp_path / f"{name}.json"
    artifact.write_mapping(m, p)
    return m, p


@pytest.mark.parametrize("prof_name", ["loihi1", "loihi2", "loihi2-optimistic"])
def test_every_core_within_limits(small_net, tmp_path, prof_name):
    prof = profile.load(prof_name)
    m, p = _map(small_net, prof, tmp_path, "a")
    doc = json.loads(p.read_text())
    lim = doc["limits"]
    brute = brute_usage(doc)
    assert len(doc["cores"]) == m.n_cores == doc["totals"]["cores"]
    for c in doc["cores"]:
        for r, v in brute[c["core"]].items():
            assert v == c["usage"][r], (c["core"], c["population"], r)
            assert lim[r] is None or v <= lim[r], (c["core"], r, v, lim[r])
    assert artifact.verify(doc) == []
    # cores sit on usable mesh positions, one tile each, chips hold <= usable_cores
    chips = {}
    for c in doc["cores"]:
        chips[c["chip"]] = chips.get(c["chip"], 0) + 1
    assert max(chips.values()) <= prof.usable_cores
    # achieved never below the lower bound
    for name, t in m.tilings.items():
        assert t.n_tiles >= m.bounds[name]["cores"]


def test_lowered_graph_and_determinism(tmp_path):
    prof = profile.load("loihi2")
    net = build_network(lowered_graph())
    _, p1 = _map(net, prof, tmp_path, "one")
    _, p2 = _map(net, prof, tmp_path, "two")
    assert p1.read_bytes() == p2.read_bytes()
    doc = json.loads(p1.read_text())
    assert artifact.verify(doc) == []
    d = next(p for p in doc["network"]["populations"] if p["name"] == "d")
    assert [gr["src"] for gr in d["groups"]] == ["a", "c"]      # two groups into one LIF


def test_verify_catches_a_violation(small_net, tmp_path):
    prof = profile.load("loihi1")
    _, p = _map(small_net, prof, tmp_path, "v")
    doc = json.loads(p.read_text())
    doc["cores"][0]["rows"][1] += 1      # tile grows: usage no longer matches / coverage
    assert artifact.verify(doc)
