"""nircompile.geometry: the index rule against brute force, counts against real torch
convolutions of all-ones tensors, and one MAC/connection count shared by the static report,
the calibration budget, the simulator's accounting and the mapper."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from helpers.synth import random_graph
from nircompile import geometry as geo
from nircompile.backends.loihi2_map import mapper, network as mnet
from nircompile.backends.loihi2_map.cost import Tiling
from nircompile.lowered import build_network
from nircompile.ir import Conv2d, ConvTranspose2d
from nircompile.passes.calibrate import synapse_macs_per_step
from nircompile.reports.static import static_report

AXES = st.tuples(st.integers(1, 9), st.integers(1, 4), st.integers(1, 3), st.integers(0, 3),
                 st.integers(1, 2))


@given(AXES, st.booleans())
def test_tap_matrix_is_the_index_rule(params, transposed):
    n, k, s, p, d = params
    if transposed:
        n_in, n_out = n, max(1, (n - 1) * s - 2 * p + d * (k - 1) + 1)
    else:
        n_in, n_out = n, max(1, (n + 2 * p - d * (k - 1) - 1) // s + 1)
    ax = geo.Axis(n_in, n_out, k, s, p, d, transposed)
    T = np.zeros((n_out, n_in), int)
    for o in range(n_out):
        for i in range(n_in):
            for m in range(k):
                hit = (i == s * o + d * m - p) if not transposed else (o == s * i + d * m - p)
                T[o, i] += hit
    assert np.array_equal(geo.tap_matrix(ax), T)
    assert np.array_equal(geo.axis_fanout(ax), T.sum(0))
    assert geo.axis_taps(ax) == T.sum()
    for b in (1, 2, 3):
        assert np.array_equal(geo.block_taps(ax, b),
                              [T[o:o + b].sum() for o in range(0, n_out, b)])


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 3), st.integers(1, 3), st.sampled_from([1, 2]), st.integers(3, 9),
       st.integers(1, 3), st.integers(1, 2), st.integers(0, 2), st.integers(1, 2),
       st.booleans())
def test_connections_and_fan_in_equal_a_real_convolution_of_ones(cg, og, groups, n, k, s, p,
                                                                 d, transposed):
    """conv(ones input, ones weight) counts, per output, the synapses that exist; their sum
    is the connections, their maximum the fan-in (transposed: dilation 1, away from the
    borders, which a large enough input always has)."""
    ci, co = cg * groups, og * groups
    if transposed:
        d = 1
        w = torch.ones(ci, og, k, k, dtype=torch.float64)
        y = F.conv_transpose2d(torch.ones(1, ci, n, n, dtype=torch.float64), w, stride=s,
                               padding=min(p, k - 1), groups=groups)
        node = ConvTranspose2d(weight=w.numpy().astype(np.float32), stride=s,
                               padding=min(p, k - 1), groups=groups)
    else:
        w = torch.ones(co, cg, k, k, dtype=torch.float64)
        if n + 2 * p < d * (k - 1) + 1:
            return
        y = F.conv2d(torch.ones(1, ci, n, n, dtype=torch.float64), w, stride=s, padding=p,
                     dilation=d, groups=groups)
        node = Conv2d(weight=w.numpy().astype(np.float32), stride=s, padding=p, dilation=d,
                      groups=groups)
    if y.numel() == 0:
        return
    macs, conns = geo.layer_counts(node, (ci, n, n), tuple(y.shape[1:]))
    assert conns == int(y.sum())
    assert macs == ci // groups * k * k * co * y.shape[2] * y.shape[3]
    big = 4 * k * s + 1
    yb = (F.conv_transpose2d(torch.ones(1, ci, big, big, dtype=torch.float64), w, stride=s,
                             padding=min(p, k - 1), groups=groups) if transposed else
          F.conv2d(torch.ones(1, ci, big, big, dtype=torch.float64), w, stride=s, padding=p,
                   dilation=d, groups=groups))
    assert geo.fan_in(node) == int(yb.max())


def test_one_connection_count_for_report_calibration_simulator_and_mapper():
    """Every synapse group of a random lowered graph: the simulator's accounting (via
    layer_counts), the mapper's group geometry and its per-tile counts agree; the static
    report and the calibration budget sum the same numbers."""
    g = random_graph(3)
    sim = build_network(g)
    mp = mnet.from_lowered(sim)
    groups = {gr.name: gr for p in mp.mapped() for gr in p.groups}
    total = 0
    for name, sg in sim.groups.items():
        _, conns = geo.layer_counts(sg.node, sg.in_shape, sg.out_shape)
        mg = groups[name]
        assert geo.connections(mg.c_out, mg.cin_per_group, mg.ay, mg.ax) == conns, name
        pop = mp.pops[sg.target]
        for tile in ((1, 1, 1), (3, 2, 5), pop.shape):
            t = Tiling(pop, *[min(a, b) for a, b in zip(tile, pop.shape)])
            assert int(mapper._connections(t, mg).sum()) == conns, (name, tile)
        total += conns
    assert synapse_macs_per_step(g) == total
    rep = static_report(g)
    rows = {r["name"]: r["connections"] for r in rep["layers"]}
    for name, c in rows.items():
        sg = sim.groups[name]
        assert c == geo.layer_counts(sg.node, sg.in_shape, sg.out_shape)[1]


def test_one_definition_of_the_counts():
    """grep: the MAC and connection count, fan-in and the index rule live in geometry.py."""
    import re
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    pats = [r"^\s*def (layer_counts|tap_matrix|fan_in|group_fan_in|axis_fanout_conv)\(",
            r"^\s*def synapse_macs_per_step\(", r"^class Axis\b"]
    found = {}
    for d in ("nircompile", "backends", "frontends"):
        for f in (root / d).rglob("*.py"):
            for pat in pats:
                for m in re.finditer(pat, f.read_text(), re.M):
                    found.setdefault(m.group(0).strip(), []).append(
                        str(f.relative_to(root)))
    for what, files in found.items():
        assert len(files) == 1, (what, files)
        assert files in (["nircompile/geometry.py"], ["nircompile/passes/calibrate.py"])
