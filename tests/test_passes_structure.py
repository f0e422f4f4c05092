"""Structural lowering passes (nircompile/passes/structure.py, lower.py): every pass runs the
float executor before and after and compares; the MaxPool relay is checked bit for bit on the
integer simulator; the tracer idioms of public models."""

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from torch import nn

from nircompile.backends.loihi2_sim import build_network, readout_values, simulate
from helpers.onnx_run import run_onnx

from nircompile.backends.onnx_export import build_model
from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import UnsupportedModel, trace
from nircompile.ir import MaxPool2d, Readout, Relay
from nircompile.passes.fold import FoldBatchNorm
from nircompile.passes.lower import AbsorbBias, FoldPoolIntoLinear, LowerAdd, check_lowered
from nircompile.passes.pipelines import compile_graph
from nircompile.passes.structure import Canonicalize, ComposePools, InsertReadout, LowerMaxPool

T = 5


def lk(beta=0.9, thr=0.5, **kw):
    return snn.Leaky(beta=beta, threshold=thr, init_hidden=True, **kw)


def _scaled(m, gain=3.0):
    torch.manual_seed(0)
    with torch.no_grad():
        for p in m.parameters():
            p.mul_(gain)
    return m.eval()


class PoolsEverywhere(nn.Module):
    """conv -> AvgPool -> LIF (bias through the pool), LIF -> sum pool -> conv, LIF -> MaxPool
    -> conv, residual current + spikes, AdaptiveAvgPool -> flatten -> linear readout, + c."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), lk()
        self.c2, self.p2, self.l2 = nn.Conv2d(4, 4, 3, padding=1), nn.AvgPool2d(2), lk()
        self.p3, self.c3, self.l3 = nn.LPPool2d(1, 2), nn.Conv2d(4, 6, 3, padding=1), lk()
        self.c4, self.l4 = nn.Conv2d(6, 6, 3, padding=1), lk()
        self.gap, self.fc = nn.AdaptiveAvgPool2d(1), nn.Linear(6, 3)

    def forward(self, x):
        s1 = F.max_pool2d(self.l1(self.c1(x)), 2)
        s2 = self.l2(self.p2(self.c2(s1)) + 0.1)
        s3 = self.l3(self.c3(self.p3(s2)))
        s4 = self.l4(self.c4(s3) + s3)
        return self.fc(self.gap(s4).flatten(1))


def _graph():
    return trace(_scaled(PoolsEverywhere()), (2, 16, 16))


def _x(shape=(2, 16, 16), b=2):
    return np.random.default_rng(0).random((b,) + shape).astype(np.float32)


def _outputs(g, x):
    return run_float(g, x, T).outputs


@pytest.mark.parametrize("passes", [
    [Canonicalize()],
    [Canonicalize(), LowerMaxPool()],
    [Canonicalize(), LowerMaxPool(), ComposePools()],
    [Canonicalize(), LowerMaxPool(), ComposePools(), FoldPoolIntoLinear()],
    [Canonicalize(), LowerMaxPool(), ComposePools(), FoldPoolIntoLinear(), InsertReadout()],
    [Canonicalize(), LowerMaxPool(), ComposePools(), FoldPoolIntoLinear(), InsertReadout(),
     LowerAdd(), AbsorbBias()],
])
def test_each_pass_keeps_the_float_function(passes):
    g = _graph()
    x = _x()
    before = run_float(g, x, T)
    h = g.copy()
    for p in passes:
        h, _ = p(h)
        h.check()
    after = run_float(h, x, T)
    for o in before.outputs:
        np.testing.assert_allclose(after.outputs[o], before.outputs[o], rtol=1e-5, atol=1e-5)
    for n in before.spikes:  # LIF names survive; float rounding may flip a rare spike
        assert (after.spikes[n] == before.spikes[n]).mean() > 0.995, n


def test_the_lowered_form_holds_pools_relays_identity_and_readout():
    g = _graph()
    res = compile_graph(g, calib=None, x_default=_x(), timesteps=T, quantize=False)
    h = res.graph
    assert check_lowered(h) == []
    kinds = {type(h.node(n)).__name__ for n in h.names()}
    assert "Relay" in kinds and "Readout" in kinds
    assert not kinds & {"MaxPool2d", "AvgPool2d", "LPPool2d", "AdaptiveAvgPool2d",
                        "AddConstant", "Add"}
    assert any(".identity[" in n for n in h.names())


def test_float_target_equals_snntorch_bit_for_bit():
    m = _scaled(PoolsEverywhere())
    g = trace(m, (2, 16, 16))
    x = _x()
    import snntorch.utils as su
    su.reset(m)
    with torch.no_grad():
        ref = np.stack([m(torch.as_tensor(x)).numpy() for _ in range(T)])
    assert np.array_equal(_outputs(g, x)["output.0"], ref)


def test_relay_is_the_exact_or_of_its_spikes_on_every_integer_engine():
    g = _graph()
    x = _x()
    q = compile_graph(g, calib=None, x_default=x, timesteps=T).graph
    net = build_network(q)
    relay = [n for n in net.pops if isinstance(net.pops[n].node, Relay)][0]
    src = net.groups[net.pops[relay].groups[0]].src
    fast = simulate(net, x, T, record_vmem=True)
    ref = simulate(net, x, T, engine="reference", record_vmem=True)
    for n in net.pops:
        assert np.array_equal(fast.spikes[n], ref.spikes[n]), n
        assert np.array_equal(fast.vmem[n], ref.vmem[n]), n
    s = torch.as_tensor(fast.spikes[src].astype(np.float32)).flatten(0, 1)
    want = F.max_pool2d(s, 2).reshape(fast.spikes[relay].shape).numpy().astype(np.uint8)
    assert np.array_equal(fast.spikes[relay], want)
    spikes, vmem, _ = run_onnx(build_model(q), q, x, T)
    assert all(np.array_equal(spikes[n], fast.spikes[n]) for n in net.pops)
    for lif in net.readouts:
        assert np.array_equal(vmem[lif], fast.vmem[lif])


def test_readout_value_is_the_models_output_up_to_quantization():
    class Head(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(8, 4)

        def forward(self, x):
            return self.fc(x)
    g = trace(Head().eval(), (8,))
    x = _x((8,))
    q = compile_graph(g, calib=None, x_default=x, timesteps=T).graph
    net = build_network(q)
    (lif,) = net.readouts
    assert isinstance(net.pops[lif].node, Readout)
    sim = simulate(net, x, T)
    got = readout_values(net.pops[lif], sim.outputs["output.0"])
    want = run_float(g, x, T).outputs["output.0"]
    np.testing.assert_allclose(got, want, atol=0.02 * np.abs(want).max())


def test_maxpool_of_currents_is_refused_naming_the_layer():
    class CurMax(nn.Module):
        def __init__(self):
            super().__init__()
            self.c, self.mp, self.l = nn.Conv2d(1, 2, 3), nn.MaxPool2d(2), lk()

        def forward(self, x):
            return self.l(self.mp(self.c(x)))
    g = trace(CurMax().eval(), (1, 8, 8))
    assert g.of_type(MaxPool2d) == ["mp"]
    with pytest.raises(UserError, match=r"^mp \(MaxPool2d\) reads c, a synaptic current"):
        compile_graph(g, calib=None, x_default=_x((1, 8, 8)), timesteps=T)


def test_reshapes_dropouts_and_output_tuples_trace():
    class Shapes(nn.Module):
        def __init__(self):
            super().__init__()
            self.c, self.l = nn.Conv2d(1, 2, 3, padding=1), lk(output=True)
            self.d, self.i = nn.Dropout2d(0.3), nn.Identity()
            self.fl, self.un = nn.Flatten(1, 3), nn.Unflatten(1, (128,))
            self.fc, self.l2 = nn.Linear(128, 3), lk()

        def forward(self, x):
            spk, mem = self.l(self.i(self.d(self.c(x))))
            y = self.un(self.fl(spk))              # a full flatten, then a no-op unflatten
            y = y.view(y.size(0), -1).reshape(-1, 128)
            return self.l2(self.fc(y))
    g = trace(Shapes().eval(), (1, 8, 8))
    ops = [g.node(n).op for n in g.topo_order()]
    assert ops.count("Flatten") == 1 and "Dropout2d" not in ops


def test_time_loop_forward_is_traced_as_its_repeated_step():
    class Loop(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc1, self.lif1 = nn.Linear(4, 3), snn.Leaky(beta=0.9)

        def forward(self, x):
            mem = self.lif1.init_leaky()
            out = []
            for _ in range(25):
                spk, mem = self.lif1(self.fc1(x), mem)
                out.append(spk)
            return torch.stack(out)
    g = trace(Loop(), (4,))
    assert g.meta["time_loop"]["steps"] == 25
    assert [g.node(n).op for n in g.topo_order()] == ["Input", "Linear", "LIF", "Output"]


def test_error_lists_at_most_ten_items():
    class Many(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(4, 4)

        def forward(self, x):
            for _ in range(30):
                x = torch.sin(self.fc(x))
            return x
    with pytest.raises(UnsupportedModel) as e:
        trace(Many(), (4,))
    assert str(e.value).count(";") <= 10 and "more)" in str(e.value)


def test_batchnorm_then_pool_compose():
    class BNPool(nn.Module):
        def __init__(self):
            super().__init__()
            self.c, self.bn, self.p, self.l = (nn.Conv2d(1, 3, 3), nn.BatchNorm2d(3),
                                               nn.AvgPool2d(2), lk())

        def forward(self, x):
            return self.l(self.p(self.bn(self.c(x))))
    m = _scaled(BNPool())
    m.bn.running_mean.fill_(0.2)
    g = trace(m, (1, 10, 10))
    x = _x((1, 10, 10))
    h, _ = FoldBatchNorm()(g.copy())
    h, changed = ComposePools()(h)
    assert changed and check_lowered(AbsorbBias()(h)[0]) == []
    np.testing.assert_allclose(run_float(h, x, T).outputs["output.0"],
                               run_float(g, x, T).outputs["output.0"])


def test_membrane_output_float_exact_and_integer_targets_agree():
    import onnxruntime as ort
    import snntorch.utils as su

    from nircompile.intsem import encode_input
    from nircompile.ir import MembraneOutput

    class MemOut(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc, self.l = nn.Linear(8, 6), lk(0.8)
            self.fc2, self.l2 = nn.Linear(6, 3), lk(0.9, output=True, reset_mechanism="zero")

        def forward(self, x):
            spk, mem = self.l2(self.fc2(self.l(self.fc(x))))
            return mem
    m = _scaled(MemOut())
    x = _x((8,))
    g = trace(m, (8,))
    assert isinstance(g.node("output.0"), MembraneOutput)
    su.reset(m)
    with torch.no_grad():
        ref = np.stack([m(torch.as_tensor(x)).numpy() for _ in range(T)])
    assert np.array_equal(run_float(g, x, T).outputs["output.0"], ref)
    q = compile_graph(g, calib=None, x_default=x, timesteps=T).graph
    net = build_network(q)
    fast, slow = simulate(net, x, T), simulate(net, x, T, engine="reference")
    assert np.array_equal(fast.outputs["output.0"], slow.outputs["output.0"])
    model = build_model(q)
    sess = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    state = {i.name: np.zeros([2] + list(i.shape[1:]),
                              np.uint8 if i.name.endswith(":s") else np.int32)
             for i in sess.get_inputs() if i.name != "input_q"}
    got = []
    for _ in range(T):
        out = dict(zip(names, sess.run(names, {"input_q": encode_input(x, 8, np.uint8), **state})))
        state = {k: out[f"{k}_next"] for k in state}
        got.append(out["output.0"])
    assert np.array_equal(np.stack(got), fast.outputs["output.0"])


def test_pipelined_schedule_with_relays_and_readouts_equals_aligned():
    from nircompile.backends.loihi2_sim import balance_delays
    g = _graph()
    x = _x()
    q = compile_graph(g, calib=None, x_default=x, timesteps=T).graph
    aligned = simulate(build_network(q), x, T, record_vmem=True)
    balance_delays(q)
    net = build_network(q)
    fast = simulate(net, x, T, schedule="pipelined", record_vmem=True)
    slow = simulate(net, x, T, schedule="pipelined", engine="reference", record_vmem=True)
    for n in net.pops:
        assert np.array_equal(fast.spikes[n], slow.spikes[n]), n
        assert np.array_equal(fast.window(n), aligned.spikes[n]), n
        assert np.array_equal(fast.window(n, "vmem"), aligned.vmem[n]), n


def test_maxpool_of_currents_opt_in_approximation_is_named_and_measured():
    class CurMax(nn.Module):
        def __init__(self):
            super().__init__()
            self.c, self.mp, self.l = nn.Conv2d(1, 3, 3), nn.MaxPool2d(2), lk()
            self.fc, self.l2 = nn.Linear(3 * 3 * 3, 4), lk()

        def forward(self, x):
            return self.l2(self.fc(self.l(self.mp(self.c(x))).flatten(1)))
    g = trace(_scaled(CurMax()), (1, 8, 8))
    x = _x((1, 8, 8))
    with pytest.raises(UserError, match="--maxpool-currents after-neuron"):
        compile_graph(g, calib=None, x_default=x, timesteps=T)
    res = compile_graph(g, calib=None, x_default=x, timesteps=T, maxpool_currents="after-neuron")
    assert any("approximation --maxpool-currents after-neuron: mp" in w for w in res.warnings)
    assert isinstance(res.graph.node("l"), Relay) and "l.prepool" in res.graph
    net = build_network(res.graph)
    fast, slow = simulate(net, x, T), simulate(net, x, T, engine="reference")
    assert all(np.array_equal(fast.spikes[n], slow.spikes[n]) for n in net.pops)
    ref = run_float(g, x, T).spikes["l"]
    assert fast.spikes["l"].shape == ref.shape  # parity compares it with the original neuron
