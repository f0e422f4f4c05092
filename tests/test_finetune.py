"""Deployment-aware fine-tuning (nircompile.finetune): the trainable module computes the
network the compiler deploys; measured against the compiler's dequantized graph, the
bit-exact simulator and the unfolded model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nircompile.backends.loihi2_sim import simulate
from nircompile.backends.loihi2_sim.parity import deployable_parity, output_agreement
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.finetune import deployable
from nircompile.frontends.snntorch_fx import trace
from nircompile.passes.fidelity import compare_spikes, summarize
from nircompile.passes.pipelines import compile_graph
from nircompile.passes.quantize import dequantize, quantize_input

T = 4


@pytest.fixture
def setup(small_detector):
    rng = np.random.default_rng(0)
    calib = rng.random((4, 11, 32, 32)).astype(np.float32) * (rng.random((4, 11, 32, 32)) < 0.3)
    x = rng.random((2, 11, 32, 32)).astype(np.float32) * (rng.random((2, 11, 32, 32)) < 0.3)
    return small_detector, calib, x


def _mean(ref, test):
    return summarize(compare_spikes(ref, test))["mean_agreement"]


def test_module_is_the_dequantized_compiled_network(setup):
    model, calib, x = setup
    dm = deployable(model, calib, T, chip_rounding=False)
    res = dm.compile()
    deq = run_float(dequantize(res.graph), quantize_input(x, 8), T).spikes
    mod = dm.spikes(x)
    assert set(mod) == set(res.graph.lif_names())
    assert _mean(deq, mod) >= 0.999
    assert dm.report["folded"]["groupnorm"] and dm.report["folded"]["estimator"]


def test_module_tracks_the_simulator_and_folds_like_the_compiler(setup):
    model, calib, x = setup
    dm = deployable(model, calib, T, gn_calib=calib[:3])   # the compile's 3 calibration frames
    sim = simulate(dm.compile().graph, x, T)
    mod = dm.spikes(x)
    assert _mean(mod, {n: sim.window(n) for n in mod}) >= 0.99
    # the exported plain model's float graph is the compiler's fold of the GN model
    est = dm.report["folded"]["estimator"]
    ref = compile_graph(trace(model, (11, 32, 32)), calib=calib, x_default=x[:1],
                        timesteps=T, gn_estimator=est, quantize=False, max_calib_frames=4)
    exp = compile_graph(trace(dm.export(), (11, 32, 32)), calib=calib, x_default=x[:1],
                        timesteps=T, quantize=False)
    assert _mean(run_float(ref.folded_graph, x, T).spikes,
                 run_float(exp.folded_graph, x, T).spikes) >= 0.999


def test_straight_through_gradients_and_refresh(setup):
    model, calib, x = setup
    dm = deployable(model, calib, T)
    m = dm.model.train()
    for mod in m.modules():
        if hasattr(mod, "reset_mem"):
            mod.reset_mem()
    out = [m.step(torch.from_numpy(x)) for _ in range(T)]
    loss = sum(o.float().mean() for step in out for o in step)
    loss.backward()
    conv = m.db1.c1.conv.parametrizations.weight.original
    thr = m.db1.c1.lif.parametrizations.threshold.original
    beta = m.db1.c1.lif.parametrizations.beta.original
    assert conv.grad is not None and float(conv.grad.abs().sum()) > 0
    assert thr.grad is not None and beta.grad is not None
    # the forward value is on the grid: mantissas are integers within 8 bits
    fq = dm.weight_q["db1.c1.conv"]
    w = m.db1.c1.conv.weight.detach().double()
    mant = w * fq.scale.view(-1, 1, 1, 1) / 2.0 ** fq.exps[0]
    assert torch.allclose(mant, mant.round(), atol=1e-6) and float(mant.abs().max()) <= 127
    with torch.no_grad():
        conv.mul_(1.5)
    dm.refresh()
    assert dm.report["refreshes"] == 2
    res = dm.last_compile
    assert int(res.graph.node("db1.c1.conv").weight_exp) == int(fq.exps[0])
    assert torch.allclose(fq.scale, torch.as_tensor(res.graph.node("db1.c1.lif").quant.scale))


def test_export_loads_into_the_folded_architecture(setup):
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    model, calib, _ = setup
    dm = deployable(model, calib, T)
    folded = SpikingBEVDetector(width=0.25, input_size=32, timesteps=4, gn_groups=0)
    folded.load_state_dict(dm.state_dict())
    assert not any(isinstance(mm, torch.nn.GroupNorm) for mm in folded.modules())


def test_bad_calibration_shape_is_a_user_error(setup):
    model, calib, _ = setup
    with pytest.raises(UserError, match="calibration frames"):
        deployable(model, calib[:, :5], T, input_shape=(11, 32, 32))


def test_output_agreement_top1_and_argmax():
    rng = np.random.default_rng(1)
    ref = {"cls": (rng.random((4, 8, 10)) < 0.3).astype(np.uint8),
           "map": (rng.random((4, 2, 5, 6, 6)) < 0.3).astype(np.uint8)}
    same = output_agreement(ref, ref)
    assert same["cls"]["top1"] == 1.0 and same["cls"]["count_agreement"] == 1.0
    assert same["map"]["argmax_agreement"] == 1.0
    other = {"cls": np.zeros_like(ref["cls"]), "map": ref["map"]}
    other["cls"][:, :, 9] = 1   # every sample's top-1 becomes class 9
    got = output_agreement(ref, other)["cls"]["top1"]
    want = float(np.mean(ref["cls"].sum(0).argmax(1) == 9))
    assert got == want


def test_deployable_parity_reports_both_references(setup):
    model, calib, x = setup
    dm = deployable(model, calib, T)
    seen = []
    rep = deployable_parity(dm, x, readout_agreement=lambda r, t: seen.append(set(r)) or
                            {"n": len(r)})
    for key in ("module", "float_folded"):
        r = rep["references"][key]
        assert r["layers_compared"] == len(dm.groups)
        assert set(r["outputs"]) == set(rep["output_layers"])
        assert r["readout"] == {"n": 3}
    assert rep["references"]["module"]["summary"]["mean_agreement"] >= 0.99


def _bn_net(pool: bool):
    import snntorch as snn
    from torch import nn

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = nn.Conv2d(2, 6, 3, padding=1)
            self.bn = nn.BatchNorm2d(6)
            self.lif = snn.Leaky(beta=0.9, threshold=0.4, init_hidden=True)
            self.pool = nn.AvgPool2d(2) if pool else nn.Identity()
            self.lifp = snn.Leaky(beta=0.9, threshold=0.2, init_hidden=True) if pool \
                else nn.Identity()
            self.conv2 = nn.Conv2d(6, 3, 3, padding=1)
            self.out = snn.Leaky(beta=0.8, threshold=0.4, init_hidden=True)

        def step(self, x):
            return self.out(self.conv2(self.lifp(self.pool(self.lif(self.bn(self.conv(x)))))))

    torch.manual_seed(1)
    net = Net()
    with torch.no_grad():
        net.bn.running_mean.uniform_(-0.2, 0.2)
        net.bn.running_var.uniform_(0.5, 2.0)
    return net.eval()


def test_batchnorm_folds_exactly_and_pooling_is_refused():
    rng = np.random.default_rng(2)
    calib = rng.random((4, 2, 8, 8)).astype(np.float32)
    net = _bn_net(pool=False)
    dm = deployable(net, calib, T)
    assert dm.report["folded"]["batchnorm"] == ["bn"]
    assert isinstance(dm.export().bn, torch.nn.Identity)
    ref = run_float(trace(net, (2, 8, 8)), calib, T).spikes          # BN model, float
    fold = run_float(trace(dm.export(), (2, 8, 8)), calib, T).spikes  # folded, float
    assert _mean(ref, fold) >= 0.999
    sim = simulate(dm.compile().graph, calib, T)
    mod = dm.spikes(calib)
    assert _mean(mod, {n: sim.window(n) for n in mod}) >= 0.99
    with pytest.raises(UserError, match="pooling"):
        deployable(_bn_net(pool=True), calib, T)
