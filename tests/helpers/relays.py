"""Graphs and an integer simulation for the fan-in relay tests (test-only code).

:func:`simulate_relays` runs a lowered graph that may hold the mapper's graded relays
(``GradedRelay``/``RelaySum`` of ``backends/loihi2_map/fanin.py``) in the aligned schedule.
"""

from __future__ import annotations

import numpy as np

from nircompile.backends.loihi2_map.fanin import GradedRelay, RelaySum
from nircompile.lowered import Group as SGroup
from nircompile.backends.loihi2_sim.reference import synapse
from nircompile.intsem import encode_input, lif_step, shift, theta
from nircompile.ir import (LIF, Conv2d, ConvTranspose2d, Flatten, Graph, Input, LIFQuant,
                           Output)


def lif(c, vth):
    q = LIFQuant(du=4095, dv=410, vth_mant=np.full(c, vth, np.int64),
                 bias_mant=np.zeros(c, np.int64), bias_exp=0, scale=np.ones(c))
    return LIF(beta=np.array(0.9, np.float32), threshold=np.array(1.0, np.float32), quant=q)


def conv(rng, co, ci, k, exp, stride=1, pad=None, transposed=False):
    shape = (ci, co, k, k) if transposed else (co, ci, k, k)
    wm = rng.integers(-128, 128, size=shape).astype(np.int8)
    cls = ConvTranspose2d if transposed else Conv2d
    kw = {} if transposed else {"padding": k // 2 if pad is None else pad}
    return cls(weight=wm.astype(np.float32), bias=None, stride=stride, weight_mant=wm,
               weight_exp=exp, **kw)


def lowered_graph(seed=0):
    """Input -> conv -> LIF a; a -> conv -> LIF b; b -> convT -> LIF c;
    LIF d <- two groups (from a: 24 ch 3x3, from c: 20 ch 3x3, negative exponents)."""
    rng = np.random.default_rng(seed)
    g = Graph()
    g.add("in", Input(shape=(3, 8, 8), encoding_bits=8))
    g.add("a.conv", conv(rng, 24, 3, 3, -5), ["in"])
    g.add("a", lif(24, 40), ["a.conv"])
    g.add("b.conv", conv(rng, 20, 24, 3, -3, stride=2), ["a"])
    g.add("b", lif(20, 30), ["b.conv"])
    g.add("c.conv", conv(rng, 20, 20, 2, -2, stride=2, transposed=True), ["b"])
    g.add("c", lif(20, 30), ["c.conv"])
    g.add("d.g0", conv(rng, 16, 24, 3, -3), ["a"])
    g.add("d.g1", conv(rng, 16, 20, 3, -4), ["c"])
    g.add("d", lif(16, 25), ["d.g0", "d.g1"])
    g.add("out", Output(), ["d"])
    g.check()
    return g


def simulate_relays(graph: Graph, x: np.ndarray, timesteps: int) -> dict[str, np.ndarray]:
    """Aligned-schedule integer simulation of a lowered graph that may hold relays.

    The reference simulator's synapse kernels and the neuron update of
    :func:`nircompile.intsem.lif_step`; relays follow ``backends/loihi2_map/fanin.py``.
    Returns LIF name -> uint8 spikes ``[T, B, ...]``.
    """
    shapes = graph.infer_shapes()
    order = graph.topo_order()
    x = np.asarray(x, np.float32)
    inp = graph.input_names()[0]
    if tuple(x.shape) == tuple(shapes[inp]):
        x = x[None]
    q = encode_input(x, graph.node(inp).encoding_bits, scale=graph.node(inp).scale)
    B = q.shape[0]
    sgroups = {}
    for n in order:
        node = graph.node(n)
        if node.is_synapse and not isinstance(node, RelaySum):
            (src,) = graph.inputs(n)
            flat = isinstance(graph.node(src), Flatten)
            real = graph.inputs(src)[0] if flat else src
            sgroups[n] = SGroup(name=n, node=node, src=real, target="", flatten=flat,
                                in_shape=shapes[src], src_shape=shapes[real],
                                out_shape=shapes[n], graded=isinstance(graph.node(real), Input))
    state, hist = {}, {}
    for _ in range(timesteps):
        val: dict[str, np.ndarray] = {inp: q}
        for n in order:
            node = graph.node(n)
            ins = graph.inputs(n)
            if isinstance(node, (Input, Output, Flatten)):
                continue
            if n in sgroups:
                g = sgroups[n]
                val[n] = synapse(g, val[g.src])
                if not isinstance(graph.node(graph.consumers(n)[0]), GradedRelay):
                    val[n] = shift(val[n], int(node.weight_exp))
            elif isinstance(node, GradedRelay):
                val[n] = val[ins[0]]                       # exact partial sum, unshifted
            elif isinstance(node, RelaySum):
                val[n] = shift(sum(val[i] for i in ins), int(node.weight_exp))
            elif isinstance(node, LIF):
                shape = (B,) + tuple(shapes[n])
                bc = (-1,) + (1,) * (len(shape) - 2)
                u, v, s_prev = state.get(n, (np.zeros(shape, np.int64),) * 3)
                qz = node.quant
                a = sum(val[i] for i in ins)
                C = shapes[n][0]
                ch = lambda arr: np.broadcast_to(np.asarray(arr, np.int64).reshape(-1),  # noqa
                                                 (C,)) if np.size(arr) in (1, C) else arr
                st = lif_step(u, v, s_prev, a, du=int(qz.du), dv=int(qz.dv),
                              theta=theta(ch(qz.vth_mant)).reshape(bc),
                              bias=(ch(qz.bias_mant) << int(qz.bias_exp)).reshape(bc),
                              reset=node.reset)
                u, v, s = st.u, st.v, st.s
                state[n] = (u, v, s)
                val[n] = s
                hist.setdefault(n, []).append(s)
    return {n: np.stack(h).astype(np.uint8) for n, h in hist.items()}
