"""The trace check (nircompile.frontends.snntorch_check): every run from a torch model first
compares the traced graph with the model's own forward, so a form the tracer reads wrongly is
refused instead of deployed.

A tracing defect is simulated by tracing right and then changing the graph (a weight: seen
in the first step; a decay: seen only in the second); the model itself is unchanged.
"""

import json

import numpy as np
import pytest
import snntorch as snn
import torch
import zoo
from helpers.snn import save_checkpoint
from torch import nn

import nircompile.frontends.torch_file as torch_file
from nircompile import compile as nc_compile
from nircompile.cli import main
from nircompile.errors import UserError
from nircompile.frontends.snntorch_check import CHECK_STEPS, check_against_module
from nircompile.frontends.snntorch_fx import trace
from nircompile.frontends.torch_file import LoadedModel
from nircompile.ir import LIF, Linear


def _gain(model, g=3.0):
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(g)
    return model


def _ck(tmp_path):
    torch.manual_seed(0)
    m = _gain(zoo.ConvLinear())
    return m, str(save_checkpoint(m, tmp_path / "m.pt", (2, 8, 8), 3, arch="zoo:ConvLinear"))


def _broken(monkeypatch, edit):
    """The file frontend's trace, followed by ``edit(graph)``: a tracer defect."""
    real = torch_file.trace

    def wrong(model, shape):
        g = real(model, shape)
        edit(g)
        return g
    monkeypatch.setattr(torch_file, "trace", wrong)


def _weight_off(g):
    n = next(n for n in g.topo_order() if g.node(n).op in ("Conv2d", "Linear"))
    g.node(n).weight = np.asarray(g.node(n).weight * np.float32(1.5))


def _decay_off(g):
    for n in g.lif_names():
        node = g.node(n)
        node.beta = np.asarray(np.asarray(node.beta, np.float32) * np.float32(0.5))


def test_a_faithful_trace_is_checked_and_reported(tmp_path):
    _, ck = _ck(tmp_path)
    assert main([ck, "--target", "float", "-o", str(tmp_path / "o")]) == 0
    rep = json.loads((tmp_path / "o" / "report.json").read_text())
    chk = rep["model"]["trace_check"]
    assert chk["result"] == "equal" and chk["steps"] == CHECK_STEPS
    assert chk["outputs"] >= 1 and chk["populations"] >= 1
    assert "trace check" in rep["timing"]["phases"]


def test_loihi2_sim_checks_against_its_reference_run(tmp_path, monkeypatch):
    """On loihi2-sim the check reads the traced graph's steps from the float reference run
    the target starts anyway (one frame, background runs on): the same result as running
    the graph itself; with two frames it runs the graph itself."""
    from nircompile.backends.loihi2_sim import reference_run
    monkeypatch.setattr(reference_run, "usable_cores", lambda: 2)
    _, ck = _ck(tmp_path)
    x2 = tmp_path / "x2.npy"
    np.save(x2, np.random.default_rng(0).random((2, 2, 8, 8), np.float32))
    for args, run in (([], "the target's float reference run of the traced graph"),
                      (["--input", str(x2)], "its own")):
        out = tmp_path / f"o{len(args)}"
        assert main([ck, "--target", "loihi2-sim", "-o", str(out)] + args) == 0
        chk = json.loads((out / "report.json").read_text())["model"]["trace_check"]
        assert chk["graph_run"] == run and chk["result"] == "equal", chk


@pytest.mark.parametrize("edit, step", [(_weight_off, 1), (_decay_off, 2)])
@pytest.mark.parametrize("target", ["float", "loihi2-sim", "nir"])
def test_a_wrong_trace_is_refused_before_anything_is_written(tmp_path, capsys, monkeypatch,
                                                             edit, step, target):
    _, ck = _ck(tmp_path)
    _broken(monkeypatch, edit)
    out = tmp_path / "o"
    code = main([ck, "--target", target, "-o", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "does not compute what the model's forward computes" in err[0], err[0]
    assert f"at step {step}" in err[0], err[0]
    assert not out.exists()


def test_a_wrong_trace_is_named_before_a_pass_that_fails_on_it(tmp_path, capsys, monkeypatch):
    """The comparison comes after the pass pipeline (it may read the target's reference
    run); when a pass fails, the check is finished first, and the wrong trace is what the
    one line says."""
    import nircompile.api as api
    _, ck = _ck(tmp_path)
    _broken(monkeypatch, _weight_off)

    def failing(*a, **k):
        raise UserError("a pass failed on the graph")
    monkeypatch.setattr(api, "compile_from_ctx", failing)
    code = main([ck, "--target", "loihi2-sim", "-o", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "does not compute what" in err[0], err


def test_the_api_refuses_a_wrong_trace_of_a_module(monkeypatch):
    torch.manual_seed(0)
    m = _gain(zoo.ConvLinear())
    _broken(monkeypatch, _weight_off)
    with pytest.raises(UserError, match="does not compute what the model's forward"):
        nc_compile(m, "float", x=np.random.default_rng(0).random((1, 2, 8, 8), np.float32),
                   timesteps=2, input_shape=(2, 8, 8))


def test_validate_refuses_a_wrong_trace_before_its_journal(tmp_path, capsys, monkeypatch):
    _, ck = _ck(tmp_path)
    data = tmp_path / "frames.npy"
    np.save(data, np.random.default_rng(0).random((2, 2, 8, 8), np.float32))
    _broken(monkeypatch, _weight_off)
    out = tmp_path / "val"
    code = main(["validate", ck, "--data", str(data), "-o", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "does not compute what the model's forward" in err[-1], err
    assert not out.exists() or not any(out.iterdir())


def test_a_difference_the_frontend_announced_is_a_warning():
    """Where the frontend noted that the float graph computes in another float order or
    precision than the model, a difference is that note's, not a tracing defect."""
    torch.manual_seed(0)
    m = _gain(zoo.ConvLinear())
    g = trace(m, (2, 8, 8))
    _weight_off(g)
    src = {"warnings": ["float reference: a layer computes in float64 in snnTorch"]}
    loaded = LoadedModel(graph=g, module=m, input_shape=(2, 8, 8), timesteps=3, source=src)
    x = np.random.default_rng(0).random((1, 2, 8, 8), np.float32)
    section = check_against_module(loaded, x, 3)
    assert section["result"].startswith("differs")
    assert any("differs from the model's own forward" in w for w in src["warnings"])


class _Loop(nn.Module):
    """snnTorch's tutorial loop, reading x[step] (time-major) or the same x, stacking its
    outputs on dim 0 or batch-first on dim 1."""

    def __init__(self, time_major: bool, stack_dim: int):
        super().__init__()
        self.time_major, self.stack_dim = time_major, stack_dim
        self.fc1, self.lif1 = nn.Linear(12, 10), snn.Leaky(beta=0.9)
        self.fc2, self.lif2 = nn.Linear(10, 4), snn.Leaky(beta=0.8)

    def forward(self, x):
        mem1, mem2 = self.lif1.init_leaky(), self.lif2.init_leaky()
        rec = []
        for step in range(5):
            spk1, mem1 = self.lif1(self.fc1(x[step] if self.time_major else x), mem1)
            spk2, mem2 = self.lif2(self.fc2(spk1), mem2)
            rec.append(spk2)
        return torch.stack(rec, dim=self.stack_dim)


@pytest.mark.parametrize("time_major, stack_dim", [(False, 0), (True, 0)])
def test_loop_models_are_compared_step_by_step(time_major, stack_dim):
    torch.manual_seed(0)
    m = _gain(_Loop(time_major, stack_dim))
    x = np.random.default_rng(0).random((1, 12), np.float32)
    g = trace(m, (12,))
    loaded = LoadedModel(graph=g, module=m, input_shape=(12,), timesteps=5, source={})
    section = check_against_module(loaded, x, 5)
    assert section["result"] == "equal", section
    assert section["populations"] == 2 and section["outputs"] == 1
    lin = next(n for n in g.topo_order() if isinstance(g.node(n), Linear))
    g.node(lin).weight = g.node(lin).weight * np.float32(-1.0)
    with pytest.raises(UserError, match="at step 1"):
        check_against_module(LoadedModel(graph=g, module=m, input_shape=(12,), timesteps=5,
                                         source={}), x, 5)


def test_graph_lif_names_are_the_modules_checked():
    torch.manual_seed(0)
    m = _gain(zoo.ConvLinear())
    g = trace(m, (2, 8, 8))
    names = {n for n in g.lif_names() if isinstance(g.node(n), LIF)}
    assert names <= {n for n, mod in m.named_modules() if isinstance(mod, snn.SpikingNeuron)}


class _DictOut(zoo.ConvLinear):
    def forward(self, x):
        return {"spikes": super().forward(x)}


class _Fails(zoo.ConvLinear):
    def forward(self, x):
        raise RuntimeError("needs a batch of 2")


def test_a_return_value_it_cannot_compare_leaves_the_layers_compared():
    torch.manual_seed(0)
    m = _gain(zoo.ConvLinear())
    g = trace(m, (2, 8, 8))
    x = np.random.default_rng(0).random((1, 2, 8, 8), np.float32)
    other = _DictOut()
    other.load_state_dict(m.state_dict())
    section = check_against_module(LoadedModel(graph=g, module=other, input_shape=(2, 8, 8),
                                               timesteps=3, source={}), x, 3)
    assert section == {"steps": 2, "outputs": 0, "populations": 2, "result": "equal",
                       "graph_run": "its own"}
    src = {}
    section = check_against_module(LoadedModel(graph=g, module=_Fails(), input_shape=(2, 8, 8),
                                               timesteps=3, source=src), x, 3)
    assert section["result"] == ("not compared: the model's forward raised RuntimeError on "
                                 "the input frame")
    assert any("not checked against the model's own forward" in w for w in src["warnings"])
