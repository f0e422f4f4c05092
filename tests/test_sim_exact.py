"""Bit-exactness of the loihi2-sim engines: fast == reference, pipelined == shifted aligned."""

import functools

import numpy as np
import pytest
import torch

from nircompile.backends.loihi2_sim import balance_delays, build_network, simulate
from nircompile.backends.loihi2_sim.fast import FastSimulator
from helpers.synth import random_frame, random_graph

T = 4
# the neuron update: compiled (numba: the int32 kernel where exact, else int64), numba with
# the int64 kernels only, and the torch-ops fallback
KERNELS = ["numba", "numba-int64", "torch"]


@pytest.fixture(params=KERNELS)
def kernel(request, monkeypatch):
    if request.param == "numba-int64":
        from nircompile.backends.loihi2_sim import lif_kernel
        monkeypatch.setattr(lif_kernel, "fits_int32", lambda *a: False)
        return "numba"
    return request.param


def _fast(g, kernel, method="auto", layered=True, threads=None):
    return FastSimulator(build_network(g), method=method, neuron_kernel=kernel, layered=layered,
                         threads=threads)


def _same(a, b, vmem=True):
    assert a.spikes.keys() == b.spikes.keys()
    for n in a.spikes:
        np.testing.assert_array_equal(a.spikes[n], b.spikes[n], err_msg=n)
    if vmem:
        for n in a.vmem:
            np.testing.assert_array_equal(a.vmem[n], b.vmem[n], err_msg=n)
    assert a.counts == b.counts


@pytest.mark.parametrize("seed", range(6))
def test_fast_equals_reference_random(seed, kernel):
    g = random_graph(seed)
    x = random_frame(g, batch=2, seed=seed)
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    sim = _fast(g, kernel)
    assert sim.neuron_kernel == kernel and sim.feedforward()
    _same(ref, sim.run(x, T, record_vmem=True))
    _same(ref, sim.run(x, T), vmem=False)          # no readout
    assert any(v.any() for v in ref.spikes.values())


@pytest.mark.parametrize("seed", range(3))
def test_step_by_step_equals_layer_by_layer(seed, kernel):
    """The aligned schedule step by step (the path for recurrent networks) equals the
    reference too."""
    g = random_graph(seed + 30)
    x = random_frame(g, batch=2, seed=seed)
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    _same(ref, _fast(g, kernel, layered=False).run(x, T, record_vmem=True))


def test_layer_chunks_carry_state(monkeypatch):
    """Populations split into chunks of one step each still equal the reference."""
    from nircompile.backends.loihi2_sim import bands
    monkeypatch.setattr(bands, "STEP_BUDGET_BYTES", 1)
    g = random_graph(2)
    x = random_frame(g, batch=2, seed=2)
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    sim = _fast(g, "numba")
    assert all(sim._chunk(n, 2, T) == 1 for n in sim.net.pops)
    _same(ref, sim.run(x, T, record_vmem=True))


def test_torch_fallback_is_a_warning():
    g = random_graph(0)
    assert _fast(g, "numba").warnings == []
    w = _fast(g, "torch").warnings
    assert len(w) == 1 and "torch ops" in w[0]


@functools.lru_cache(maxsize=1)
def _hot_seed():
    """The first random graph whose reference run saturates or wraps."""
    for s in range(12):
        g = random_graph(s)
        r = simulate(g, random_frame(g, 1), 3, engine="reference")
        if sum(c["saturations"] + c["wraps"] for c in r.counts["pops"].values()):
            return s
    return None


def test_saturation_and_wrap_are_exercised_and_counted(kernel):
    hot = _hot_seed()
    assert hot is not None, "no random graph saturates"
    g = random_graph(hot)
    x = random_frame(g, 1)
    _same(simulate(g, x, 3, engine="reference", record_vmem=True),
          _fast(g, kernel).run(x, 3, record_vmem=True))


@pytest.mark.parametrize("method", ["intmm", "f32", "f64", "events"])
def test_every_fast_method_is_exact(method, kernel):
    g = random_graph(7)
    x = random_frame(g, batch=1, seed=1)
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    _same(ref, _fast(g, kernel, method).run(x, T, record_vmem=True))


def _check_pipelined(g, x, kernel="numba"):
    info = balance_delays(g)
    sim = _fast(g, kernel)
    al = sim.run(x, T)
    pl = sim.run(x, T, schedule="pipelined")
    assert pl.steps == T + info["depth"]
    for n in al.spikes:
        d = info["latency"][n]
        np.testing.assert_array_equal(pl.spikes[n][d:d + T], al.spikes[n], err_msg=n)
        assert not pl.spikes[n][:d].any()
    for o in al.outputs:
        d = info["output_depth"][o]
        np.testing.assert_array_equal(pl.outputs[o][d:d + T], al.outputs[o])
    return info, al, pl


@pytest.mark.parametrize("seed", range(4))
def test_pipelined_is_shifted_aligned_random(seed, kernel):
    g = random_graph(seed + 20)
    _check_pipelined(g, random_frame(g, 2, seed), kernel)


def test_pipelined_reference_equals_fast(kernel):
    g = random_graph(11)
    balance_delays(g)
    x = random_frame(g, 1)
    _same(simulate(g, x, T, "pipelined", engine="reference", record_vmem=True),
          _fast(g, kernel).run(x, T, "pipelined", record_vmem=True))


def test_unbalanced_delays_still_match_reference(kernel):
    g = random_graph(5)
    for n in build_network(g).groups:
        g.node(n).delay = int(np.random.default_rng(len(n)).integers(0, 3))
    x = random_frame(g, 1)
    _same(simulate(g, x, 3, "pipelined", engine="reference"),
          _fast(g, kernel).run(x, 3, "pipelined"), vmem=False)


# reduced detector, compiled by the project's passes ------------------------------------------
@pytest.fixture(scope="module")
def detector():
    from nircompile.examples.bev_detector.model import SpikingBEVDetector, block_of
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.passes.pipelines import compile_graph
    torch.manual_seed(0)
    m = SpikingBEVDetector(width=0.25, input_size=32, timesteps=T)
    g = trace(m, (11, 32, 32))
    g.meta["blocks"] = {n: block_of(n) or n.split(".")[0] for n in g.names()}
    x = np.random.default_rng(0).random((1, 11, 32, 32), dtype=np.float32)
    res = compile_graph(g, calib=None, x_default=x, timesteps=T)
    return res.graph, x


def test_detector_fast_equals_reference(detector, kernel):
    g, x = detector
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    sim = _fast(g, kernel)
    _same(ref, sim.run(x, T, record_vmem=True))
    _same(ref, sim.run(x, T), vmem=False)


def test_detector_pipelined_depth_23(detector):
    g, x = detector
    info, al, _ = _check_pipelined(g.copy(), x)
    assert info["depth"] == 23
    assert info["max_delay_used"] <= 62
    assert any(v.any() for v in al.spikes.values())


def _wide_graph(seed=0):
    """Channel counts and transposed convs that select the oneDNN paths: a 2x2/s2 and a
    3x3/s3 transposed conv (per-tap ``qconvt``), 140 -> 150 channels (``qconv_split``)."""
    from nircompile.ir import LIF, Conv2d, ConvTranspose2d, Graph, Input, LIFQuant, Output
    rng = np.random.default_rng(seed)

    def lif(c, vth):
        q = LIFQuant(du=4095, dv=410, vth_mant=rng.integers(vth // 2, vth, c),
                     bias_mant=np.zeros(c, np.int64), bias_exp=0, scale=np.ones(c))
        return LIF(beta=np.array(0.9, np.float32), threshold=np.array(1.0, np.float32),
                   reset=["subtract", "zero"][seed % 2], quant=q)

    def conv(co, ci, k, exp, stride=1, transposed=False):
        wm = rng.integers(-128, 128, size=(ci, co, k, k) if transposed else (co, ci, k, k))
        wm = wm.astype(np.int8)
        if transposed:
            return ConvTranspose2d(weight=wm.astype(np.float32), stride=stride, weight_mant=wm,
                                   weight_exp=exp)
        return Conv2d(weight=wm.astype(np.float32), stride=stride, padding=k // 2,
                      weight_mant=wm, weight_exp=exp)

    g = Graph()
    g.add("in", Input(shape=(3, 6, 6), encoding_bits=8))
    g.add("a.conv", conv(24, 3, 3, -5), ["in"])
    g.add("a", lif(24, 40), ["a.conv"])
    g.add("u.conv", conv(140, 24, 2, -2, stride=2, transposed=True), ["a"])
    g.add("u", lif(140, 30), ["u.conv"])
    g.add("t.conv", conv(20, 24, 3, 1, stride=3, transposed=True), ["a"])
    g.add("t", lif(20, 30), ["t.conv"])
    g.add("d.g0", conv(150, 140, 3, -5), ["u"])
    g.add("d.g1", conv(150, 140, 1, -1), ["u"])
    g.add("d", lif(150, 30), ["d.g0", "d.g1"])
    g.add("e.g0", conv(16, 20, 3, -3), ["t"])
    g.add("e", lif(16, 30), ["e.g0"])
    g.add("out", Output(), ["d"])
    g.add("out2", Output(), ["e"])
    g.check()
    return g


@pytest.mark.parametrize("method", ["auto", "qconv", "qconv_split", "qconvt", "intmm", "f32",
                                    "events"])
@pytest.mark.parametrize("seed", [0, 1])
def test_onednn_paths_are_exact(method, seed, kernel):
    """Every method on wide and transposed layers equals the reference, with and without
    readout (the kernel reads a transposed convolution's phase layout in place)."""
    from nircompile.backends.loihi2_sim.fast import _HAS_QCONV
    if method.startswith("qconv") and not _HAS_QCONV:
        pytest.skip("this torch build has no oneDNN int8 convolution")
    g = _wide_graph(seed)
    x = random_frame(g, batch=2, seed=seed)
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    sim = _fast(g, kernel, method)
    if method.startswith("qconv") or method in ("intmm", "events"):
        assert method in set(sim_m for sim_m in (k.method for k in sim.kernels.values()))
    _same(ref, sim.run(x, T, record_vmem=True))
    _same(ref, sim.run(x, T), vmem=False)
    assert all(ref.spikes[n].any() for n in ("u", "t", "d", "e"))


@pytest.mark.parametrize("case", ["random0", "random3", "random5", "wide-auto", "wide-intmm",
                                  "wide-f32", "wide-qconvt", "wide-events", "detector"])
@pytest.mark.parametrize("threads", [1, 3])
def test_bands_of_rows_equal_reference(case, threads, monkeypatch, detector):
    """The layer-at-a-time run band by band (here the smallest bands: one row, or a
    transposed convolution's kernel height, and one step each) equals the reference, on
    the calling thread and as a wavefront on three threads (bands of up to ``WINDOW``
    populations at once, rows of the result copied out by the bands)."""
    from nircompile.backends.loihi2_sim import bands
    monkeypatch.setattr(bands, "BAND_BYTES", 1)
    kind, _, arg = case.partition("-")
    if case == "detector":
        g, x = detector
    elif kind.startswith("random"):
        g = random_graph(int(kind[6:]))
        x = random_frame(g, batch=2, seed=1)
    else:
        g = _wide_graph(1)
        x = random_frame(g, batch=2, seed=1)
    ref = simulate(g, x, T, engine="reference", record_vmem=True)
    sim = _fast(g, "numba", arg or "auto", threads=threads)
    bands = {n: sim._band(n, x.shape[0], T) for n in sim.net.pops}
    banded = [n for n, b in bands.items() if b is not None]
    assert banded and all(bands[n][1] == 1 and bands[n][0] < sim.net.pops[n].shape[1]
                          for n in banded if sim.net.pops[n].shape[1] > 3)
    assert any(sim.params[n]["int32"] for n in banded)       # the int32 kernel is exercised
    if case == "detector":                  # and the merged convolutions of concatenations
        assert len(sim.concat) >= 4
    _same(ref, sim.run(x, T, record_vmem=True))
    _same(ref, sim.run(x, T), vmem=False)
    assert sim.threads == threads


def test_buffers_kept_between_runs_do_not_alias_results(detector):
    """The buffer pool outlives a run; a later run of the same simulator (another frame)
    leaves the earlier result as it was, and both equal fresh simulators."""
    g, x = detector
    sim = _fast(g, "numba")
    x2 = np.random.default_rng(5).random(x.shape, dtype=np.float32)
    r1 = sim.run(x, T, keep_spikes=True)
    kept = {n: v.copy() for n, v in r1.spikes.items()}
    assert sim.buffers.free                      # kept for the next run
    r2 = sim.run(x2, T, keep_spikes=True)
    for n in kept:
        np.testing.assert_array_equal(r1.spikes[n], kept[n], err_msg=n)
    _same(r2, _fast(g, "numba").run(x2, T, keep_spikes=True), vmem=False)
    assert any((r1.spikes[n] != r2.spikes[n]).any() for n in kept)
    sim.release()
    assert not sim.buffers.free
