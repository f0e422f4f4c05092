"""The event-driven synapse method (``events``, numba): bit for bit equal to the dense exact
methods on every covered geometry and spike density, its bands of rows, its dense switch
above ``events_max``, and its place in the method choice."""

import numpy as np
import pytest
import torch

from nircompile.backends.loihi2_sim import bands, build_network, event_kernel, methods, \
    simulate
from nircompile.backends.loihi2_sim.fast import FastSimulator
from nircompile.ir import LIF, Conv2d, ConvTranspose2d, Flatten, Graph, Input, Linear, \
    LIFQuant, Output

pytestmark = pytest.mark.skipif(not event_kernel.available(), reason="numba is not installed")

DENSITIES = [0.0, 0.03, 0.3, 1.0]


def _lif(rng, c):
    q = LIFQuant(du=4095, dv=300, vth_mant=rng.integers(20, 60, c),
                 bias_mant=np.zeros(c, np.int64), bias_exp=0, scale=np.ones(c))
    return LIF(beta=np.array(0.9, np.float32), threshold=np.array(1.0, np.float32),
               reset="subtract", quant=q)


def _graph(kind, co, seed=0, cin=5, hw=(9, 7), **geo):
    """Input -> 3x3 conv -> LIF ``a`` (a spiking source) -> the tested group ``t`` -> LIF."""
    rng = np.random.default_rng(seed)
    g = Graph()
    g.add("in", Input(shape=(2,) + hw, encoding_bits=8))
    wa = rng.integers(-128, 128, (cin, 2, 3, 3)).astype(np.int8)
    g.add("a.conv", Conv2d(weight=wa.astype(np.float32), padding=(1, 1), weight_mant=wa,
                           weight_exp=-4), ["in"])
    g.add("a", _lif(rng, cin), ["a.conv"])
    if kind == "conv":
        kh, kw = geo.pop("kernel", (3, 3))
        w = rng.integers(-128, 128, (co, cin, kh, kw)).astype(np.int8)
        g.add("t.conv", Conv2d(weight=w.astype(np.float32), weight_mant=w, weight_exp=-3,
                               **geo), ["a"])
        g.add("t", _lif(rng, co), ["t.conv"])
    elif kind == "convt":
        kh, kw = geo.pop("kernel")
        w = rng.integers(-128, 128, (cin, co, kh, kw)).astype(np.int8)
        g.add("t.conv", ConvTranspose2d(weight=w.astype(np.float32), stride=(kh, kw),
                                        weight_mant=w, weight_exp=-2), ["a"])
        g.add("t", _lif(rng, co), ["t.conv"])
    else:
        nin = cin * hw[0] * hw[1]
        w = rng.integers(-128, 128, (co, nin)).astype(np.int8)
        g.add("flat", Flatten(), ["a"])
        g.add("t.conv", Linear(weight=w.astype(np.float32), weight_mant=w, weight_exp=-5),
              ["flat"])
        g.add("t", _lif(rng, co), ["t.conv"])
    g.add("out", Output(), ["t"])
    g.check()
    return g


GEOMETRIES = {
    "3x3": ("conv", 70, dict(padding=(1, 1))),
    "1x1": ("conv", 64, dict(kernel=(1, 1))),
    "5x3-stride2-pad": ("conv", 130, dict(kernel=(5, 3), stride=(2, 1), padding=(2, 1))),
    "3x3-dilated": ("conv", 12, dict(padding=(2, 2), dilation=(2, 2))),
    # 100 inputs x 9 taps: the int16 partial sums of CHUNK rows end within and across taps
    "3x3-wide-input": ("conv", 130, dict(padding=(1, 1), cin=100)),
    "2x2-stride2-nopad": ("conv", 1, dict(kernel=(2, 2), stride=(2, 2))),
    "convt-2x2": ("convt", 40, dict(kernel=(2, 2))),
    "convt-3x2": ("convt", 9, dict(kernel=(3, 2))),
    "linear": ("linear", 33, {}),
}


def _spikes(k, density, seed=0, batch=3):
    gen = torch.Generator().manual_seed(seed)
    c, *hw = k.g.src_shape
    shape = (batch,) + tuple(hw) + (c,)
    return (torch.rand(shape, generator=gen) < density).to(torch.int8)


@pytest.mark.parametrize("geo", list(GEOMETRIES))
def test_event_kernel_equals_dense_methods(geo):
    """The event kernel (forced at every density) equals ``f64`` and ``intmm`` bit for bit on
    random spike maps of densities 0 to 1, also band by band (:meth:`GroupKernel.rows`)."""
    kind, co, kw = GEOMETRIES[geo]
    sim = FastSimulator(build_network(_graph(kind, co, **dict(kw))), method="events",
                        method_cache=False)
    k = sim.kernels["t.conv"]
    assert "events" in k.candidates and k.method == "events" and k.events_max == 1.0
    for i, d in enumerate(DENSITIES):
        x = _spikes(k, d, seed=i)
        ev = k(x, "events")
        assert ev.dtype == torch.int32
        assert torch.equal(ev.to(torch.int64), k(x, "f64").to(torch.int64)), d
        if "intmm" in k.candidates:
            assert torch.equal(ev, k(x, "intmm").to(torch.int32))
        step = k.row_step()
        if step is None or kind == "linear":
            continue
        full = k(x, "events", raw=True)
        full = full.y if hasattr(full, "y") else full
        H = k.g.out_shape[1]
        for r0 in range(0, H, 2 * step):
            part = k.rows(x, r0, min(H, r0 + 2 * step))
            part = part.y if hasattr(part, "y") else part
            a, b = (r0 // step, min(H, r0 + 2 * step) // step) if kind == "convt" \
                else (r0, min(H, r0 + 2 * step))
            assert torch.equal(part, full[:, a:b])


@pytest.mark.parametrize("geo", ["3x3", "5x3-stride2-pad", "convt-3x2", "linear"])
def test_events_runs_equal_reference(geo, monkeypatch):
    """Whole runs with the event method (layer by layer in bands, and step by step; at every
    density, or only up to 0.3, denser calls on the dense method) equal the reference
    simulator: spikes, membrane readout and every count."""
    kind, co, kw = GEOMETRIES[geo]
    g = _graph(kind, co, seed=1, **dict(kw))
    x = np.random.default_rng(1).random((2, 2, 9, 7), dtype=np.float32)
    ref = simulate(g, x, 4, engine="reference", record_vmem=True)
    assert ref.spikes["a"].any() and ref.spikes["t"].any()
    for layered, bands_rows, dmax in ((True, None, 1.0), (True, 1, 0.3), (False, None, 0.3)):
        if bands_rows:                      # one-row bands, some above events_max (dense)
            monkeypatch.setattr(bands, "BAND_BYTES", 1)
        sim = FastSimulator(build_network(g), method="events", layered=layered,
                            method_cache=False)
        k = sim.kernels["t.conv"]
        assert k.method == "events"
        k.events_max = dmax
        res = sim.run(x, 4, record_vmem=True)
        for n in ref.spikes:
            np.testing.assert_array_equal(ref.spikes[n], res.spikes[n], err_msg=n)
            np.testing.assert_array_equal(ref.vmem[n], res.vmem[n], err_msg=n)
        assert ref.counts == res.counts


def test_dense_switch_above_events_max(monkeypatch):
    """A call denser than ``events_max`` is computed by ``events_dense`` (the same integers);
    one at or below it by the event kernel; also when the caller gives the spike count (the
    band run, from its per-pixel counts)."""
    kind, co, kw = GEOMETRIES["3x3"]
    sim = FastSimulator(build_network(_graph(kind, co, **dict(kw))), method="events",
                        method_cache=False)
    k = sim.kernels["t.conv"]
    k.events_max = 0.1
    calls = []
    real = event_kernel.conv_events
    monkeypatch.setattr(event_kernel, "conv_events",
                        lambda *a, **kw: calls.append(1) or real(*a, **kw))
    for d, used in ((0.05, True), (0.5, False)):
        x = _spikes(k, d)
        for hint in (None, int(x.sum())):       # counted here, or the caller's count
            calls.clear()
            assert torch.equal(k(x, spikes=hint).to(torch.int64),
                               k(x, "f64").to(torch.int64))
            assert bool(calls) == used
    # a count that says dense is followed without counting; one that says sparse is checked
    x = _spikes(k, 0.5)
    calls.clear()
    assert torch.equal(k(x, spikes=0).to(torch.int64), k(x, "f64").to(torch.int64))
    assert not calls


def test_not_eligible_groups_have_no_events_candidate():
    """Graded input (the first layer) and grouped convolutions are not covered."""
    from helpers.synth import random_graph
    sim = FastSimulator(build_network(random_graph(3)), method_cache=False)
    for n, k in sim.kernels.items():
        node = k.node
        grouped = isinstance(node, Conv2d) and node.groups > 1
        if k.g.graded or grouped or k.is_pool:
            assert "events" not in k.candidates, n


def test_choice_strings_round_trip():
    """:meth:`GroupKernel.choice` / :meth:`set_choice` (the choice cache and the validate
    workers' method list carry it); malformed or foreign choices are refused."""
    kind, co, kw = GEOMETRIES["3x3"]
    k = FastSimulator(build_network(_graph(kind, co, **dict(kw))), method_cache=False) \
        .kernels["t.conv"]
    assert k.set_choice("events:qconv:0.125") and k.choice() == "events:qconv:0.125"
    assert (k.method, k.events_dense, k.events_max) == ("events", "qconv", 0.125)
    for bad in ("events:events:0.1", "events:qconv:x", "events:qconv:2", "events:nope:0.1",
                "nope"):
        assert not k.set_choice(bad)
    assert k.set_choice("intmm") and k.choice() == "intmm"


def test_choose_events_by_timing(monkeypatch):
    """The method choice keeps ``events`` only where it is ``SWITCH_MARGIN`` times faster
    than the dense method at the lower timed density; ``events_max`` interpolates between
    the two timed densities, up to where it is ``EVENTS_MAX_MARGIN`` times faster. (Times
    are set here; the real ones depend on the CPU.)"""
    kind, co, kw = GEOMETRIES["3x3"]
    net = build_network(_graph(kind, co, **dict(kw)))
    lo, hi = methods.EVENT_DENSITIES

    def fake(t_lo, t_hi, t_dense):
        def timing_call(self, x, force_events=False):
            d = float(x.float().mean())
            def run(m):
                t = (t_lo if d < (lo + hi) / 2 else t_hi) if m == "events" else t_dense
                clock[0] += t
            return run
        return timing_call

    clock = [0.0]
    monkeypatch.setattr(methods.time, "perf_counter", lambda: clock[0])
    monkeypatch.setattr(methods, "AUTO_MEASURE_MACS", 0)
    for (t_lo, t_hi, t_dense), expect in (((1.0, 10.0, 4.0), "events"),
                                          ((3.0, 10.0, 4.0), None)):
        monkeypatch.setattr(methods, "timing_call", fake(t_lo, t_hi, t_dense))
        sim = FastSimulator(net, method_cache=False)
        k = sim.kernels["t.conv"]
        if expect is None:
            assert k.method != "events" and "events" not in k.candidates
            continue
        assert k.method == "events" and k.events_dense in k.candidates
        # t(d) = 1 + 50 (d - lo); t(d) * margin = 4 at d = lo + (4 / margin - 1) / 50
        m = methods.EVENTS_MAX_MARGIN
        assert k.events_max == pytest.approx(lo + (4 / m - 1) / 50, abs=1e-4)
        info = sim.method_info["t.conv"]
        assert info["events_max"] == k.events_max and info["events_dense"] == k.events_dense


def test_band_groups_are_timed_on_one_thread(monkeypatch):
    """A group computed in band tasks (one oneDNN thread each) is timed on one thread, a
    group computed whole at torch's thread count; torch's count is restored after."""
    kind, co, kw = GEOMETRIES["3x3"]
    net = build_network(_graph(kind, co, **dict(kw)))
    seen = []
    real = methods.timing_call

    def spy(self, x, force_events=False):
        run = real(self, x, force_events)

        def timed(m):
            seen.append(torch.get_num_threads())
            run(m)
        return timed

    monkeypatch.setattr(methods, "timing_call", spy)
    monkeypatch.setattr(methods, "AUTO_MEASURE_MACS", 0)
    keep = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        sim = FastSimulator(net, method_cache=False)
        k = sim.kernels["t.conv"]
        for band in (True, False):
            seen.clear()
            methods.choose(k, True, band=band)
            assert seen and set(seen) == ({1} if band else {2})
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(keep)
