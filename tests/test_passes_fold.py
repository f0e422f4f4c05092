"""BatchNorm folding (exact) and GroupNorm folding (calibrated)."""

import numpy as np
import pytest
import snntorch as snn
import torch
from torch import nn

from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import BatchNorm2d, GroupNorm
from nircompile.passes import ESTIMATORS, FoldBatchNorm, FoldGroupNorm, compare_spikes


def spikes_equal_up_to_rounding(g_ref, g_test, x, T, tol=1e-4):
    """Spikes identical except where the reference membrane lies within ``tol`` of the
    threshold (float rounding may flip those) up to the first such step."""
    lifs = g_ref.lif_names()
    a = run_float(g_ref, x, T, record_mem=lifs)
    b = run_float(g_test, x, T)
    for n in lifs:
        thr = np.asarray(g_ref.node(n).threshold)
        near = np.abs(a.mems[n] - thr) < tol
        if near.any():  # flips may cascade after the first borderline step
            t0 = int(np.argmax(near.reshape(T, -1).any(1)))
            assert (a.spikes[n][:t0] == b.spikes[n][:t0]).all(), n
        else:
            assert (a.spikes[n] == b.spikes[n]).all(), n


class BNNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(3, 8, 3, padding=1)
        self.bn1 = nn.BatchNorm2d(8)
        self.l1 = snn.Leaky(beta=0.9, threshold=0.5, init_hidden=True)
        self.c2 = nn.ConvTranspose2d(8, 4, 2, stride=2)
        self.bn2 = nn.BatchNorm2d(4)
        self.l2 = snn.Leaky(beta=0.9, threshold=0.5, init_hidden=True)

    def forward(self, x):
        return self.l2(self.bn2(self.c2(self.l1(self.bn1(self.c1(x))))))


def test_batchnorm_fold_exact():
    torch.manual_seed(1)
    m = BNNet()
    for bn in (m.bn1, m.bn2):
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.2, 0.2)
    g = trace(m.eval(), (3, 8, 8))
    x = np.random.default_rng(0).random((2, 3, 8, 8), dtype=np.float32)
    g2, changed = FoldBatchNorm()(g.copy())
    assert changed and not g2.of_type(BatchNorm2d) and not g2.verify()
    spikes_equal_up_to_rounding(g, g2, x, 6)
    ref = run_float(g, x, 6).spikes
    assert sum(v.sum() for v in ref.values()) > 0  # the test network fires


class GNNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(3, 8, 3, padding=1)
        self.gn1 = nn.GroupNorm(2, 8)
        self.l1 = snn.Leaky(beta=0.9, threshold=1.0, init_hidden=True)
        self.c2 = nn.Conv2d(8, 8, 3, padding=1)
        self.gn2 = nn.GroupNorm(4, 8)
        self.l2 = snn.Leaky(beta=0.9, threshold=1.0, init_hidden=True)

    def forward(self, x):
        return self.l2(self.gn2(self.c2(self.l1(self.gn1(self.c1(x))))))


def test_groupnorm_fold_same_frame_high_agreement():
    torch.manual_seed(0)
    g = trace(GNNet().eval(), (3, 16, 16))
    x = np.random.default_rng(0).random((1, 3, 16, 16), dtype=np.float32)
    p = FoldGroupNorm(x, x, timesteps=6, estimator="auto", candidates=ESTIMATORS)
    g2, changed = p(g.copy())
    assert changed and not g2.of_type(GroupNorm) and not g2.verify()
    rep = p.report
    assert set(rep["estimators"]) == set(ESTIMATORS)
    assert rep["chosen"] in ESTIMATORS and "auto" in rep["reason"]
    best = max(v["summary"]["mean_agreement"] for v in rep["estimators"].values())
    assert rep["estimators"][rep["chosen"]]["summary"]["mean_agreement"] == best
    # execute before/after: the first layer's GN sees the same frame every step -> exact-ish
    c = compare_spikes(run_float(g, x, 6).spikes, run_float(g2, x, 6).spikes)
    assert c["l1"]["agreement"] > 0.97
    assert np.mean([v["agreement"] for v in c.values()]) > 0.9
    assert p.lif_stats and p.heldout_spikes


def test_groupnorm_fixed_estimator_reason():
    torch.manual_seed(0)
    g = trace(GNNet().eval(), (3, 16, 16))
    x = np.random.default_rng(0).random((1, 3, 16, 16), dtype=np.float32)
    p = FoldGroupNorm(x, x, timesteps=3, estimator="pooled")
    p(g.copy())
    assert p.report["chosen"] == "pooled" and "--gn-estimator" in p.report["reason"]


def test_unknown_estimator():
    from nircompile.errors import UserError
    with pytest.raises(UserError, match="gn-estimator"):
        FoldGroupNorm(np.zeros((1, 3, 4, 4)), np.zeros((1, 3, 4, 4)), 2, estimator="median")
