"""Static per-layer statistics: MACs in the paper's convention, true connections, neurons,
parameters; summed per block (the detector's Stem, DB1..DB4, UB4_4..UB1_2, heads).

* ``macs_paper`` and ``connections``: :func:`nircompile.geometry.layer_counts` (the paper's
  convention ``C_in/groups * kh * kw * C_out * H_out * W_out``, transposed convolutions at
  their output resolution; and the synapses that exist, borders and stride included).
* ``neurons``: size of the LIF population the layer drives (through normalization nodes);
  a layer whose output is concatenated with others into one population (``torch.cat`` of
  currents, read by a LIF) drives its own part of it: its output's size (the parts of a
  concatenation sum to the population);
  ``params``: the layer's weights and bias plus the parameters of the normalization and LIF
  nodes it drives, so the column sums to the model's parameter count.
"""

from __future__ import annotations

import numpy as np

from nircompile.geometry import layer_counts
from nircompile.ir import (LIF, Add, BatchNorm2d, Concat, Conv2d, ConvTranspose2d, Graph,
                           GroupNorm, Linear)

SYNAPSE_LAYERS = (Conv2d, ConvTranspose2d, Linear)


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


def concat_part(graph: Graph, name: str) -> str | None:
    """The LIF a synapse layer drives a part of through a concatenation (single-consumer
    normalization and Concat nodes on the way, one Concat at least), or None (a sum, Add,
    on the way: its summands share the part, counted as :func:`driven_chain` does)."""
    cur, through = name, False
    while True:
        cons = graph.consumers(cur)
        if len(cons) != 1:
            return None
        cur = cons[0]
        node = graph.node(cur)
        if isinstance(node, LIF):
            return cur if through else None
        if isinstance(node, Concat):
            through = True
        elif not isinstance(node, (BatchNorm2d, GroupNorm)):
            return None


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
        neurons = int(np.prod(shapes[lif])) if lif else 0
        if lif is None and concat_part(graph, name) is not None:
            neurons = int(np.prod(shapes[name]))   # its part of the concatenated population
        layers.append({
            "name": name, "op": node.op, "block": blocks_of.get(name, name.split(".")[0]),
            "in_shape": list(shapes[src]), "out_shape": list(shapes[name]),
            "macs_paper": macs, "connections": conns,
            "neurons": neurons,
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
