"""Cross-target agreement, third zoo: the lowering forms of the session's tests
``test_known_gaps12`` (a Linear of the last axis of a multi-axis sample; CubaLI / LI
readouts with ``v_leak != 0``; NIR ``tau = inf`` neurons), ``test_probe_models12`` (a neuron
on flattened currents; first states sized ``torch.zeros(x.size(0), n)``; ``RLeaky
(all_to_all=False)`` on the input; Lapicque) and ``test_nir_exporters8`` (a neuron's edge to
itself; sinabs' Conv1d with tuple parameters), each on every target: loihi2-sim follows the
folded float graph, onnxruntime == loihi2-sim bit for bit, the NIR file read back runs as the
float target bit for bit, the loihi2 mapping accounts for every neuron, and the written Lava
program (lava-nc 0.10) == loihi2-sim pipelined, or refuses in one line naming the form.
(The float target == the source framework: checked by the tests that introduced the forms,
and again here for the snnTorch models.)
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
import test_known_gaps12 as kg
import test_nir_exporters8 as ne
import test_probe_models12 as pm
from helpers.snn import assert_sim_follows, loop_traced, same_as_snntorch
from test_lava_target import lava_python, lava_vs_sim  # noqa: F401  (fixture)
from test_target_agreement import (assert_mapping_accounts, assert_nir_round_trip,
                                   assert_onnx_is_sim)

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load, nir_to_graph
from nircompile.passes.pipelines import compile_graph

T = 4


def _sinabs_conv1d():
    """The NIR graph of ``test_nir_exporters8.test_sinabs_conv1d_with_tuple_parameters...``
    (one-element tuple parameters, batch axes), read through ``nir.write``."""
    import nir
    rng = np.random.default_rng(12)
    c1 = nir.Conv1d(input_shape=32, weight=ne._w(rng, 6, 3, 3, scale=0.8), stride=(2,),
                    padding=(1,), dilation=(1,), groups=1, bias=ne._w(rng, 6, scale=0.1))

    def iaf(shape):
        return nir.IF(r=np.ones(shape, np.float32), v_threshold=np.ones(shape, np.float32),
                      v_reset=np.zeros(shape, np.float32))
    return ne._chain({"input": nir.Input(np.array([1, 3, 32])), "c": c1, "n": iaf((1, 6, 16)),
                      "f": nir.Flatten(input_type={"input": np.array([0, 0, 0])}, start_dim=1,
                                       end_dim=-1),
                      "fc": nir.Affine(ne._w(rng, 4, 96, scale=0.5), np.zeros(4, np.float32)),
                      "n2": iaf((1, 4)), "output": nir.Output(np.array([1, 4]))}), \
        ne._frames(rng, 3, 32)


def _nir_file(ng, x, tmp_path):
    import nir
    nir.write(str(tmp_path / "src.nir"), ng)
    return x, load(tmp_path / "src.nir").graph


def _case(name, tmp_path):
    """``(x, traced graph)`` of one form's representative."""
    torch.manual_seed(0)
    if name.startswith("rows-"):
        form = name[5:]
        return same_as_snntorch(kg.RowsLinear(form).eval(), kg.ROWS_SHAPES[form], T)[1:]
    if name.startswith("v_leak-"):
        ng = kg._cubali_net([0.2, -0.1, 0.0, 0.5], name.endswith("CubaLI"))
        return _nir_file(ng, np.random.default_rng(7).random((2, 6)).astype(np.float32),
                         tmp_path)
    if name.startswith("tau-inf-"):
        kind = name[8:]
        ng = kg._lava_net((0.25, 0) if kind == "CubaLIF" else (0.25, 0.5),
                          (0, 0) if kind == "CubaLIF" else None, kind)
        return _nir_file(ng, (np.random.default_rng(12).random((2, 6)) * 1.5).astype(
            np.float32), tmp_path)
    if name == "flat-currents":
        return same_as_snntorch(pm.FlatCurrents(), (2, 8, 8), T)[1:]
    if name == "sized-first-state":
        return loop_traced(pm.SizedFirstState("size", False), (10,), pm.T, "loop", 5.0)
    if name == "rleaky-on-input":
        return loop_traced(pm.RLeakyOnInput(True), (6,), pm.T)
    if name == "lapicque":
        return loop_traced(pm.LapicqueRC(), (10,), pm.T, "loop", 50.0)
    if name.startswith("self-loop-"):
        ng, x = ne._self_loop(name[10:])
        return _nir_file(ng, x, tmp_path)
    assert name == "sinabs-conv1d"
    return _nir_file(*_sinabs_conv1d(), tmp_path)


CASES = ["rows-flatten", "rows-conv", "rows-readout", "v_leak-CubaLI", "v_leak-LI",
         "tau-inf-LIF", "tau-inf-LI", "tau-inf-CubaLIF", "flat-currents", "sized-first-state",
         "rleaky-on-input", "lapicque", "self-loop-flat", "self-loop-conv-cubalif",
         "self-loop-nested", "sinabs-conv1d"]


@pytest.mark.parametrize("name", CASES)
def test_the_new_forms_agree_on_every_target(name, lava_python, tmp_path):
    """Before (the readouts with ``v_leak``, Lapicque): the NIR file read back differed from
    the float target in the last float32 bit of the membranes (8 of 32, 10 of 32 and 20 of
    24 values): the export folded a synapse's output factor (the importer's input gain
    ``r dt / tau``, Lapicque's ``R``, ``1 / C``, ``dt``) into its weights, and ``(W c) x``
    rounds otherwise than ``c (W x)``. Now a factor that is not a power of two stays a
    ``nir.Scale`` (``compose_linear._rounding_factors``): read back, the float target bit for
    bit. Lava refuses the CubaLI's start current in one line naming it."""
    x, g = _case(name, tmp_path)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.9)
    assert_onnx_is_sim(comp.graph, x)
    assert_nir_round_trip(g, x, tmp_path)
    assert_mapping_accounts(comp.graph)
    if name == "v_leak-CubaLI":
        from nircompile.backends.lava.codegen import refuse_start_states
        from nircompile.backends.loihi2_sim import build_network
        with pytest.raises(UserError) as e:
            refuse_start_states(build_network(comp.graph), "lava")
        assert "\n" not in str(e.value) and "CubaLI" in str(e.value)
        return
    lava_vs_sim(lava_python, copy.deepcopy(comp.graph), x, tmp_path, T)


def test_a_power_of_two_factor_still_folds_and_others_stay_a_scale():
    """The rule's sides: ``syn -> Scale(0.5)`` folds into the weights (exact), ``syn ->
    Scale(5.1) -> Scale(2)`` stays one ``Scale(10.2)`` (the power of two merged), and the
    file's graph computes the float graph's values bit for bit."""
    from nircompile.ir import Graph, Input, Linear, Output, Scale
    from nircompile.passes.compose_linear import exact_linear_forms
    rng = np.random.default_rng(3)
    g = Graph()
    g.add("input", Input(shape=(6,)), [])
    g.add("a", Linear(weight=rng.standard_normal((4, 6)).astype(np.float32)), ["input"])
    g.add("s1", Scale(value=np.array([0.5], np.float32)), ["a"])
    g.add("b", Linear(weight=rng.standard_normal((3, 4)).astype(np.float32)), ["s1"])
    g.add("s2", Scale(value=np.array([5.1], np.float32)), ["b"])
    g.add("s3", Scale(value=np.array([2.0], np.float32)), ["s2"])
    g.add("output", Output(), ["s3"])
    e = exact_linear_forms(g.copy())
    assert [n for n in e.topo_order() if isinstance(e.node(n), Scale)] == ["s2"]
    assert e.node("s2").value.tolist() == [np.float32(5.1) * np.float32(2.0)]
    x = rng.standard_normal((2, 6)).astype(np.float32)
    (a,), (b,) = (run_float(h, x, 1).outputs.values() for h in (g, e))
    np.testing.assert_array_equal(b, a)


def test_a_neuron_on_flattened_currents_whose_spikes_are_returned_deploys(lava_python,
                                                                          tmp_path):
    """The neighbour the ``neuron-before-flatten`` rule had left (its spikes also returned,
    flat; refused in one line naming the fix): an Output reader now returns the population's
    spikes flat (``Output.shape``, ``tests/test_known_gaps14.py``), so it deploys: the float
    target is snnTorch bit for bit, loihi2-sim follows the folded float graph, onnx ==
    loihi2-sim, the NIR file reads back as the float target, the mapping accounts for every
    neuron and Lava == loihi2-sim pipelined."""
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(pm.FlatCurrents(returned=True), (2, 8, 8), T)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.9)
    assert_onnx_is_sim(comp.graph, x)
    assert_nir_round_trip(g, x, tmp_path)
    assert_mapping_accounts(comp.graph)
    lava_vs_sim(lava_python, copy.deepcopy(comp.graph), x, tmp_path, T)
