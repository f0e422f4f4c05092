"""The neuron/NIR architectures of the public zoo through every target, and the NIR
paper's SCNN exported by nircompile against the independent simulation of NIR's equations."""

import numpy as np
import pytest
from nir_reference import simulate_nir
from public_zoo import CASES
from public_zoo.runner import TARGETS, build, run_case

from nircompile.backends.nir_export import graph_to_nir
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace

NEURON_CASES = ["snntorch-synaptic-doc", "snntorch-rleaky-doc", "snntorch-rsynaptic-doc",
                "snntorch-conv-rleaky", "nir-paper-braille-rsnn"]


def _case(name):
    return next(c for c in CASES if c.name == name)


@pytest.mark.parametrize("name", NEURON_CASES)
def test_neuron_case_through_every_target(name):
    res = run_case(_case(name), targets=TARGETS)
    for t, (ok, text) in res.items():
        assert ok, (t, text)


def test_nir_paper_scnn_export_matches_nir_equations():
    case = _case("nir-paper-scnn")
    model, x = build(case)
    g = trace(model, case.input_shape)
    ng = graph_to_nir(g, case.timesteps)
    assert {"IF", "SumPool2d", "Conv2d", "Linear"} <= {type(n).__name__ for n in
                                                       ng.nodes.values()}
    ref = simulate_nir(ng, x, case.timesteps)
    ours = run_float(g, x, case.timesteps).spikes
    for n, s in ref.items():
        np.testing.assert_array_equal(ours[n], s, err_msg=n)
    assert all(s.sum() > 0 for s in ref.values())
