"""Concat lowering, Add lowering, bias absorption: identical spikes before and after."""

import numpy as np
import pytest
import snntorch as snn
import torch
from torch import nn

from nircompile.errors import UserError
from nircompile.examples.bev_detector.model import SpikingBEVDetector
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import LIF, Add, Concat, GroupNorm, Input, Output, SYNAPSE_TYPES, Flatten
from nircompile.passes import AbsorbBias, LowerAdd, LowerConcat, check_lowered
from nircompile.passes.fold import fold_groupnorms


def _same(a, b, min_agree=1.0):
    for k in a:
        agree = (a[k] == b[k]).mean()
        assert agree >= min_agree, (k, agree)


def _frozen_detector():
    """Small detector with GN folded by fixed statistics (so lowering can run)."""
    torch.manual_seed(0)
    m = SpikingBEVDetector(width=0.25, input_size=32)
    g = trace(m, (11, 32, 32))
    stats = {}
    for n in g.of_type(GroupNorm):
        G = g.node(n).num_groups
        stats[n] = {"mean": np.zeros((1, 1, G)), "var": np.full((1, 1, G), 0.25)}
    g = fold_groupnorms(g, stats, "pooled")
    for n in g.lif_names():
        g.node(n).threshold = np.asarray(0.5, np.float32)
    return g


def test_concat_lowering_detector_identical_spikes():
    g = _frozen_detector()
    x = np.random.default_rng(0).random((1, 11, 32, 32), dtype=np.float32)
    before = run_float(g, x, 4).spikes
    assert sum(v.sum() for v in before.values()) > 0
    g2, changed = LowerConcat()(g.copy())
    assert changed and not g2.of_type(Concat) and not g2.verify()
    # cat(up, cat(c2, pool)) -> three groups into one population, named D[source]
    assert g2.inputs("ub4_4.conv.lif") == ["ub4_4.conv.conv[ub4_4.up.lif]",
                                           "ub4_4.conv.conv[db4.c2.lif]",
                                           "ub4_4.conv.conv[db3.pool.lif]"]
    after = run_float(g2, x, 4).spikes
    _same(before, after, 0.9999)  # summation order differs: float rounding only
    g3, _ = AbsorbBias()(g2)
    assert check_lowered(g3) == []
    for n, node in g3.items():
        assert isinstance(node, (Input, Output, LIF, Flatten) + SYNAPSE_TYPES)
        if node.is_synapse:
            assert getattr(node, "bias", None) is None and len(g3.inputs(n)) == 1
    assert g3.node("db1.c1.lif").bias.shape == (8, 1, 1)
    _same(before, run_float(g3, x, 4).spikes, 0.9999)


class AddNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(2, 4, 3, padding=1)
        self.c2 = nn.Conv2d(2, 4, 3, padding=1)
        self.l1 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True)
        self.l2 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True)
        self.c3 = nn.Conv2d(4, 4, 3, padding=1)          # conv(l1 + l2): spike add
        self.l3 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True)
        self.c4 = nn.Conv2d(4, 4, 1)
        self.c5 = nn.Conv2d(4, 4, 1)
        self.l4 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True)  # c4(l3) + c5(l2)
        self.fc = nn.Linear(4 * 6 * 6, 5)
        self.l5 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True)

    def forward(self, x):
        a, b = self.l1(self.c1(x)), self.l2(self.c2(x))
        c = self.l3(self.c3(a + b))
        d = self.l4(self.c4(c) + self.c5(b))
        return d, self.l5(self.fc(torch.flatten(d, 1)))


def test_add_lowering_identical_spikes():
    torch.manual_seed(0)
    g = trace(AddNet().eval(), (2, 6, 6))
    x = np.random.default_rng(0).random((2, 2, 6, 6), dtype=np.float32)
    before = run_float(g, x, 5).spikes
    g2, changed = LowerAdd()(g.copy())
    assert changed and not g2.of_type(Add) and not g2.verify()
    assert g2.inputs("l3") == ["c3[l1]", "c3[l2]"]
    assert g2.inputs("l4") == ["c4", "c5"]
    g3, _ = AbsorbBias()(g2)
    assert check_lowered(g3) == []
    assert g3.node("l5").bias.shape == (5,)
    after = run_float(g3, x, 5).spikes
    _same(before, after, 0.999)
    assert sum(v.sum() for v in before.values()) > 0


def test_a_neuron_reading_a_concatenation_reads_its_parts_in_their_channel_ranges():
    """``lif2(cat(lif(c(x)), x))``: refused before ('reads the concatenation'); a
    concatenation read by a population is the sum of its parts, each a synapse group into
    its own channel range (here spikes through identity groups), the same float run."""
    class CatIntoLif(nn.Module):
        def __init__(self):
            super().__init__()
            self.c = nn.Conv2d(2, 2, 1)
            self.l = snn.Leaky(beta=0.5, threshold=0.3, init_hidden=True)
            self.l2 = snn.Leaky(beta=0.5, threshold=0.3, init_hidden=True)

        def forward(self, x):
            return self.l2(torch.cat([self.l(self.c(x)), x], 1))

    torch.manual_seed(0)
    g = trace(CatIntoLif().eval(), (2, 4, 4))
    x = np.random.default_rng(0).random((2, 2, 4, 4), dtype=np.float32)
    before = run_float(g, x, 5).spikes
    g2, _ = LowerConcat()(g.copy())
    g2, _ = LowerAdd()(g2)
    assert not g2.of_type(Concat) and not g2.of_type(Add) and len(g2.inputs("l2")) == 2
    _same(before, run_float(g2, x, 5).spikes)
    assert before["l2"].any()


def test_concat_into_unsupported_consumer_is_a_user_error():
    class Bad(nn.Module):
        def __init__(self):
            super().__init__()
            self.c = nn.Conv2d(2, 2, 1)
            self.l = snn.Leaky(beta=0.5, init_hidden=True)

        def forward(self, x):
            return self.l(torch.nn.functional.max_pool2d(torch.cat([self.c(x), x], 1), 2))

    g = trace(Bad().eval(), (2, 4, 4))
    with pytest.raises(UserError) as e:
        LowerConcat()(g)
    assert "\n" not in str(e.value)


def test_fold_pool_into_linear_is_exact():
    import torch
    import zoo

    from nircompile.executor import run_float
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.passes.lower import CheckLowered, FoldPoolIntoLinear
    from nircompile.passes.pipelines import compile_graph
    torch.manual_seed(0)
    g = trace(zoo.ConvLinear().eval(), (2, 8, 8))
    x = np.random.default_rng(0).random((2, 2, 8, 8), dtype=np.float32) * 2
    before = run_float(g, x, 5, record_mem=["lif2"])
    res = compile_graph(g, calib=None, x_default=x, timesteps=5, quantize=False)
    after = run_float(res.folded_graph, x, 5, record_mem=["lif2"])
    assert "fold-pool-into-linear" in res.passes_run
    assert not any(res.folded_graph.node(n).op == "AvgPool2d" for n in res.folded_graph.names())
    CheckLowered()(res.folded_graph)
    np.testing.assert_allclose(after.mems["lif2"], before.mems["lif2"], atol=1e-5)
    for n in before.spikes:
        np.testing.assert_array_equal(after.spikes[n], before.spikes[n])
    assert FoldPoolIntoLinear()(res.folded_graph)[1] is False  # fixed point
