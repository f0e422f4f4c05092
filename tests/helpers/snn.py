"""snnTorch ground truth, threshold tweaks and checkpoint files for the tests."""

from __future__ import annotations

import numpy as np
import snntorch as snn
import torch


def snntorch_run(model: torch.nn.Module, x: torch.Tensor, timesteps: int):
    """Run ``model.step`` (or forward) ``timesteps`` times from reset; record every Leaky's
    spikes and membranes as numpy ``[T, B, ...]`` keyed by module path."""
    rec: dict[str, tuple[list, list]] = {}
    hooks = []
    for name, mod in model.named_modules():
        if isinstance(mod, snn.SpikingNeuron):
            mod.reset_mem()
            rec[name] = ([], [])

            def hook(m, inp, out, name=name):
                spk = out[0] if isinstance(out, tuple) else out
                rec[name][0].append(spk.detach().clone())
                rec[name][1].append(m.mem.detach().clone())
            hooks.append(mod.register_forward_hook(hook))
    step = getattr(model, "step", None) or model
    try:
        with torch.no_grad():
            for _ in range(timesteps):
                step(x)
    finally:
        for h in hooks:
            h.remove()
    spikes = {k: torch.stack(v[0]).numpy().astype(np.uint8) for k, v in rec.items()}
    mems = {k: torch.stack(v[1]).numpy() for k, v in rec.items()}
    return spikes, mems


def lower_thresholds(model: torch.nn.Module, value: float = 0.3) -> torch.nn.Module:
    """Make a randomly initialised model fire: set every scalar Leaky threshold."""
    for mod in model.modules():
        if isinstance(mod, snn.Leaky):
            mod.threshold.data = torch.full_like(mod.threshold.data, value)
    return model


def save_checkpoint(model, path, input_shape, timesteps, arch=None, kwargs=None):
    torch.save({"arch": arch or f"{type(model).__module__}:{type(model).__name__}",
                "kwargs": kwargs or {}, "state_dict": model.state_dict(),
                "input_shape": list(input_shape), "timesteps": timesteps}, path)
    return path


def assert_sim_follows(graph, x, timesteps: int, want: dict, min_agreement: float) -> None:
    """The compiled ``graph``'s two simulator engines agree bit for bit, and follow the float
    spikes ``want`` (``[T, B, ...]`` by population) on more than ``min_agreement`` of all
    spiking neuron-steps and on 90 % of each population's."""
    from nircompile.backends.loihi2_sim import build_network, simulate
    net = build_network(graph)
    fast = simulate(net, x, timesteps)
    slow = simulate(net, x, timesteps, engine="reference")
    same = total = 0
    for n in net.pops:
        assert np.array_equal(fast.spikes[n], slow.spikes[n]), n
        if n in want and n not in net.readouts:
            eq = fast.spikes[n] == want[n].reshape(fast.spikes[n].shape)
            assert want[n].any() and eq.mean() > 0.9, (n, eq.mean())
            same, total = same + eq.sum(), total + eq.size
    assert same / total > min_agreement, same / total


def same_as_snntorch(model, shape, timesteps: int, tune: bool = True, scale: bool = True,
                     any_spikes: bool = False):
    """``(model, x, graph)``: the model (weights scaled up by ``public_zoo.common.
    scale_weights`` unless ``scale`` is False, firing rates tuned on ``x`` unless ``tune`` is
    False) traced, and its float target run equal to snnTorch's own forward bit for bit on a
    seeded U[0, 1) batch ``x`` of two samples; ``any_spikes``: every output spikes somewhere."""
    from public_zoo.common import scale_weights, tune_rates
    from public_zoo.runner import snntorch_outputs

    from nircompile.executor import run_float
    from nircompile.frontends.snntorch_fx import trace
    if scale:
        model = scale_weights(model, 3.0, 0)
    x = np.random.default_rng(0).random((2,) + tuple(shape)).astype(np.float32)
    if tune:
        model = tune_rates(model, x, timesteps)
    ref = snntorch_outputs(model, x, timesteps)
    g = trace(model, shape)
    got = list(run_float(g, x, timesteps).outputs.values())
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert np.array_equal(a.reshape(b.shape), b)
        assert b.any() or not any_spikes
    assert_trace_check_passes(model, g, x, shape, timesteps)
    return model, x, g


def assert_trace_check_passes(model, graph, x, shape, timesteps: int) -> dict:
    """The run's trace check (nircompile.frontends.snntorch_check) on a model whose float
    target equals snnTorch: it must not refuse, and compares something."""
    from nircompile.frontends.snntorch_check import check_against_module
    from nircompile.frontends.torch_file import LoadedModel
    loaded = LoadedModel(graph=graph, module=model, input_shape=tuple(shape),
                         timesteps=timesteps, source={})
    section = check_against_module(loaded, x[:1], timesteps)
    assert section["result"] == "equal", section
    return section


def deploys_like_snntorch(model, shape, timesteps: int, min_agreement: float = 0.97,
                          **kw):
    """:func:`same_as_snntorch` (``kw``), then the loihi2-sim lowering of the traced graph
    follows its folded float graph (:func:`assert_sim_follows`); ``(model, x, graph)``."""
    from nircompile.executor import run_float
    from nircompile.passes.pipelines import compile_graph
    model, x, g = same_as_snntorch(model, shape, timesteps, **kw)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=timesteps)
    want = run_float(comp.folded_graph, x, timesteps).spikes
    assert_sim_follows(comp.graph, x, timesteps, want, min_agreement)
    return model, x, g


def refused_at_trace(model, shape, *match) -> str:
    """The one-line refusal (UserError) of tracing ``model``, holding every ``match``."""
    import pytest

    from nircompile.errors import UserError
    from nircompile.frontends.snntorch_fx import trace
    with pytest.raises(UserError) as e:
        trace(model.eval(), shape)
    text = str(e.value)
    assert "\n" not in text
    for m in match:
        assert m in text, (m, text)
    return text


def loop_reference(model, x, layout: str, timesteps: int) -> list:
    """The module's own forward on the frame ``x`` (``"loop"``: it loops ``timesteps``
    steps itself) or on the frame repeated along the time axis it reads (``"x[step]"``:
    ``[T, B, ...]``, ``"x[:, step]"``: ``[B, T, ...]``), from reset; one array per output."""
    from public_zoo.common import reset_neurons
    reset_neurons(model)
    xt = torch.as_tensor(x)
    if layout == "x[step]":
        xt = xt[None].repeat(timesteps, *([1] * xt.dim()))
    elif layout == "x[:, step]":
        xt = xt[:, None].repeat(1, timesteps, *([1] * (xt.dim() - 1)))
    with torch.no_grad():
        out = model(xt)
    return [o.numpy() for o in (out if isinstance(out, tuple) else (out,))]


def refused_at_compile(graph, x, timesteps: int, *match) -> str:
    """The one-line refusal (UserError) of compiling ``graph`` for loihi2-sim's pipeline on
    frames ``x``, holding every ``match``."""
    import pytest

    from nircompile.errors import UserError
    from nircompile.passes.pipelines import compile_graph
    with pytest.raises(UserError) as e:
        compile_graph(graph, calib=None, x_default=x, timesteps=timesteps)
    text = str(e.value)
    assert "\n" not in text
    for m in match:
        assert m in text, (m, text)
    return text


def loop_traced(model, shape, timesteps: int, layout: str = "loop", gain: float = 3.0):
    """``(x, graph)``: a loop model (weights scaled by ``gain``) traced, its float target
    equal to the module's own forward (:func:`loop_reference`) bit for bit on every output,
    each output non-zero somewhere; ``x`` a seeded U[0, 1) batch of two frames."""
    from public_zoo.common import scale_weights

    from nircompile.executor import run_float
    from nircompile.frontends.snntorch_fx import trace
    model = scale_weights(model, gain, 0).eval()
    x = np.random.default_rng(0).random((2,) + tuple(shape)).astype(np.float32)
    ref = loop_reference(model, x, layout, timesteps)
    g = trace(model, shape)
    got = list(run_float(g, x, timesteps).outputs.values())
    assert len(got) == len(ref)
    for a, b in zip(got, ref):
        assert b.any() and np.array_equal(a.reshape(b.shape), b)
    return x, g


def loop_deploys(model, shape, timesteps: int, layout: str = "loop", gain: float = 3.0,
                 min_agreement: float = 0.95):
    """:func:`loop_traced`, then the loihi2-sim lowering follows the folded float graph;
    returns the traced graph."""
    from nircompile.executor import run_float
    from nircompile.passes.pipelines import compile_graph
    x, g = loop_traced(model, shape, timesteps, layout, gain)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=timesteps)
    assert_sim_follows(comp.graph, x, timesteps, run_float(comp.folded_graph, x, timesteps).spikes,
                       min_agreement)
    return g


def assert_random_sim_follows(graph, x, timesteps: int, want: dict,
                              min_agreement: float = 0.85) -> None:
    """:func:`assert_sim_follows`' rule where a random model or graph (the fuzzers'
    ``tests/test_torch_fuzz.py``, ``tests/test_nir_fuzz.py``) may have a population that
    never spikes: both engines bit for bit; all neuron-steps of the populations the float
    graph makes spike agree over ``min_agreement``, each population of 8 neurons or more
    over 80 % (a population of two neurons behind a recurrent one drifts by quantization:
    84 % seen) with its firing rate within 0.1 of the float graph's. ``min_agreement``
    0.85, not 0.9: three recurrent populations of 4 neurons in a chain drift to 90 % by
    quantization over 14 steps, their rates within 0.03."""
    from nircompile.backends.loihi2_sim import build_network, simulate
    net = build_network(graph)
    slow = simulate(net, x, timesteps, engine="reference")
    fast = simulate(net, x, timesteps)
    same = total = 0
    for n in net.pops:
        assert np.array_equal(fast.spikes[n], slow.spikes[n]), n
        if n in want and n not in net.readouts and want[n].any():
            w = want[n].reshape(fast.spikes[n].shape)
            eq = fast.spikes[n] == w
            if w[0, 0].size >= 8:     # (one neuron of two near its threshold: 75 %)
                assert eq.mean() > 0.8, (n, eq.mean())
                assert abs(float(fast.spikes[n].mean()) - float(w.mean())) < 0.1, n
            same, total = same + eq.sum(), total + eq.size
    assert not total or same / total > min_agreement, same / total
