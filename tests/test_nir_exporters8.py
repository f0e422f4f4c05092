"""NIR forms of other libraries' exporters and of hand-written files that no earlier test
covers (tests/test_nir_exporters*.py, test_nir_fuzz.py name theirs): each is exact against
NIR's own equations (``tests/nir_reference.py``, float64; every neuron's spikes bit for bit)
with the loihi2-sim lowering following the folded float graph and ``--target nir`` read
back to the same outputs, or is refused in one line (exit 2 from the CLI, no traceback).

Forms from real exporters (facts from their sources, cited per test): spikingjelly 2.0's
``export_to_nir`` of ``Conv1d`` (``stride``/``padding``/``dilation`` as ints, ``input_shape``
the signal's length), ``CUBALIFNode`` (``tau_syn = dt/(1 - c_decay)``, ``w_in = tau_syn/dt``,
``r = tau_mem/dt``), ``ParametricLIFNode`` and ``LIFNode(decay_input=False)`` (``r = tau``)
(github:fangwei123456/spikingjelly ``spikingjelly/activation_based/nir_exchange/to_nir.py``);
snnTorch 1.0's ``RLeaky(all_to_all=False)`` (``w_rec = Linear(diag(V))``), which nirtorch 2.6
inlines as top-level nodes named ``r.lif``, ``r.w_rec`` (github:jeshraghian/snntorch
``snntorch/export_nir.py``); sinabs' ``Conv1d`` with one-element tuples and the batch axis
in the Input's and the neurons' shapes (github:synsense/sinabs ``sinabs/nir.py``).

Defects fixed here (before -> after):

* a neuron's edge to itself (``N -> N``; NIR delivers a loop's previous step, so ``N`` reads
  its own last spikes through an identity): refused as "a loop ... not a neuron's own
  recurrent synapse" -> the LIF's recurrent synapse of ones (flat, conv, nested, beside a
  loop through a ``Linear``);
* a layer of 0 units (``Affine`` of weight ``(0, N)``) or a pool window larger than its
  input: the float target ran, loihi2-sim exit 1 ``internal error: PassError: pass
  'quantize' ...`` -> one line naming the node and its empty output;
* a parameter stored as text (``v_threshold`` of bytes): exit 1 ``internal error:
  ValueError: could not convert string to float``; complex weights: accepted, the imaginary
  part dropped silently (an accepted-but-wrong result) -> one line naming the node and field;
* an unknown node type (``'Affinee'``) or a node without ``type``: ``AssertionError:
  AssertionError`` / ``KeyError: 'type'`` -> the node, its type and the types nir knows;
* the graph metadata ``dt`` or ``timesteps`` as an array of one element (``[1e-4]``,
  ``[10]``): refused as "not a positive number" -> read as that number;
* a 1-d signal's input given in NIR's own shape (``--input`` of ``[B, C, L]`` for an Input
  ``(C, L)``, which the model holds as ``(C, 1, L)``): exit 2 ``the model needs [B, C, 1,
  L]`` -> the same values read in the model's shape (``nircompile/data.py`` ``batch_of``);
* no ``timesteps`` anywhere: ``--timesteps None is not given`` -> ``--timesteps is not
  given``;
* an Affine/Conv bias whose size is not the outputs (``(3,)`` for 8, ``(1,)`` for 3
  channels, a per-position ``(C, H, W)``) or a Conv's groups that do not divide its output
  channels: imported, then exit 1 ``internal error: RuntimeError`` at the float run; a
  ``(2, 4)`` bias of 8 outputs flattened and run -> one line naming the node (the IR's
  ``Linear``/``Conv2d`` checks, and the importer's reading of NIR's ``W x + b``);
* a Conv1d ``stride``/``dilation``/``padding`` of two values: the first taken silently ->
  one line (a one-element tuple stays exact).
"""

from __future__ import annotations

import copy

import h5py
import nir
import numpy as np
import pytest
from helpers.nir_nodes import cli_refuses, deploys_via_cli, nir_lif, normal_weights

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load

T = 16
DT = 1e-4
_w = normal_weights


def _lif(shape, thr=0.5, tau=5e-4):
    return nir_lif(shape, thr, tau, DT)


def _chain(nodes, extra=(), meta=None):
    keys = list(nodes)
    return nir.NIRGraph(nodes=nodes, edges=list(zip(keys[:-1], keys[1:])) + list(extra),
                        metadata={"dt": DT} if meta is None else meta, type_check=False)


def _conv(rng, cin, cout, k=3, pad=1, scale=0.8):
    return nir.Conv2d(input_shape=np.array([6, 6]), weight=_w(rng, cout, cin, k, k, scale=scale),
                      bias=_w(rng, cout, scale=0.1), stride=1, padding=pad, dilation=1, groups=1)


def _frames(rng, *shape, scale=2.0):
    return (rng.random((2,) + shape) * scale).astype(np.float32)


def _refused(path, capsys, tmp_path, *match, target="loihi2-sim"):
    """The CLI refuses ``path`` with exit 2 and ONE error line holding every ``match``."""
    return cli_refuses(path, capsys, tmp_path / "refused", T, *match, target=target)


def _deploys(ng, x, tmp_path, capsys, ref=None):
    """:func:`helpers.nir_nodes.deploys_via_cli` at this file's ``T`` and ``DT``."""
    return deploys_via_cli(ng, x, tmp_path, capsys, T, DT, ref)


# --- hand-written forms of the exporters' node kinds ---------------------------------------

def _form(name):
    rng = np.random.default_rng(sum(map(ord, name)))
    if name == "conv1d-arrays-groups":
        # Conv1d parameters as 1-element arrays and tuples, a grouped conv, a zero bias
        c1 = nir.Conv1d(input_shape=40, weight=_w(rng, 8, 2, 5, scale=0.8),
                        bias=_w(rng, 8, scale=0.1), stride=np.array([2]), padding=np.array([2]),
                        dilation=np.array([1]), groups=2)
        c2 = nir.Conv1d(input_shape=20, weight=_w(rng, 4, 8, 3, scale=0.5),
                        bias=np.zeros(4, np.float32), stride=(1,), padding=(2,), dilation=(2,),
                        groups=1)
        return _chain({"input": nir.Input(np.array([4, 40])), "c1": c1, "l1": _lif((8, 20), 0.4),
                       "c2": c2, "l2": _lif((4, 20), 0.3),
                       "output": nir.Output(np.array([4, 20]))}), _frames(rng, 4, 40)
    if name == "conv2d-asymmetric":
        # padding per axis [2, 0], dilation (2, 1), stride a numpy integer, groups 2
        c = nir.Conv2d(input_shape=np.array([8, 8]), weight=_w(rng, 4, 1, 3, 3, scale=0.8),
                       bias=_w(rng, 4, scale=0.1), stride=np.int64(1), padding=np.array([2, 0]),
                       dilation=np.array([2, 1]), groups=2)
        return _chain({"input": nir.Input(np.array([2, 8, 8])), "c": c, "l1": _lif((4, 8, 6), 0.4),
                       "output": nir.Output(np.array([4, 8, 6]))}), _frames(rng, 2, 8, 8)
    if name == "avgpool-padded-sumpool-overlapping":
        c = nir.Conv2d(input_shape=np.array([8, 8]), weight=_w(rng, 3, 2, 3, 3, scale=0.8),
                       bias=_w(rng, 3, scale=0.1), stride=1, padding=1, dilation=1, groups=1)
        return _chain({
            "input": nir.Input(np.array([2, 8, 8])), "c": c, "l1": _lif((3, 8, 8), 0.4),
            "p": nir.AvgPool2d(kernel_size=np.array([3, 3]), stride=np.array([2, 2]),
                               padding=np.array([1, 1])),
            "l2": _lif((3, 4, 4), 0.1),
            "p2": nir.SumPool2d(kernel_size=np.array([2, 2]), stride=np.array([1, 1]),
                                padding=np.array([0, 0])),
            "l3": _lif((3, 3, 3), 0.5), "output": nir.Output(np.array([3, 3, 3]))}), \
            _frames(rng, 2, 8, 8)
    if name == "flatten-negative-dims-linear":
        return _chain({"input": nir.Input(np.array([2, 6, 6])), "c": _conv(rng, 2, 3),
                       "l1": _lif((3, 6, 6), 0.4),
                       "f": nir.Flatten(input_type={"input": np.array([3, 6, 6])}, start_dim=-3,
                                        end_dim=-1),
                       "fc": nir.Linear(_w(rng, 5, 108, scale=0.3)), "l2": _lif((5,), 0.3),
                       "output": nir.Output(np.array([5]))}), _frames(rng, 2, 6, 6)
    if name == "flatten-of-a-signal":
        c1 = nir.Conv1d(input_shape=16, weight=_w(rng, 6, 3, 3, scale=0.8),
                        bias=_w(rng, 6, scale=0.1), stride=1, padding=1, dilation=1, groups=1)
        return _chain({"input": nir.Input(np.array([3, 16])), "c": c1, "l1": _lif((6, 16), 0.4),
                       "f": nir.Flatten(input_type={"input": np.array([6, 16])}, start_dim=0,
                                        end_dim=-1),
                       "fc": nir.Affine(_w(rng, 5, 96, scale=0.3), _w(rng, 5, scale=0.1)),
                       "l2": _lif((5,), 0.3), "output": nir.Output(np.array([5]))}), \
            _frames(rng, 3, 16)
    if name == "if-own-loop-through-a-linear":
        ng = _chain({"input": nir.Input(np.array([6])),
                     "fc": nir.Affine(_w(rng, 8, 6), _w(rng, 8, scale=0.1)),
                     "n": nir.IF(r=np.ones(8, np.float32), v_threshold=np.ones(8, np.float32),
                                 v_reset=np.zeros(8, np.float32)),
                     "fc2": nir.Linear(_w(rng, 4, 8, scale=2)), "l2": _lif((4,), 0.3),
                     "output": nir.Output(np.array([4]))}, extra=[("n", "rec"), ("rec", "n")])
        ng.nodes["rec"] = nir.Linear(_w(rng, 8, 8, scale=0.5))
        return ng, _frames(rng, 6)
    if name == "cubalif-own-loop-through-an-affine":
        ts, tm = np.full(8, 2e-4, np.float32), np.full(8, 5e-4, np.float32)
        cl = nir.CubaLIF(tau_syn=ts, tau_mem=tm, r=tm / DT, v_leak=np.zeros(8, np.float32),
                         v_threshold=np.full(8, 0.3, np.float32), w_in=ts / DT,
                         v_reset=np.zeros(8, np.float32))
        ng = _chain({"input": nir.Input(np.array([6])),
                     "fc": nir.Affine(_w(rng, 8, 6), _w(rng, 8, scale=0.1)), "n": cl,
                     "fc2": nir.Linear(_w(rng, 4, 8, scale=2)), "l2": _lif((4,), 0.3),
                     "output": nir.Output(np.array([4]))}, extra=[("n", "rec"), ("rec", "n")])
        ng.nodes["rec"] = nir.Affine(_w(rng, 8, 8, scale=0.5), _w(rng, 8, scale=0.2))
        return ng, _frames(rng, 6)
    if name == "threshold-per-channel-on-a-conv":
        return _chain({"input": nir.Input(np.array([2, 6, 6])), "c": _conv(rng, 2, 3),
                       "th": nir.Threshold(np.array([0.2, 0.5, 0.8], np.float32).reshape(3, 1, 1)),
                       "c2": _conv(rng, 3, 2), "n": _lif((2, 6, 6), 0.5),
                       "output": nir.Output(np.array([2, 6, 6]))}), _frames(rng, 2, 6, 6)
    if name == "weights-float64-int-float16":
        return _chain({"input": nir.Input(np.array([6])),
                       "fc": nir.Affine(_w(rng, 8, 6).astype(np.float64),
                                        _w(rng, 8, scale=0.1).astype(np.float64)),
                       "l1": _lif((8,), 0.3),
                       "fc2": nir.Affine(rng.integers(-2, 3, (6, 8)).astype(np.int32),
                                         np.zeros(6, np.int64)),
                       "l2": _lif((6,), 0.3),
                       "fc3": nir.Linear(_w(rng, 4, 6, scale=2).astype(np.float16)),
                       "l3": _lif((4,), 0.3), "output": nir.Output(np.array([4]))}), \
            _frames(rng, 6)
    raise KeyError(name)


FORMS = ["conv1d-arrays-groups", "conv2d-asymmetric", "avgpool-padded-sumpool-overlapping",
         "flatten-negative-dims-linear", "flatten-of-a-signal", "if-own-loop-through-a-linear",
         "cubalif-own-loop-through-an-affine", "threshold-per-channel-on-a-conv",
         "weights-float64-int-float16"]


@pytest.mark.parametrize("name", FORMS)
def test_exporter_node_forms_deploy_exactly(name, tmp_path, capsys):
    ng, x = _form(name)
    _deploys(ng, x, tmp_path, capsys)


def test_sinabs_conv1d_with_tuple_parameters_and_batch_axes(tmp_path, capsys):
    """sinabs' ``to_nir`` (github:synsense/sinabs ``sinabs/nir.py``) writes a Conv1d's
    stride/padding/dilation as PyTorch's one-element tuples, an ``IAF``'s ``r`` and
    ``v_threshold`` in its ``v_mem`` shape (``(1, C, L)`` after a batch of one), the Flatten's
    type as the placeholder ``[0, 0, 0]`` and a Linear as an Affine with zero bias; nirtorch
    writes the Input's type with the batch. Exact against the well-typed graph."""
    rng = np.random.default_rng(12)
    c1 = nir.Conv1d(input_shape=32, weight=_w(rng, 6, 3, 3, scale=0.8), stride=(2,),
                    padding=(1,), dilation=(1,), groups=1, bias=_w(rng, 6, scale=0.1))

    def iaf(shape):
        return nir.IF(r=np.ones(shape, np.float32), v_threshold=np.ones(shape, np.float32),
                      v_reset=np.zeros(shape, np.float32))
    ng = _chain({"input": nir.Input(np.array([1, 3, 32])), "c": c1, "n": iaf((1, 6, 16)),
                 "f": nir.Flatten(input_type={"input": np.array([0, 0, 0])}, start_dim=1,
                                  end_dim=-1),
                 "fc": nir.Affine(_w(rng, 4, 96, scale=0.5), np.zeros(4, np.float32)),
                 "n2": iaf((1, 4)), "output": nir.Output(np.array([1, 4]))})
    ref = copy.deepcopy(ng)
    ref.nodes.update({"input": nir.Input(np.array([3, 32])), "n": iaf((6, 16)), "n2": iaf((4,)),
                      "f": nir.Flatten(input_type={"input": np.array([6, 16])}, start_dim=0,
                                       end_dim=-1)})
    _deploys(ng, _frames(rng, 3, 32), tmp_path, capsys, ref=ref)


# --- real exporters -------------------------------------------------------------------------

def test_snntorch_rleaky_diagonal_recurrence_inlined_with_dotted_names(tmp_path, capsys):
    """snnTorch 1.0 ``export_to_nir`` of ``RLeaky(all_to_all=False, V=...)`` writes the loop as
    ``Linear(diag(V))``; nirtorch 2.6 inlines the subgraph as top-level nodes ``r.lif`` and
    ``r.w_rec`` (dotted names) with ``r.lif <-> r.w_rec``. Exact against NIR's equations."""
    torch = pytest.importorskip("torch")
    snn = pytest.importorskip("snntorch")
    from snntorch.export_nir import export_to_nir
    torch.manual_seed(0)

    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = torch.nn.Linear(6, 8)
            self.r = snn.RLeaky(beta=0.8, all_to_all=False, V=torch.linspace(-0.5, 0.8, 8),
                                init_hidden=True, threshold=0.5, reset_mechanism="zero")
            self.fc2 = torch.nn.Linear(8, 4)
            self.l2 = snn.Leaky(beta=torch.full((4,), 0.9), init_hidden=True, output=True,
                                threshold=torch.full((4,), 0.3))

        def forward(self, x):
            return self.l2(self.fc2(self.r(self.fc(x))))
    net = Net()
    with torch.no_grad():
        net.fc.weight.mul_(3)
        net.fc2.weight.mul_(3)
    ng = export_to_nir(net, torch.zeros(1, 6), ignore_dims=[0])
    assert {"r.lif", "r.w_rec"} <= set(ng.nodes)
    g = _deploys(ng, _frames(np.random.default_rng(5), 6, scale=3.0), tmp_path, capsys)
    assert g.node("r.lif").recurrent is not None


def _sj_hooks(mods):
    rec = {i: [] for i in range(len(mods))}
    for i, m in enumerate(mods):
        m.register_forward_hook(lambda mod, inp, out, i=i: rec[i].append(
            out.detach().numpy().copy()))
    return rec


@pytest.mark.parametrize("net_kind", ["conv1d-audio", "cubalif-plif", "multi-step"])
def test_spikingjelly_conv1d_cubalif_plif_reproduce_spikingjelly(net_kind, tmp_path):
    """spikingjelly 2.0 ``export_to_nir``: ``Conv1d`` (ints, ``input_shape`` the length, a
    zero bias for ``bias=False``), ``LIFNode(decay_input=False)`` (``r = tau``), ``IFNode``
    (``r = 1/dt``), a ``Linear`` without bias, ``CUBALIFNode`` (``c_decay = 0``: no current
    memory; ``0.5``) and ``ParametricLIFNode``; and a multi-step net (``step_mode='m'``, the
    example input ``[T, B, C, H, W]``: the exporter drops both axes from the neurons' and the
    Flatten's types, names the Input ``input_1``): the same spikes as spikingjelly's own
    forward, step by step."""
    torch = pytest.importorskip("torch")
    pytest.importorskip("spikingjelly.activation_based")
    from spikingjelly.activation_based import functional, layer, neuron
    from spikingjelly.activation_based.nir_exchange import export_to_nir
    from torch import nn
    torch.manual_seed(0)
    if net_kind == "conv1d-audio":
        net = nn.Sequential(
            layer.Conv1d(3, 6, 5, stride=2, padding=2),
            neuron.LIFNode(tau=3.0, v_threshold=0.4, v_reset=0.0, decay_input=False),
            layer.Conv1d(6, 4, 3, padding=2, dilation=2, bias=False),
            neuron.IFNode(v_threshold=0.5, v_reset=0.0), layer.Flatten(),
            layer.Linear(4 * 16, 5, bias=False), neuron.LIFNode(tau=2.0, v_threshold=0.3))
        x = torch.rand(2, 3, 32)
        mods = [net[1], net[3], net[6]]
    elif net_kind == "multi-step":
        m = dict(step_mode="m")
        net = nn.Sequential(
            layer.Conv2d(2, 4, 3, padding=1, **m),
            neuron.LIFNode(tau=2.0, v_threshold=0.5, v_reset=0.0, **m), layer.Flatten(**m),
            layer.Linear(4 * 36, 5, **m), neuron.IFNode(v_threshold=0.5, v_reset=0.0, **m))
        x = torch.rand(2, 2, 6, 6)
        mods = [net[1], net[4]]
    else:
        net = nn.Sequential(
            layer.Linear(6, 8), neuron.CUBALIFNode(c_decay=0.0, v_decay=0.75, v_threshold=0.5,
                                                   v_reset=0.0),
            layer.Linear(8, 8), neuron.CUBALIFNode(c_decay=0.5, v_decay=0.75, v_threshold=0.5,
                                                   v_reset=0.0),
            layer.Linear(8, 4), neuron.ParametricLIFNode(init_tau=3.0, v_threshold=0.3,
                                                         v_reset=0.0))
        x = torch.rand(2, 6)
        mods = [net[1], net[3], net[5]]
    with torch.no_grad():
        for m in net:
            if hasattr(m, "weight"):
                m.weight.mul_(3)
    steps = x[None].repeat(T, *([1] * x.ndim))     # [T, B, ...] for the multi-step net
    export_to_nir(net, steps if net_kind == "multi-step" else x, save_path=tmp_path / "sj.nir")
    rec = _sj_hooks(mods)
    functional.reset_net(net)
    with torch.no_grad():
        for _ in range(1 if net_kind == "multi-step" else T):
            net(steps if net_kind == "multi-step" else x)
    g = load(tmp_path / "sj.nir").graph
    r = run_float(g, x.numpy(), T)
    names = g.lif_names()
    assert len(names) == len(mods)
    for i, n in enumerate(names):
        want = np.concatenate(rec[i]).reshape(r.spikes[n].shape)
        np.testing.assert_array_equal(r.spikes[n], want, err_msg=n)
        assert want.any(), n


# --- a neuron's edge to itself --------------------------------------------------------------

def _self_loop(kind):
    rng = np.random.default_rng(20)
    if kind == "flat":
        return _chain({"input": nir.Input(np.array([6])),
                       "fc": nir.Affine(_w(rng, 8, 6), _w(rng, 8, scale=0.1)),
                       "n": _lif((8,), 0.3), "output": nir.Output(np.array([8]))},
                      extra=[("n", "n")]), _frames(rng, 6)
    if kind == "conv-cubalif":
        ts, tm = np.full((3, 6, 6), 2e-4, np.float32), np.full((3, 6, 6), 5e-4, np.float32)
        cl = nir.CubaLIF(tau_syn=ts, tau_mem=tm, r=tm / DT, v_leak=np.zeros_like(ts),
                         v_threshold=np.full_like(ts, 0.6), w_in=ts / DT,
                         v_reset=np.zeros_like(ts))
        return _chain({"input": nir.Input(np.array([2, 6, 6])), "c": _conv(rng, 2, 3), "n": cl,
                       "output": nir.Output(np.array([3, 6, 6]))}, extra=[("n", "n")]), \
            _frames(rng, 2, 6, 6)
    if kind == "nested":
        sub = nir.NIRGraph(nodes={"input": nir.Input(np.array([8])), "lif": _lif((8,), 0.3),
                                  "output": nir.Output(np.array([8]))},
                           edges=[("input", "lif"), ("lif", "lif"), ("lif", "output")],
                           type_check=False)
        return _chain({"input": nir.Input(np.array([6])),
                       "fc": nir.Affine(_w(rng, 8, 6), _w(rng, 8, scale=0.1)), "r": sub,
                       "fc2": nir.Linear(_w(rng, 4, 8, scale=2)), "l2": _lif((4,), 0.3),
                       "output": nir.Output(np.array([4]))}), _frames(rng, 6)
    ng = _chain({"input": nir.Input(np.array([6])),
                 "fc": nir.Affine(_w(rng, 8, 6), _w(rng, 8, scale=0.1)), "n": _lif((8,), 0.3),
                 "output": nir.Output(np.array([8]))},
                extra=[("n", "n"), ("n", "w"), ("w", "n")])
    ng.nodes["w"] = nir.Linear(_w(rng, 8, 8, scale=0.4))
    return ng, _frames(rng, 6)


@pytest.mark.parametrize("kind", ["flat", "conv-cubalif", "nested", "beside-a-linear-loop"])
def test_a_neurons_edge_to_itself_is_its_identity_recurrence(kind, tmp_path, capsys):
    """``N -> N``: NIR sums ``N``'s previous spikes into its input (the reference's loop
    rule); before, refused as a loop that is no neuron's own recurrent synapse."""
    ng, x = _self_loop(kind)
    g = _deploys(ng, x, tmp_path, capsys)
    name = "r.lif" if kind == "nested" else "n"
    assert g.node(name).recurrent is not None
    # the loop matters: without it the spikes differ
    cut = copy.deepcopy(ng)
    inner = cut.nodes["r"] if kind == "nested" else cut
    inner.edges = [e for e in inner.edges if e[0] != e[1]]
    from nircompile.frontends.nir_import import nir_to_graph
    a = run_float(g, x, T).spikes[name]
    b = run_float(nir_to_graph(cut), x, T).spikes[name]
    assert not np.array_equal(a, b)


@pytest.mark.parametrize("loop", ["readout-to-itself", "two-synapses", "through-a-delay"])
def test_other_loops_are_still_refused_in_one_line(loop, tmp_path, capsys):
    rng = np.random.default_rng(21)
    body = nir.LI(tau=np.full(8, 1e-3, np.float32), r=np.ones(8, np.float32),
                  v_leak=np.zeros(8, np.float32)) if loop == "readout-to-itself" else _lif((8,))
    extra = {"readout-to-itself": [("n", "n")], "two-synapses": [("n", "a"), ("a", "b"),
                                                                   ("b", "n")],
             "through-a-delay": [("n", "b"), ("b", "a"), ("a", "n")]}[loop]
    ng = _chain({"input": nir.Input(np.array([6])),
                 "fc": nir.Affine(_w(rng, 8, 6), _w(rng, 8, scale=0.1)), "n": body,
                 "output": nir.Output(np.array([8]))}, extra=extra)
    ng.nodes["a"] = nir.Linear(_w(rng, 8, 8))
    ng.nodes["b"] = nir.Delay(np.full(8, 2 * DT, np.float32)) if loop == "through-a-delay" \
        else nir.Scale(np.full(8, 0.5, np.float32))
    if loop == "readout-to-itself":
        del ng.nodes["a"], ng.nodes["b"]
    nir.write(str(tmp_path / "m.nir"), ng)
    _refused(tmp_path / "m.nir", capsys, tmp_path, "NIR graph has a loop through",
             "or neuron -> itself")


# --- empty signals ----------------------------------------------------------------------------

@pytest.mark.parametrize("form", ["layer-of-no-units", "pool-window-over-its-input"])
def test_a_signal_of_no_values_is_refused_in_one_line(form, tmp_path, capsys):
    """Before: the float target ran and loihi2-sim failed with exit 1 ``internal error:
    PassError: pass 'quantize' produced an invalid graph ... cannot reshape array of size
    0``."""
    rng = np.random.default_rng(22)
    if form == "layer-of-no-units":
        ng = _chain({"input": nir.Input(np.array([6])),
                     "fc": nir.Affine(np.zeros((0, 6), np.float32), np.zeros(0, np.float32)),
                     "l1": _lif((8,)), "fc2": nir.Linear(np.zeros((4, 0), np.float32)),
                     "l2": _lif((4,)), "output": nir.Output(np.array([4]))})
        node = "fc (Linear): its output [0] holds no values"
    else:
        ng = _chain({"input": nir.Input(np.array([2, 6, 6])), "c": _conv(rng, 2, 3),
                     "n": _lif((3, 6, 6)),
                     "p": nir.SumPool2d(np.array([8, 8]), np.array([8, 8]), np.array([0, 0])),
                     "n2": _lif((3, 1, 1)), "output": nir.Output(np.array([3, 1, 1]))})
        node = "p (SumPool2d): its output [3, 0, 0] holds no values"
    nir.write(str(tmp_path / "m.nir"), ng)
    for target in ("float", "loihi2-sim"):
        _refused(tmp_path / "m.nir", capsys, tmp_path, node, "re-export", target=target)


# --- hostile and odd files --------------------------------------------------------------------

def _good(path):
    rng = np.random.default_rng(23)
    nir.write(str(path), _chain({"input": nir.Input(np.array([6])),
                                 "fc": nir.Affine(_w(rng, 8, 6), _w(rng, 8, scale=0.1)),
                                 "l1": _lif((8,), 0.3), "fc2": nir.Linear(_w(rng, 4, 8)),
                                 "l2": _lif((4,), 0.3), "output": nir.Output(np.array([4]))}))


def _set(key, value):
    def edit(f):
        v = value(f) if callable(value) else value
        del f[key]
        f[key] = v
    return edit


def _edge(a, b):
    return _set("node/edges", lambda f: np.vstack([f["node/edges"][()], [[a, b]]]))


_N = "node/nodes/"
HOSTILE = {
    # (edit of a good file, what the one line says)
    "threshold-as-text": (_set(_N + "l1/v_threshold", np.array([b"x"] * 8)),
                          "node 'l1' (v_threshold) holds text values, not numbers"),
    "weight-complex": (_set(_N + "fc/weight", np.ones((8, 6), np.complex64) * (1 + 1j)),
                       "node 'fc' (weight) holds complex numbers"),
    "input-shape-as-text": (_set(_N + "input/shape", np.array([b"6"])),
                            "node 'input' (shape) holds text values"),
    "unknown-type": (_set(_N + "fc/type", "Affinee"),
                     "node 'fc' has type 'Affinee', which is not a NIR node type"),
    "no-type": (lambda f: f.__delitem__(_N + "fc/type"), "node 'fc' has no 'type' entry"),
    "no-weight": (lambda f: f.__delitem__(_N + "fc/weight"), "missing 1 required"),
    "no-edges": (lambda f: f.__delitem__("node/edges"), "must hade a 'edges' entry"),
    "threshold-nan": (_set(_N + "l1/v_threshold", np.full(8, np.nan, np.float32)),
                      "node 'l1' (v_threshold) has non-finite values"),
    "tau-zero": (_set(_N + "l1/tau", np.zeros(8, np.float32)), "l1 (LIF): tau 0 is below dt"),
    "weight-3d": (_set(_N + "fc/weight", np.ones((8, 6, 1), np.float32)),
                  "fc (Affine): weight of shape (8, 6, 1) is not a matrix"),
    "edges-of-three": (_set("node/edges", np.array([[b"input", b"fc", b"l1"]])),
                       "is not a pair of node names"),
    "no-edge-at-all": (_set("node/edges", np.zeros((0, 2), dtype="S1")),
                       "output (Output): has no incoming edge"),
    "cycle-without-a-neuron": (_edge(b"fc2", b"fc2"), "NIR graph has a loop through ['fc2']"),
    "cycle-through-the-output": (_edge(b"output", b"fc"), "NIR graph has a loop through"),
    "dt-zero": (_set("node/metadata/dt", 0.0), "the graph metadata 'dt' (0.0) is not a "
                                                "positive number"),
    "timesteps-fraction": (lambda f: f["node/metadata"].create_dataset("timesteps", data=2.5),
                           "the graph metadata 'timesteps' (2.5) is not a positive integer"),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_files_are_refused_in_one_line_with_exit_2(case, tmp_path, capsys):
    edit, said = HOSTILE[case]
    path = tmp_path / "m.nir"
    _good(path)
    with h5py.File(path, "a") as f:
        edit(f)
    _refused(path, capsys, tmp_path, said, target="float")
    with pytest.raises(UserError):
        load(path)


def test_dt_and_timesteps_of_one_element_are_that_number(tmp_path):
    """``dt = [2e-4]`` and ``timesteps = [12]`` (arrays of one element): refused before as
    "not a positive number"; now read as the number, the same import as the scalars."""
    path = tmp_path / "m.nir"
    _good(path)
    with h5py.File(path, "a") as f:
        del f["node/metadata/dt"]
        f["node/metadata/dt"] = np.array([2e-4])
        f["node/metadata"].create_dataset("timesteps", data=np.array([12]))
    lm = load(path)
    assert lm.timesteps == 12 and lm.source["dt"] == {"dt": 2e-4, "source": "file"}
    ref = load(path, dt=2e-4, timesteps=12)
    x = _frames(np.random.default_rng(24), 6)
    a, b = run_float(lm.graph, x, 12), run_float(ref.graph, x, 12)
    for k in a.spikes:
        np.testing.assert_array_equal(a.spikes[k], b.spikes[k])


def test_a_file_without_timesteps_names_the_option_not_none(tmp_path, capsys):
    """A NIR file says no ``timesteps`` (nir.write's exporters never do) and none is given:
    one line ``--timesteps is not given ...`` (before: ``--timesteps None is not given``)."""
    from nircompile.cli import main
    _good(tmp_path / "m.nir")
    code = main([str(tmp_path / "m.nir"), "--target", "float", "-o", str(tmp_path / "o")])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert code == 2 and len(lines) == 1, lines
    assert "--timesteps is not given" in lines[0] and "None" not in lines[0], lines[0]


def _synapse_file(path, form):
    rng = np.random.default_rng(25)
    if form.startswith("affine"):
        b = {"affine-bias-of-3-for-8": _w(rng, 3), "affine-bias-2x4-for-8": _w(rng, 2, 4)}[form]
        ng = _chain({"input": nir.Input(np.array([6])), "fc": nir.Affine(_w(rng, 8, 6), b),
                     "l1": _lif((8,), 0.3), "output": nir.Output(np.array([8]))})
    else:
        groups = 2 if form == "conv-groups-not-dividing" else 1
        bias = {"conv-bias-of-1-for-3": np.array([0.3], np.float32),
                "conv-bias-per-position": _w(rng, 3, 6, 6)}.get(form, _w(rng, 3))
        c = nir.Conv2d(input_shape=np.array([6, 6]), weight=_w(rng, 3, 2 // groups, 3, 3),
                       bias=bias, stride=1, padding=1, dilation=1, groups=groups)
        ng = _chain({"input": nir.Input(np.array([2, 6, 6])), "c": c, "l1": _lif((3, 6, 6)),
                     "output": nir.Output(np.array([3, 6, 6]))})
    nir.write(str(path), ng)


@pytest.mark.parametrize("form,said", [
    ("affine-bias-of-3-for-8", "fc (Affine): bias of shape (3,) does not fit 8 outputs"),
    ("affine-bias-2x4-for-8", "fc (Affine): bias of shape (2, 4) does not fit 8 outputs"),
    ("conv-bias-of-1-for-3", "c (Conv2d): bias holds 1 value(s) for 3 output channels"),
    ("conv-bias-per-position", "c (Conv2d): bias of shape (3, 6, 6) does not fit 3 output "
                               "channels"),
    ("conv-groups-not-dividing", "c (Conv2d): groups 2 does not divide the 3 output "
                                 "channels")])
def test_a_synapse_bias_or_groups_that_fit_no_reading_are_refused_in_one_line(
        form, said, tmp_path, capsys):
    """A bias whose size is not the synapse's outputs, a Conv's groups that do not divide
    its output channels. Before: imported, then exit 1 ``internal error: RuntimeError: The
    expanded size of the tensor (8) must match ...`` / ``Given groups=2, expected weight to
    be divisible by 2`` at the float run; the ``(2, 4)`` bias of 8 outputs was flattened and
    run (NIR's ``W x + b`` does not broadcast it)."""
    _synapse_file(tmp_path / "m.nir", form)
    _refused(tmp_path / "m.nir", capsys, tmp_path, said, target="float")


def test_a_bias_with_unit_axes_is_the_per_output_bias(tmp_path, capsys):
    """``(1, N)`` for an Affine and ``(C, 1, 1)`` for a Conv2d (numpy's broadcasting of
    ``W x + b`` and of a conv's per-channel bias): exact, as before."""
    rng = np.random.default_rng(26)
    c = nir.Conv2d(input_shape=np.array([6, 6]), weight=_w(rng, 3, 2, 3, 3),
                   bias=_w(rng, 3, 1, 1, scale=0.2), stride=1, padding=1, dilation=1, groups=1)
    ng = _chain({"input": nir.Input(np.array([2, 6, 6])), "c": c, "l1": _lif((3, 6, 6), 0.4),
                 "f": nir.Flatten(input_type={"input": np.array([3, 6, 6])}, start_dim=0,
                                  end_dim=-1),
                 "fc": nir.Affine(_w(rng, 5, 108, scale=0.3), _w(rng, 1, 5, scale=0.3)),
                 "l2": _lif((5,), 0.3), "output": nir.Output(np.array([5]))})
    ref = copy.deepcopy(ng)
    ref.nodes["c"].bias = ref.nodes["c"].bias.reshape(3)
    ref.nodes["fc"].bias = ref.nodes["fc"].bias.reshape(5)
    _deploys(ng, _frames(rng, 2, 6, 6), tmp_path, capsys, ref=ref)


@pytest.mark.parametrize("field", ["stride", "dilation", "padding"])
def test_a_conv1d_parameter_of_two_values_is_refused_in_one_line(field, tmp_path, capsys):
    """A Conv1d has one stride, dilation and padding (PyTorch's ``(k,)``: one value, read
    exactly, as ``test_sinabs_conv1d_with_tuple_parameters_and_batch_axes``); a pair fits no
    reading. Before: its first value was taken silently (a stride ``[2, 3]`` ran as 2)."""
    rng = np.random.default_rng(27)
    kw = dict(stride=1, padding=1, dilation=1)
    kw[field] = np.array([2, 3])
    c1 = nir.Conv1d(input_shape=16, weight=_w(rng, 4, 3, 3), bias=_w(rng, 4), groups=1, **kw)
    nir.write(str(tmp_path / "m.nir"),
              _chain({"input": nir.Input(np.array([3, 16])), "c": c1, "l1": _lif((4, 8)),
                      "output": nir.Output(np.array([4, 8]))}))
    _refused(tmp_path / "m.nir", capsys, tmp_path,
             f"c (Conv1d): {field} [2, 3] of a Conv1d is not one integer", target="float")
