"""Cross-target agreement on a zoo of small models no other test names: for each model the
frontend accepts, every target that accepts it says the same thing.

* float target == snnTorch's own forward, bit for bit (``helpers.snn.same_as_snntorch``);
* ``nir``: the file the target writes, read back by nircompile's NIR frontend, runs equal to
  the float graph it was written from (the traced graph with BatchNorm folded and NIR's
  exact rewrites, ``nir_export.nir_float_graph``) bit for bit, and that graph's outputs are
  the float target's; where snnTorch's own ``import_from_nir`` can read the file (zero reset,
  one threshold per population, one Output) its spikes are snnTorch's too;
* ``onnx`` in onnxruntime == ``loihi2-sim`` (the fast engine) bit for bit: every
  population's spikes, its state after the step (``P:v_next``: the pre-reset ``v`` less the
  reset the step applied) and every graph Output the export declares (spikes, or the int32
  pre-reset ``v`` of a readout / membrane output);
* ``loihi2``: the mapping covers every neuron of every population of the quantized network
  exactly once, lists every synapse group of it with its source, and its usage recomputed
  from ``mapping.json`` alone (``artifact.verify``) has no problem;
* ``lava``: the written ``lava_net.py`` in lava-nc 0.10 == ``loihi2-sim --schedule
  pipelined`` (spikes and membranes; ``tests/test_lava_target.py``'s runner, skipped without
  Python 3.10);
* the CLI: ``loihi2-sim --save-spikes`` and ``onnx`` on one checkpoint and one ``--input``
  agree bit for bit, and ``model.nir`` compiled again by the CLI is the same float network.

Forms: Conv1d audio nets (stride, dilation, groups, AvgPool1d/MaxPool1d), BatchNorm1d MLPs
with per-neuron thresholds, an upsampling neck concatenated with a skip, residual adds,
MaxPool2d of spikes, global average pooling, per-neuron beta/threshold, recurrent neurons
(RLeaky, linear and convolutional), Synaptic neurons, leaky-integrator readouts, a plain
Linear readout, membrane outputs, two heads, immediate reset (``reset_delay=False``),
depthwise-separable convs and a strided transposed conv; and the forms this file's fixes
made deployable: upsampled conv currents (an FPN merge), pools and upsamplings of a
concatenation (DenseNet transitions, a U-Net decoder), recurrent populations across tiles.
"""

from __future__ import annotations

import json

import nir
import numpy as np
import onnxruntime as ort
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from helpers.onnx_run import run_onnx
from helpers.snn import same_as_snntorch, save_checkpoint
from torch import nn

from nircompile.backends.loihi2_map import artifact
from nircompile.backends.loihi2_map import profile as map_profile
from nircompile.backends.loihi2_map.mapper import map_network
from nircompile.backends.loihi2_sim import build_network, simulate
from nircompile.backends.nir_export import nir_float_graph, write_nir
from nircompile.backends.onnx_export import build_model, start_state
from nircompile.executor import frames_view, run_float
from nircompile.frontends.nir_import import load as load_nir
from nircompile.intsem import encode_input
from nircompile.passes.pipelines import compile_graph
from test_lava_target import lava_python, lava_vs_sim, post_step_v  # noqa: F401  (fixture)

T = 4


def lk(beta=0.9, thr=0.5, **kw):
    return snn.Leaky(beta=beta, threshold=thr, init_hidden=True, **kw)


class Audio1d(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv1d(2, 6, 5, stride=2, padding=2), lk()
        self.c2, self.l2 = nn.Conv1d(6, 6, 3, dilation=2, padding=2, groups=3), lk(0.8, 0.4)
        self.p = nn.AvgPool1d(2)
        self.fc, self.l3 = nn.Linear(6 * 8, 4), lk(0.85, 0.3)

    def forward(self, x):
        s = self.l2(self.c2(self.l1(self.c1(x))))
        return self.l3(self.fc(self.p(s).flatten(1)))


class BN1dMLP(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1, self.bn1 = nn.Linear(16, 12), nn.BatchNorm1d(12)
        self.l1 = snn.Leaky(beta=0.9, threshold=torch.linspace(0.2, 0.8, 12),
                            init_hidden=True, learn_threshold=True)
        self.fc2, self.bn2 = nn.Linear(12, 8), nn.BatchNorm1d(8)
        self.l2 = lk(0.8, 0.4, reset_mechanism="zero")
        self.fc3 = nn.Linear(8, 3)
        self.ro = snn.Leaky(beta=0.7, init_hidden=True, reset_mechanism="none", output=True)

    def forward(self, x):
        s = self.l2(self.bn2(self.fc2(self.l1(self.bn1(self.fc1(x))))))
        _, mem = self.ro(self.fc3(s))
        return mem


class UpNeck(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), lk()
        self.c2, self.l2 = nn.Conv2d(4, 6, 3, stride=2, padding=1), lk()
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.c3, self.l3 = nn.Conv2d(10, 4, 3, padding=1), lk(0.8, 0.4)

    def forward(self, x):
        a = self.l1(self.c1(x))
        b = self.l2(self.c2(a))
        return self.l3(self.c3(torch.cat([self.up(b), a], 1)))


class ResPool(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), lk()
        self.c2, self.l2 = nn.Conv2d(4, 4, 3, padding=1), lk(0.8, 0.4)
        self.c3 = nn.Conv2d(4, 4, 3, padding=1)
        self.l3 = lk(0.9, 0.5, reset_mechanism="zero")
        self.mp = nn.MaxPool2d(2)
        self.c4, self.l4 = nn.Conv2d(4, 6, 3, padding=2, dilation=2), lk()
        self.gap, self.fc = nn.AdaptiveAvgPool2d(1), nn.Linear(6, 3)
        self.l5 = lk(0.9, 0.2)

    def forward(self, x):
        a = self.l1(self.c1(x))
        b = self.l2(self.c2(a))
        c = self.l3(self.c3(b) + a)
        d = self.l4(self.c4(self.mp(c)))
        return self.l5(self.fc(self.gap(d).flatten(1)))


class PerNeuronThr(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(2, 4, 3, padding=1, groups=2)
        g = torch.Generator().manual_seed(3)
        self.l1 = snn.Leaky(beta=torch.rand(4, 8, 8, generator=g) * 0.4 + 0.55,
                            threshold=torch.rand(4, 8, 8, generator=g) * 0.5 + 0.25,
                            init_hidden=True, learn_beta=True, learn_threshold=True)
        self.c2, self.l2 = nn.Conv2d(4, 4, 3, stride=2, padding=1), lk(0.9, 0.4)
        self.fc = nn.Linear(64, 5)
        self.l3 = lk(0.8, 0.3, reset_mechanism="zero")

    def forward(self, x):
        return self.l3(self.fc(self.l2(self.c2(self.l1(self.c1(x)))).flatten(1)))


class RecurrentMLP(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(10, 12)
        self.r1 = snn.RLeaky(beta=0.85, threshold=0.5, linear_features=12, init_hidden=True)
        self.fc2, self.l2 = nn.Linear(12, 4), lk(0.9, 0.3)

    def forward(self, x):
        return self.l2(self.fc2(self.r1(self.fc1(x))))


class SynapticConv(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(2, 4, 3, padding=1)
        self.s1 = snn.Synaptic(alpha=0.7, beta=0.85, threshold=0.5, init_hidden=True)
        self.p = nn.AvgPool2d(2)
        self.fc = nn.Linear(4 * 16, 5)
        self.s2 = snn.Synaptic(alpha=0.6, beta=0.9, threshold=0.4, init_hidden=True,
                               reset_mechanism="zero")

    def forward(self, x):
        return self.s2(self.fc(self.p(self.s1(self.c1(x))).flatten(1)))


class LIReadout(nn.Module):
    """conv -> LIF -> flatten -> linear -> leaky integrator (mem readout)."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(1, 4, 3, stride=2, padding=1), lk()
        self.fc = nn.Linear(4 * 16, 3)
        self.li = snn.Leaky(beta=0.8, init_hidden=True, reset_mechanism="none", output=True)

    def forward(self, x):
        _, mem = self.li(self.fc(self.l1(self.c1(x)).flatten(1)))
        return mem


class ConcatFlat(nn.Module):
    """Two branches concatenated flat into a Linear."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 3, 3, padding=1), lk()
        self.c2, self.l2 = nn.Conv2d(2, 2, 5, padding=2, stride=2), lk(0.8, 0.4)
        self.fc, self.l3 = nn.Linear(3 * 64 + 2 * 16, 4), lk(0.9, 0.3)

    def forward(self, x):
        a = self.l1(self.c1(x)).flatten(1)
        b = self.l2(self.c2(x)).flatten(1)
        return self.l3(self.fc(torch.cat([a, b], 1)))


class DepthSep(nn.Module):
    """Depthwise-separable: grouped 3x3 depthwise (groups=C) + pointwise, ConvTranspose up."""

    def __init__(self):
        super().__init__()
        self.c0, self.l0 = nn.Conv2d(2, 6, 3, padding=1), lk()
        self.dw, self.l1 = nn.Conv2d(6, 6, 3, stride=2, padding=1, groups=6), lk(0.8, 0.4)
        self.pw, self.l2 = nn.Conv2d(6, 4, 1), lk()
        self.ct, self.l3 = nn.ConvTranspose2d(4, 2, 2, stride=2), lk(0.9, 0.3)

    def forward(self, x):
        return self.l3(self.ct(self.l2(self.pw(self.l1(self.dw(self.l0(self.c0(x))))))))



class MemOut(nn.Module):
    """Returns the spikes and the membrane of a spiking Leaky (membrane output)."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), lk()
        self.fc = nn.Linear(4 * 64, 5)
        self.l2 = snn.Leaky(beta=0.85, threshold=0.4, init_hidden=True, output=True)

    def forward(self, x):
        spk, mem = self.l2(self.fc(self.l1(self.c1(x)).flatten(1)))
        return spk, mem


class LinearReadout(nn.Module):
    """The last layer is a Linear with no neuron after it (a readout of summed currents)."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1, stride=2), lk()
        self.fc = nn.Linear(4 * 16, 3)

    def forward(self, x):
        return self.fc(self.l1(self.c1(x)).flatten(1))


class ImmediateReset(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1 = nn.Linear(12, 10)
        self.l1 = snn.Leaky(beta=0.9, threshold=0.5, init_hidden=True, reset_delay=False)
        self.fc2 = nn.Linear(10, 4)
        self.l2 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True, reset_delay=False,
                            reset_mechanism="zero")

    def forward(self, x):
        return self.l2(self.fc2(self.l1(self.fc1(x))))



class ConvRecurrent(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(2, 4, 3, padding=1)
        self.r1 = snn.RLeaky(beta=0.85, threshold=0.5, conv2d_channels=4, kernel_size=3,
                             init_hidden=True)
        self.fc, self.l2 = nn.Linear(4 * 64, 4), lk(0.9, 0.3)

    def forward(self, x):
        return self.l2(self.fc(self.r1(self.c1(x)).flatten(1)))




class TwoHeads(nn.Module):
    """Two outputs from different depths; a shared population read by both heads; a
    leaky-integrator readout head and a spiking head."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, padding=1), lk()
        self.c2, self.l2 = nn.Conv2d(4, 4, 3, padding=1, stride=2), lk(0.8, 0.4)
        self.fa = nn.Linear(4 * 16, 3)
        self.ra = snn.Leaky(beta=0.9, init_hidden=True, reset_mechanism="none", output=True)
        self.fb, self.lb = nn.Linear(4 * 64, 2), lk(0.9, 0.3)

    def forward(self, x):
        a = self.l1(self.c1(x))
        b = self.l2(self.c2(a))
        _, m = self.ra(self.fa(b.flatten(1)))
        return self.lb(self.fb(a.flatten(1))), m


class PerNeuronBeta1d(nn.Module):
    """Conv1d with per-channel beta (C, 1) and per-neuron threshold (C, L)."""

    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv1d(2, 4, 3, padding=1)
        self.l1 = snn.Leaky(beta=torch.linspace(0.6, 0.95, 4).reshape(4, 1),
                            threshold=torch.linspace(0.2, 0.7, 4 * 12).reshape(4, 12),
                            init_hidden=True)
        self.mp = nn.MaxPool1d(2)
        self.c2, self.l2 = nn.Conv1d(4, 4, 3, stride=2, padding=1), lk(0.8, 0.4)
        self.fc, self.l3 = nn.Linear(4 * 3, 3), lk(0.9, 0.3, reset_mechanism="zero")

    def forward(self, x):
        s = self.l2(self.c2(self.mp(self.l1(self.c1(x)))))
        return self.l3(self.fc(s.flatten(1)))




class CatPool(nn.Module):
    """Two branches' spikes concatenated, average-pooled, then a conv (a DenseNet transition:
    ``torchvision/models/densenet.py`` ``_Transition`` pools the concatenated features of a
    dense block before the next block's convs)."""

    def __init__(self):
        super().__init__()
        self.c1, self.l1 = nn.Conv2d(2, 3, 3, padding=1), lk()
        self.c2, self.l2 = nn.Conv2d(2, 2, 1), lk(0.8, 0.4)
        self.c3, self.l3 = nn.Conv2d(5, 4, 3, padding=1), lk()

    def forward(self, x):
        s = torch.cat([self.l1(self.c1(x)), self.l2(self.c2(x))], 1)
        return self.l3(self.c3(F.avg_pool2d(s, 2)))


class CatMap(nn.Module):
    """Two branches' spikes concatenated, then max-pooled (``mode="max"``: a DenseNet-BC
    stem/transition written with ``nn.MaxPool2d``) or nearest-upsampled (``mode="up"``: a
    U-Net decoder that upsamples the merged features, ``F.interpolate(torch.cat(...))``)
    before a conv."""

    def __init__(self, mode="max"):
        super().__init__()
        self.mode = mode
        s = 1 if mode == "max" else 2
        self.c1, self.l1 = nn.Conv2d(2, 3, 3, padding=1, stride=s), lk()
        self.c2, self.l2 = nn.Conv2d(2, 2, 1, stride=s), lk(0.8, 0.4)
        self.c3, self.l3 = nn.Conv2d(5, 4, 3, padding=1), lk()

    def forward(self, x):
        s = torch.cat([self.l1(self.c1(x)), self.l2(self.c2(x))], 1)
        m = F.max_pool2d(s, 2) if self.mode == "max" else F.interpolate(s, scale_factor=2)
        return self.l3(self.c3(m))


MODELS = {
    "CatPool": (CatPool, (2, 8, 8)),
    "Audio1d": (Audio1d, (2, 32)),
    "BN1dMLP": (BN1dMLP, (16,)),
    "UpNeck": (UpNeck, (2, 8, 8)),
    "ResPool": (ResPool, (2, 8, 8)),
    "PerNeuronThr": (PerNeuronThr, (2, 8, 8)),
    "RecurrentMLP": (RecurrentMLP, (10,)),
    "SynapticConv": (SynapticConv, (2, 8, 8)),
    "LIReadout": (LIReadout, (1, 8, 8)),
    "ConcatFlat": (ConcatFlat, (2, 8, 8)),
    "DepthSep": (DepthSep, (2, 8, 8)),
    "MemOut": (MemOut, (2, 8, 8)),
    "LinearReadout": (LinearReadout, (2, 8, 8)),
    "ImmediateReset": (ImmediateReset, (12,)),
    "ConvRecurrent": (ConvRecurrent, (2, 8, 8)),
    "TwoHeads": (TwoHeads, (2, 8, 8)),
    "PerNeuronBeta1d": (PerNeuronBeta1d, (2, 12)),
}


def _built(name):
    """``(model, x, traced graph, compiled)``: the float target equal to snnTorch, then the
    default pipeline on the same frames."""
    cls, shape = MODELS[name]
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(cls().eval(), shape, T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    return model, x, g, comp


def onnx_outputs(model, graph, x, timesteps):
    """The graph Outputs the ONNX export declares, per step ``[T, B, ...]``, in onnxruntime."""
    net = build_network(graph)
    xs = frames_view(np.asarray(x, np.float32), net.input_shape)
    q = encode_input(xs, net.encoding_bits, np.int32 if net.input_signed else np.uint8,
                     net.input_scale, net.input_signed)
    so = ort.SessionOptions()
    so.intra_op_num_threads = so.inter_op_num_threads = 1
    sess = ort.InferenceSession(model.SerializeToString(), so,
                                providers=["CPUExecutionProvider"])
    start = start_state(net)
    state = {}
    for p, pop in net.pops.items():
        for k, dt in (("u", np.int32), ("v", np.int32), ("s", np.uint8)):
            a = start.get(f"{p}:{k}")
            shp = (q.shape[0], *pop.shape)
            state[f"{p}:{k}"] = np.zeros(shp, dt) if a is None else \
                np.ascontiguousarray(np.broadcast_to(a, shp))
    names = [o.name for o in sess.get_outputs()]
    rec = {o: [] for o in net.outputs}
    for _ in range(timesteps):
        res = dict(zip(names, sess.run(names, {"input_q": q, **state})))
        state = {k: res[f"{k}_next"] for k in state}
        for o in rec:
            rec[o].append(res[o])
    return {o: np.stack(v) for o, v in rec.items()}


def assert_onnx_is_sim(q, x):
    """onnxruntime on the ONNX export == the fast engine of loihi2-sim, bit for bit."""
    net = build_network(q)
    sim = simulate(net, x, T, record_vmem=True)
    model = build_model(q)
    spikes, vnext, _ = run_onnx(model, q, x, T)
    for p in net.pops:
        np.testing.assert_array_equal(spikes[p], sim.spikes[p], err_msg=p)
        np.testing.assert_array_equal(
            vnext[p].astype(np.int64), post_step_v(net, p, sim.vmem[p], sim.spikes[p]),
            err_msg=f"v after the step of {p}")
    outs = onnx_outputs(model, q, x, T)
    valued = net.value_outputs()
    assert set(outs) == set(net.outputs) and outs
    for o, p in net.outputs.items():
        want = net.as_output(o, sim.vmem[p] if o in valued else sim.spikes[p])
        np.testing.assert_array_equal(outs[o].astype(np.int64), want.astype(np.int64),
                                      err_msg=o)
    assert any(s.any() for s in sim.spikes.values())
    return sim


def assert_mapping_accounts(q):
    """Every neuron of every population mapped once, every group listed, usage verified,
    the tiles' synapses those of the network (``geometry.layer_counts``)."""
    from nircompile.geometry import layer_counts
    net = build_network(q)
    m = map_network(net, map_profile.load("loihi2"), rates={p: 0.1 for p in net.pops},
                    timesteps=T)
    doc = artifact.mapping_json(m)
    assert artifact.verify(doc) == []
    if not any(p.role == "relay" for p in m.net.pops.values()):
        want = sum(layer_counts(net.groups[g].node, tuple(
            net.pops[net.groups[g].src].shape if net.groups[g].src in net.pops
            else net.input_shape), tuple(pop.shape))[1]
            for pop in net.pops.values() for g in pop.groups)
        assert sum(int(u["connections"].sum()) for u in m.usage.values()) == want
    pops = {p["name"]: p for p in doc["network"]["populations"]}
    for name, pop in net.pops.items():
        seen = np.zeros(pop.shape if len(pop.shape) == 3 else (pop.shape[0], 1, 1), int)
        for c in doc["cores"]:
            if c["population"] == name:
                (c0, c1), (y0, y1), (x0, x1) = c["channels"], c["rows"], c["cols"]
                seen[c0:c1, y0:y1, x0:x1] += 1
        assert (seen == 1).all(), name
        want = sorted(net.groups[g].src for g in pop.groups)
        got = pops[name]["groups"]
        relayed = [g["src"] for g in got if g["src"] not in net.pops and g["src"] != net.input]
        assert relayed or sorted(g["src"] for g in got) == want, name


def assert_nir_round_trip(g, x, tmp_path):
    """The NIR file of the float graph, read back, runs like it; its outputs are the float
    target's."""
    ng = nir_float_graph(g)
    path = tmp_path / "m.nir"
    write_nir(ng, path, T)
    back = load_nir(path).graph
    want, got, fl = run_float(ng, x, T), run_float(back, x, T), run_float(g, x, T)
    assert len(got.outputs) == len(want.outputs) == len(fl.outputs)
    for a, b, c in zip(want.outputs.values(), got.outputs.values(), fl.outputs.values()):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
        np.testing.assert_array_equal(np.asarray(a).reshape(np.shape(c)), c)
    return path


@pytest.mark.parametrize("name", sorted(MODELS))
def test_targets_agree(name, tmp_path):
    _, x, g, comp = _built(name)
    assert_nir_round_trip(g, x, tmp_path)
    assert_onnx_is_sim(comp.graph, x)
    assert_mapping_accounts(comp.graph)


class Audio1dZero(Audio1d):
    """:class:`Audio1d` with zero reset everywhere (what snnTorch's importer reads)."""

    def __init__(self):
        super().__init__()
        for m in (self.l1, self.l2, self.l3):
            m.reset_mechanism = "zero"
            m.reset_mechanism_val = torch.as_tensor(1)


def test_snntorch_reads_our_nir_file_of_a_1d_audio_net(tmp_path):
    """snnTorch's own ``import_from_nir`` on the ``nir`` export of a Conv1d net (written as
    ``(C, 1, L)`` Conv2d/AvgPool2d): the same spikes as the snnTorch model (zero reset, one
    threshold per population: what its importer reads)."""
    import nirtorch  # noqa: F401  (snnTorch's NIR import needs it; a test extra)
    from snntorch.import_nir import import_from_nir
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(Audio1dZero().eval(), (2, 32), T)
    path = assert_nir_round_trip(g, x, tmp_path)
    (want,) = run_float(g, x, T).outputs.values()
    for b in range(x.shape[0]):
        net = import_from_nir(nir.read(path))
        got = []
        with torch.no_grad():
            for _ in range(T):
                o = net(torch.from_numpy(x[b:b + 1].reshape(1, 2, 1, 32)))
                got.append((o[0] if isinstance(o, tuple) else o).numpy())
        np.testing.assert_array_equal(np.stack(got).reshape(T, -1), want[:, b])
    assert want.any()


class WideRecurrent(nn.Module):
    """A convolutional RLeaky of 16 x 32 x 32 neurons: more than one core's 8192, so its
    recurrent group crosses tiles (snntorch ``RLeaky(conv2d_channels=, kernel_size=)``)."""

    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(2, 16, 3, padding=1)
        self.r1 = snn.RLeaky(beta=0.85, threshold=0.5, conv2d_channels=16, kernel_size=3,
                             init_hidden=True)
        self.c2, self.l2 = nn.Conv2d(16, 4, 3, stride=4, padding=1), lk(0.9, 0.3)

    def forward(self, x):
        return self.l2(self.c2(self.r1(self.c1(x))))


@pytest.mark.parametrize("profile", ["loihi2", "loihi2-optimistic"])
def test_mapping_counts_the_output_axons_of_a_recurrent_group(profile):
    """A recurrent population's spikes reach its own tiles through output axons like any
    reader's. The mapper left them out of its cost (its usage differed from the one
    ``mapping.json`` gives by recomputation: ``recorded output_axons 256 != 320`` on
    :class:`ConvRecurrent`); now the tiling search counts them per candidate and the
    recorded usage is the recomputed one, here with the loop across several tiles, for the
    tiles predicted for Lava's compiler (``loihi2``: the loop's axon-map entries counted
    too) and for the own partitioner (``loihi2-optimistic``)."""
    from nircompile.frontends.snntorch_fx import trace
    torch.manual_seed(0)
    g = trace(WideRecurrent().eval(), (2, 32, 32))
    x = np.random.default_rng(0).random((1, 2, 32, 32), dtype=np.float32)
    q = compile_graph(g, calib=None, x_default=x, timesteps=2).graph
    net = build_network(q)
    m = map_network(net, map_profile.load(profile), rates={p: 0.1 for p in net.pops},
                    timesteps=2)
    doc = artifact.mapping_json(m)
    assert artifact.verify(doc) == []
    assert doc["basis"] == {"loihi2": "lava", "loihi2-optimistic": "search"}[profile]
    tiles = [c for c in doc["cores"] if c["population"] == "r1"]
    assert len(tiles) > 1
    assert all(c["usage"]["output_axons"] > 0 for c in tiles)


@pytest.mark.parametrize("name", ["PerNeuronBeta1d", "TwoHeads", "ImmediateReset"])
def test_lava_agrees_with_loihi2_sim(name, lava_python, tmp_path):
    _, x, _, comp = _built(name)
    lava_vs_sim(lava_python, comp.graph, x, tmp_path, T)


def test_cli_targets_agree(tmp_path):
    """One checkpoint, one ``--input``: ``loihi2-sim --save-spikes`` and ``onnx`` (run in
    onnxruntime) give the same spikes; ``model.nir`` of the ``nir`` target loads as the same
    float network (the float target's outputs on the CLI's frames)."""
    from nircompile.cli import main
    from nircompile.frontends.torch_file import load_model
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(UpNeck().eval(), (2, 8, 8), T)
    ck = save_checkpoint(model, tmp_path / "m.pt", (2, 8, 8), T,
                         arch="test_target_agreement:UpNeck")
    np.save(tmp_path / "x.npy", x)
    common = [str(ck), "--input", str(tmp_path / "x.npy"), "--timesteps", str(T)]
    for target in ("loihi2-sim", "onnx", "nir", "loihi2"):
        extra = ["--save-spikes"] if target == "loihi2-sim" else []
        assert main([*common, "--target", target, "-o", str(tmp_path / target), *extra]) == 0
    with np.load(tmp_path / "loihi2-sim" / "spikes.npz") as z:
        sim = {k: z[k] for k in z.files}
    import onnx
    q = load_model(str(ck)).graph
    q = compile_graph(q, calib=None, x_default=x, timesteps=T).graph
    spikes, _, _ = run_onnx(onnx.load(tmp_path / "onnx" / "model.onnx"), q, x, T)
    assert set(spikes) == set(sim)
    for p in sim:
        np.testing.assert_array_equal(spikes[p], sim[p], err_msg=p)
    back = load_nir(tmp_path / "nir" / "model.nir").graph
    for a, b in zip(run_float(back, x, T).outputs.values(), run_float(g, x, T).outputs.values()):
        np.testing.assert_array_equal(a, b)
    doc = json.loads((tmp_path / "loihi2" / "mapping.json").read_text())
    assert artifact.verify(doc) == []


class UpsampledCurrents(nn.Module):
    """An FPN-style top-down merge of currents: ``F.interpolate(conv(x), 2) + lateral``
    (torchvision ``ops/feature_pyramid_network.py`` ``FeaturePyramidNetwork.forward``: the
    inner conv's output upsampled and added to the next lateral 1x1 conv), here on spikes,
    with a strided transposed conv as the second term (``mode="sum_t"``) or the upsampled
    current alone into a neuron (``mode="alone"``)."""

    def __init__(self, mode="lateral"):
        super().__init__()
        self.mode = mode
        self.c1, self.l1 = nn.Conv2d(2, 4, 3, stride=2, padding=1), lk()
        self.inner = nn.Conv2d(4, 3, 3, padding=1)
        self.lateral = nn.Conv2d(2, 3, 1)
        self.ct = nn.ConvTranspose2d(4, 3, 3, stride=2, padding=1, output_padding=1)
        self.l2 = lk(0.8, 0.4)

    def forward(self, x):
        a = self.l1(self.c1(x))
        up = F.interpolate(self.inner(a), scale_factor=2, mode="nearest")
        if self.mode == "alone":
            return self.l2(up)
        return self.l2(up + (self.ct(a) if self.mode == "sum_t" else self.lateral(x)))


@pytest.mark.parametrize("mode", ["lateral", "sum_t", "alone"])
def test_upsampled_conv_currents_deploy_on_every_target(mode, tmp_path):
    """The nearest upsampling of a conv's output (a current) read by a neuron or a sum was
    refused by every integer target (``add: adds ['Conv2d', 'Upsample'] outputs; an Add must
    sum only synapse outputs``; alone: ``no structured composite form``) though the float and
    NIR targets ran it: it is one transposed conv (kernel ``s*K``, stride ``s``), composed on
    the chip's pipeline. Float == snnTorch, the simulator follows the folded graph, ONNX ==
    loihi2-sim, the mapping accounts for it, the NIR file round-trips."""
    from helpers.snn import assert_sim_follows
    from nircompile.ir import ConvTranspose2d
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(UpsampledCurrents(mode).eval(), (2, 8, 8), T,
                                   any_spikes=True)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    q = comp.graph
    assert isinstance(q.node("interpolate"), ConvTranspose2d) and "inner" not in q
    want = run_float(comp.folded_graph, x, T).spikes
    assert_sim_follows(q, x, T, want, 0.97)
    assert_onnx_is_sim(q, x)
    assert_mapping_accounts(q)
    assert_nir_round_trip(g, x, tmp_path)


def test_upsampled_strided_conv_current_is_refused_in_one_line():
    """A conv of stride 2 upsampled by 2 has no synapse form: one line naming it."""
    from nircompile.errors import UserError

    class M(UpsampledCurrents):
        def __init__(self):
            super().__init__()
            self.inner = nn.Conv2d(4, 3, 3, stride=2, padding=1)

        def forward(self, x):
            a = self.l1(self.c1(x))
            return self.l2(F.interpolate(self.inner(a), scale_factor=4) + self.lateral(x))

    from nircompile.frontends.snntorch_fx import trace
    g = trace(M().eval(), (2, 8, 8))
    x = np.random.default_rng(0).random((1, 2, 8, 8), dtype=np.float32)
    with pytest.raises(UserError, match="upsampling interpolate of inner") as e:
        compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert "\n" not in str(e.value)


def test_cli_lava_agrees_with_cli_loihi2_sim(lava_python, tmp_path):
    """``--target lava`` from the CLI, its ``lava_net.py`` run in lava-nc 0.10 on the same
    frames: the spikes of ``loihi2-sim --schedule pipelined --save-spikes`` (aligned steps
    both), on a 1-d model with per-neuron thresholds (``PerNeuronBeta1d``)."""
    from nircompile.cli import main
    from test_lava_target import run_lava
    torch.manual_seed(0)
    model, x, _ = same_as_snntorch(PerNeuronBeta1d().eval(), (2, 12), T)
    ck = save_checkpoint(model, tmp_path / "m.pt", (2, 12), T,
                         arch="test_target_agreement:PerNeuronBeta1d")
    np.save(tmp_path / "x.npy", x)
    common = [str(ck), "--input", str(tmp_path / "x.npy"), "--timesteps", str(T)]
    assert main([*common, "--target", "lava", "-o", str(tmp_path / "lava")]) == 0
    assert main([*common, "--target", "loihi2-sim", "--schedule", "pipelined",
                 "--save-spikes", "-o", str(tmp_path / "sim")]) == 0
    with np.load(tmp_path / "sim" / "spikes.npz") as z:
        sim = {k: z[k] for k in z.files}
    got, _ = run_lava(lava_python, tmp_path / "lava", x, membranes=False)
    assert sorted(got) == sorted(sim)
    for p in sim:
        np.testing.assert_array_equal(got[p], sim[p], err_msg=p)
    assert any(v.any() for v in sim.values())


def test_nir_target_writes_a_pool_of_a_concatenation(tmp_path):
    """``avg_pool(cat(a, b)) -> conv``: loihi2-sim, onnx and loihi2 ran it, the ``nir`` target
    refused it (``concatenation cat feeds avg_pool2d (AvgPool2d); only a Conv2d ... can be
    split per input``). A pool is per channel, so it is the concatenation of the pooled
    parts; the conv after it is split per part. The file, read back, is the float target."""
    import nircompile
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(CatPool().eval(), (2, 8, 8), T, any_spikes=True)
    r = nircompile.compile(model, target="nir", x=x, input_shape=(2, 8, 8), timesteps=T)
    assert r.report["nir"]["node_types"]["AvgPool2d"] == 2
    back = load_nir(r.path / "model.nir").graph
    (a,), (b,) = run_float(back, x, T).outputs.values(), run_float(g, x, T).outputs.values()
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("name", ["Audio1d", "PerNeuronBeta1d", "RecurrentMLP", "MemOut"])
def test_nir_file_compiles_to_the_same_integer_network(name, tmp_path):
    """The ``nir`` export read back and compiled for loihi2-sim: the same spikes at every
    output's population as the model compiled from PyTorch (one float network, one
    quantization)."""
    _, x, g, comp = _built(name)
    back = load_nir(assert_nir_round_trip(g, x, tmp_path)).graph
    qb = compile_graph(back, calib=None, x_default=x, timesteps=T).graph
    na, nb = build_network(comp.graph), build_network(qb)
    a, b = simulate(na, x, T), simulate(nb, x, T)
    assert list(na.outputs) == list(nb.outputs)
    for o in na.outputs:
        np.testing.assert_array_equal(b.spikes[nb.outputs[o]], a.spikes[na.outputs[o]], o)


@pytest.mark.parametrize("mode", ["max", "up"])
def test_a_pool_or_upsampling_of_a_concatenation_deploys(mode, tmp_path):
    """``max_pool2d(cat(a, b))`` / ``interpolate(cat(a, b))`` before a conv: refused by
    loihi2-sim, onnx and loihi2 (``max_pool2d.sum (SumPool2d) reads the concatenation cat``,
    ``interpolate (Upsample) reads the concatenation cat; only Conv2d, ... can be split``) and
    for max by nir too, while the float target ran them. A per-channel map of a
    concatenation is the concatenation of the mapped parts (``passes.lower.
    concat_after_channel_maps``, shared by lower-concat and the NIR export). Float ==
    snnTorch, the simulator follows the folded graph, onnx == loihi2-sim, the mapping
    accounts, the NIR file is the float target."""
    from helpers.snn import assert_sim_follows
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(CatMap(mode).eval(), (2, 8, 8), T, any_spikes=True)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.97)
    assert_onnx_is_sim(comp.graph, x)
    assert_mapping_accounts(comp.graph)
    assert_nir_round_trip(g, x, tmp_path)
