"""The ``balance-delays`` pass (nircompile/passes/delays.py): executed before and after, run
by the pass manager in the loihi2-sim pipelined flow, seen by --stop-after and --dump-ir."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zoo
from helpers.snn import save_checkpoint
from helpers.synth import random_frame, random_graph

from nircompile.backends.loihi2_sim import balance_delays, build_network, simulate
from nircompile.cli import main
from nircompile.errors import UserError
from nircompile.ir import from_json
from nircompile.passes import PassError, PassManager
from nircompile.passes.delays import BalanceDelays
from nircompile.passes.pipelines import compile_graph

T = 4


@pytest.mark.parametrize("seed", [3, 21])
def test_pass_makes_pipelined_equal_aligned_shifted_by_depth(seed):
    """Execute before and after: the aligned run of the graph before the pass equals, for
    every population, the pipelined run of the graph after it, shifted by its depth."""
    before = random_graph(seed)
    x = random_frame(before, 2, seed)
    aligned = simulate(before, x, T, engine="reference", record_vmem=True)
    p = BalanceDelays()
    pm = PassManager([p])
    after = pm.run(before.copy())
    assert pm.passes_run == ["balance-delays"] and pm.records[0].changed
    pipe = simulate(after, x, T, schedule="pipelined", engine="reference", record_vmem=True)
    lat = p.report["latency"]
    assert pipe.steps == T + p.report["depth"] and p.report["depth"] == max(lat.values())
    for n in aligned.spikes:
        d = lat[n]
        np.testing.assert_array_equal(pipe.spikes[n][d:d + T], aligned.spikes[n], err_msg=n)
        np.testing.assert_array_equal(pipe.vmem[n][d:d + T], aligned.vmem[n], err_msg=n)
        assert not pipe.spikes[n][:d].any()
    net = build_network(after)
    for g, grp in net.groups.items():      # all paths into a population arrive together
        if not grp.recurrent:
            src = 0 if grp.src == net.input else lat[grp.src]
            assert src + 1 + grp.delay == lat[grp.target], g


def test_pass_protocol_changed_and_idempotent():
    g = random_graph(21)
    p = BalanceDelays()
    g, changed = p(g)
    assert changed and p.report["balanced"]
    assert p.report["max_delay_used"] == max(p.report["delays"].values())
    g2, changed2 = BalanceDelays()(g.copy())
    assert not changed2
    assert {n: getattr(g2.node(n), "delay", None) for n in g2.g.nodes} == \
        {n: getattr(g.node(n), "delay", None) for n in g.g.nodes}
    # the function and the pass agree (the loihi2-sim API re-exports the function)
    assert balance_delays(random_graph(21)) == p.report


def test_requires_a_quantized_graph():
    g = random_graph(3)
    for n in build_network(g).groups:
        node = g.node(n)
        if hasattr(node, "weight_mant") and not n.endswith(".recurrent"):
            node.weight_mant = None
            break
    with pytest.raises(PassError, match="requires a quantized graph"):
        PassManager([BalanceDelays()]).run(g)


def test_delay_above_the_profile_field_is_refused():
    g = random_graph(21)
    need = balance_delays(g.copy())["max_delay_used"]
    assert need >= 1
    with pytest.raises(UserError, match="delay balancing needs delays above"):
        BalanceDelays(max_delay=need - 1)(g)


@pytest.fixture(scope="module")
def skip_model(tmp_path_factory):
    """ConcatAdd: concat/add skips, so balancing sets non-zero delays."""
    d = tmp_path_factory.mktemp("delays")
    torch.manual_seed(0)
    path = save_checkpoint(zoo.ConcatAdd().eval(), d / "m.pt", (2, 8, 8), 3,
                           arch="zoo:ConcatAdd")
    return d, path


def _graph_and_frame(path):
    from nircompile.api import load_model
    from nircompile.options import CompileOptions
    loaded = load_model(path, CompileOptions())
    x = np.random.default_rng(0).random((1, 2, 8, 8), dtype=np.float32)
    return loaded.graph, x


def test_flow_runs_the_pass_in_the_manager(skip_model, tmp_path):
    _, path = skip_model
    g, x = _graph_and_frame(path)
    res = compile_graph(g, calib=None, x_default=x, timesteps=3, flow=("balance-delays",),
                        stop_after="balance-delays", dump_ir=tmp_path)
    assert res.passes_run[-3:] == ["check-lowered", "quantize", "balance-delays"]
    rep = res.report["flow"]["balance-delays"]
    assert rep["max_delay_used"] >= 1
    dumped = sorted(tmp_path.glob("*_balance-delays.json"))
    assert len(dumped) == 1
    ir = from_json(dumped[0].read_text())
    for gname, delay in rep["delays"].items():
        assert ir.node(gname).delay == delay
    # without the flow: no such pass, and the same graph otherwise
    plain = compile_graph(g, calib=None, x_default=x, timesteps=3)
    assert "balance-delays" not in plain.passes_run
    legacy = plain.graph.copy()
    assert balance_delays(legacy) == rep
    with pytest.raises(UserError, match="stop-after"):
        compile_graph(g, calib=None, x_default=x, timesteps=3, stop_after="balance-delays")


def test_cli_stop_after_balance_delays_dumps_the_delays(skip_model, capsys):
    d, path = skip_model
    base = [str(path), "--target", "loihi2-sim", "--schedule", "pipelined", "--json"]
    assert main(base + ["-o", str(d / "full")]) == 0
    full = json.loads((d / "full" / "report.json").read_text())
    assert main(base + ["-o", str(d / "stop"), "--stop-after", "balance-delays",
                        "--dump-ir", str(d / "ir")]) == 0
    capsys.readouterr()
    stop = json.loads((d / "stop" / "report.json").read_text())
    for k in ("max_delay_used", "delays", "steps_per_frame", "depth", "output_depth"):
        assert stop["schedule"][k] == full["schedule"][k], k
    sched = full["schedule"]
    assert sched["max_delay_used"] >= 1 and sched["delays"]
    assert sched["steps_per_frame"] == full["timesteps"] + sched["depth"]
    assert [p["name"] for p in full["passes"]["passes"]][-2:] == ["balance-delays",
                                                                   "check-limits"]
    assert [p["name"] for p in stop["passes"]["passes"]][-1] == "balance-delays"
    (dump,) = sorted((d / "ir").glob("*_balance-delays.json"))
    ir = from_json(dump.read_text())
    assert {n: ir.node(n).delay for n in sched["delays"]} == sched["delays"]
    assert all(ir.node(n).start_offset >= 1 for n in ir.lif_names())
    # the same numbers as balancing the aligned compile result outside the pipeline
    g, x = _graph_and_frame(path)
    legacy = balance_delays(compile_graph(g, calib=None, x_default=x, timesteps=3).graph)
    assert sched["max_delay_used"] == legacy["max_delay_used"]
    assert sched["delays"] == {k: v for k, v in legacy["delays"].items() if v}


def test_cli_stop_before_the_flow_or_outside_it(skip_model, capsys):
    d, path = skip_model
    rc = main([str(path), "--target", "loihi2-sim", "--schedule", "pipelined", "-o",
               str(d / "early"), "--stop-after", "quantize"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "balance-delays" in err[0], err
    rc = main([str(path), "--target", "loihi2-sim", "-o", str(d / "aligned"), "--stop-after",
               "balance-delays"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not a pass of this pipeline" in err[0], err
