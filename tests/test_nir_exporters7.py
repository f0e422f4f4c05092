"""NIR forms real exporters write that the importer refused before; each now exact against
NIR's own equations (``tests/nir_reference.py``, float64) on the graph's well-typed
equivalent, with the loihi2-sim lowering following the folded float graph, and through the
command line (``float``, ``loihi2-sim``, ``inspect``, and ``--target nir`` read back to the
same outputs):

* a neuron whose parameters are sized by its channels, ``(C,)``, for a ``(C, H, W)``
  population, all one value: snnTorch's ``export_to_nir`` of ``RLeaky``/``RSynaptic`` with a
  convolutional recurrence (github:jeshraghian/snntorch, ``snntorch/export_nir.py``: the
  subgraph ``input -> lif <-> w_rec``, ``lif -> output`` with ``n_neurons =
  w_rec.weight.shape[0]``, the conv's output channels, and ``np.ones(n_neurons) * beta``).
  Before: ``v_reset of shape (4,) does not fit the population (4, 6, 6)``;
* parameters carrying a batch of copies, ``(B, C, H, W)``: sinabs' ``to_nir``
  (github:synsense/sinabs, ``sinabs/nir.py``) writes an ``IAF``'s ``r`` and
  ``v_threshold`` in the shape of its ``v_mem``, which holds the batch of the sample data;
  the Input's type carries it too (nirtorch's ``extract_nir_graph``). Before: ``v_reset of
  shape (3, 4, 6, 6) does not fit the population (4, 6, 6)``; parameters whose slices
  differ stay refused;
* node names kept as integers: a graph whose nodes are keyed ``0, 1, ...`` (lava-dl's
  ``lava_to_nir`` example, github:neuromorphs/NIR ``docs/source/examples/lava/
  lava_to_nir.py``, numbers its layers) is written by ``nir.write`` with integer edges that
  ``nir.read`` refuses; HDF5 keeps the names as strings ``"0"``, ``"1"``. Before: exit 2,
  ``not a valid NIR graph (TypeError: Unexpected non-string type ...)``;
* a ``CubaLI`` readout with ``v_leak != 0`` (norse's ``LICell``): ``--target nir`` refused to
  write back what it had read; now a ``CubaLI`` with that ``v_leak``;
* a population's spikes flattened for the Output (sinabs' DynapCNN-style ``conv -> IAF ->
  Flatten``): loihi2-sim refused the Output reading a Flatten; now the Output reads the
  population.
"""

from __future__ import annotations

import copy

import nir
import numpy as np
import pytest
from helpers.nir_nodes import assert_follows_nir, leaky_readout_net, nir_lif, normal_weights
from nir_reference import simulate_nir

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load, nir_to_graph

T = 16
DT = 1e-4
C = 4
_w = normal_weights


def _conv(rng, cin, cout, scale=1.0):
    return nir.Conv2d(input_shape=np.array([6, 6]), weight=_w(rng, cout, cin, 3, 3, scale=scale),
                      bias=_w(rng, cout, scale=0.1), stride=1, padding=1, dilation=1, groups=1)


def _graph(nodes, edges=None):
    keys = list(nodes)
    edges = list(zip(keys[:-1], keys[1:])) if edges is None else edges
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata={"dt": DT}, type_check=False)


def _params_to(ng, shapes: dict):
    """``ng`` with each named neuron's array parameters broadcast to its population's shape
    (dropping the copies along leading axes): the well-typed graph of the same values."""
    ng = copy.deepcopy(ng)
    for path, shape in shapes.items():
        g = ng
        *subs, leaf = path.split(".")
        for s in subs:
            g = g.nodes[s]
        n = g.nodes[leaf]
        for k, v in vars(n).items():
            if isinstance(v, np.ndarray) and k not in ("input_type", "output_type"):
                while v.ndim > len(shape):
                    v = v[0]
                if v.shape[-1:] != shape[-1:] and np.all(v == v.flat[0]):
                    v = v.flat[0]    # one value for every neuron
                setattr(n, k, np.ascontiguousarray(np.broadcast_to(v, shape)))
    return ng


def _exact(path, ref_ng, x):
    """The file's import == NIR's equations on ``ref_ng`` (every neuron's spikes bit for
    bit, each fires; every Output within float32 rounding); the loihi2-sim lowering follows
    the folded float graph."""
    g = load(path).graph
    return g, assert_follows_nir(g, ref_ng, x, T, DT)


def _cli_targets(path, x, tmp_path, capsys):
    """float, loihi2-sim and inspect exit 0 without an error line; the ``--target nir``
    file reads back to the same outputs bit for bit."""
    from nircompile.cli import main
    np.save(tmp_path / "x.npy", x[:1])
    for target in ("float", "loihi2-sim", "nir"):
        out = tmp_path / f"out-{target}"
        code = main([str(path), "--target", target, "-o", str(out), "--input",
                     str(tmp_path / "x.npy"), "--timesteps", str(T)])
        err = capsys.readouterr().err
        assert code == 0 and "error" not in err, (target, err)
    assert main(["inspect", str(path)]) == 0
    assert "error" not in capsys.readouterr().err
    a = run_float(load(path).graph, x, T)
    b = run_float(load(tmp_path / "out-nir" / "model.nir").graph, x, T)
    assert set(a.outputs) == set(b.outputs)
    for o in a.outputs:
        np.testing.assert_array_equal(a.outputs[o], b.outputs[o].reshape(a.outputs[o].shape))


# --- snnTorch's RLeaky / RSynaptic with a conv recurrence ---------------------------------

def _snntorch_conv_recurrent(cuba: bool):
    """conv -> subgraph ``r`` (snnTorch's layout, the neuron's parameters ``(C,)``) ->
    Flatten -> Affine -> LIF."""
    rng = np.random.default_rng(0)
    ones = np.ones(C, np.float32)
    if cuba:   # RSynaptic: tau_syn = dt/(1 - alpha), w_in = tau_syn/dt, r = tau_mem/dt
        ts, tm = DT / (1 - 0.5) * ones, DT / (1 - 0.8) * ones
        lif = nir.CubaLIF(tau_syn=ts, tau_mem=tm, r=tm / DT, v_leak=0 * ones,
                          v_threshold=0.4 * ones, w_in=ts / DT, v_reset=0 * ones)
    else:      # RLeaky: tau = dt/(1 - beta), r = tau/dt
        tau = DT / (1 - 0.8) * ones
        lif = nir.LIF(tau=tau, r=tau / DT, v_leak=0 * ones, v_threshold=0.5 * ones,
                      v_reset=0 * ones)
    w_rec = _conv(rng, C, C, scale=0.3)
    sub = nir.NIRGraph(nodes={"input": nir.Input(np.array([C])), "lif": lif, "w_rec": w_rec,
                              "output": nir.Output(np.array([C]))},
                       edges=[("input", "lif"), ("lif", "w_rec"), ("w_rec", "lif"),
                              ("lif", "output")], type_check=False)
    ng = _graph({"input": nir.Input(np.array([2, 6, 6])), "c": _conv(rng, 2, C), "r": sub,
                 "f": nir.Flatten(input_type={"input": np.array([C, 6, 6])}, start_dim=0,
                                  end_dim=-1),
                 "fc": nir.Affine(_w(rng, 5, C * 36, scale=0.2), _w(rng, 5, scale=0.1)),
                 "o": nir_lif((5,), 0.3, 5e-4, DT), "output": nir.Output(np.array([5]))})
    return ng, _params_to(ng, {"r.lif": (C, 6, 6)})


@pytest.mark.parametrize("cuba", [False, True], ids=["RLeaky", "RSynaptic"])
def test_snntorch_conv_recurrence_with_channel_sized_parameters(cuba, tmp_path, capsys):
    ng, ref = _snntorch_conv_recurrent(cuba)
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    x = np.random.default_rng(1).random((2, 2, 6, 6)).astype(np.float32)
    g, _ = _exact(path, ref, x)
    lif = g.node("r.lif")
    assert lif.recurrent is not None and np.asarray(lif.threshold).size == 1
    assert (lif.alpha is not None) == cuba
    _cli_targets(path, x, tmp_path, capsys)


def test_channel_sized_parameters_that_differ_are_still_refused():
    """``(C,)`` values that differ fit no reading of a ``(C, H, W)`` population (numpy
    aligns them with W): refused in one line naming the shapes."""
    ng, _ = _snntorch_conv_recurrent(False)
    ng.nodes["r"].nodes["lif"].v_threshold = np.array([0.3, 0.4, 0.5, 0.6], np.float32)
    with pytest.raises(UserError, match=r"v_threshold of shape \(4,\) does not fit the "
                                        r"population \(4, 6, 6\)"):
        nir_to_graph(ng)


# --- sinabs: parameters in the shape of v_mem, batch included -------------------------------

def _sinabs_batched(batch: int):
    """sinabs' ``Conv2d -> IAF -> SumPool2d -> Flatten -> Linear -> IAF`` (to_nir after a
    forward of ``batch`` samples: IF parameters ``(B, ...)``, the Input type ``(B, C, H, W)``,
    the Flatten's type sinabs' placeholder ``[0, 0, 0, 0]``, the Linear an Affine with zero
    bias)."""
    rng = np.random.default_rng(2)

    def iaf(shape, thr):
        return nir.IF(r=np.ones(shape, np.float32), v_threshold=np.full(shape, thr, np.float32),
                      v_reset=np.zeros(shape, np.float32))
    b = (batch,)
    ng = _graph({"input": nir.Input(np.array(b + (2, 6, 6))), "0": _conv(rng, 2, C),
                 "1": iaf(b + (C, 6, 6), 1.0),
                 "2": nir.SumPool2d(np.array([2, 2]), np.array([2, 2]), np.array([0, 0])),
                 "3": nir.Flatten(input_type={"input": np.array([0, 0, 0, 0])}, start_dim=1,
                                  end_dim=-1),
                 "4": nir.Affine(_w(rng, 5, C * 9, scale=0.5), np.zeros(5, np.float32)),
                 "5": iaf(b + (5,), 0.5), "output": nir.Output(np.array(b + (5,)))})
    return ng, _params_to(ng, {"1": (C, 6, 6), "5": (5,)})


@pytest.mark.parametrize("batch", [3])
def test_sinabs_parameters_with_a_batch_of_copies(batch, tmp_path, capsys):
    ng, ref = _sinabs_batched(batch)
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    x = np.random.default_rng(3).random((2, 2, 6, 6)).astype(np.float32) * 2
    _exact(path, ref, x)
    _cli_targets(path, x, tmp_path, capsys)


def test_batch_slices_that_differ_are_still_refused():
    ng, _ = _sinabs_batched(3)
    thr = np.asarray(ng.nodes["5"].v_threshold).copy()
    thr[1] += 0.25
    ng.nodes["5"].v_threshold = thr
    with pytest.raises(UserError, match=r"v_threshold of shape \(3, 5\) does not fit"):
        nir_to_graph(ng)


# --- integer node names ---------------------------------------------------------------------

def test_integer_node_names_and_edges(tmp_path, capsys):
    """lava-dl's layout: ``Input -> Linear -> CubaLIF -> Affine -> CubaLIF -> Output``
    keyed ``0..5`` (CubaLIF in lava_to_nir's convention: ``tau = dt / decay``,
    ``r = tau_mem/dt``, ``w_in = tau_syn/dt``), the edges integers."""
    rng = np.random.default_rng(4)

    def cuba(n, vdecay, idecay, thr):
        tm, ts = DT / vdecay, DT / idecay
        return nir.CubaLIF(tau_syn=np.full(n, ts), tau_mem=np.full(n, tm), r=np.full(n, tm / DT),
                           v_leak=np.zeros(n), v_threshold=np.full(n, thr),
                           w_in=np.full(n, ts / DT), v_reset=np.zeros(n))
    nodes = {0: nir.Input(np.array([6])), 1: nir.Linear(_w(rng, 8, 6)),
             2: cuba(8, 0.25, 0.5, 0.5), 3: nir.Affine(_w(rng, 4, 8), _w(rng, 4, scale=0.1)),
             4: cuba(4, 0.1, 1.0, 0.3), 5: nir.Output(np.array([4]))}
    edges = [(k, k + 1) for k in range(5)]
    path = tmp_path / "m.nir"
    nir.write(str(path), nir.NIRGraph(nodes=nodes, edges=edges, metadata={"dt": DT},
                                      type_check=False))
    with pytest.raises(TypeError):
        nir.read(str(path))          # nir's own reader refuses the integer edges
    ref = nir.NIRGraph(nodes={str(k): v for k, v in nodes.items()},
                       edges=[(str(a), str(b)) for a, b in edges], type_check=False)
    x = np.random.default_rng(5).random((2, 6)).astype(np.float32)
    g, _ = _exact(path, ref, x)
    assert set(g.lif_names()) == {"2", "4"}
    _cli_targets(path, x, tmp_path, capsys)


# --- CubaLI with v_leak: the NIR export writes it back ----------------------------------------

def test_cubali_with_v_leak_is_exported_back_and_deploys_on_loihi2_sim(tmp_path, capsys):
    """A ``CubaLI`` readout with ``v_leak != 0`` and ``r = w_in = 1`` (norse's ``LICell``
    export, github:norse/norse ``norse/torch/utils/export_nir.py`` ``_map_leaky_integrator``;
    hxtorch writes its readouts so too). The import (a start current ``syn_init = b`` with
    the current's bias ``b (1 - alpha)``) equals NIR's equations; ``--target nir`` writes it
    back as a type-checked ``CubaLI`` with that ``v_leak`` (before: exit 2, ``an integrator
    starting at a state other than 0 has no NIR form``), which reads back to the same
    membranes; loihi2-sim runs it (it refused it in one line naming ``v_leak`` until the
    readout lowering kept the start current: ``tests/test_known_gaps12.py`` checks the
    simulator's values)."""
    from nircompile.cli import main
    ng = leaky_readout_net([0.2, -0.1, 0.0, 0.5])
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    x = np.random.default_rng(7).random((2, 6)).astype(np.float32)
    spikes, outs = simulate_nir(ng, x, T, dt=1e-3, outputs=True)
    r = run_float(load(path).graph, x, T)
    np.testing.assert_array_equal(r.spikes["lif"], spikes["lif"])
    assert spikes["lif"].any()
    np.testing.assert_allclose(r.outputs["output"], outs["output"], rtol=1e-5, atol=1e-6)
    np.save(tmp_path / "x.npy", x[:1])
    assert main([str(path), "--target", "nir", "-o", str(tmp_path / "o"), "--timesteps",
                 str(T)]) == 0, capsys.readouterr().err
    back = nir.read(str(tmp_path / "o" / "model.nir"))       # nir's type check on
    (cli,) = [v for v in back.nodes.values() if isinstance(v, nir.CubaLI)]
    assert np.any(np.asarray(cli.v_leak))
    rb = run_float(load(tmp_path / "o" / "model.nir").graph, x, T)
    np.testing.assert_allclose(rb.outputs["output"], r.outputs["output"], rtol=1e-5, atol=1e-6)
    capsys.readouterr()
    code = main([str(path), "--target", "loihi2-sim", "-o", str(tmp_path / "s"), "--input",
                 str(tmp_path / "x.npy"), "--timesteps", str(T)])
    err = capsys.readouterr().err
    assert code == 0 and "error" not in err, err


# --- spikes flattened for the Output ----------------------------------------------------------

@pytest.mark.parametrize("shared", [False, True], ids=["output-only", "output-and-affine"])
def test_spikes_flattened_for_the_output_are_the_population(shared, tmp_path, capsys):
    """sinabs' DynapCNN-style net ends ``Conv2d -> IAF -> Flatten`` (an all-conv net whose
    last conv leaves ``(10, 1, 1)``; sinabs' ``to_nir`` writes the Flatten as the last node,
    the Output reading it). The Output reads the population's spikes, in its shape (the same
    values in C order, warned). Before: the float target ran, loihi2-sim refused ``f
    (Flatten): allowed only between a LIF/Input and a Linear; output (Output): reads
    ['Flatten'], not a LIF``. ``shared``: the Flatten feeds an Affine -> LIF too (its own
    Output), so it stays for the Affine and the Output reads the population."""
    rng = np.random.default_rng(8)

    def iaf(shape, thr):
        return nir.IF(r=np.ones(shape, np.float32), v_threshold=np.full(shape, thr, np.float32),
                      v_reset=np.zeros(shape, np.float32))
    last = nir.Conv2d(input_shape=np.array([3, 3]), weight=_w(rng, 10, C, 3, 3, scale=0.6),
                      bias=_w(rng, 10, scale=0.1), stride=1, padding=0, dilation=1, groups=1)
    ng = _graph({"input": nir.Input(np.array([2, 6, 6])), "0": _conv(rng, 2, C),
                 "1": iaf((C, 6, 6), 1.0),
                 "2": nir.SumPool2d(np.array([2, 2]), np.array([2, 2]), np.array([0, 0])),
                 "3": last, "4": iaf((10, 1, 1), 0.5),
                 "5": nir.Flatten(input_type={"input": np.array([10, 1, 1])}, start_dim=0,
                                  end_dim=-1),
                 "output": nir.Output(np.array([10]))})
    if shared:
        ng.nodes.update({"6": nir.Affine(_w(rng, 3, 10, scale=1.5), _w(rng, 3, scale=0.1)),
                         "7": nir_lif((3,), 0.3, 5e-4, DT), "out2": nir.Output(np.array([3]))})
        ng.edges += [("5", "6"), ("6", "7"), ("7", "out2")]
    path = tmp_path / "m.nir"
    nir.write(str(path), ng)
    x = np.random.default_rng(9).random((2, 2, 6, 6)).astype(np.float32) * 2
    lm = load(path)
    said = "Output output reads the Flatten 5" if shared else "Flatten 5 of the spikes of 4"
    assert any(said in w for w in lm.source["warnings"]), lm.source["warnings"]
    _exact(path, ng, x)
    _cli_targets(path, x, tmp_path, capsys)
