"""Pass manager: verify after every pass, failure naming, stop_after, dump_ir."""

import json

import numpy as np
import pytest
import snntorch as snn
import torch
from torch import nn

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import from_json
from nircompile.passes import FoldBatchNorm, LowerAdd, LowerConcat, PassError, PassManager


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.c1 = nn.Conv2d(2, 4, 3, padding=1)
        self.l1 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True)
        self.c2 = nn.Conv2d(6, 3, 3, padding=1)
        self.bn = nn.BatchNorm2d(3)
        self.l2 = snn.Leaky(beta=0.8, threshold=0.3, init_hidden=True)

    def forward(self, x):
        return self.l2(self.bn(self.c2(torch.cat([self.l1(self.c1(x)), x], 1))))


@pytest.fixture
def graph():
    torch.manual_seed(0)
    return trace(Net().eval(), (2, 8, 8))


def breaker(graph):
    """A broken pass: leaves a conv whose weight does not fit its input."""
    n = graph.of_type(__import__("nircompile.ir", fromlist=["Conv2d"]).Conv2d)[0]
    graph.node(n).weight = np.zeros((4, 5, 3, 3), np.float32)
    return graph, True


def test_verify_failure_names_pass_and_predecessors(graph):
    pm = PassManager([FoldBatchNorm(), LowerConcat(), breaker])
    with pytest.raises(PassError) as err:
        pm.run(graph)
    e = err.value
    assert e.pass_name == "breaker"
    assert e.before == ["fold-batchnorm", "lower-concat"]
    assert "breaker" in str(e) and "fold-batchnorm, lower-concat" in str(e)


def test_stop_after_and_dump_ir(graph, tmp_path):
    x = np.random.default_rng(0).random((1, 2, 8, 8), dtype=np.float32)
    before = run_float(graph, x, 4).spikes
    pm = PassManager([FoldBatchNorm(), LowerConcat(), LowerAdd()], dump_ir=tmp_path,
                     stop_after="lower-concat", fixed_point=("lower-add",))
    out = pm.run(graph)
    assert pm.passes_run == ["fold-batchnorm", "lower-concat"]
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["00_input.json", "01_fold-batchnorm.json", "02_lower-concat.json"]
    g2 = from_json((tmp_path / "02_lower-concat.json").read_text())
    assert sorted(g2.names()) == sorted(out.names())
    assert json.loads((tmp_path / "00_input.json").read_text())["format"] == "nircompile-ir"
    after = run_float(g2, x, 4).spikes
    for k in before:
        assert (before[k] == after[k]).mean() > 0.999


def test_unknown_stop_after(graph):
    with pytest.raises(UserError, match="not a pass"):
        PassManager([FoldBatchNorm()], stop_after="nope")


def test_fixed_point_repeats_until_unchanged(graph):
    calls = []

    def once_more(g):
        calls.append(1)
        return g, len(calls) < 3

    once_more.name = "once-more"
    pm = PassManager([once_more], fixed_point=("once-more",))
    pm.run(graph)
    assert len(calls) == 3 and pm.records[0].iterations == 3
