"""The float executor's fused neuron update equals its torch operations bit for bit.

Membranes are compared as raw float32 bits (``view(torch.int32)``; a NaN matches any NaN,
see :func:`_same`), spikes exactly, over
hypothesis-drawn populations: shapes, scalar / per-channel / per-neuron / partly broadcast
parameters, beta outside [0, 1], thresholds 0 and negative, ties ``m == threshold``,
huge values, subnormals, infinities, NaN, every reset, both reset timings, one to three
inputs, a folded bias, a synaptic current, a recurrent Linear, several steps.
"""

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nircompile import float_lif
from nircompile.executor import FloatExecutor, run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import LIF, Graph, Input, Linear, Output

pytestmark = pytest.mark.skipif(not float_lif.available(),
                                reason="numba is not installed: there is no fused update")

SPECIAL = [0.0, -0.0, 1.0, -1.0, 0.5, 0.9, 1.5, -0.5, 2.0, 1e-45, -1e-45, 1e-40, -3e-39,
           1.17549435e-38, 3e38, -3e38, float("inf"), float("-inf"), float("nan")]
f32 = st.floats(width=32, allow_nan=True, allow_infinity=True, allow_subnormal=True)
value = st.one_of(st.sampled_from(SPECIAL), f32, st.floats(-3, 3, width=32))


def _bits(t):
    return t.contiguous().view(torch.int32)


def _same(a, b):
    """Bit for bit, except that a NaN equals any NaN: IEEE 754 leaves open which NaN's
    sign and payload an operation on NaNs returns (torch's own differ between its
    vectorized and scalar loops, and LLVM may commute operands)."""
    na, nb = torch.isnan(a), torch.isnan(b)
    return torch.equal(na, nb) and torch.equal(_bits(a)[~na], _bits(b)[~nb])


def _param_shape(draw, shape, kind):
    C = shape[1]
    rest = shape[2:]
    if kind == "scalar":
        return ()
    if kind == "channel":
        return (C,) + (1,) * len(rest)
    if kind == "neuron":
        return tuple(shape[1:])
    # partly broadcast: some axes of the neuron shape kept, the others 1
    keep = draw(st.lists(st.booleans(), min_size=len(shape) - 1, max_size=len(shape) - 1))
    return tuple(d if k else 1 for d, k in zip(shape[1:], keep))


@st.composite
def population(draw):
    if draw(st.booleans()):
        shape = (draw(st.integers(1, 2)), draw(st.integers(1, 4)), draw(st.integers(1, 5)),
                 draw(st.integers(1, 6)))
    else:
        shape = (draw(st.integers(1, 2)), draw(st.integers(1, 40)))
    kinds = ["scalar", "channel", "neuron", "partial"]
    arr = lambda shp, elems: np.array(  # noqa: E731
        draw(st.lists(elems, min_size=int(np.prod(shp)), max_size=int(np.prod(shp)))),
        np.float32).reshape(shp)
    beta = arr(_param_shape(draw, shape, draw(st.sampled_from(kinds))),
               st.one_of(st.sampled_from([0.0, 0.5, 0.9, 1.0, -0.3, 1.7, float("nan")]),
                         value))
    thr = arr(_param_shape(draw, shape, draw(st.sampled_from(kinds))),
              st.one_of(st.sampled_from([0.0, -0.0, 1.0, -1.0, 0.5, float("inf")]), value))
    bias = None
    if draw(st.booleans()):
        bias = arr(_param_shape(draw, shape, draw(st.sampled_from(kinds))), value)
    alpha = None
    if draw(st.booleans()):                      # Synaptic / RSynaptic
        alpha = arr(_param_shape(draw, shape, draw(st.sampled_from(kinds))),
                    st.one_of(st.sampled_from([0.0, 0.5, 0.8, 1.0, -0.2, 1.3]), value))
    reset = draw(st.sampled_from(sorted(float_lif.RESET_CODES)))
    node = LIF(beta=beta, threshold=thr, reset=reset, bias=bias, alpha=alpha,
               reset_delay=draw(st.booleans()))
    if len(shape) == 2 and draw(st.booleans()):
        N = shape[1]
        node.recurrent = Linear(weight=arr((N, N), st.floats(-2, 2, width=32)))
    n_in = draw(st.integers(1, 3))
    steps = draw(st.integers(1, 4))
    # inputs: drawn values, the thresholds themselves (ties), and the special values
    pool = st.one_of(value, st.sampled_from(sorted({float(v) for v in thr.ravel()}, key=str)))
    inputs = [[arr(shape, pool) for _ in range(n_in)] for _ in range(steps)]
    return shape, node, inputs


def _executors(shape, node):
    g = Graph()
    g.add("x", Input(shape=tuple(shape[1:])))
    g.add("lif", node, ["x"])
    g.add("out", Output(), ["lif"])
    fused, ref = FloatExecutor(g, spikes_uint8=True), FloatExecutor(g, fused=False,
                                                                      spikes_uint8=True)
    fused._fuse_now, ref._fuse_now = True, False
    return fused, ref


def _run_both(shape, node, inputs, hold=False, channels_last=False):
    fused, ref = _executors(shape, node)
    calls = []
    orig = float_lif.lif_update

    def counting(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    float_lif.lif_update = counting
    held = []
    try:
        for step in inputs:
            outs = []
            for ex in (fused, ref):
                args = [torch.from_numpy(a.copy()) for a in step]
                if channels_last:
                    args = [a.contiguous(memory_format=torch.channels_last) for a in args]
                with torch.no_grad():
                    s = ex._op_LIF("lif", ex.nodes["lif"], args, None)
                outs.append((s, ex.mem["lif"], ex.spikes_u8["lif"], ex.u_in.get("lif"),
                             ex.syn.get("lif")))
            (s1, m1, u1, i1, c1), (s2, m2, u2, i2, c2) = outs
            assert (c1 is None) == (c2 is None)
            if c1 is not None:
                assert _same(c1, c2)
            assert _same(m1, m2), (m1, m2)
            assert torch.equal(_bits(s1), _bits(s2))
            assert torch.equal(u1, u2)
            assert (i1 is None) == (i2 is None)
            if i1 is not None:
                assert _same(i1, i2)
            if hold:
                held.append((s1, m1.clone(), m1, s1.clone()))
            del outs, s1, m1, u1, i1, c1, s2, m2, u2, i2, c2
    finally:
        float_lif.lif_update = orig
    return len(calls), held


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(population())
def test_fused_update_equals_torch_bit_for_bit(case):
    shape, node, inputs = case
    calls, _ = _run_both(shape, node, inputs)
    assert calls == len(inputs)          # the fused kernel ran every step


@st.composite
def image_population(draw):
    """A population of ``[B, C, H, W]`` with C > 1 and H * W > 1 (channels-last memory is
    then not also C-contiguous)."""
    shape, node, inputs = draw(population())
    if len(shape) != 4 or shape[1] < 2 or shape[2] * shape[3] < 2:
        shape = (shape[0], 3, 2, 3)
        node.recurrent = None
        reshaped = lambda a: np.resize(a, shape).astype(np.float32)  # noqa: E731
        inputs = [[reshaped(a) for a in step] for step in inputs]
        for k in ("beta", "threshold", "bias", "alpha"):
            v = getattr(node, k)
            if v is not None and v.size > 1:
                setattr(node, k, np.resize(v, (3, 1, 1)).astype(np.float32))
    return shape, node, inputs


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(image_population())
def test_fused_update_channels_last_equals_torch(case):
    """Channels-last populations: the fused kernel reads them in NHWC order, per-channel
    parameters repeated along rows of whole pixels; per-neuron parameters run the torch
    operations."""
    shape, node, inputs = case
    calls, _ = _run_both(shape, node, inputs, channels_last=True)
    per_pixel = any(v is not None and v.ndim >= 2 and v.shape[-2:] != (1, 1)
                    for v in (node.beta, node.threshold, node.bias, node.alpha))
    assert calls == (0 if per_pixel else len(inputs))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(population())
def test_values_a_caller_keeps_never_change(case):
    """Membranes and spikes the caller still references are not reused as buffers."""
    shape, node, inputs = case
    _, held = _run_both(shape, node, inputs + inputs, hold=True)
    for s, m_copy, m, s_copy in held:
        assert _same(m, m_copy)
        assert torch.equal(s, s_copy)


def test_buffers_of_dropped_steps_are_reused():
    shape = (1, 3, 8, 8)
    node = LIF(beta=np.array(0.9, np.float32), threshold=np.ones((3, 1, 1), np.float32))
    fused, _ = _executors(shape, node)
    ptrs = []
    for t in range(4):
        with torch.no_grad():
            fused._op_LIF("lif", fused.nodes["lif"], [torch.rand(shape) * 2], None)
        ptrs.append((fused.mem["lif"].data_ptr(), fused.spk["lif"].data_ptr()))
    assert ptrs[3][0] == ptrs[1][0]          # the membrane of the step before last
    assert ptrs[3][1] == ptrs[2][1]          # the spikes of the last step
    view = fused.mem["lif"].numpy()          # a numpy array shares the membrane: kept
    keep = view.copy()
    for t in range(2):
        with torch.no_grad():
            fused._op_LIF("lif", fused.nodes["lif"], [torch.rand(shape) * 2], None)
    np.testing.assert_array_equal(view, keep)


def test_uncovered_cases_run_the_torch_operations():
    shape = (2, 5)
    node = LIF(beta=np.full((5,), 0.8, np.float32), threshold=np.ones((), np.float32),
               alpha=np.full((5,), 0.5, np.float32))
    fused, ref = _executors(shape, node)
    called = []
    orig = float_lif.lif_update
    float_lif.lif_update = lambda *a, **k: called.append(1)
    try:
        for ex in (fused, ref):
            with torch.no_grad():
                x = torch.arange(10, dtype=torch.float32).reshape(shape) / 4
                for _ in range(2):                                 # not contiguous: torch
                    ex._op_LIF("lif", ex.nodes["lif"], [x.t().contiguous().t()], None)
        assert _same(fused.mem["lif"], ref.mem["lif"])
        node2 = LIF(beta=np.array(0.9, np.float32), threshold=np.ones((), np.float32))
        f2, _ = _executors(shape, node2)
        with torch.no_grad():
            f2._op_LIF("lif", f2.nodes["lif"], [torch.ones(shape, dtype=torch.float64)], None)
    finally:
        float_lif.lif_update = orig
    assert called == []


def test_flush_to_zero_mode_is_detected():
    assert not float_lif.flushes_denormals()
    if not torch.set_flush_denormal(True):
        pytest.skip("this CPU has no flush-to-zero mode (no SSE3 DAZ)")
    try:
        assert float_lif.flushes_denormals()
        g = Graph()
        g.add("x", Input(shape=(4,)))
        g.add("lif", LIF(beta=np.array(0.5, np.float32), threshold=np.ones((), np.float32)),
              ["x"])
        g.add("out", Output(), ["lif"])
        ex = FloatExecutor(g)
        ex.step(torch.ones(1, 4))
        assert not ex._fuse_now              # torch's own flushing operations ran
    finally:
        torch.set_flush_denormal(False)


def test_detector_fused_equals_torch(small_detector):
    g = trace(small_detector, (11, 32, 32))
    x = torch.rand(1, 11, 32, 32)
    a = run_float(g, x.numpy(), 4, record_mem=g.lif_names())
    ex = FloatExecutor(g, fused=False)
    for t in range(4):
        vals = ex.step(x)
        for n in g.lif_names():
            np.testing.assert_array_equal(a.spikes[n][t], vals[n].to(torch.uint8).numpy())
            assert np.array_equal(a.mems[n][t].view(np.int32),
                                  ex.mem[n].numpy().view(np.int32)), n
    assert sum(int(v.sum()) for v in a.spikes.values()) > 0


@pytest.mark.parametrize("row", [3, 12, 21, 8192])
def test_channels_last_rows_of_several_pixels_equal_torch(monkeypatch, row):
    """Rows of one pixel (``row`` = C), of several pixels over several rows, of a pixel count
    that does not divide the population, and of the whole population, bit for bit."""
    monkeypatch.setattr(float_lif, "_NHWC_ROW", row)
    rng = np.random.default_rng(row)
    shape = (2, 3, 5, 7)
    node = LIF(beta=rng.random((3, 1, 1), np.float32), threshold=np.float32(0.7) +
               rng.random((3, 1, 1), np.float32), reset="subtract",
               bias=rng.standard_normal((3, 1, 1)).astype(np.float32))
    inputs = [[rng.standard_normal(shape).astype(np.float32)] for _ in range(4)]
    calls, _ = _run_both(shape, node, inputs, channels_last=True)
    assert calls == len(inputs)
    nch, inner, arrays = float_lif.param_layout(
        shape, {"beta": torch.from_numpy(node.beta), "thr": None}, channels_last=True)
    assert nch == 1 and inner % 3 == 0 and 70 % (inner // 3) == 0
    assert inner // 3 == max(d for d in range(1, max(1, row // 3) + 1) if 70 % d == 0)


def test_detector_channels_last(small_detector):
    """A channels-last run: fused equals torch bit for bit (spikes and membranes, read in
    logical order), the fused kernel runs, and it agrees with the NCHW run up to spikes
    of membranes within float32 rounding of the threshold."""
    g = trace(small_detector, (11, 32, 32))
    x = torch.rand(1, 11, 32, 32)
    fused = FloatExecutor(g, channels_last=True, spikes_uint8=True)
    ref = FloatExecutor(g, channels_last=True, fused=False)
    nchw = FloatExecutor(g)
    differ = total = 0
    for t in range(4):
        a, b, c = fused.step(x), ref.step(x), nchw.step(x)
        for n in g.lif_names():
            assert torch.equal(a[n], b[n]), n
            assert torch.equal(fused.spikes_u8[n], b[n].to(torch.uint8)), n
            assert _same(fused.mem[n], ref.mem[n]), n
            differ += int((a[n] != c[n]).sum())
            total += a[n].numel()
    assert any(k[2] == "nhwc" and v is not None for k, v in fused._layouts.items())
    assert any(w.ndim == 4 and not w.is_contiguous() for p in fused.params.values()
               for k, w in p.items() if k == "weight")
    assert differ <= 1e-3 * total



def _concat_graph() -> Graph:
    """input -> conv -> lif_a; lif_a -> conv -> lif_b; cat(lif_b, lif_a) -> conv -> lif_c;
    cat(lif_c, cat_1, input) -> output: spikes of two populations in one Concat, a Concat
    reading another Concat and the input, a population read by two Concats."""
    from nircompile.ir import Concat, Conv2d
    rng = np.random.default_rng(5)

    def conv(cin, cout):
        return Conv2d(weight=rng.normal(0, 0.6, (cout, cin, 3, 3)).astype(np.float32),
                      bias=rng.normal(0, 0.1, (cout,)).astype(np.float32), padding=(1, 1))

    def lif(c):
        return LIF(beta=np.asarray(0.85, np.float32),
                   threshold=rng.uniform(0.3, 0.7, (c, 1, 1)).astype(np.float32))
    g = Graph()
    g.add("input", Input(shape=(2, 6, 6)))
    g.add("ca", conv(2, 3), ["input"])
    g.add("lif_a", lif(3), ["ca"])
    g.add("cb", conv(3, 4), ["lif_a"])
    g.add("lif_b", lif(4), ["cb"])
    g.add("cat_1", Concat(), ["lif_b", "lif_a"])
    g.add("cc", conv(7, 5), ["cat_1"])
    g.add("lif_c", lif(5), ["cc"])
    g.add("cat_2", Concat(), ["lif_c", "cat_1", "input"])
    g.add("cd", conv(14, 2), ["cat_2"])
    g.add("lif_d", lif(2), ["cd"])
    g.add("output", Output(), ["lif_d"])
    g.add("output_cat", Output(), ["cat_2"])
    return g


@pytest.mark.parametrize("batch", [1, 2])
def test_spikes_written_into_concat_outputs_equal_torch_cat(batch):
    """NCHW, one sample: the spikes of populations a Concat reads are written into its
    output (no copy; checked by address), and every value of every step equals the torch
    operations' (``torch.cat``) bit for bit, values held across steps included; with two
    samples the Concat copies, with the same values."""
    g = _concat_graph()
    x = torch.as_tensor(np.random.default_rng(1).random((batch, 2, 6, 6), dtype=np.float32) * 3)
    fused, ref = FloatExecutor(g), FloatExecutor(g, fused=False)
    assert set(fused._into) == {"lif_a", "lif_b", "lif_c"}
    held = []
    with torch.no_grad():
        for t in range(6):
            keep = {"lif_a", "lif_b", "lif_c", "cat_1", "cat_2", "output"}
            a, b = fused.step(x, keep=keep), ref.step(x, keep=keep)
            for k in keep:
                assert torch.equal(a[k], b[k]), (t, k)
            if batch == 1:
                assert a["cat_1"].data_ptr() == a["lif_b"].data_ptr()
                assert a["cat_2"].data_ptr() == a["lif_c"].data_ptr()
            if t % 2:
                held.append((a, {k: v.clone() for k, v in a.items()}))
    for a, copy in held:
        for k in a:
            assert torch.equal(a[k], copy[k]), k
