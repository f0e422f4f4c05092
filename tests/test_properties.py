"""Property-based tests on random small graphs (bounded so the suite stays fast)."""

import numpy as np
from graphgen import random_float_graph, random_frames
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nircompile.executor import run_float
from nircompile.ir import GroupNorm, SumPool2d
from nircompile.passes.pipelines import compile_graph
from nircompile.passes.quantize import quantize_mantissa

SETTINGS = settings(max_examples=12, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 4))
def test_folding_and_lowering_preserve_spikes_without_groupnorm(seed, stages):
    g = random_float_graph(seed, n_stages=stages)
    for n in g.of_type(GroupNorm):  # GN folding is calibrated, not exact: drop it here
        g.redirect(n, g.inputs(n)[0])
        g.remove(n)
    x = random_frames(g, seed=seed)
    res = compile_graph(g, calib=None, x_default=x, timesteps=4, quantize=False)
    a = run_float(g, x, 4, record_mem=g.lif_names())
    b = run_float(res.folded_graph, x, 4, record_mem=g.lif_names())
    for n in g.lif_names():
        np.testing.assert_allclose(a.mems[n][0], b.mems[n][0], atol=1e-4, err_msg=n)
        assert (a.spikes[n] == b.spikes[n]).mean() >= 0.99, n


@SETTINGS
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 4),
       mode=st.sampled_from(["per-channel", "per-population"]), bits=st.integers(2, 8))
def test_quantized_graph_respects_ranges_and_rounding_bound(seed, stages, mode, bits):
    g = random_float_graph(seed, n_stages=stages)
    x = random_frames(g, seed=seed)
    res = compile_graph(g, calib=x, x_default=x, timesteps=3, quant_mode=mode,
                        input_bits=bits)
    q = res.graph
    assert q.node(q.input_names()[0]).encoding_bits == bits
    for n in q.lif_names():
        lif = q.node(n)
        p = lif.quant
        assert 0 <= p.du <= 4095 and 0 <= p.dv <= 4095
        assert np.all((p.vth_mant >= 0) & (p.vth_mant < 2 ** 17))
        assert np.all((p.bias_mant >= -4096) & (p.bias_mant <= 4095)) and 0 <= p.bias_exp <= 7
        for grp in q.inputs(n):
            node = q.node(grp)
            assert node.weight_mant is not None and node.weight_exp is not None
            assert np.all(np.abs(node.weight_mant.astype(int)) <= 128)
            if not isinstance(node, SumPool2d):
                assert node.weight_mant.dtype == np.int8
    # the documented rounding bound: |mant * 2**e - x| <= 2**(e - 1) (half an LSB)
    w = np.random.default_rng(seed).normal(0, 10 ** np.random.default_rng(seed).uniform(-4, 4),
                                           (6, 5))
    mant, e = quantize_mantissa(w)
    assert np.abs(mant).max() <= 127
    assert np.all(np.abs(mant * 2.0 ** e - w) <= 2.0 ** (e - 1) * (1 + 1e-12))
