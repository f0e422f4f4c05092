"""Bit widths from the profile: the quantizer, the lowered network, the reference simulator,
the ONNX export and the bundle use the widths ``--profile`` declares (nircompile.intsem
BitWidths); the fast engine (both neuron kernels, every synapse method) equals the reference
at the declared widths."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import zoo
from helpers.onnx_run import run_onnx
from helpers.snn import save_checkpoint
from helpers.synth import random_frame, random_graph

from nircompile.backends.loihi2_sim import (load_bundle,
                                            simulate, write_bundle)
from nircompile.backends.loihi2_sim.fast import FastSimulator
from nircompile.backends.onnx_export import build_model
from nircompile.cli import main
from nircompile.errors import UserError
from nircompile.frontends.snntorch_fx import trace
from nircompile.intsem import LOIHI2, BitWidths
from nircompile.ir import LIF, Conv2d, Graph, Input, LIFQuant, Output
from nircompile.lowered import WIDTHS_META, build_network
from nircompile.passes.limits import load_profile
from nircompile.passes.pipelines import compile_graph

T = 3
NARROW = {"state_bits": 20, "weight_bits": 6}


def _widths(**kw) -> BitWidths:
    return BitWidths(**{**LOIHI2.as_dict(), **kw})


def _profile(path, **constants):
    raw = json.loads(json.dumps(load_profile("loihi2").raw))
    for k, v in constants.items():
        raw["constants"][k] = {"value": v, "assumption": True, "note": "test width"}
    path.write_text(json.dumps(raw))
    return path


def _drive_graph(widths: BitWidths) -> Graph:
    """Input (1, 1, 1) -> two 1x1 convs (mantissa 31, exponents 0 and 1) -> two integrating
    populations (dv = 0, du = 4095: ``u = a << 6``) that never fire (largest threshold)."""
    g = Graph(meta={WIDTHS_META: widths.as_dict()})
    g.add("input", Input(shape=(1, 1, 1), encoding_bits=8))
    for name, e in (("sat", 0), ("wrap", 1)):
        g.add(f"{name}.conv", Conv2d(weight=np.zeros((1, 1, 1, 1), np.float32),
                                     weight_mant=np.full((1, 1, 1, 1), 31, np.int8),
                                     weight_exp=e), ["input"])
        g.add(name, LIF(beta=np.float32(1.0), threshold=np.float32(1.0), reset="subtract",
                        quant=LIFQuant(du=widths.decay_one - 1, dv=0,
                                       vth_mant=np.array([widths.vth_max], np.int64),
                                       bias_mant=np.zeros(1, np.int64), bias_exp=0,
                                       scale=np.ones(1))), [f"{name}.conv"])
        g.add(f"out.{name}", Output(), [name])
    g.check()
    return g


def test_reference_saturates_and_wraps_at_the_declared_width():
    """a = 31 * 255 (<< 1 for ``wrap``), u = a << 6: 505,920 and 1,011,840 per step. With
    state_bits 20, v of ``sat`` saturates at 2**19 - 1 and u of ``wrap`` wraps to
    1,011,840 - 2**20; with the default 24 bits neither happens."""
    x = np.ones((1, 1, 1, 1), np.float32)
    narrow = simulate(_drive_graph(_widths(state_bits=20)), x, T, engine="reference",
                      record_vmem=True)
    v = {n: narrow.vmem[n][:, 0, 0, 0, 0].tolist() for n in ("sat", "wrap")}
    assert v["sat"] == [505_920, 2 ** 19 - 1, 2 ** 19 - 1]
    assert v["wrap"] == [-36_736 * k for k in (1, 2, 3)]
    assert narrow.counts["pops"]["sat"]["saturations"] == 2
    assert narrow.counts["pops"]["wrap"]["wraps"] == 3
    wide = simulate(_drive_graph(LOIHI2), x, T, engine="reference", record_vmem=True)
    assert wide.vmem["sat"][:, 0, 0, 0, 0].tolist() == [505_920 * k for k in (1, 2, 3)]
    assert wide.vmem["wrap"][:, 0, 0, 0, 0].tolist() == [1_011_840 * k for k in (1, 2, 3)]
    assert wide.counts["pops"]["wrap"]["wraps"] == 0
    # the fast engine takes the same widths
    for kernel in ("numba", "torch"):
        fast = FastSimulator(build_network(_drive_graph(_widths(state_bits=20))),
                             neuron_kernel=kernel).run(x, T, record_vmem=True)
        for n in narrow.vmem:
            np.testing.assert_array_equal(fast.vmem[n], narrow.vmem[n], err_msg=n)
        assert fast.counts == narrow.counts


def _narrowed(seed: int, widths: BitWidths) -> Graph:
    g = random_graph(seed, hot=True)
    for grp in build_network(g).groups.values():
        m = np.asarray(grp.node.weight_mant)
        grp.node.weight_mant = np.clip(m, widths.weight_mant_min,
                                       widths.weight_mant_max).astype(m.dtype)
    g.meta[WIDTHS_META] = widths.as_dict()
    return g


@pytest.mark.parametrize("seed", [1, 6])
def test_onnx_equals_the_reference_with_the_declared_widths(seed):
    w = _widths(**NARROW)
    g = _narrowed(seed, w)
    x = random_frame(g, 2, seed)
    ref = simulate(g, x, 4, engine="reference", record_vmem=True)
    assert sum(c["saturations"] for c in ref.counts["pops"].values()) > 0
    spikes, vmem, _ = run_onnx(build_model(g), g, x, 4)
    for n in ref.spikes:
        np.testing.assert_array_equal(spikes[n], ref.spikes[n], err_msg=n)
        assert np.abs(vmem[n]).max() <= w.v_max
    # the same graph simulated as 24-bit differs: the widths are used, not constants
    wide = g.copy()
    wide.meta[WIDTHS_META] = LOIHI2.as_dict()
    ref24 = simulate(wide, x, 4, engine="reference", record_vmem=True)
    assert any(not np.array_equal(ref24.vmem[n], ref.vmem[n]) for n in ref.vmem)


def test_onnx_refuses_widths_it_cannot_hold():
    g = _drive_graph(_widths(weight_bits=10))
    with pytest.raises(UserError, match="weight_bits 10"):
        build_model(g)


@pytest.fixture(scope="module")
def narrow_profile(tmp_path_factory):
    d = tmp_path_factory.mktemp("widths")
    return d, _profile(d / "narrow.json", **NARROW)


def _conv_linear():
    torch.manual_seed(0)
    return zoo.ConvLinear().eval()


def test_quantizer_takes_the_profile_widths(narrow_profile):
    _, prof = narrow_profile
    g = trace(_conv_linear(), (2, 8, 8))
    x = np.random.default_rng(0).random((2, 2, 8, 8), dtype=np.float32) * 2
    res = compile_graph(g, calib=x, x_default=x[:1], timesteps=T, profile=prof)
    w = _widths(**NARROW)
    q = res.graph
    assert q.meta[WIDTHS_META] == w.as_dict()
    net = build_network(q)
    assert net.bits == w
    mants = [np.asarray(grp.node.weight_mant) for grp in net.groups.values()]
    assert all(m.min() >= -32 and m.max() <= 31 for m in mants)
    assert max(int(np.abs(m).max()) for m in mants) == 31       # the full 6-bit range
    assert not [v for v in res.violations if v["check"] == "weight_bits"]
    rep = res.report["quantization"]
    assert rep["bit_widths"] == w.as_dict()
    assert rep["headroom_definition"].startswith("2**19 ")
    default = compile_graph(g, calib=x, x_default=x[:1], timesteps=T)
    assert WIDTHS_META in default.graph.meta and "bit_widths" not in \
        default.report["quantization"]
    # the 20-bit range gives a 16x smaller scale than 24 bits (both capped by the membrane)
    s20 = max(p["scale_max"] for p in rep["populations"].values())
    s24 = max(p["scale_max"] for p in default.report["quantization"]["populations"].values())
    assert s20 < s24 / 8
    sim = simulate(q, x, T, engine="reference", record_vmem=True)
    assert max(int(np.abs(v).max()) for v in sim.vmem.values()) <= w.v_max
    spikes, _, _ = run_onnx(build_model(q), q, x, T)
    for n in sim.spikes:
        np.testing.assert_array_equal(spikes[n], sim.spikes[n], err_msg=n)


@pytest.mark.parametrize("widths", [dict(state_bits=20, decay_bits=10),
                                    dict(state_bits=20, weight_bits=10, decay_bits=10),
                                    dict(state_bits=28, state_shift=4, weight_bits=6)])
@pytest.mark.parametrize("kernel", ["numba", "torch"])
def test_fast_engine_equals_the_reference_at_other_widths(widths, kernel):
    """Random hot graphs narrowed to the widths (mantissas clipped; 10-bit weights leave the
    int8 synapse methods out): both neuron kernels equal the reference, spikes, vmem and
    counts, in both schedules of the fast engine."""
    w = _widths(**widths)
    for seed in (1, 6):
        g = _narrowed(seed, w)
        if w.weight_bits > 8:          # mantissas beyond int8: the int8 methods drop out
            for grp in build_network(g).groups.values():
                m = np.asarray(grp.node.weight_mant).astype(np.int16) * 4
                grp.node.weight_mant = np.clip(m, w.weight_mant_min, w.weight_mant_max)
        net = build_network(g)
        x = random_frame(g, batch=2, seed=seed)
        ref = simulate(g, x, 4, engine="reference", record_vmem=True)
        for layered in (True, False):
            sim = FastSimulator(net, neuron_kernel=kernel, layered=layered)
            if w.weight_bits > 8:
                assert not {"qconv", "qconv_split", "qconvt", "intmm"} & {
                    k.method for k in sim.kernels.values() if k.wm.size and (
                        k.wm.min() < -128 or k.wm.max() > 127)}
            res = sim.run(x, 4, record_vmem=True)
            for n in ref.spikes:
                np.testing.assert_array_equal(res.spikes[n], ref.spikes[n], err_msg=n)
                np.testing.assert_array_equal(res.vmem[n], ref.vmem[n], err_msg=n)
            assert res.counts == ref.counts
            plain = sim.run(x, 4)          # no readout: the int32 plain kernel
            for n in ref.spikes:
                np.testing.assert_array_equal(plain.spikes[n], ref.spikes[n], err_msg=n)
            assert plain.counts == ref.counts


def test_bundle_keeps_the_widths(tmp_path):
    w = _widths(state_bits=20, weight_bits=10)
    g = _drive_graph(w)
    g.node("wrap.conv").weight_mant = np.full((1, 1, 1, 1), 300, np.int16)
    write_bundle(g, tmp_path)
    doc = json.loads((tmp_path / "network.json").read_text())
    assert doc["bit_widths"] == w.as_dict()
    assert {r["weight"]["dtype"] for r in doc["synapse_groups"]} == {"int16"}
    g2 = load_bundle(tmp_path)
    assert build_network(g2).bits == w
    x = np.ones((1, 1, 1, 1), np.float32)
    a = simulate(g, x, T, engine="reference", record_vmem=True)
    b = simulate(g2, x, T, engine="reference", record_vmem=True)
    for n in a.vmem:
        np.testing.assert_array_equal(a.vmem[n], b.vmem[n])
    doc["bit_widths"]["state_bits"] = "wide"
    (tmp_path / "network.json").write_text(json.dumps(doc))
    with pytest.raises(UserError, match="bit_widths"):
        load_bundle(tmp_path)


def test_cli_loihi2_sim_simulates_the_profile_widths(narrow_profile, capsys):
    d, prof = narrow_profile
    ck = save_checkpoint(_conv_linear(), d / "m.pt", (2, 8, 8), T, arch="zoo:ConvLinear")
    out = d / "out"
    assert main([str(ck), "--target", "loihi2-sim", "-o", str(out), "--profile", str(prof),
                 "--json"]) == 0
    capsys.readouterr()
    rep = json.loads((out / "report.json").read_text())
    assert rep["simulation"]["engine"] == "fast"
    assert json.loads((out / "network.json").read_text())["bit_widths"]["state_bits"] == 20
    assert rep["parity"]["agreement"] is not None
