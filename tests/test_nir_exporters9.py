"""NIR forms the extended fuzzer (``tests/test_nir_fuzz.py``: nested blocks, a Flatten typed
with time and batch axes, Outputs other nodes read, Outputs fed by several nodes, parameters
of a batch of copies, pools padded per axis, files as nir 0.2 wrote them) found mishandled,
each executed against NIR's own equations (``tests/nir_reference.py``, float64: every
neuron's spikes bit for bit) with the loihi2-sim lowering following the folded float graph,
the CLI's float, loihi2-sim and nir targets run and ``--target nir`` read back to the same
outputs; or refused in one line (exit 2, no traceback).

Defects fixed here (before -> after):

* a ``Flatten`` whose ``input_type`` has two leading axes, ``(T, B, C, H, W)`` with
  ``start_dim=2`` (its per-sample input flattened whole): only one leading axis was read as a
  batch, so the flatten was read as a flatten of ``W`` alone (no change): refused (``v_threshold
  of shape (48,) does not fit the population (3, 4, 4)``; with an Input typed ``(T, C, H, W)``
  and no neuron between, ``flattens dims 2..-1 of [14, 4, 3, 6] into [14, 72]``) -> every axis
  of the type beyond its input's rank leads, and the Input's per-sample shape is the tail the
  Input's and the Flatten's types share (``nir_inline.flatten_reading``,
  ``per_sample_shape``);
* an ``Output`` that other nodes read too (NIR's edges are identities: its readers read what
  it receives; ``Output -> LIF``, ``Output -> Output``): exit 1 ``internal error: GraphError:
  output (Output): has consumers [...]`` -> its readers read the value it receives
  (``_Converter._output``); a membrane Output read so is refused in one line;
* any IR invariant the conversion leaves broken: an internal error -> one line naming it;
* a nested graph's ``dt`` metadata (a graph put together from separately exported blocks):
  ignored, the file imported at the default 1e-4 with a warning that it "carries no dt" ->
  the file's step when the top graph says none; nested graphs that disagree (with the top
  graph or each other): one line, ``--dt`` chooses;
* sinabs' ``to_nir`` traced with a sample batch ``B`` (github:synsense/sinabs
  ``sinabs/nir.py``: a ``Flatten`` typed ``[0, 0, 0, 0]``, neuron parameters of the state's
  shape ``(B, ...)``): a Flatten reading the Input refused for ``B = 2`` (``flattens dims
  1..-1 of [2, 2, 4, 4] into [2, 32]``) and read with the batch inside the sample for
  ``B = 1``; a neuron reading the Input with ``B = 3`` copies refused -> a type that shares
  no axis with its input lets the Flatten's Affine/Linear readers decide the per-sample
  shape, and leading axes of copies count as batch axes as leading ones do (``nir_inline.
  per_sample_shape``);
* an Output reading a node beside other readers counted as a reader that says nothing about
  the shape, so an Input's batch axis stayed (``expects a (C, H, W) input, got (1, 1, 4,
  3)``) -> an Output takes any shape and decides nothing;
* a ``Scale`` that varies within a channel: refused at import -> the IR's elementwise
  ``Scale`` (exact on the float target; the integer targets refuse it in one line);
* an Input with a batch axis read by a recurrent layer whose loop is a Conv2d and whose
  neuron has one-value parameters: the loop, taken out as the neuron's recurrent synapse,
  no longer told the rank, so the batch axis stayed (refused) -> the loop's weights are a
  reader of the neuron.
"""

from __future__ import annotations

import nir
import numpy as np
import pytest
from helpers.nir_nodes import (assert_follows_nir, cli, cli_refuses, deploys_via_cli,
                               nir_lif, normal_weights)

from nircompile.errors import UserError
from nircompile.frontends.nir_import import load

T = 14
DT = 1e-4
_w = normal_weights


def _lif(shape, thr=0.4, tau=5e-4):
    return nir_lif(shape, thr, tau, DT)


def _graph(nodes, edges):
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata={"dt": DT}, type_check=False)


def _chain(nodes, extra=()):
    keys = list(nodes)
    return _graph(nodes, list(zip(keys[:-1], keys[1:])) + list(extra))


def _conv(rng, cin, cout, hw, scale=0.9):
    return nir.Conv2d(input_shape=np.array(hw), weight=_w(rng, cout, cin, 3, 3, scale=scale),
                      bias=_w(rng, cout, scale=0.1) + 0.2, stride=1, padding=1, dilation=1,
                      groups=1)


def _deploys(ng, x, tmp_path, capsys):
    """:func:`helpers.nir_nodes.deploys_via_cli` at this file's ``T`` and ``DT``."""
    return deploys_via_cli(ng, x, tmp_path, capsys, T, DT)


def _refused(ng, tmp_path, capsys, *match):
    """The importer and the CLI refuse ``ng`` in ONE line (exit 2) holding every ``match``."""
    path = tmp_path / "r.nir"
    nir.write(str(path), ng)
    with pytest.raises(UserError) as e:
        load(path)
    assert "\n" not in str(e.value).strip()
    return cli_refuses(path, capsys, tmp_path / "r", T, *match, target="float")


# --- a Flatten typed with time and batch axes ------------------------------------------------

@pytest.mark.parametrize("input_lead", [(), (T,)])
def test_flatten_typed_with_time_and_batch_axes(input_lead, tmp_path, capsys):
    """``Flatten(input_type=(T, 1, C, H, W), start_dim=2)``: its per-sample input ``(C, H,
    W)`` flattened whole (NIR's dims count the axes of the node's own type), read by a LIF of
    per-neuron ``(48,)`` parameters, then an Affine; the Input typed ``(C, H, W)`` or ``(T, C,
    H, W)``. Refused before (the flatten read as one of ``W`` alone)."""
    rng = np.random.default_rng(0)
    c, h = 3, 4
    n = c * h * h
    lif = _lif((n,), 0.3)
    lif.v_threshold = rng.uniform(0.2, 0.5, n).astype(np.float32)
    ng = _chain({"input": nir.Input(np.array(input_lead + (2, h, h))),
                 "c": _conv(rng, 2, c, (h, h)), "l1": _lif((c, h, h), 0.3),
                 "f": nir.Flatten(input_type={"input": np.array((T, 1, c, h, h))}, start_dim=2,
                                  end_dim=-1),
                 "l2": lif, "fc": nir.Affine(_w(rng, 5, n, scale=0.4), _w(rng, 5, scale=0.1)),
                 "l3": _lif((5,), 0.3), "output": nir.Output(np.array([5]))})
    x = (rng.random((2, 2, h, h)) * 2).astype(np.float32)
    _deploys(ng, x, tmp_path, capsys)


def test_input_time_axis_read_by_a_flatten_typed_with_time_and_batch_axes(tmp_path,
                                                                            capsys):
    """An Input typed ``(T, C, H, W)`` read by a ``Flatten`` typed ``(T, 1, C, H, W)``
    (``start_dim=2``), then an Affine: refused before (the Input kept its time axis, the
    flatten ``[14, 2, 3, 4] into [14, 24]`` partial); the tail both types share is the
    per-sample ``(C, H, W)``."""
    rng = np.random.default_rng(4)
    ng = _chain({"input": nir.Input(np.array([T, 2, 3, 4])),
                 "f": nir.Flatten(input_type={"input": np.array([T, 1, 2, 3, 4])}, start_dim=2,
                                  end_dim=-1),
                 "fc": nir.Affine(_w(rng, 5, 24, scale=0.5), _w(rng, 5, scale=0.1) + 0.1),
                 "l1": _lif((5,), 0.3), "output": nir.Output(np.array([5]))})
    x = (rng.random((2, 2, 3, 4)) * 2).astype(np.float32)
    assert _input_shape(ng, tmp_path) == (2, 3, 4)
    _deploys(ng, x, tmp_path, capsys)


def _input_shape(ng, tmp_path):
    """The per-sample input shape the importer reads from ``ng``'s file."""
    nir.write(str(tmp_path / "s.nir"), ng)
    return tuple(load(tmp_path / "s.nir").input_shape)


# --- an Output other nodes read ---------------------------------------------------------------

@pytest.mark.parametrize("reader", ["lif", "linear", "output"])
def test_output_read_by_other_nodes(reader, tmp_path, capsys):
    """``... -> LIF -> tap (Output) -> reader``: a NIR edge is an identity, so the reader
    (a LIF directly, a Linear, another Output) reads the spikes the tap receives; the tap
    stays an Output. An internal error before (the IR's Outputs have no consumers)."""
    rng = np.random.default_rng(1)
    nodes = {"input": nir.Input(np.array([6])),
             "fc": nir.Affine(_w(rng, 5, 6, scale=0.8), _w(rng, 5, scale=0.1) + 0.2),
             "l1": _lif((5,), 0.3), "tap": nir.Output(np.array([5]))}
    if reader == "lif":
        nodes["l2"] = _lif((5,), 0.8)
    elif reader == "linear":
        nodes["fc2"] = nir.Linear(_w(rng, 4, 5, scale=1.5))
        nodes["l2"] = _lif((4,), 0.3)
    nodes["output"] = nir.Output(np.array([1]))
    x = (rng.random((2, 6)) * 2).astype(np.float32)
    g = _deploys(_chain(nodes), x, tmp_path, capsys)
    assert {"tap", "output"} <= set(g.output_names())


def test_membrane_output_read_by_a_synapse_is_refused(tmp_path, capsys):
    """An Output of an LI readout's membrane that a Linear reads (nircompile passes a
    membrane only to an Output): one line naming the reader, exit 2."""
    rng = np.random.default_rng(2)
    f = lambda v: np.full(5, v, np.float32)  # noqa: E731
    ng = _chain({"input": nir.Input(np.array([6])), "fc": nir.Linear(_w(rng, 5, 6)),
                 "li": nir.LI(tau=f(5e-4), r=f(5.0), v_leak=f(0)),
                 "tap": nir.Output(np.array([5])), "fc2": nir.Linear(_w(rng, 4, 5)),
                 "l2": _lif((4,), 0.3), "output": nir.Output(np.array([4]))})
    _refused(ng, tmp_path, capsys, "fc2", "membrane")


def test_spiking_membrane_output_read_by_a_synapse_is_refused(tmp_path, capsys):
    """An Output nircompile's metadata marks as a spiking LIF's membrane
    (``nircompile.op = MembraneOutput``) that a Linear reads: one line, exit 2 (its readers
    would have read the spikes)."""
    rng = np.random.default_rng(3)
    tap = nir.Output(np.array([5]))
    tap.metadata = {"nircompile.op": "MembraneOutput"}
    ng = _chain({"input": nir.Input(np.array([6])), "fc": nir.Linear(_w(rng, 5, 6)),
                 "l1": _lif((5,), 0.3), "tap": tap, "fc2": nir.Linear(_w(rng, 4, 5)),
                 "l2": _lif((4,), 0.3), "output": nir.Output(np.array([4]))})
    _refused(ng, tmp_path, capsys, "tap", "membrane")


# --- dt in a nested graph's metadata ----------------------------------------------------------

def _block(rng, dt, meta):
    """A nested graph ``input -> Affine -> LIF -> output`` (6 -> 5) whose LIF has unit gain
    at step ``dt`` (``r = tau/dt``), with graph metadata ``meta``."""
    tau = np.full(5, 4 * dt, np.float32)
    lif = nir.LIF(tau=tau, r=tau / np.float32(dt), v_leak=np.zeros(5, np.float32),
                  v_threshold=np.full(5, 0.3, np.float32), v_reset=np.zeros(5, np.float32))
    return nir.NIRGraph(nodes={"input": nir.Input(np.array([6])),
                               "fc": nir.Affine(_w(rng, 5, 6, scale=0.8),
                                                _w(rng, 5, scale=0.1) + 0.2),
                               "lif": lif, "output": nir.Output(np.array([5]))},
                        edges=[("input", "fc"), ("fc", "lif"), ("lif", "output")],
                        metadata=meta, type_check=False)


def test_dt_of_a_nested_graph_is_the_files_step(tmp_path, capsys):
    """A graph put together from separately exported blocks: the top graph carries no
    metadata, the nested block says ``dt = 1e-3``. Imported at the default 1e-4 before
    (its LIF's gain ``r dt/tau`` 0.1 instead of 1, and "the file carries no dt"); now the
    file's step is the nested graph's."""
    rng = np.random.default_rng(5)
    dt = 1e-3
    ng = nir.NIRGraph(nodes={"input": nir.Input(np.array([6])),
                             "blk": _block(rng, dt, {"dt": dt}),
                             "fc2": nir.Linear(_w(rng, 4, 5, scale=1.5)),
                             "l2": nir_lif((4,), 0.3, 4 * dt, dt),
                             "output": nir.Output(np.array([4]))},
                      edges=[("input", "blk"), ("blk", "fc2"), ("fc2", "l2"), ("l2", "output")],
                      metadata={}, type_check=False)
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    loaded = load(path)
    assert loaded.source["dt"] == {"dt": dt, "source": "file"}
    assert not [w for w in loaded.source["warnings"] if "no dt" in w]
    x = (rng.random((2, 6)) * 2).astype(np.float32)
    assert_follows_nir(loaded.graph, ng, x, T, dt)


@pytest.mark.parametrize("top", [{"dt": 1e-4}, {}])
def test_nested_graphs_that_disagree_on_dt_are_refused(top, tmp_path, capsys):
    """A nested graph's ``dt`` other than the top graph's (or another nested graph's): one
    line naming it (exit 2); ``--dt`` chooses."""
    rng = np.random.default_rng(6)
    ng = nir.NIRGraph(nodes={"input": nir.Input(np.array([6])),
                             "a": _block(rng, 1e-3, {"dt": 1e-3}),
                             "fc2": nir.Linear(_w(rng, 6, 5, scale=1.5)),
                             "b": _block(rng, 1e-4, {"dt": 1e-4}),
                             "output": nir.Output(np.array([5]))},
                      edges=[("input", "a"), ("a", "fc2"), ("fc2", "b"), ("b", "output")],
                      metadata=top, type_check=False)
    line = _refused(ng, tmp_path, capsys, "nested graph 'a'", "dt")
    assert ("'b'" in line) == (not top), line
    nir.write(str(tmp_path / "o.nir"), ng)
    assert load(tmp_path / "o.nir", dt=1e-4).source["dt"]["source"] == "option"


# --- sinabs' batch: the Flatten typed all zeros, parameters of B copies --------------------

def _iaf(shape, thr=0.5):
    """sinabs' ``IAF`` export (github:synsense/sinabs ``sinabs/nir.py``
    ``_extract_sinabs_module``): ``nir.IF`` with ``r = 1`` and the threshold, both of the
    neuron state's shape (the sample batch leading)."""
    return nir.IF(r=np.ones(shape, np.float32), v_threshold=np.full(shape, thr, np.float32),
                  v_reset=np.zeros(shape, np.float32))


def _sinabs_flatten():
    """sinabs' ``torch.nn.Flatten`` export (same file): ``nir.Flatten(input_type={"input":
    [0, 0, 0, 0]}, start_dim=1, end_dim=-1)``, a type that says nothing."""
    return nir.Flatten(input_type={"input": np.array([0, 0, 0, 0])}, start_dim=1, end_dim=-1)


@pytest.mark.parametrize("batch", [1, 2])
def test_sinabs_mlp_whose_flatten_reads_the_input(batch, tmp_path, capsys):
    """sinabs' ``to_nir`` of ``Flatten -> Linear -> IAF`` traced with a sample batch of
    ``B``: Input ``(B, 2, 4, 4)``, the Flatten typed zeros, the IAF's parameters ``(B, 5)``.
    Before: ``B = 2`` refused (``flattens dims 1..-1 of [2, 2, 4, 4] into [2, 32]``), ``B = 1``
    read with the batch axis as part of the sample (input ``(1, 2, 4, 4)``); the Flatten's
    readers (an Affine of 32 inputs) now decide the per-sample ``(2, 4, 4)``."""
    rng = np.random.default_rng(7)
    ng = _chain({"input": nir.Input(np.array([batch, 2, 4, 4])), "f": _sinabs_flatten(),
                 "fc": nir.Affine(_w(rng, 5, 32, scale=0.4), np.full(5, 0.6, np.float32)),
                 "l": _iaf((batch, 5)), "output": nir.Output(np.array([batch, 5]))})
    assert _input_shape(ng, tmp_path) == (2, 4, 4)
    x = rng.random((batch, 2, 4, 4)).astype(np.float32)
    _deploys(ng, x, tmp_path, capsys)


def test_neuron_reading_a_batched_input_with_parameters_of_copies(tmp_path, capsys):
    """An IAF reading the Input directly (a spiking input layer), sinabs-style with a
    sample batch of 3: Input ``(3, 2, 4, 4)``, its parameters ``(3, 2, 4, 4)`` (three copies),
    then a Conv2d. Refused before (only leading axes of size 1 counted as a batch: the Input
    kept ``(3, 2, 4, 4)`` and the Conv2d ``expects a (C, H, W) input``); now leading axes of
    copies count too and the neuron's reader decides ``(2, 4, 4)``. The oracle runs the batch
    of 3 the file was traced with."""
    rng = np.random.default_rng(8)
    b = 3
    ng = _chain({"input": nir.Input(np.array([b, 2, 4, 4])), "l1": _iaf((b, 2, 4, 4), 0.4),
                 "c": _conv(rng, 2, 3, (4, 4)), "l2": _iaf((b, 3, 4, 4), 0.6),
                 "output": nir.Output(np.array([b, 3, 4, 4]))})
    assert _input_shape(ng, tmp_path) == (2, 4, 4)
    x = rng.random((b, 2, 4, 4)).astype(np.float32)
    _deploys(ng, x, tmp_path, capsys)


def test_output_reading_the_input_reader_decides_nothing(tmp_path, capsys):
    """An Input typed ``(1, C, H, W)`` read by a neuron of ``(1, C, H, W)`` parameters that
    an Output reads beside a Conv2d (found by the fuzzer): refused before (the Output, which
    takes any shape, counted as a reader that says nothing, so the batch axis stayed and the
    Conv2d ``expects a (C, H, W) input, got (1, 1, 4, 3)``)."""
    rng = np.random.default_rng(9)
    lif = _lif((1, 1, 4, 3), 0.3)
    lif.v_threshold = rng.uniform(0.2, 0.5, (1, 1, 4, 3)).astype(np.float32)
    ng = _graph({"input": nir.Input(np.array([1, 1, 4, 3])), "l1": lif,
                 "c": nir.Conv2d(input_shape=np.array([4, 3]), weight=_w(rng, 2, 1, 3, 3),
                                 bias=np.full(2, 0.2, np.float32), stride=1, padding=1,
                                 dilation=1, groups=1),
                 "l2": _lif((2, 4, 3), 0.3), "output": nir.Output(np.array([2, 4, 3])),
                 "output2": nir.Output(np.array([1, 1, 4, 3]))},
                [("input", "l1"), ("l1", "c"), ("c", "l2"), ("l2", "output"),
                 ("l1", "output2")])
    assert _input_shape(ng, tmp_path) == (1, 4, 3)
    x = (rng.random((2, 1, 4, 3)) * 2).astype(np.float32)
    _deploys(ng, x, tmp_path, capsys)


# --- a Scale that varies within a channel ---------------------------------------------------

def test_scale_varying_within_a_channel_runs_on_the_float_target(tmp_path, capsys):
    """NIR ``Scale`` of a full ``(C, H, W)`` factor before a LIF: refused at import before
    ("a scale that varies over H, W has no exact IR synapse"); now the IR's elementwise
    ``Scale``: the float target equals NIR's equations, the integer targets refuse it in one
    line naming the node."""
    rng = np.random.default_rng(10)
    ng = _chain({"input": nir.Input(np.array([2, 4, 4])), "c": _conv(rng, 2, 3, (4, 4)),
                 "l1": _lif((3, 4, 4), 0.3),
                 "s": nir.Scale(rng.uniform(0.5, 2.0, (3, 4, 4)).astype(np.float32)),
                 "l2": _lif((3, 4, 4), 0.5), "output": nir.Output(np.array([3, 4, 4]))})
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    x = (rng.random((2, 2, 4, 4)) * 2).astype(np.float32)
    assert_follows_nir(load(path).graph, ng, x, T, DT, sim=False)
    code, err = cli([path, "--target", "loihi2-sim", "-o", tmp_path / "o", "--timesteps", T],
                     capsys)
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert code == 2 and len(lines) == 1 and "s:" in lines[0] and "Traceback" not in err, err


def test_batched_input_read_by_a_recurrent_conv_layer(tmp_path, capsys):
    """An Input typed ``(1, C, H, W)`` read (through a Scale of one value) by snnTorch's
    ``RLeaky`` subgraph with a convolutional loop and one-value LIF parameters (found by the
    fuzzer): refused before (the loop's Conv2d, taken out as the LIF's recurrent synapse, was
    no reader any more, so nothing said the rank and the batch axis stayed: ``recurrent
    synapse rec.w_rec does not map the population (1, 4, 3, 3) to itself``); the loop's
    weights now count as a reader of the neuron."""
    rng = np.random.default_rng(11)
    c = 4
    sub = nir.NIRGraph(
        nodes={"input": nir.Input(np.array([c, 3, 3])), "lif": _lif((1,), 0.3),
               "w_rec": nir.Conv2d(input_shape=np.array([3, 3]), weight=_w(rng, c, c, 3, 3,
                                                                          scale=0.3),
                                   bias=np.zeros(c, np.float32), stride=1, padding=1,
                                   dilation=1, groups=1),
               "output": nir.Output(np.array([c, 3, 3]))},
        edges=[("input", "lif"), ("lif", "w_rec"), ("w_rec", "lif"), ("lif", "output")],
        type_check=False)
    ng = _chain({"input": nir.Input(np.array([1, c, 3, 3])),
                 "s": nir.Scale(np.full(1, 0.9, np.float32)), "rec": sub,
                 "output": nir.Output(np.array([c, 3, 3]))})
    assert _input_shape(ng, tmp_path) == (c, 3, 3)
    x = (rng.random((2, c, 3, 3)) * 0.6).astype(np.float32)
    _deploys(ng, x, tmp_path, capsys)
