"""NIR export and import of membrane outputs, non-square kernels, nearest upsampling and
concatenations reading split convolutions (backends/nir_export.py, frontends/nir_import.py).

Every round trip runs the float executor on the graph before export and on the graph read
back from the written file (``nir.write`` -> ``load``) and compares spikes and outputs bit for
bit."""

from __future__ import annotations

import numpy as np
import pytest

import nir
from nircompile.backends.nir_export import graph_to_nir, write_nir
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load, nir_to_graph
from nircompile.ir import (LIF, Add, AvgPool2d, Concat, Conv2d, Flatten, Graph, Input,
                           LeakyReadout, Linear, MembraneOutput, Output, Readout, Upsample)

T = 6


def _w(rng, *shape, s=0.5):
    return rng.normal(0, s, shape).astype(np.float32)


def _lif(beta=0.9, thr=1.0, **kw):
    return LIF(beta=np.array(beta, np.float32), threshold=np.array(thr, np.float32), **kw)


def _round_trip(g: Graph, x: np.ndarray, tmp_path, type_checked=True):
    """(graph read back from the file, NIR graph written); asserts bit-exact spikes and
    outputs, and that ``nir.read`` with type checking accepts the file when promised."""
    path = tmp_path / "m.nir"
    ng = write_nir(g, path, T)
    if type_checked:
        nir.read(path)          # nir's own type check on
    back = load(path).graph
    a, b = run_float(g, x, T), run_float(back, x, T)
    assert set(a.outputs) == set(b.outputs)
    for o in a.outputs:
        assert np.array_equal(a.outputs[o], b.outputs[o]), o
    for n in a.spikes:
        if n in b.spikes:
            assert np.array_equal(a.spikes[n], b.spikes[n]), n
    return back, ng


def _mlp(readout: LIF, mem_only: bool):
    rng = np.random.default_rng(1)
    g = Graph()
    g.add("input", Input(shape=(12,)))
    g.add("fc1", Linear(weight=_w(rng, 16, 12), bias=_w(rng, 16, s=0.1)), ["input"])
    g.add("l1", _lif(reset="subtract"), ["fc1"])
    g.add("fc2", Linear(weight=_w(rng, 5, 16)), ["l1"])
    g.add("ro", readout, ["fc2"])
    if not mem_only:
        g.add("spk", Output(), ["ro"])
    g.add("mem", MembraneOutput(), ["ro"])
    g.check()
    return g, rng.random((2, 12)).astype(np.float32) * 2


@pytest.mark.parametrize("readout, kind", [
    (_lif(0.8, 1.0, reset="none"), nir.LI),
    (_lif(1.0, 0.7, reset="none"), nir.I),
    (LeakyReadout(beta=np.array(0.85, np.float32), bias=np.full(5, 0.05, np.float32)), nir.LI),
    (Readout(), nir.I),
])
def test_membrane_readout_is_nir_li_or_i_and_round_trips_exactly(tmp_path, readout, kind):
    g, x = _mlp(readout, mem_only=True)
    back, ng = _round_trip(g, x, tmp_path)
    assert isinstance(ng.nodes["ro"], kind)
    assert "nircompile.membrane_outputs" not in ng.metadata   # standard NIR
    assert type(back.node("ro")) is type(readout)
    assert isinstance(back.node("mem"), MembraneOutput)
    assert np.any(run_float(g, x, T).outputs["mem"])


def test_li_parameters_follow_the_lif_convention():
    """tau = dt/(1-beta), r = tau/dt, v_leak = bias/(1-beta): Euler gives m = beta m + I + b."""
    g, _ = _mlp(LeakyReadout(beta=np.array(0.75, np.float32), bias=np.full(5, 0.1, np.float32)),
                mem_only=True)
    li = graph_to_nir(g, T).nodes["ro"]
    dt = 1e-4
    assert np.allclose(1 - dt / li.tau, 0.75) and np.allclose(li.r * dt / li.tau, 1)
    # the bias went onto fc2 (bias-free, feeds only the readout): exact
    assert np.all(li.v_leak == 0)


def test_membrane_of_a_spiking_population_round_trips_through_metadata(tmp_path):
    g, x = _mlp(_lif(0.9, 0.5, reset="subtract"), mem_only=False)
    back, ng = _round_trip(g, x, tmp_path)
    assert isinstance(ng.nodes["ro"], nir.LIF)
    assert ng.metadata["nircompile.membrane_outputs"] == "mem"
    assert isinstance(back.node("mem"), MembraneOutput) and type(back.node("spk")) is Output


def test_readout_read_as_its_input_exports_its_synapses(tmp_path):
    rng = np.random.default_rng(2)
    g = Graph()
    g.add("input", Input(shape=(8,)))
    g.add("fc1", Linear(weight=_w(rng, 6, 8)), ["input"])
    g.add("l1", _lif(), ["fc1"])
    g.add("fc2", Linear(weight=_w(rng, 3, 6), bias=_w(rng, 3, s=0.1)), ["l1"])
    g.add("ro", Readout(), ["fc2"])
    g.add("out", Output(), ["ro"])
    x = rng.random((2, 8)).astype(np.float32) * 3
    ng = graph_to_nir(g, T)
    assert "ro" not in ng.nodes and ("fc2", "out") in ng.edges
    back = nir_to_graph(ng)
    assert np.array_equal(run_float(g, x, T).outputs["out"], run_float(back, x, T).outputs["out"])


@pytest.mark.parametrize("r_of_tau", [lambda tau, dt: tau / dt, lambda tau, dt: np.ones(3)])
def test_foreign_li_file_is_forward_euler(r_of_tau):
    dt = 1e-3
    tau, w = np.full(3, 0.01), np.eye(3, dtype=np.float32)

    def graph(r):
        return nir.NIRGraph(nodes={
            "input": nir.Input(input_type=np.array([3])), "w": nir.Linear(weight=w),
            "li": nir.LI(tau=tau, r=r, v_leak=np.zeros(3)),
            "output": nir.Output(output_type=np.array([3]))},
            edges=[("input", "w"), ("w", "li"), ("li", "output")], metadata={"dt": dt})
    r = r_of_tau(tau, dt)
    g = nir_to_graph(graph(r))
    x = np.array([[1.0, 0.5, 0.0]], np.float32)
    got = run_float(g, x, 4).outputs["output"][:, 0]
    v, ref = np.zeros(3), []
    for _ in range(4):
        v = v + dt / tau * (-v + r * x[0])
        ref.append(v.copy())
    assert np.allclose(got, np.array(ref), rtol=1e-6)
    assert np.any(got)


def test_a_membrane_read_by_a_synapse_is_refused():
    ng = nir.NIRGraph(nodes={
        "input": nir.Input(input_type=np.array([3])), "w": nir.Linear(weight=np.eye(3)),
        "li": nir.LI(tau=np.full(3, 1e-3), r=np.full(3, 10.0), v_leak=np.zeros(3)),
        "w2": nir.Linear(weight=np.eye(3)), "output": nir.Output(output_type=np.array([3]))},
        edges=[("input", "w"), ("w", "li"), ("li", "w2"), ("w2", "output")])
    with pytest.raises(UserError, match="membrane"):
        nir_to_graph(ng)


def _conv1d_net(kernel, dilation=(1, 1), stride=(1, 1)):
    """(C, 1, L) populations: the IR's Conv1d is a (1, k) Conv2d."""
    rng = np.random.default_rng(3)
    kh, kw = kernel
    pad = (dilation[0] * (kh - 1) // 2, dilation[1] * (kw - 1) // 2)
    g = Graph()
    g.add("input", Input(shape=(3, 1, 16) if kh == 1 else (3, 12, 10)))
    g.add("c1", Conv2d(weight=_w(rng, 5, 3, kh, kw), bias=_w(rng, 5, s=0.1), padding=pad,
                       dilation=dilation, stride=stride), ["input"])
    g.add("l1", _lif(0.9, 0.6), ["c1"])
    g.add("c2", Conv2d(weight=_w(rng, 4, 5, kh, kw), padding=pad, dilation=dilation),
          ["l1"])
    g.add("l2", _lif(0.8, 0.5, reset="zero"), ["c2"])
    g.add("pool", AvgPool2d(kernel_size=(1, 2), stride=(1, 2)), ["l2"])
    g.add("f", Flatten(), ["pool"])
    shp = g.infer_shapes()["f"]
    g.add("fc", Linear(weight=_w(rng, 3, shp[0])), ["f"])
    g.add("l3", _lif(0.9, 0.4), ["fc"])
    g.add("out", Output(), ["l3"])
    g.check()
    x = rng.random((2,) + g.node("input").shape).astype(np.float32) * 2
    return g, x


@pytest.mark.parametrize("kernel, dilation, stride", [
    ((1, 5), (1, 1), (1, 1)), ((1, 3), (1, 2), (1, 1)), ((3, 1), (1, 1), (1, 1)),
    ((1, 5), (1, 1), (1, 2))])
def test_non_square_kernels_round_trip_with_nir_type_check(tmp_path, kernel, dilation, stride):
    g, x = _conv1d_net(kernel, dilation, stride)
    back, ng = _round_trip(g, x, tmp_path)
    assert ng.nodes["c1"].weight.shape[2] == ng.nodes["c1"].weight.shape[3]
    assert back.node("c1").weight.shape[2:] == kernel
    assert back.node("c1").padding == g.node("c1").padding


def test_mixed_parity_kernel_is_written_with_its_true_type(tmp_path):
    rng = np.random.default_rng(4)
    g = Graph()
    g.add("input", Input(shape=(2, 1, 12)))
    g.add("c", Conv2d(weight=_w(rng, 3, 2, 1, 4), padding=(0, 1)), ["input"])
    g.add("l", _lif(0.9, 0.5), ["c"])
    g.add("out", Output(), ["l"])
    x = rng.random((2, 2, 1, 12)).astype(np.float32) * 2
    back, ng = _round_trip(g, x, tmp_path, type_checked=False)
    assert ng.metadata["nircompile.untyped_kernels"] == "c"
    assert back.node("c").weight.shape[2:] == (1, 4)


def _neck():
    """EMS-YOLO style: nearest upsampling of a coarse map concatenated with a fine one."""
    rng = np.random.default_rng(5)
    g = Graph()
    g.add("input", Input(shape=(2, 8, 8)))
    g.add("c1", Conv2d(weight=_w(rng, 4, 2, 3, 3), padding=1), ["input"])
    g.add("l1", _lif(0.9, 0.5), ["c1"])
    g.add("c2", Conv2d(weight=_w(rng, 4, 4, 3, 3), padding=1, stride=2), ["l1"])
    g.add("l2", _lif(0.9, 0.5), ["c2"])
    g.add("up", Upsample(scale=(2, 2)), ["l2"])
    g.add("cat", Concat(), ["up", "l1"])
    g.add("fuse", Conv2d(weight=_w(rng, 3, 8, 3, 3), padding=1), ["cat"])
    g.add("l3", _lif(0.9, 0.5), ["fuse"])
    g.add("out", Output(), ["l3"])
    g.check()
    return g, rng.random((2, 2, 8, 8)).astype(np.float32) * 2


def test_nearest_upsampling_round_trips_as_upsample(tmp_path):
    g, x = _neck()
    back, ng = _round_trip(g, x, tmp_path, type_checked=False)
    assert isinstance(ng.nodes["up"], nir.Conv2d)
    assert ng.metadata["nircompile.strided_transpose"] == "up"
    assert isinstance(back.node("up"), Upsample) and back.node("up").scale == (2, 2)


def test_concatenation_reading_a_split_convolution(tmp_path):
    """cat([conv(cat(a, b)), a]) -> conv: the inner conv is split per part, and the outer
    concatenation reads the sum of its parts (it raised KeyError before)."""
    rng = np.random.default_rng(6)
    g = Graph()
    g.add("inp", Input(shape=(2, 6, 6)))
    g.add("c1", Conv2d(weight=_w(rng, 3, 2, 3, 3), padding=1), ["inp"])
    g.add("l1", _lif(0.9, 0.5), ["c1"])
    g.add("c2", Conv2d(weight=_w(rng, 3, 2, 3, 3), padding=1), ["inp"])
    g.add("l2", _lif(0.9, 0.5), ["c2"])
    g.add("cat1", Concat(), ["l1", "l2"])
    g.add("s2.syn", Conv2d(weight=_w(rng, 4, 6, 3, 3), padding=1), ["cat1"])
    g.add("cat2", Concat(), ["s2.syn", "l1"])
    g.add("z", Conv2d(weight=_w(rng, 4, 7, 3, 3), padding=1), ["cat2"])
    g.add("lz", _lif(0.9, 0.5), ["z"])
    g.add("out", Output(), ["lz"])
    g.check()
    x = rng.random((2, 2, 6, 6)).astype(np.float32) * 3
    ng = graph_to_nir(g, T)
    back = nir_to_graph(ng)
    assert any(isinstance(back.node(n), Add) for n in back.names())
    a, b = run_float(g, x, T), run_float(back, x, T)
    assert np.any(a.outputs["out"])
    for n in ("l1", "l2", "lz"):
        assert np.array_equal(a.spikes[n], b.spikes[n]), n


def test_nir_target_warns_about_membranes_of_spiking_populations(tmp_path):
    """``--target nir``: the file is written and the run's warnings name the outputs that
    only nircompile reads as membranes."""
    from test_properties import _ctx

    from nircompile.cli import TARGETS, _resolve
    g, x = _mlp(_lif(0.9, 0.5, reset="subtract"), mem_only=False)
    ctx = _ctx(g, x, T, "nir", tmp_path)
    assert _resolve(TARGETS["nir"])(ctx) in (0, None)
    ctx.out.commit()
    assert any("membrane of a spiking population" in w and "mem" in w for w in ctx.warnings)
    back = load(tmp_path / "model.nir").graph
    assert isinstance(back.node("mem"), MembraneOutput)


def test_recurrent_non_square_kernel_round_trips(tmp_path):
    rng = np.random.default_rng(7)
    g = Graph()
    g.add("input", Input(shape=(2, 1, 10)))
    g.add("c", Conv2d(weight=_w(rng, 3, 2, 1, 3), padding=(0, 1)), ["input"])
    g.add("l", _lif(0.9, 0.5, recurrent=Conv2d(weight=_w(rng, 3, 3, 1, 3), padding=(0, 1))),
          ["c"])
    g.add("out", Output(), ["l"])
    g.check()
    x = rng.random((2, 2, 1, 10)).astype(np.float32) * 2
    back, ng = _round_trip(g, x, tmp_path)
    assert back.node("l").recurrent.weight.shape[2:] == (1, 3)


def test_beta_zero_neuron_round_trips(tmp_path):
    """A memoryless LIF (beta = 0) is written with tau = dt, which float32 may round a last
    bit below dt: read back as decay 0, bit for bit (it was refused as tau < dt)."""
    g, x = _mlp(_lif(0.0, 0.6, reset="subtract"), mem_only=False)
    back, ng = _round_trip(g, x, tmp_path)
    assert np.asarray(back.node("ro").beta).max() == 0
