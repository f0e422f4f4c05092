"""The accepted-but-wrong guard (nircompile/passes/guard.py): recorded on every compile, and
a lowering or quantization that changes the model is refused naming the layer."""

from __future__ import annotations

import numpy as np
import pytest
from neuron_models import build

from nircompile.frontends.snntorch_fx import trace
from nircompile.passes import guard as guardmod
from nircompile.passes import lower as lowermod
from nircompile.passes import quantize as quantmod
from nircompile.passes.guard import GuardError, check_held, check_lowering
from nircompile.passes.pipelines import compile_graph

T = 6


def _case(case="per_neuron_threshold_conv"):
    model, x = build(case)
    graph = trace(model, tuple(x.shape[1:]))
    return graph, np.clip(x.numpy() / 1.5, 0, 1)


def test_every_compile_records_both_checks():
    graph, x = _case()
    res = compile_graph(graph, calib=x, x_default=x, timesteps=T)
    g = res.report["guard"]
    assert g["lowering"]["population_steps_checked"] >= 2
    assert g["lowering"]["max_rel_membrane_error"] < 1e-5
    assert g["parameters"]["parameters"] >= 4
    # float only (no quantization): the lowering check still runs
    res = compile_graph(graph, calib=x, x_default=x, timesteps=T, quantize=False)
    assert "lowering" in res.report["guard"] and "parameters" not in res.report["guard"]


def test_a_lowering_that_changes_the_model_is_refused(monkeypatch):
    """A bias lost in lowering (simulated by a broken absorb-bias) is an error naming lif1."""
    graph, x = _case("synaptic_conv")
    real = lowermod.AbsorbBias.__call__

    def lose_bias(self, g):
        g, changed = real(self, g)
        g.node("lif1").bias = None
        return g, changed

    monkeypatch.setattr(lowermod.AbsorbBias, "__call__", lose_bias)
    with pytest.raises(GuardError, match=r"^lif1: the lowered network's membrane differs"):
        compile_graph(graph, calib=x, x_default=x, timesteps=T)


def test_check_lowering_names_the_first_wrong_population():
    graph, x = _case("synaptic_conv")
    res = compile_graph(graph, calib=x, x_default=x, timesteps=T, quantize=False)
    lowered = res.folded_graph
    bad = lowered.copy()
    fc2 = bad.inputs("lif2")[0]
    bad.node(fc2).weight = bad.node(fc2).weight * 1.1
    check_lowering(lowered, lowered, x, T)      # identical graphs pass
    with pytest.raises(GuardError, match=r"^lif2: "):
        check_lowering(lowered, bad, x, T)


def test_a_parameter_collapsed_per_channel_is_refused(monkeypatch):
    """The quantizer's former per-neuron threshold bug (pixel (0, 0) for the whole channel)
    is caught by the parameter check, naming the layer and the parameter."""
    graph, x = _case()

    def first_pixel(rows, shape, dtype=np.int64):
        return np.ascontiguousarray(rows[:, 0]).astype(dtype)

    monkeypatch.setattr(quantmod, "_by_channel", first_pixel)
    with pytest.raises(GuardError, match=r"^lif1: the threshold is not held"):
        compile_graph(graph, calib=x, x_default=x, timesteps=T)


@pytest.mark.parametrize("field", ["dv", "weights", "bias"])
def test_check_held_catches_each_parameter(field):
    graph, x = _case("per_neuron_decays_conv" if field != "bias" else "synaptic_conv")
    res = compile_graph(graph, calib=x, x_default=x, timesteps=T)
    q = res.graph
    check_held(q)
    lif = q.node("lif1")
    if field == "dv":
        dv = np.asarray(lif.quant.dv)
        lif.quant.dv = np.full(dv.shape[:1], int(dv.mean()), np.int64)   # one per channel
        match = "beta"
    elif field == "weights":
        g = q.node(q.inputs("lif2")[0])
        g.weight_mant = np.where(g.weight_mant > 0, g.weight_mant - 1, g.weight_mant) \
            .astype(g.weight_mant.dtype)
        match = "the weights"
    else:
        lif.bias = np.asarray(lif.bias) * 2 + 0.5
        match = "the bias"
    with pytest.raises(GuardError, match=match):
        check_held(q)


def test_guard_costs_little_on_the_shipped_detector():
    """Both checks on the shipped 64 x 64 detector: a small part of the compile."""
    from pathlib import Path

    from nircompile.api import load_model
    from nircompile.options import CompileOptions
    root = Path(__file__).resolve().parents[1] / "examples" / "bev_detector"
    lm = load_model(str(root / "checkpoint.pt"), CompileOptions())
    cal = np.load(root / "calib_frames.npy")[:2]
    res = compile_graph(lm.graph, calib=cal, x_default=cal[:1], timesteps=lm.timesteps)
    g = res.report["guard"]
    assert g["lowering"]["populations"] >= 20 and g["parameters"]["parameters"] >= 50
    assert g["lowering"]["seconds"] + g["parameters"]["seconds"] < 0.5 * res.report["seconds"]
    assert guardmod.GUARD_STEPS == 4
