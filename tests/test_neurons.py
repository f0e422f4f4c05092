"""Every supported snnTorch neuron: float executor == snnTorch bit for bit."""

import numpy as np
import pytest
from helpers.snn import snntorch_run
from neuron_models import CASES, build

from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace

T = 8


@pytest.mark.parametrize("case", sorted(CASES))
def test_float_executor_equals_snntorch(case):
    model, x = build(case)
    graph = trace(model, tuple(x.shape[1:]))
    ours = run_float(graph, x.numpy(), T, record_mem=graph.lif_names())
    ref_spk, ref_mem = snntorch_run(model, x, T)
    fired = 0
    for name in ref_spk:
        np.testing.assert_array_equal(ours.spikes[name], ref_spk[name], err_msg=name)
        np.testing.assert_array_equal(ours.mems[name], ref_mem[name], err_msg=name)
        fired += int(ref_spk[name].sum())
    assert 0 < fired < sum(v.size for v in ref_spk.values())
