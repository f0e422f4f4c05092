"""NIR forms the importer refused, or crashed on, before; each now exact against NIR's own
equations (``tests/nir_reference.py``, float64) with the loihi2-sim lowering following the
folded float graph, or refused in one line that names the problem:

* per-neuron parameters read by NIR's numpy broadcasting in NIR's own coordinates: an
  exporter's leading axis of size 1 (``(1, N)`` for a population of ``N``) and a 1-d
  signal's per-channel ``(C, 1)`` (NIR's signal is ``(C, L)``, the IR's ``(C, 1, L)``), for
  neurons, ``Threshold``, ``Scale`` and a recurrent ``Scale`` (refused before: ``v_reset of
  shape (1, 6) does not fit the population (6,)``);
* a neuron's own recurrent loop through a ``Conv1d`` (snnTorch's ``RLeaky`` subgraph layout,
  ``snntorch/export_nir.py`` in github:jeshraghian/snntorch: nodes ``input``, ``lif``,
  ``w_rec``, ``output`` with ``lif -> w_rec -> lif``, here on a signal): the LIF's ``1 x k``
  recurrent Conv2d (refused before as a loop nircompile does not support);
* a file node named like a node the importer adds (``<neuron>.identity``): exit 1
  ``internal error: GraphError ... exists already`` before;
* no ``Output`` node, a negative convolution padding, a pool padding over half its window:
  ``internal error`` (exit 1, "report it") before, one refusal line now;
* a file whose only time constants are readouts' (``LI``), without ``dt``: now warned like
  the neurons' (the default ``dt`` was taken silently);
* a neuron's own loops through Conv2ds of one stride and dilation but other kernels,
  paddings or groups (a depthwise 3x3 beside a per-channel Scale): one recurrent synapse
  (refused before), and a population with a per-channel current decay beside a per-neuron
  membrane decay (NIR ``tau_syn`` per channel, ``tau_mem`` per position; snnTorch
  ``Synaptic(alpha=(C, 1, 1), beta=(C, H, W))``): loihi2-sim's quantizer raised an internal
  error;
* a readout's membrane flattened for its Output (``LI -> Flatten -> Output``): the Output
  reads the membrane itself (refused before as a membrane read by a Flatten).
"""

from __future__ import annotations

import nir
import numpy as np
import pytest
from helpers.nir_nodes import assert_follows_nir, nir_lif, normal_weights
from helpers.snn import assert_sim_follows

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load, nir_to_graph
from nircompile.passes.pipelines import compile_graph

T = 24
DT = 1e-4


_w = normal_weights


def _lif(shape, thr=0.5, tau=5e-4):
    return nir_lif(shape, thr, tau, DT)


def _conv1d(rng, cin, cout, k=3, pad=1, scale=0.6):
    return nir.Conv1d(input_shape=10, weight=_w(rng, cout, cin, k, scale=scale),
                      bias=_w(rng, cout, scale=0.1), stride=1, padding=pad, dilation=1,
                      groups=1)


def _graph(nodes, edges):
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata={"dt": DT}, type_check=False)


def _chain(nodes):
    keys = list(nodes)
    return _graph(nodes, list(zip(keys[:-1], keys[1:])))


def _exact(ng, x, sim=True, tmp_path=None):
    """The import (from the written file when ``tmp_path``) == NIR's equations: every
    neuron's spikes bit for bit (each fires), every Output within float32 rounding; the
    simulator follows the folded float graph."""
    if tmp_path is not None:
        nir.write(str(tmp_path / "m.nir"), ng)
        ng = nir.read(str(tmp_path / "m.nir"), type_check=False)
        g = load(tmp_path / "m.nir").graph
    else:
        g = nir_to_graph(ng)
    assert_follows_nir(g, ng, x, T, DT, sim)
    return g


# --- parameters in NIR's coordinates ------------------------------------------------------

def _lead_axis():
    """``(1, N)`` parameters of a flat population (was refused)."""
    rng = np.random.default_rng(0)
    n = 6
    lif = _lif((1, n))
    lif.v_threshold = (np.abs(_w(rng, 1, n, scale=0.3)) + 0.3).astype(np.float32)
    return _chain({"input": nir.Input(np.array([8])),
                   "fc": nir.Affine(_w(rng, n, 8), _w(rng, n, scale=0.1)), "l1": lif,
                   "fc2": nir.Affine(_w(rng, 3, n), _w(rng, 3, scale=0.1)),
                   "l2": _lif((3,), thr=0.3), "output": nir.Output(np.array([3]))}), (8,)


def _signal_per_channel():
    """A signal ``(C, L)`` whose neuron, Threshold and Scale are per channel, ``(C, 1)``:
    numpy broadcasts that against NIR's ``(C, L)`` (was refused against the IR's
    ``(C, 1, L)``)."""
    rng = np.random.default_rng(1)
    c = 4
    lif = _lif((c, 1))
    lif.v_threshold = np.array([[0.3], [0.5], [0.7], [0.4]], np.float32)
    lif.tau = np.array([[3e-4], [5e-4], [8e-4], [2e-4]], np.float32)
    lif.r = lif.tau / DT
    return _chain({"input": nir.Input(np.array([3, 10])), "c1": _conv1d(rng, 3, c),
                   "l1": lif, "sc": nir.Scale(np.array([[1.5], [0.5], [2.0], [1.0]],
                                                        np.float32)),
                   "c2": _conv1d(rng, c, c), "th": nir.Threshold(np.full((c, 1), 0.4,
                                                                         np.float32)),
                   "c3": _conv1d(rng, c, 2), "l3": _lif((2, 1), thr=0.6),
                   "output": nir.Output(np.array([2, 10]))}), (3, 10)


def _recurrent_scale_per_channel():
    """A signal population's own loop through a ``(C, 1)`` Scale."""
    rng = np.random.default_rng(2)
    c = 3
    nodes = {"input": nir.Input(np.array([3, 10])), "c1": _conv1d(rng, 3, c),
             "l1": _lif((c, 10)), "rec": nir.Scale(np.array([[-0.4], [0.3], [0.2]],
                                                             np.float32)),
             "output": nir.Output(np.array([c, 10]))}
    return _graph(nodes, [("input", "c1"), ("c1", "l1"), ("l1", "rec"), ("rec", "l1"),
                          ("l1", "output")]), (3, 10)


FORMS = {"(1, N) parameters": _lead_axis, "signal (C, 1) parameters": _signal_per_channel,
         "signal recurrent (C, 1) Scale": _recurrent_scale_per_channel}


@pytest.mark.parametrize("form", list(FORMS))
def test_parameters_broadcast_in_nirs_own_coordinates(form, tmp_path):
    ng, shape = FORMS[form]()
    x = np.random.default_rng(3).random((2,) + shape).astype(np.float32) * 2
    _exact(ng, x, tmp_path=tmp_path)


def test_a_parameter_that_fits_no_reading_is_still_refused():
    ng, _ = _lead_axis()
    # (2, N) whose rows differ: not per neuron (equal rows are a batch of copies,
    # tests/test_nir_exporters7.py)
    ng.nodes["l1"].v_threshold = np.repeat(np.array([[0.5], [0.6]], np.float32), 6, axis=1)
    with pytest.raises(UserError, match=r"v_threshold of shape \(2, 6\) does not fit"):
        nir_to_graph(ng)


# --- a recurrent Conv1d -------------------------------------------------------------------

def _rleaky_signal(nested: bool, bias: bool):
    rng = np.random.default_rng(4)
    c = 4
    rec = _conv1d(rng, c, c, scale=0.3)
    if not bias:
        rec.bias = np.zeros(c, np.float32)
    if nested:   # snnTorch's RLeaky subgraph layout, on a (C, L) signal
        cell = nir.NIRGraph(nodes={"input": nir.Input(np.array([c, 10])), "lif": _lif((c, 10)),
                                   "w_rec": rec, "output": nir.Output(np.array([c, 10]))},
                            edges=[("input", "lif"), ("lif", "w_rec"), ("w_rec", "lif"),
                                   ("lif", "output")], type_check=False)
        nodes = {"input": nir.Input(np.array([3, 10])), "c1": _conv1d(rng, 3, c),
                 "rlif": cell, "c2": _conv1d(rng, c, 2), "l2": _lif((2, 10), thr=0.4),
                 "output": nir.Output(np.array([2, 10]))}
        return _chain(nodes)
    nodes = {"input": nir.Input(np.array([3, 10])), "c1": _conv1d(rng, 3, c),
             "lif": _lif((c, 10)), "w_rec": rec, "output": nir.Output(np.array([c, 10]))}
    return _graph(nodes, [("input", "c1"), ("c1", "lif"), ("lif", "w_rec"), ("w_rec", "lif"),
                          ("lif", "output")])


@pytest.mark.parametrize("nested,bias", [(False, False), (True, True)])
def test_a_neurons_own_conv1d_loop_is_its_recurrent_synapse(nested, bias, tmp_path):
    ng = _rleaky_signal(nested, bias)
    x = np.random.default_rng(5).random((2, 3, 10)).astype(np.float32) * 2
    g = _exact(ng, x, tmp_path=tmp_path)
    lif = g.node("rlif.lif" if nested else "lif")
    assert lif.recurrent is not None and lif.recurrent.weight.shape[2:] == (1, 3)


def test_a_conv1d_loop_read_by_other_nodes_too_is_spyxs_form():
    """``W`` read from the neuron and from the layer before it: ``W`` feed-forward and its
    bias-free copy recurrent (as for an Affine, tests/test_nir_exporters2.py)."""
    rng = np.random.default_rng(6)
    c = 3
    nodes = {"input": nir.Input(np.array([c, 10])), "l0": _lif((c, 10), thr=0.3),
             "w": _conv1d(rng, c, c, scale=0.5), "l1": _lif((c, 10)),
             "output": nir.Output(np.array([c, 10]))}
    ng = _graph(nodes, [("input", "l0"), ("l0", "w"), ("w", "l1"), ("l1", "w"),
                        ("l1", "output")])
    x = np.random.default_rng(7).random((2, c, 10)).astype(np.float32) * 2
    _exact(ng, x, sim=False)


# --- names, outputs, geometry -------------------------------------------------------------

def test_a_file_node_named_like_an_added_identity_synapse(tmp_path):
    """``l0`` reads the Input directly (the importer adds ``l0.identity`` before it); the
    file's own Affine after it is named ``l0.identity``."""
    rng = np.random.default_rng(8)
    ng = _chain({"input": nir.Input(np.array([8])), "l0": _lif((8,), thr=0.3),
                 "l0.identity": nir.Affine(_w(rng, 6, 8), _w(rng, 6, scale=0.1)),
                 "l1": _lif((6,)), "output": nir.Output(np.array([6]))})
    x = np.random.default_rng(9).random((2, 8)).astype(np.float32) * 3
    g = _exact(ng, x, tmp_path=tmp_path)
    assert g.inputs("l1") == ["l0.identity"]


def _cli(path, capsys):
    from nircompile.cli import main
    code = main([str(path), "--target", "float", "-o", str(path.parent / "out"),
                 "--timesteps", "4"])
    return code, capsys.readouterr().err


def _refusal(ng, tmp_path, capsys, match):
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    code, err = _cli(path, capsys)
    assert code == 2, err
    assert "internal error" not in err and "Traceback" not in err
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert len(lines) == 1 and match in lines[0], err


def test_a_graph_without_an_output_is_refused_in_one_line(tmp_path, capsys):
    rng = np.random.default_rng(10)
    ng = _graph({"input": nir.Input(np.array([8])), "fc": nir.Affine(_w(rng, 6, 8),
                                                                      _w(rng, 6)),
                 "l1": _lif((6,))}, [("input", "fc"), ("fc", "l1")])
    _refusal(ng, tmp_path, capsys, "NIR graph has no Output node")


def _conv_then_pool(pad=1, pool_k=2, pool_pad=0):
    rng = np.random.default_rng(11)
    conv = nir.Conv2d(input_shape=np.array([6, 6]), weight=_w(rng, 2, 2, 3, 3),
                      bias=_w(rng, 2), stride=1, padding=np.array([pad, pad]), dilation=1,
                      groups=1)
    h = 6 + 2 * pad - 2
    o = (h + 2 * pool_pad - pool_k) // 2 + 1
    return _chain({"input": nir.Input(np.array([2, 6, 6])), "c": conv, "l1": _lif((2, h, h)),
                   "p": nir.SumPool2d(kernel_size=np.array([pool_k, pool_k]),
                                      stride=np.array([2, 2]),
                                      padding=np.array([pool_pad, pool_pad])),
                   "l2": _lif((2, o, o)), "output": nir.Output(np.array([2, o, o]))})


@pytest.mark.parametrize("kw,match", [
    (dict(pad=-1), "c (Conv2d): padding [-1, -1] is negative"),
    (dict(pool_pad=2), "p (SumPool2d): padding [2, 2] of a [2, 2] window"),
    (dict(pool_k=3, pool_pad=-1), "p (SumPool2d): padding [-1, -1] of a [3, 3] window")])
def test_padding_pytorch_does_not_define_is_refused_in_one_line(kw, match, tmp_path, capsys):
    _refusal(_conv_then_pool(**kw), tmp_path, capsys, match)


def test_the_same_geometry_within_bounds_is_exact():
    x = np.random.default_rng(12).random((2, 2, 6, 6)).astype(np.float32) * 2
    _exact(_conv_then_pool(pad=1, pool_k=3, pool_pad=1), x, sim=False)


def test_an_input_type_without_a_shape_names_the_option(tmp_path, capsys):
    rng = np.random.default_rng(13)
    ng = _chain({"input": nir.Input(np.array([], np.int64)),
                 "fc": nir.Affine(_w(rng, 6, 8), _w(rng, 6)), "l1": _lif((6,)),
                 "output": nir.Output(np.array([6]))})
    _refusal(ng, tmp_path, capsys, "pass the input's shape with --input-shape")
    assert load(tmp_path / "m.nir", input_shape=(8,)).input_shape == (8,)


def test_a_readout_only_file_without_dt_is_warned(tmp_path):
    """Affine -> LI -> Output and no dt: the LI's tau is discretised with the default dt,
    which the import now says (as it does for neurons)."""
    rng = np.random.default_rng(14)
    li = nir.LI(tau=np.full(4, 3e-3, np.float32), r=np.ones(4, np.float32),
                v_leak=np.zeros(4, np.float32))
    ng = nir.NIRGraph(nodes={"input": nir.Input(np.array([8])),
                             "fc": nir.Affine(_w(rng, 4, 8), _w(rng, 4)), "li": li,
                             "output": nir.Output(np.array([4]))},
                      edges=[("input", "fc"), ("fc", "li"), ("li", "output")],
                      type_check=False)
    nir.write(str(tmp_path / "li.nir"), ng)
    warns = load(tmp_path / "li.nir").source["warnings"]
    assert any("carries no dt" in w and "(li)" in w for w in warns), warns
    ng.metadata = {"dt": 1e-3}
    nir.write(str(tmp_path / "li_dt.nir"), ng)
    assert not any("carries no dt" in w for w in load(tmp_path / "li_dt.nir")
                   .source["warnings"])


# --- several recurrent convolutions; per-neuron and per-channel decays ----------------------

def _conv2d(rng, cin, cout, groups=1, pad=1, k=3, scale=0.5):
    return nir.Conv2d(input_shape=np.array([6, 6]), weight=_w(rng, cout, cin // groups, k, k,
                                                             scale=scale),
                      bias=_w(rng, cout, scale=0.1), stride=1, padding=pad, dilation=1,
                      groups=groups)


def _cuba_two_loops(per_position_tau_mem: bool, loops: int):
    """A conv CubaLIF population with its own depthwise 3x3 ``'same'`` loop and (``loops ==
    2``) a per-channel ``Scale`` loop (a 1x1): one recurrent synapse, the Scale's taps at the
    kernel's centre (was refused: "2 recurrent synapses of different forms"). ``tau_syn``
    per channel, ``tau_mem`` per position: the quantizer's per-channel ``du`` beside a
    per-neuron ``dv`` (was an internal error on loihi2-sim)."""
    rng = np.random.default_rng(15)
    c, shp = 3, (3, 6, 6)
    tau_mem = (rng.random(shp) * 5e-4 + 2e-4) if per_position_tau_mem else np.full(shp, 4e-4)
    cuba = nir.CubaLIF(tau_syn=np.broadcast_to(rng.random((c, 1, 1)) * 3e-4 + 2e-4, shp).copy(),
                       tau_mem=tau_mem, r=np.full(shp, 2.0), v_leak=np.zeros(shp),
                       v_threshold=rng.random(shp) * 0.5 + 0.3, v_reset=np.zeros(shp),
                       w_in=np.full(shp, 1.5))
    nodes = {"input": nir.Input(np.array([2, 6, 6])), "c": _conv2d(rng, 2, c), "l1": cuba,
             "rec": _conv2d(rng, c, c, groups=c, pad="same"),
             "f": nir.Flatten(input_type={"input": np.array(shp)}, start_dim=0, end_dim=-1),
             "fc": nir.Affine(_w(rng, 4, 108, scale=0.3), _w(rng, 4)),
             "l2": nir.IF(r=np.full(4, 1 / DT), v_threshold=np.full(4, 0.5),
                          v_reset=np.zeros(4)), "output": nir.Output(np.array([4]))}
    edges = [("l1", "rec"), ("rec", "l1"), ("fc", "l2"), ("input", "c"), ("c", "l1"),
             ("l1", "f"), ("f", "fc"), ("l2", "output")]
    if loops == 2:
        nodes["sc"] = nir.Scale(_w(rng, c, 1, 1, scale=0.3))
        edges += [("l1", "sc"), ("sc", "l1")]
    return _graph(nodes, edges)


@pytest.mark.parametrize("per_position,loops", [(False, 2), (True, 2)])
def test_conv_loops_of_other_geometries_and_mixed_decays(per_position, loops, tmp_path):
    x = np.random.default_rng(16).random((2, 2, 6, 6)).astype(np.float32) * 2
    g = _exact(_cuba_two_loops(per_position, loops), x, tmp_path=tmp_path)
    rec = g.node("l1").recurrent
    assert rec.weight.shape[2:] == (3, 3) and rec.padding == (1, 1)


def test_two_loops_of_other_dilations_are_still_refused():
    """Loops of different dilations have no one kernel: refused naming both forms."""
    from nircompile.frontends.nir_recurrent import summed_synapse
    from nircompile.ir import Conv2d
    a = Conv2d(weight=np.ones((2, 2, 3, 3), np.float32), padding=(1, 1))
    b = Conv2d(weight=np.ones((2, 2, 3, 3), np.float32), padding=(1, 1), dilation=(2, 2))
    with pytest.raises(ValueError, match="dilation"):
        summed_synapse([a, b])


def test_snntorch_synaptic_with_per_channel_alpha_and_per_neuron_beta_compiles():
    """The quantizer's report of the decay processes took a per-channel ``du`` and a
    per-neuron ``dv`` of one population (snnTorch ``Synaptic(alpha=(C, 1, 1), beta=(C, H,
    W))``): an internal error before; now it compiles and follows the float graph."""
    import snntorch as snn
    import torch
    from torch import nn

    from nircompile.frontends.snntorch_fx import trace

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            torch.manual_seed(0)
            self.c = nn.Conv2d(2, 3, 3, padding=1)
            self.syn = snn.Synaptic(alpha=torch.tensor([0.3, 0.5, 0.7]).reshape(3, 1, 1),
                                    beta=torch.rand(3, 6, 6) * 0.5 + 0.4,
                                    threshold=0.5, init_hidden=True)
            with torch.no_grad():
                self.c.weight.mul_(3)

        def forward(self, x):
            return self.syn(self.c(x))

    x = np.random.default_rng(17).random((2, 2, 6, 6)).astype(np.float32)
    g = trace(Net(), (2, 6, 6))
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    want = run_float(comp.folded_graph, x, T).spikes
    assert_sim_follows(comp.graph, x, T, want, 0.9)


# --- a membrane flattened for its Output ----------------------------------------------------

def _li_flatten(reader="output"):
    rng = np.random.default_rng(18)
    c, shp = 3, (3, 6, 6)
    nodes = {"input": nir.Input(np.array([2, 6, 6])), "c": _conv2d(rng, 2, c),
             "l1": _lif(shp, thr=0.4), "c2": _conv2d(rng, c, c),
             "li": nir.LI(tau=np.full(shp, 3e-4), r=np.full(shp, 3.0), v_leak=np.zeros(shp)),
             "f": nir.Flatten(input_type={"input": np.array(shp)}, start_dim=0, end_dim=-1)}
    if reader == "affine":
        nodes["fc"] = nir.Affine(_w(rng, 4, 108), _w(rng, 4))
    nodes["output"] = nir.Output(np.array([4 if reader == "affine" else 108]))
    return _chain(nodes)


def test_a_readouts_membrane_flattened_for_its_output_is_that_membrane(tmp_path):
    """conv -> LIF -> conv -> LI -> Flatten -> Output (refused before: "f (Flatten): reads
    the membrane of li"): the Output reads the LI's membrane, the same values in C order
    (kept in its (C, H, W) shape, with a warning saying so)."""
    x = np.random.default_rng(19).random((2, 2, 6, 6)).astype(np.float32) * 2
    g = _exact(_li_flatten(), x, tmp_path=tmp_path)
    assert g.node(g.inputs("output")[0]).op == "LeakyReadout"
    warns = load(tmp_path / "m.nir").source["warnings"]
    assert any("Flatten f of the membrane li" in w for w in warns), warns


def test_a_flattened_membrane_read_by_a_synapse_is_still_refused():
    with pytest.raises(UserError, match="reads the membrane of li"):
        nir_to_graph(_li_flatten("affine"))
