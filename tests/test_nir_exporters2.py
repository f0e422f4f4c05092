"""NIR files in the forms other libraries' exporters write, beyond tests/test_nir_exporters.py:
each imports to the float run of NIR's own equations (tests/nir_reference.py) or is refused
in one line naming the node. Built with the ``nir`` package as the exporters build them
(facts from their sources, cited per test):

* nirtorch ``to_nir.py`` ``extract_nir_graph`` (neuromorphs/nirtorch): the Input's type is
  ``sample_data.shape`` unless ``ignore_dims`` is given, so sinabs ``sinabs/nir.py``
  (synsense/sinabs ``to_nir``), norse ``norse/torch/utils/export_nir.py`` and older snnTorch
  exports carry the batch axis: ``Input([1, 2, 34, 34])`` before ``Conv2d(2 -> 16)``.
* spyx ``src/spyx/nir.py`` (kmheckel/spyx ``to_nir``): ``RLIF``/``RCuBaLIF`` subgraphs with
  edges ``input -> w_rec``, ``w_rec -> lif``, ``lif -> w_rec``; ``PSU_LIF`` as ``LI`` followed
  by ``Threshold``; ``LIF`` with ``r = beta``, ``tau = dt / (1 - beta)``, ``dt = 1``.
* snnTorch ``snntorch/import_nir.py`` and spyx ``_replace_rnn_subgraph_with_nirgraph`` drop
  a repeated edge; nirtorch's ``nir_interpreter.py`` reads the edges into a node as a set.
"""

from __future__ import annotations

import nir
from helpers.norse_nets import iaf_mlp
import numpy as np
import pytest
from nir_reference import simulate_nir

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load, nir_to_graph

T = 12
RNG = [np.random.default_rng(7)]


@pytest.fixture(autouse=True)
def _seeded():
    """The same weights for a test whatever ran before it."""
    RNG[0] = np.random.default_rng(7)


def _w(*shape, scale=1.0):
    return RNG[0].normal(0, scale, shape).astype(np.float32)


def _if(shape, thr=1.0):
    return nir.IF(r=np.ones(shape, np.float32), v_threshold=np.full(shape, thr, np.float32))


def _graph(nodes, edges, dt=None):
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata={} if dt is None else {"dt": dt},
                        type_check=False)


def _chain(nodes):
    keys = list(nodes)
    return list(zip(keys[:-1], keys[1:]))


def _same_as_reference(ng, g, shape, dt=1e-4, scale=1.0):
    """Float outputs of the import == NIR's equations (float64 reference), some spikes."""
    x = (np.random.default_rng(1).random((2,) + tuple(shape)) * scale).astype(np.float32)
    spikes, outs = simulate_nir(ng, x, T, dt=dt, outputs=True)
    r = run_float(g, x, T)
    assert set(outs) <= set(r.outputs)
    for k, ref in outs.items():
        np.testing.assert_allclose(r.outputs[k].reshape(ref.shape), ref, atol=1e-5, err_msg=k)
    for k, s in spikes.items():
        if k in r.spikes:
            np.testing.assert_array_equal(r.spikes[k].reshape(s.shape), s, err_msg=k)
    assert sum(float(np.sum(v)) for v in outs.values()) > 0
    return r


# nirtorch-based exporters: the Input type keeps the batch (or time) axis --------------------
def _sinabs_cnn(lead):
    """sinabs' to_nir of Conv2d -> IAF -> SumPool2d -> Flatten -> Linear -> IAF (the layers of
    NIR's paper/02_cnn/cnn_sinabs.nir), Input type ``lead + (2, 8, 8)``."""
    return {"input": nir.Input({"input": np.array(lead + (2, 8, 8))}),
            "0": nir.Conv2d(input_shape=(8, 8), weight=_w(4, 2, 3, 3), stride=(1, 1),
                            padding=(1, 1), dilation=(1, 1), groups=1,
                            bias=np.zeros(4, np.float32)),
            "1": _if((4, 8, 8)),
            "2": nir.SumPool2d(kernel_size=(2, 2), stride=(2, 2), padding=(0, 0)),
            "3": nir.Flatten(input_type={"input": np.array([4, 4, 4])}, start_dim=0,
                             end_dim=-1),
            "4": nir.Affine(_w(5, 64), np.zeros(5, np.float32)),
            "5": _if((5,)),
            "output": nir.Output({"output": np.array(lead + (5,))})}


@pytest.mark.parametrize("lead", [(1,), (3,), (10, 1)])
def test_input_type_with_leading_batch_or_time_axes_is_read_per_sample(lead, tmp_path):
    """Before: refused (``0 (Conv2d): expects a (C, H, W) input, got (1, 2, 8, 8)``)."""
    nodes = _sinabs_cnn(lead)
    ng = _graph(nodes, _chain(nodes))
    nir.write(tmp_path / "s.nir", ng)
    lm = load(tmp_path / "s.nir")
    assert lm.input_shape == (2, 8, 8)
    (w,) = [m for m in lm.source["warnings"] if "leading axis" in m]
    assert f"{list(lead + (2, 8, 8))}" in w and "--input-shape" in w
    _same_as_reference(nir.read(tmp_path / "s.nir", type_check=False), lm.graph, (2, 8, 8),
                       scale=2.0)


def test_norse_style_batch_axis_before_an_affine():
    """norse's to_nir: ``Input([3, 12])`` (batch 3) before ``Affine(12 -> 6)``: per sample
    ``(12,)``. A per-sample shape the consumers take whole is kept (no warning)."""
    nodes = {"input": nir.Input({"input": np.array([3, 12])}),
             "0": nir.Affine(_w(6, 12, scale=1.5), np.zeros(6, np.float32)),
             "1": _if((6,)), "output": nir.Output({"output": np.array([3, 6])})}
    ng = _graph(nodes, _chain(nodes))
    g = nir_to_graph(ng)
    assert g.node("input").shape == (12,)
    _same_as_reference(ng, g, (12,))
    nodes["input"] = nir.Input({"input": np.array([12])})
    g = nir_to_graph(_graph(nodes, _chain(nodes)))
    assert not [m for m in g.meta["import_warnings"] if "leading axis" in m]


def test_a_leading_axis_a_consumer_takes_is_kept():
    """``Input([1, 8, 8])`` before a Conv2d of one input channel is a (C, H, W) image: kept.
    ``Input([2, 12])`` before an Affine of 24 inputs is no batch axis: refused as before."""
    nodes = {"input": nir.Input({"input": np.array([1, 8, 8])}),
             "c": nir.Conv2d(input_shape=(8, 8), weight=_w(2, 1, 3, 3), stride=1, padding=1,
                             dilation=1, groups=1, bias=np.zeros(2, np.float32)),
             "n": _if((2, 8, 8)), "output": nir.Output({"output": np.array([2, 8, 8])})}
    assert nir_to_graph(_graph(nodes, _chain(nodes))).node("input").shape == (1, 8, 8)
    nodes = {"input": nir.Input({"input": np.array([2, 12])}),
             "a": nir.Affine(_w(3, 24), np.zeros(3, np.float32)), "n": _if((3,)),
             "output": nir.Output({"output": np.array([3])})}
    with pytest.raises(UserError, match=r"a \(Linear\): expects \(\.\.\., 24\) input, "
                                        r"got \(2, 12\)"):
        nir_to_graph(_graph(nodes, _chain(nodes)))


# graph structure: nodes nothing reads, repeated edges --------------------------------------
def test_nodes_no_output_depends_on_are_left_out_with_a_warning():
    """A dangling Affine (no edges) and a branch ending in a neuron nothing reads. Before:
    refused (``unused (Affine): has no incoming edge``)."""
    nodes = {"input": nir.Input({"input": np.array([6])}),
             "a": nir.Affine(_w(4, 6, scale=1.5), np.zeros(4, np.float32)), "n": _if((4,)),
             "output": nir.Output({"output": np.array([4])}),
             "unused": nir.Affine(_w(3, 6), np.zeros(3, np.float32)),
             "side": nir.Linear(_w(3, 6)), "side_n": _if((3,))}
    ng = _graph(nodes, [("input", "a"), ("a", "n"), ("n", "output"), ("input", "side"),
                        ("side", "side_n")])
    g = nir_to_graph(ng)
    assert "unused" not in g.names() and "side_n" not in g.names()
    (w,) = [m for m in g.meta["import_warnings"] if "no Output depends on" in m]
    assert "side" in w and "unused" in w
    _same_as_reference(ng, g, (6,))


def test_a_repeated_edge_is_one_edge_with_a_warning():
    """``("a", "n")`` listed twice: the importers of snnTorch, spyx and nirtorch read one
    edge; the import now says so (before: silently)."""
    nodes = {"input": nir.Input({"input": np.array([4])}),
             "a": nir.Affine(_w(4, 4), np.zeros(4, np.float32)), "n": _if((4,), 0.5),
             "output": nir.Output({"output": np.array([4])})}
    ng = _graph(nodes, [("input", "a"), ("a", "n"), ("a", "n"), ("n", "output")])
    g = nir_to_graph(ng)
    assert any("listed twice" in m and "a -> n" in m for m in g.meta["import_warnings"])
    _same_as_reference(ng, g, (4,), scale=2.0)


# node forms --------------------------------------------------------------------------------
def test_scale_broadcast_per_channel():
    """``Scale`` of shape ``(C, 1, 1)`` on a ``(C, H, W)`` input is NIR's ``x * scale`` per
    channel. Before: refused (``scale of shape (3, 1, 1) does not match its input``)."""
    nodes = {"input": nir.Input({"input": np.array([2, 6, 6])}),
             "c": nir.Conv2d(input_shape=(6, 6), weight=_w(3, 2, 3, 3), stride=1, padding=1,
                             dilation=1, groups=1, bias=np.zeros(3, np.float32)),
             "s": nir.Scale(scale=np.array([0.5, 1.5, 2.0], np.float32).reshape(3, 1, 1)),
             "n": _if((3, 6, 6)), "output": nir.Output({"output": np.array([3, 6, 6])})}
    ng = _graph(nodes, _chain(nodes))
    _same_as_reference(ng, nir_to_graph(ng), (2, 6, 6))


def _spyx_recurrent(cls, w_rec):
    """spyx's ``_spyx_recurrent_to_nirgraph`` (dt = 1, r = beta), inside ``to_nir``'s chain."""
    beta, alpha = np.full(5, 0.8), np.full(5, 0.6)
    if cls is nir.LIF:
        lif = nir.LIF(tau=1 / (1 - beta), v_threshold=np.full(5, 0.2), v_leak=np.zeros(5),
                      r=beta)
    else:
        lif = nir.CubaLIF(tau_mem=1 / (1 - beta), tau_syn=1 / (1 - alpha),
                          v_threshold=np.full(5, 0.05), v_leak=np.zeros(5), r=beta)
    sub = nir.NIRGraph(nodes={"layer_1.lif": lif, "layer_1.w_rec": w_rec,
                              "layer_1.input": nir.Input({"input": np.array([5])}),
                              "layer_1.output": nir.Output({"output": np.array([5])})},
                       edges=[("layer_1.input", "layer_1.w_rec"),
                              ("layer_1.w_rec", "layer_1.lif"),
                              ("layer_1.lif", "layer_1.w_rec"),
                              ("layer_1.lif", "layer_1.output")], type_check=False)
    nodes = {"input": nir.Input({"input": np.array([8])}),
             "output": nir.Output({"output": np.array([5])}),
             "layer_0": nir.Affine(_w(5, 8, scale=2.0), _w(5, scale=0.2) + 0.3), "layer_1": sub}
    return _graph(nodes, [("input", "layer_0"), ("layer_0", "layer_1"),
                          ("layer_1", "output")])


@pytest.mark.parametrize("cls", [nir.LIF, nir.CubaLIF])
@pytest.mark.parametrize("affine", [False, True])
def test_spyx_recurrent_subgraph_whose_input_enters_the_loop_synapse(cls, affine, tmp_path):
    """The neuron receives ``W (x + s[t-1])`` (+ an Affine's bias once): ``W`` is its
    feed-forward synapse and, bias-free, its recurrent one. Before: refused (a loop that is
    not a neuron's own recurrent synapse)."""
    w = _w(5, 5, scale=0.8)
    w_rec = nir.Affine(w, _w(5, scale=0.3)) if affine else nir.Linear(w)
    ng = _spyx_recurrent(cls, w_rec)
    nir.write(tmp_path / "r.nir", ng)
    g = load(tmp_path / "r.nir", dt=1.0).graph
    (lif,) = g.lif_names()
    assert g.node(lif).recurrent is not None
    r = _same_as_reference(nir.read(tmp_path / "r.nir", type_check=False), g, (8,), dt=1.0,
                           scale=2.0)
    assert 0 < r.spikes[lif].mean() < 1


def test_spyx_psu_lif_leaky_integrator_then_threshold_is_a_reset_free_neuron(tmp_path):
    """spyx's PSU_LIF export: ``LI`` (tau = dt/(1-beta), r = 1) -> ``Threshold``: spikes
    ``v > threshold`` of a ``v`` that never resets (a LIF with ``reset="none"``). Before:
    refused (the Threshold reads the membrane of an LI). Its NIR export reads back the same."""
    from nircompile.backends.nir_export import graph_to_nir
    beta = np.full(6, 0.9, np.float32)
    nodes = {"input": nir.Input({"input": np.array([8])}),
             "layer_0": nir.Linear(_w(6, 8)),
             "layer_1": nir.LI(tau=1 / (1 - beta), r=np.ones(6, np.float32),
                               v_leak=np.zeros(6, np.float32)),
             "layer_1_threshold": nir.Threshold(threshold=np.full(6, 0.5, np.float32)),
             "output": nir.Output({"output": np.array([6])})}
    ng = _graph(nodes, _chain(nodes))
    g = nir_to_graph(ng, dt=1.0)
    (lif,) = g.lif_names()
    assert g.node(lif).reset == "none"
    r = _same_as_reference(ng, g, (8,), dt=1.0, scale=2.0)
    nir.write(tmp_path / "back.nir", graph_to_nir(g, T))
    back = load(tmp_path / "back.nir").graph
    x = (np.random.default_rng(1).random((2, 8)) * 2.0).astype(np.float32)
    np.testing.assert_array_equal(run_float(back, x, T).outputs["output"],
                                  run_float(g, x, T).outputs["output"])
    assert r.outputs["output"].any()


@pytest.mark.parametrize("shape", [(5,), (3, 4, 4)])
def test_a_neuron_reading_the_input_or_a_neuron_directly_gets_an_identity_synapse(shape):
    """NIR's simplest graph, ``Input -> LIF -> Output`` (and a neuron reading a neuron): the
    float run was right, the integer targets refused (``inputs ['input'] are not synapse
    groups``); an identity synapse of ones in between is exact."""
    n = int(np.prod(shape))
    lif = nir.LIF(tau=np.full(shape, 2e-4), r=np.full(shape, 2.0), v_leak=np.zeros(shape),
                  v_threshold=np.full(shape, 0.3), v_reset=np.zeros(shape))
    nodes = {"input": nir.Input({"input": np.array(shape)}), "l1": lif,
             "l2": _if(shape, 1.5), "output": nir.Output({"output": np.array(shape)})}
    ng = _graph(nodes, _chain(nodes))
    g = nir_to_graph(ng)
    ident = [k for k in g.names() if ".identity" in k]
    assert len(ident) == 2 and all(g.node(k).is_synapse for k in ident)
    _same_as_reference(ng, g, shape)
    _integer_engines_agree(g, shape)
    assert n > 0


def _integer_engines_agree(g, shape, min_agree=0.95):
    """loihi2-sim: the reference and fast engines give the same spikes, and they agree with
    the float run."""
    from nircompile.backends.loihi2_sim import simulate
    from nircompile.passes.pipelines import compile_graph
    x = np.random.default_rng(2).random((2,) + tuple(shape)).astype(np.float32)
    res = compile_graph(g, calib=x, x_default=x, timesteps=T)
    ref = simulate(res.graph, x, T, engine="reference")
    fast = simulate(res.graph, x, T)
    flt = run_float(g, x, T).spikes
    fired = 0
    for k in ref.spikes:
        np.testing.assert_array_equal(ref.spikes[k], fast.spikes[k], err_msg=k)
        if k in flt:
            fired += int(flt[k].sum())
            assert np.mean(ref.spikes[k].reshape(flt[k].shape) == flt[k]) >= min_agree, k
    assert fired > 0


@pytest.mark.parametrize("form", ["sinabs-batch", "spyx-recurrent", "scale-c11"])
def test_integer_targets_on_the_newly_imported_forms(form):
    """The forms above on loihi2-sim: both engines agree bit for bit, high spike parity."""
    if form == "sinabs-batch":
        nodes = _sinabs_cnn((1,))
        g, shape = nir_to_graph(_graph(nodes, _chain(nodes))), (2, 8, 8)
    elif form == "spyx-recurrent":
        ng = _spyx_recurrent(nir.LIF, nir.Affine(_w(5, 5, scale=0.8), _w(5, scale=0.3)))
        g, shape = nir_to_graph(ng, dt=1.0), (8,)
    else:
        nodes = {"input": nir.Input({"input": np.array([2, 6, 6])}),
                 "c": nir.Conv2d(input_shape=(6, 6), weight=_w(3, 2, 3, 3), stride=1,
                                 padding=1, dilation=1, groups=1, bias=np.zeros(3, np.float32)),
                 "s": nir.Scale(scale=np.array([0.5, 1.5, 2.0], np.float32).reshape(3, 1, 1)),
                 "n": _if((3, 6, 6)), "output": nir.Output({"output": np.array([3, 6, 6])})}
        g, shape = nir_to_graph(_graph(nodes, _chain(nodes))), (2, 6, 6)
    _integer_engines_agree(g, shape, min_agree=0.9)


@pytest.mark.parametrize("pad,stride,groups", [(1, 1, 1), ("same", 1, 1), (2, 2, 2)])
def test_conv1d_on_a_signal_is_the_1xk_conv2d(pad, stride, groups):
    """sinabs' to_nir of ``nn.Conv1d`` -> IAF -> Flatten -> Linear -> IAF: NIR ``Conv1d`` on a
    ``(C, L)`` signal, per-neuron ``(C, L)`` thresholds. Imported as the IR's ``(C, 1, L)``
    (a ``1 x k`` Conv2d, as the snnTorch frontend reads ``nn.Conv1d``). Before: refused
    (``Conv1d is not supported``)."""
    lo = (10 + 2 * (1 if pad == "same" else pad) - 3) // stride + 1
    thr = np.linspace(0.5, 1.5, 4 * lo).reshape(4, lo).astype(np.float32)
    nodes = {"input": nir.Input({"input": np.array([2, 10])}),
             "c": nir.Conv1d(input_shape=10, weight=_w(4, 2 // groups, 3, scale=1.5),
                             stride=stride, padding=pad, dilation=1, groups=groups,
                             bias=_w(4, scale=0.1)),
             "n": nir.IF(r=np.ones((4, lo), np.float32), v_threshold=thr),
             "f": nir.Flatten(input_type={"input": np.array([4, lo])}, start_dim=0,
                              end_dim=-1),
             "a": nir.Affine(_w(3, 4 * lo, scale=1.5), np.full(3, 0.2, np.float32)),
             "n2": _if((3,), 0.3),
             "output": nir.Output({"output": np.array([3])})}
    ng = _graph(nodes, _chain(nodes))
    g = nir_to_graph(ng)
    assert g.node("input").shape == (2, 1, 10) and g.node("c").weight.shape[2:] == (1, 3)
    x = (np.random.default_rng(1).random((2, 2, 10)) * 2).astype(np.float32)
    spikes, outs = simulate_nir(ng, x, T, outputs=True)
    r = run_float(g, x[:, :, None, :], T)
    for k, s in spikes.items():
        np.testing.assert_array_equal(r.spikes[k].reshape(s.shape), s, err_msg=k)
    np.testing.assert_array_equal(r.outputs["output"], outs["output"])
    assert spikes["n"].any() and spikes["n2"].any()
    _integer_engines_agree(g, (2, 1, 10), min_agree=0.9)


def test_spyx_lif_form_is_named_as_spyx_not_rockpool():
    """spyx writes ``LIF(tau = dt/(1 - beta), r = beta)`` (dt = 1, no dt in the file): the
    import names that form and d = 1. Before: it was named rockpool's form with d = 6.06. The
    numbers follow NIR's equations either way."""
    beta = np.array([0.9, 0.8, 0.95, 0.7], np.float32)
    nodes = {"input": nir.Input({"input": np.array([6])}), "layer_0": nir.Linear(_w(4, 6, scale=3)),
             "layer_1": nir.LIF(tau=1 / (1 - beta), v_threshold=np.full(4, 0.1, np.float32),
                                v_leak=np.zeros(4, np.float32), r=beta),
             "output": nir.Output({"output": np.array([4])})}
    ng = _graph(nodes, _chain(nodes))
    g = nir_to_graph(ng, dt=1.0)
    w = g.meta["import_warnings"]
    assert any("spyx's exporter writes" in m and "d = 1," in m for m in w), w
    assert not any("rockpool" in m for m in w), w
    _same_as_reference(ng, g, (6,), dt=1.0, scale=2.0)


def test_norse_export_needs_no_input_shape_and_its_li_tau_is_refused_naming_norse():
    """norse 1.1 ``to_nir`` (the library itself): its Input type is ``x.shape`` with the batch
    axis; read per sample with no ``input_shape`` (before: refused, ``expects (12,) input, got
    (3, 12)``), the same spikes as norse. Its ``LIBoxCell`` is written with
    ``tau = dt / tau_mem_inv``: refused naming that convention (before: no reason given)."""
    norse = pytest.importorskip("norse.torch")
    import torch
    from torch import nn
    net, x = iaf_mlp(norse)
    rec = {1: [], 3: []}
    for i in rec:
        net[i].register_forward_hook(lambda m, inp, out, i=i: rec[i].append(
            (out[0] if isinstance(out, tuple) else out).detach().numpy().copy()))
    state = None
    with torch.no_grad():
        for _ in range(T):
            _, state = net(x, state)
    g = nir_to_graph(norse.to_nir(net, x, dt=1e-3))
    assert g.node("input").shape == (12,)
    r = run_float(g, x.numpy(), T)
    a, b = g.lif_names()
    np.testing.assert_array_equal(r.spikes[a], np.stack(rec[1][:T]))   # (to_nir's own
    np.testing.assert_array_equal(r.spikes[b], np.stack(rec[3][:T]))   # trace comes after)
    assert r.spikes[b].sum() > 0
    li = norse.SequentialState(nn.Linear(12, 4), norse.LIBoxCell())
    with pytest.raises(UserError, match=r"1 \(LI\): tau .*norse's exporter writes tau"):
        nir_to_graph(norse.to_nir(li, x, dt=1e-3))
