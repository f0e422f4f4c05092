"""compile_graph / compile_from_ctx on a small detector: report sections, stop/dump."""

import types

import numpy as np
import pytest
import torch

from nircompile.errors import UserError
from nircompile.options import CompileOptions
from nircompile.examples.bev_detector.model import SpikingBEVDetector
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes import check_lowered, compile_from_ctx, compile_graph

T = 4


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    m = SpikingBEVDetector(width=0.25, input_size=32)
    for mod in m.modules():  # random weights: lower thresholds so the network fires
        if hasattr(mod, "threshold") and isinstance(mod.threshold, torch.Tensor):
            mod.threshold.data.fill_(0.5)
    g = trace(m, (11, 32, 32))
    x = np.random.default_rng(0).random((1, 11, 32, 32), dtype=np.float32)
    calib = np.random.default_rng(1).random((3, 11, 32, 32), dtype=np.float32)
    return g, x, calib


@pytest.fixture(scope="module")
def compiled(small):
    g, x, calib = small
    return compile_graph(g, calib=calib, x_default=x, timesteps=T, profile="loihi1")


def test_full_pipeline_report(compiled, small):
    g = small[0]
    r = compiled
    assert r.passes_run == ["canonicalize", "outputs-of-populations", "scale-input",
                            "fold-batchnorm", "fold-scale",
                            "fold-groupnorm", "lower-maxpool", "compose-pools",
                            "fold-pool-into-linear", "insert-readout", "lower-reset-none",
                            "lower-concat", "select-channels", "compose-convs", "lower-add",
                            "compose-upsample",
                            "compose-dense", "identity-groups", "neuron-before-flatten",
                            "split-shared-synapses", "absorb-bias", "check-lowered", "quantize",
                            "check-limits"]
    assert check_lowered(r.folded_graph) == [] and check_lowered(r.graph) == []
    assert all(r.graph.node(n).quant is not None for n in r.graph.lif_names())
    assert r.folded_graph.node("stem.lif").quant is None
    rep = r.report
    gn = rep["groupnorm"]
    assert gn["chosen"] in gn["estimators"] and gn["reason"]
    assert len(gn["estimators"]) >= 2
    for est in gn["estimators"].values():
        assert "mean_agreement" in est["summary"] and "keypoints" in est
        assert set(est["per_layer"]) == set(g.lif_names())
    assert rep["calibration"]["frames"] == 2 and rep["calibration"]["heldout_frames"] == 1
    q = rep["quantization"]
    assert all(p["headroom_v"] > 1 for p in q["populations"].values())
    assert "per_layer" in q["fidelity"] and "keypoints" in q["fidelity"]
    assert rep["limits"]["profile"] == "loihi1"
    assert isinstance(rep["warnings"], list)


def test_stop_after_and_dump(small, tmp_path):
    g, x, _ = small
    r = compile_graph(g, calib=None, x_default=x, timesteps=2, stop_after="lower-concat",
                      dump_ir=tmp_path)
    assert r.passes_run[-1] == "lower-concat" and r.folded_graph is None
    assert (tmp_path / "12_lower-concat.json").is_file()
    assert any("no --calib" in w for w in r.warnings)
    with pytest.raises(UserError, match="stop-after"):
        compile_graph(g, calib=None, x_default=x, timesteps=2, stop_after="bogus")


def test_compile_from_ctx(small, tmp_path):
    g, x, calib = small
    opts = CompileOptions(target="loihi2-sim", gn_estimator="pooled",
                          quant_mode="per-population", input_bits=6)
    warnings = []
    ctx = types.SimpleNamespace(options=opts, graph=g, x=x, calib=calib[:1], timesteps=2,
                                report={}, warn=warnings.append, compiled={}, console=None)
    r = compile_from_ctx(ctx)
    assert ctx.report["passes"]["groupnorm"]["chosen"] == "pooled"
    assert ctx.report["passes"]["quantization"]["mode"] == "per-population"
    assert r.graph.node("input").encoding_bits == 6
    assert warnings == r.warnings
