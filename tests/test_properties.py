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


def _ctx(graph, x, T, target, outdir):
    from nircompile.cli import build_parser
    from nircompile.context import RunContext
    from nircompile.options import CompileOptions
    from nircompile.outputs import OutputDir
    args = build_parser().parse_args(["model.pt", "--target", target, "-o", str(outdir)])
    return RunContext(options=CompileOptions.from_namespace(args), graph=graph, module=None,
                      x=x, timesteps=T,
                      out=OutputDir(outdir), console=None)


@settings(max_examples=6, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 4))
def test_random_graphs_compile_on_every_target(tmp_path_factory, seed, stages):
    from nircompile.cli import TARGETS, _resolve
    from nircompile.errors import UserError
    g = random_float_graph(seed, n_stages=stages)
    x = random_frames(g, seed=seed)
    for target in TARGETS:
        ctx = _ctx(g, x, 3, target, tmp_path_factory.mktemp(target))
        try:
            code = _resolve(TARGETS[target])(ctx)
        except UserError as exc:  # a clean refusal (e.g. NIR has no strided ConvTranspose)
            assert target == "nir" and "ConvTranspose" in str(exc), (target, exc)
            ctx.out.abort()
            continue
        assert code in (0, None), target
        ctx.out.commit()


@SETTINGS
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 4))
def test_compiled_random_graphs_fast_equals_reference_and_pipelined_is_shifted(seed, stages):
    from nircompile.backends.loihi2_sim import balance_delays, simulate
    g = random_float_graph(seed, n_stages=stages)
    x = random_frames(g, batch=1, seed=seed)
    q = compile_graph(g, calib=x, x_default=x, timesteps=3).graph
    T = 4
    ref = simulate(q, x, T, engine="reference", record_vmem=True)
    fast = simulate(q, x, T, record_vmem=True)
    for n in ref.spikes:
        np.testing.assert_array_equal(ref.spikes[n], fast.spikes[n], err_msg=n)
        np.testing.assert_array_equal(ref.vmem[n], fast.vmem[n], err_msg=n)
    assert ref.counts == fast.counts
    info = balance_delays(q)
    pipe = simulate(q, x, T, schedule="pipelined")
    for n in ref.spikes:
        np.testing.assert_array_equal(pipe.window(n), ref.spikes[n], err_msg=n)
    assert info["depth"] >= 1
