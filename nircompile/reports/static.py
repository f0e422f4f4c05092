"""Static per-layer statistics: MACs in the paper's convention, true connections, neurons,
parameters; summed per block (the detector's Stem, DB1..DB4, UB4_4..UB1_2, heads).

* ``macs_paper`` = ``C_in/groups * kh * kw * C_out * H_out * W_out`` for convolutions *and*
  transposed convolutions (the paper's formula, which counts a transposed conv at its output
  resolution), ``N_in * N_out`` for linear layers.
* ``connections``: synapses that exist, borders and stride included: for a conv, the number
  of (output pixel, kernel tap) pairs whose input pixel lies inside the input, times
  ``C_in/groups * C_out``; for a transposed conv, (input pixel, tap) pairs landing inside
  the output, times ``C_in * C_out/groups``.
* ``neurons``: size of the LIF population the layer drives (through normalization nodes);
  ``params``: the layer's weights and bias plus the parameters of the normalization and LIF
  nodes it drives, so the column sums to the model's parameter count.
"""

from __future__ import annotations

import numpy as np

from nircompile.ir import (LIF, Add, BatchNorm2d, Conv2d, ConvTranspose2d, Graph, GroupNorm,
                           Linear, SumPool2d)

SYNAPSE_LAYERS = (Conv2d, ConvTranspose2d, Linear)


def axis_fanout_conv(n_in: int, n_out: int, k: int, s: int, p: int, d: int) -> np.ndarray:
    """Per input index along one axis of a conv/pool: how many (output, tap) pairs read it."""
    idx = s * np.arange(n_out)[:, None] + d * np.arange(k)[None, :] - p
    idx = idx[(idx >= 0) & (idx < n_in)]
    return np.bincount(idx, minlength=n_in).astype(np.int64)


def axis_fanout_convt(n_in: int, n_out: int, k: int, s: int, p: int, d: int) -> np.ndarray:
    """Per input index along one axis of a transposed conv: taps landing inside the output."""
    idx = s * np.arange(n_in)[:, None] + d * np.arange(k)[None, :] - p
    return ((idx >= 0) & (idx < n_out)).sum(axis=1).astype(np.int64)


def _axis_taps_conv(n_in, n_out, k, s, p, d) -> int:
    return int(axis_fanout_conv(n_in, n_out, k, s, p, d).sum())


def _axis_taps_convt(n_in, n_out, k, s, p, d) -> int:
    return int(axis_fanout_convt(n_in, n_out, k, s, p, d).sum())


def layer_counts(node, in_shape, out_shape) -> tuple[int, int]:
    """``(macs_paper, connections)`` of one synapse node."""
    if isinstance(node, Linear):
        n = int(node.weight.size)
        return n, n
    if isinstance(node, Conv2d):
        co, ci_g, kh, kw = node.weight.shape
        macs = ci_g * kh * kw * co * out_shape[1] * out_shape[2]
        taps = (_axis_taps_conv(in_shape[1], out_shape[1], kh, node.stride[0], node.padding[0],
                                node.dilation[0])
                * _axis_taps_conv(in_shape[2], out_shape[2], kw, node.stride[1],
                                  node.padding[1], node.dilation[1]))
        return int(macs), int(taps * ci_g * co)
    if isinstance(node, ConvTranspose2d):
        ci, co_g, kh, kw = node.weight.shape
        co = co_g * node.groups
        macs = ci * kh * kw * co * out_shape[1] * out_shape[2]
        taps = (_axis_taps_convt(in_shape[1], out_shape[1], kh, node.stride[0], node.padding[0],
                                 node.dilation[0])
                * _axis_taps_convt(in_shape[2], out_shape[2], kw, node.stride[1],
                                   node.padding[1], node.dilation[1]))
        return int(macs), int(taps * (ci // node.groups) * co)
    if isinstance(node, SumPool2d):
        kh, kw = node.kernel_size
        c = in_shape[0]
        macs = kh * kw * c * out_shape[1] * out_shape[2]
        taps = (_axis_taps_conv(in_shape[1], out_shape[1], kh, node.stride[0], node.padding[0], 1)
                * _axis_taps_conv(in_shape[2], out_shape[2], kw, node.stride[1],
                                  node.padding[1], 1))
        return int(macs), int(taps * c)
    raise TypeError(f"not a synapse node: {node.op}")


def _n_params(node) -> int:
    return int(sum(a.size for a in node.arrays().values()
                   if a.dtype.kind == "f"))


def driven_chain(graph: Graph, name: str) -> list[str]:
    """Nodes a synapse layer drives up to and including its LIF, through BN/GN/Add nodes that
    have only this one path (the 'stage' the layer belongs to)."""
    chain, cur = [], name
    while True:
        cons = graph.consumers(cur)
        if len(cons) != 1:
            return chain
        nxt = cons[0]
        node = graph.node(nxt)
        if isinstance(node, (BatchNorm2d, GroupNorm)):
            chain.append(nxt)
            cur = nxt
            continue
        if isinstance(node, LIF):
            chain.append(nxt)
        elif isinstance(node, Add):
            cur = nxt
            continue
        return chain


def static_report(graph: Graph) -> dict:
    """``{"layers": [...], "blocks": {...}, "totals": {...}}`` for ``nircompile inspect``."""
    shapes = graph.infer_shapes()
    blocks_of = graph.meta.get("blocks") or {}
    layers, owned = [], set()
    for name in graph.topo_order():
        node = graph.node(name)
        if not isinstance(node, SYNAPSE_LAYERS):
            continue
        (src,) = graph.inputs(name)
        macs, conns = layer_counts(node, shapes[src], shapes[name])
        chain = [n for n in driven_chain(graph, name) if n not in owned]
        owned.update(chain)
        lif = next((n for n in chain if isinstance(graph.node(n), LIF)), None)
        layers.append({
            "name": name, "op": node.op, "block": blocks_of.get(name, name.split(".")[0]),
            "in_shape": list(shapes[src]), "out_shape": list(shapes[name]),
            "macs_paper": macs, "connections": conns,
            "neurons": int(np.prod(shapes[lif])) if lif else 0,
            "params": _n_params(node) + sum(_n_params(graph.node(n)) for n in chain),
        })
    # parameters of nodes no layer owns (a LIF fed by several layers, a lone GN)
    rest = sum(_n_params(graph.node(n)) for n in graph.names()
               if n not in owned and not isinstance(graph.node(n), SYNAPSE_LAYERS))
    lif_neurons = sum(int(np.prod(shapes[n])) for n in graph.lif_names())
    blocks: dict[str, dict] = {}
    for row in layers:
        b = blocks.setdefault(row["block"], {"macs_paper": 0, "connections": 0, "neurons": 0,
                                             "params": 0, "layers": 0})
        for k in ("macs_paper", "connections", "neurons", "params"):
            b[k] += row[k]
        b["layers"] += 1
    totals = {
        "macs_paper": sum(r["macs_paper"] for r in layers),
        "connections": sum(r["connections"] for r in layers),
        "neurons": lif_neurons,
        "params": sum(r["params"] for r in layers) + rest,
        "lif_layers": len(graph.lif_names()),
        "synapse_layers": len(layers),
    }
    return {"layers": layers, "blocks": blocks, "totals": totals}
