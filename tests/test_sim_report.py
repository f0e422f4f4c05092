"""loihi2-sim accounting, energy model, bundle and target."""

import hashlib
import json

import numpy as np
import pytest

from nircompile.backends.loihi2_sim import (balance_delays, build_network, load_bundle,
                                            simulate, write_bundle)
from nircompile.backends.loihi2_sim.accounting import account
from nircompile.backends.loihi2_sim.energy import (PAPER_RATES_FILE, counted_model, load_rates,
                                                   paper_model)
from nircompile.backends.loihi2_sim.fast import fanout
from nircompile.lowered import block_of
from helpers.synth import random_frame, random_graph
from nircompile.reports.static import layer_counts


def test_paper_energy_reproduced_from_paper_rates():
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.examples.bev_detector.model import block_of as det_block
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.reports.static import static_report
    g = trace(SpikingBEVDetector(), (11, 320, 320))
    g.meta["blocks"] = {n: det_block(n) or n for n in g.names()}
    rep = static_report(g)
    pm = paper_model({b: v["macs_paper"] for b, v in rep["blocks"].items()},
                     load_rates(PAPER_RATES_FILE), 13)
    assert round(pm["e_snn_uj"], 2) == 95170.43
    assert round(pm["e_cnn_uj"], 2) == 316935.02
    assert round(pm["ratio"], 2) == 3.33
    assert not pm["blocks_without_rate"]
    printed = json.loads(PAPER_RATES_FILE.read_text())["_printed"]
    assert round(paper_model({b: v["macs_paper"] for b, v in rep["blocks"].items()},
                             printed, 13)["e_snn_uj"]) == 95173


def test_fanout_sums_to_connections_and_events_count():
    g = random_graph(2)
    net = build_network(g)
    for name, grp in net.groups.items():
        _, conns = layer_counts(grp.node, grp.in_shape, grp.out_shape)
        r, c, per = fanout(grp)
        n_in = grp.in_shape[0] if r is not None else int(np.prod(grp.in_shape))
        total = (int(r.sum() * c.sum()) if r is not None else 1) * per * n_in
        assert total == conns, name
    x = random_frame(g, 1)
    res = simulate(g, x, 3)
    acc = account(net, res)
    assert acc["totals"]["graded_macs"] == res.counts["groups"]["stem.conv"]["events"]
    assert acc["totals"]["synaptic_events"] > 0
    cm = counted_model(acc, 1)
    assert cm["e_snn_uj"] > 0 and cm["e_cnn_uj"] > 0


def test_split_group_names_map_to_original_block():
    blocks = {"db1.pool.conv": "DB1", "ub1_2.conv.conv": "UB1_2"}
    assert block_of(blocks, "db1.pool.conv[stem.lif]") == "DB1"
    assert block_of(blocks, "ub1_2.conv.conv#2") == "UB1_2"


def test_bundle_byte_identical_and_rebuilds_exactly(tmp_path):
    g = random_graph(4)
    balance_delays(g)
    write_bundle(g, tmp_path / "a")
    write_bundle(g, tmp_path / "b")
    for f in ("network.json", "weights.npz"):
        assert hashlib.sha256((tmp_path / "a" / f).read_bytes()).digest() == \
            hashlib.sha256((tmp_path / "b" / f).read_bytes()).digest()
    doc = json.loads((tmp_path / "a" / "network.json").read_text())
    assert {"populations", "synapse_groups", "input", "outputs"} <= set(doc)
    g2 = load_bundle(tmp_path / "a")
    x = random_frame(g, 2)
    for sch in ("aligned", "pipelined"):
        a = simulate(g, x, 3, sch, engine="reference", record_vmem=True)
        b = simulate(g2, x, 3, sch, record_vmem=True)
        for n in a.spikes:
            np.testing.assert_array_equal(a.spikes[n], b.spikes[n])
            np.testing.assert_array_equal(a.vmem[n], b.vmem[n])
        assert a.counts == b.counts


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    torch.manual_seed(0)
    kw = {"width": 0.25, "input_size": 32, "timesteps": 3}
    m = SpikingBEVDetector(**kw)
    p = tmp_path_factory.mktemp("ckpt") / "det.pt"
    torch.save({"arch": "nircompile.examples.bev_detector.model:SpikingBEVDetector",
                "kwargs": kw, "state_dict": m.state_dict(), "input_shape": [11, 32, 32],
                "timesteps": 3}, p)
    return p


def test_target_aligned_report_files_and_parity_exit(checkpoint, tmp_path):
    from nircompile.cli import main
    out = tmp_path / "o"
    code = main([str(checkpoint), "--target", "loihi2-sim", "-o", str(out), "--json",
                 "--save-spikes", "--parity-threshold", "1.0",
                 "--firing-rates", str(PAPER_RATES_FILE)])
    assert code == 3
    rep = json.loads((out / "report.json").read_text())
    for k in ("layers", "totals", "energy", "parity", "schedule", "groups", "blocks"):
        assert k in rep, k
    assert rep["parity"]["passed"] is False
    assert rep["schedule"]["depth"] == 23
    assert rep["simulation"]["neuron_kernel"] == "numba"
    assert not any("torch ops" in w for w in rep["warnings"])
    row = rep["layers"][0]
    for k in ("name", "firing_rate", "synaptic_events", "macs_paper", "connections",
              "saturations"):
        assert k in row
    assert {"float_groupnorm", "float_folded"} <= set(rep["parity"]["references"])
    assert "keypoints" in rep["parity"]["references"]["float_folded"]
    assert rep["energy"]["paper_model"]["rates_source"].startswith("--firing-rates")
    with np.load(out / "spikes.npz") as z:
        assert z["stem.lif"].shape == (3, 1, 4, 32, 32) and z["stem.lif"].dtype == np.uint8
    g = load_bundle(out)
    assert len(build_network(g).pops) == 27


def test_target_pipelined(checkpoint, tmp_path):
    from nircompile.cli import main
    out = tmp_path / "p"
    code = main([str(checkpoint), "--target", "loihi2-sim", "-o", str(out), "--json",
                 "--schedule", "pipelined", "--parity-threshold", "0.5"])
    assert code == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["schedule"]["steps_per_frame"] == 3 + 23
    assert rep["parity"]["passed"] is True


def test_streamed_parity_equals_whole_run_comparison():
    """Parity compares the float reference step by step; it equals comparing whole runs."""
    from nircompile.backends.loihi2_sim import simulate
    from nircompile.backends.loihi2_sim.parity import parity_report
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.executor import run_float
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.passes.fidelity import fidelity_report, keypoint_layer
    from nircompile.passes.pipelines import compile_graph
    import torch
    torch.manual_seed(0)
    g = trace(SpikingBEVDetector(width=0.125, input_size=32), (11, 32, 32))
    x = np.random.default_rng(0).random((1, 11, 32, 32), dtype=np.float32)
    res = compile_graph(g, calib=None, x_default=x, timesteps=3)
    sim = simulate(res.graph, x, 3).spikes
    outs = [n for n in sim if n.endswith(".b.lif")]
    rep = parity_report(sim, g, None, x, 3, outs, None)
    whole = fidelity_report(run_float(g, x, 3).spikes, sim, outs, keypoint_layer(g))
    got = rep["references"]["float_groupnorm"]
    assert got["per_layer"] == whole["per_layer"] and got["summary"] == whole["summary"]
    assert got.get("keypoints") == whole.get("keypoints")
