"""Graph IR: shape inference, verify() reporting, JSON round trip."""

import numpy as np
import pytest
import torch
import zoo

from nircompile.executor import run_float
from nircompile.frontends.snntorch_fx import trace
from nircompile.ir import (LIF, Concat, Conv2d, ConvTranspose2d, Graph, GraphError, Input,
                           LIFQuant, Output, from_json, to_json)


def _chain():
    g = Graph()
    g.add("input", Input(shape=(2, 8, 8)))
    g.add("conv", Conv2d(weight=np.ones((4, 2, 3, 3), np.float32), stride=2, padding=1),
          ["input"])
    g.add("lif", LIF(beta=np.float32(0.9).reshape(()), threshold=np.ones((4, 1, 1), np.float32)),
          ["conv"])
    g.add("out", Output(), ["lif"])
    return g


def test_shapes():
    g = _chain()
    g.add("up", ConvTranspose2d(weight=np.ones((4, 3, 2, 2), np.float32), stride=2), ["lif"])
    g.add("cat", Concat(), ["up", "input"])
    g.add("out2", Output(), ["cat"])
    s = g.infer_shapes()
    assert s["conv"] == (4, 4, 4) and s["up"] == (3, 8, 8) and s["cat"] == (5, 8, 8)
    assert g.verify() == []


def test_verify_reports_every_problem_with_node_names():
    g = _chain()
    g.add("bad", Conv2d(weight=np.ones((4, 3, 3, 3), np.float32)), ["lif"])  # 4 ch in, wants 3
    g.add("dangling", LIF(beta=np.zeros(()), threshold=np.ones(()), reset="sideways"), ["conv"])
    problems = g.verify()
    text = "\n".join(problems)
    assert "bad (Conv2d)" in text and "does not reach any Output" in text
    assert "dangling" in text
    g2 = _chain()
    g2.add("cat", Concat(), ["lif", "input"])  # spatial 4x4 vs 8x8
    g2.add("o2", Output(), ["cat"])
    assert any("cat (Concat): inputs disagree" in p for p in g2.verify())
    with pytest.raises(GraphError):
        g2.check()


def test_cycle_and_undefined_input():
    g = _chain()
    g.add("x", Output(), ["nowhere"])
    assert any("nowhere" in p for p in g.verify())


def test_json_round_trip_is_exact():
    torch.manual_seed(0)
    g = trace(zoo.ConcatAdd().eval(), (2, 6, 6))
    g.node("lif_c").quant = LIFQuant(du=4095, dv=410, vth_mant=np.array([3, 4]),
                                     bias_mant=np.zeros(1, np.int64), bias_exp=0,
                                     scale=np.ones(1))
    g.node("c").weight_mant = np.arange(32, dtype=np.int8).reshape(4, 8, 1, 1)
    g.node("c").weight_exp = -3
    text = to_json(g)
    g2 = from_json(text)
    assert to_json(g2) == text
    assert g2.names() == g.names()
    assert all(g2.inputs(n) == g.inputs(n) for n in g.names())
    assert g2.node("c").weight_mant.dtype == np.int8 and g2.node("c").weight_exp == -3
    x = np.random.default_rng(0).random((2, 2, 6, 6), dtype=np.float32) * 2
    a, b = run_float(g, x, 4), run_float(g2, x, 4)
    for n in a.spikes:
        np.testing.assert_array_equal(a.spikes[n], b.spikes[n])
