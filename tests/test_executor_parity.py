"""The float executor reproduces snnTorch bit for bit (spikes) and to 1e-5 (membranes)."""

import numpy as np
import pytest
import torch
import zoo
from helpers.snn import snntorch_run

from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace


def _check(model, x, T):
    graph = trace(model, tuple(x.shape[1:]))
    ours = run_float(graph, x.numpy(), T, record_mem=graph.lif_names())
    ref_spk, ref_mem = snntorch_run(model, x, T)
    assert set(ref_spk) == set(ours.spikes)
    fired = 0
    for name in ref_spk:
        np.testing.assert_array_equal(ours.spikes[name], ref_spk[name], err_msg=name)
        np.testing.assert_allclose(ours.mems[name], ref_mem[name], atol=1e-5, rtol=0,
                                   err_msg=name)
        fired += int(ref_spk[name].sum())
    assert fired > 0, "test model never fires: the comparison would be vacuous"
    return graph


@pytest.mark.parametrize("reset", ["subtract", "zero"])
def test_conv_linear_both_resets(reset):
    torch.manual_seed(1)
    _check(zoo.ConvLinear(reset).eval(), torch.rand(3, 2, 8, 8) * 2, 6)


def test_per_channel_batchnorm_dilation_groups():
    torch.manual_seed(2)
    m = zoo.PerChannel()
    m.bn.running_mean.uniform_(-0.2, 0.2)
    m.bn.running_var.uniform_(0.5, 2.0)
    m.eval()
    g = _check(m, torch.rand(2, 3, 9, 9) * 2, 6)
    assert g.node("lif").beta.shape == (6, 1, 1)


def test_concat_add_functional_convtranspose_groupnorm():
    torch.manual_seed(3)
    g = _check(zoo.ConcatAdd().eval(), torch.rand(2, 2, 6, 6) * 2, 5)
    ops = {g.node(n).op for n in g.names()}
    assert {"Concat", "Add", "ConvTranspose2d", "GroupNorm"} <= ops


def test_tuple_returning_neurons():
    torch.manual_seed(4)
    _check(zoo.TupleLeaky().eval(), torch.rand(4, 6) * 2, 6)


def test_reduced_seed_detector(small_detector):
    g = _check(small_detector, torch.rand(1, 11, 32, 32), 4)
    assert len(g.lif_names()) == 27
    assert "db1.c1.conv" in g and "db1.c1.lif" in g and "ub4_4.up.conv" in g
