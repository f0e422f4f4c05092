"""The zoo's NIR column on the models whose export needs membrane outputs, non-square
kernels or nearest upsampling: the BatchNorm-folded float graph written to a file and read
back gives the same spikes and, bit for bit, the same outputs (membranes included)."""

import numpy as np
import pytest

import nir
from public_zoo import CASES
from public_zoo.runner import _nir, build
from nircompile.backends.nir_export import nir_float_graph, write_nir
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load
from nircompile.frontends.snntorch_fx import trace

NIR_FORMS = {   # case -> the graph metadata its file needs (None: standard NIR, type-checked)
    "snntorch-tutorial5-loop": "nircompile.membrane_outputs",
    "snntorch-quickstart-spk-mem": "nircompile.membrane_outputs",
    "snntorch-sae-encoder": "nircompile.membrane_outputs",
    "snn-delays-mlp-bn1d-readout": None,          # LI readout
    "s2net-conv1d-bn1d-loop": None,               # Conv1d: square kernels
    "ems-yolo-upsample-concat-neck": "nircompile.strided_transpose",
}


@pytest.mark.parametrize("name", sorted(NIR_FORMS))
def test_zoo_case_round_trips_through_a_nir_file(tmp_path, name):
    case = next(c for c in CASES if c.name == name)
    model, x = build(case)
    graph = trace(model, case.input_shape)
    ok, text = _nir(graph, x, case.timesteps)
    assert ok, text
    g = nir_float_graph(graph)
    path = tmp_path / "m.nir"
    ng = write_nir(g, path, case.timesteps)
    key = NIR_FORMS[name]
    if key is None:
        nir.read(path)     # nir's type check on
        assert not any(k in ng.metadata for k in (
            "nircompile.membrane_outputs", "nircompile.strided_transpose",
            "nircompile.untyped_kernels"))
    else:
        assert ng.metadata.get(key)
        assert "nircompile metadata" in text
    back = load(path).graph
    a, b = run_float(g, x, case.timesteps), run_float(back, x, case.timesteps)
    assert set(a.outputs) == set(b.outputs)
    for o in a.outputs:
        assert np.array_equal(a.outputs[o], b.outputs[o]), o
    for n in a.spikes:
        assert n in b.spikes and np.array_equal(a.spikes[n], b.spikes[n]), n
