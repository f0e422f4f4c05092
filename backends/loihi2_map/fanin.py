"""Fan-in splitting with graded relay populations.

When a population's smallest tile needs more input axons (or synapse memory) than a core has
(UB4_4's conv on Loihi 1: 992 x 3 x 3 = 8,928 > 4,096), or when splitting lowers the core
count, a synapse group ``g`` (``shift(sum_i w_i s_i, e)`` into population ``P``) is cut along
its input channels into parts ``k = 1..K``. Each part feeds a **relay population** ``R_k``
(same shape as ``P``, one neuron per target neuron) that computes the exact integer partial sum

    ``p_k[t] = sum_{i in part k} w_i s_i[t]``            (no exponent, no decay, no threshold)

and sends it as a graded spike (payload ``p_k``, a signed integer; a zero payload need not be
sent). ``P`` receives the relays through one **relay-sum group** that adds the payloads of its
relays for the same neuron with weight 1 and then applies the original group's exponent:

    ``a_g[t] = shift(sum_k p_k[t], e)``                  (identical to the unsplit group)

so every population's input, hence every spike, is bit-identical to the unsplit network. The
relay adds one step of latency on hardware (a relay's output is delivered one step later,
like any synapse group): in the pipelined schedule the relay-sum group has the original
group's delay and the path is one step longer, which delay balancing treats like one more
layer; in the aligned schedule (snnTorch timing) relays are evaluated within the step.

Graph form (:func:`split_graph`): the synapse node ``s`` becomes a :class:`RelaySum` node of the
same name (``weight_exp = e``, ``delay = s.delay``) reading :class:`GradedRelay` nodes
``s#relay{k}``, each fed by a copy ``s#part{k}`` of ``s`` whose ``weight_mant`` is zero outside
part ``k``'s input channels and whose ``weight_exp`` is 0. ``graph.meta["relays"]`` records the
channel ranges. The tests run such a graph with ``tests/helpers/relays.py`` (the integer
update of :mod:`nircompile.intsem`) and compare it bit for bit with the unsplit network.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import ClassVar

import networkx as nx
import numpy as np

from nircompile.geometry import Axis
from nircompile.ir import Conv2d, ConvTranspose2d, Graph, Linear, Node

from .network import TiledGroup, TilingView, TiledPopulation


# ---------------------------------------------------------------------------- IR nodes
@dataclass(eq=False)
class GradedRelay(Node):
    """Relay population: ``y[t]`` = the exact integer output of its one input synapse group
    (``weight_exp`` 0), sent as a graded spike. No state, no threshold."""


@dataclass(eq=False)
class RelaySum(Node):
    """Relay-sum synapse group: ``shift(sum_k y_k[t], weight_exp)`` over its relay inputs."""

    arity: ClassVar[int | None] = None
    is_synapse: ClassVar[bool] = True
    weight_exp: int = 0
    delay: int = 0


# --------------------------------------------------------------- network-level split
def part_ranges(n: int, k: int) -> list[tuple[int, int]]:
    step = -(-n // k)
    return [(a, min(n, a + step)) for a in range(0, n, step)]


def split_population(net: TilingView, name: str, chunk: int, relay_all: bool = False) -> list[str]:
    """Split every group of ``name`` into input-channel parts of at most ``chunk`` channels
    (per conv group), inserting relay populations before ``name`` (in place); with
    ``relay_all`` smaller dense groups also go through one relay (fewer target input axons).
    Returns the relay names."""
    pop = net.pops[name]
    new_groups, relays = [], []
    for g in pop.groups:
        if (g.c_in <= chunk and not relay_all) or g.kind == "relay_sum":
            new_groups.append(g)
            continue
        G = g.conv_groups
        if G != 1:  # keep whole conv groups together; split only dense groups here
            new_groups.append(g)
            continue
        for k, (a, b) in enumerate(part_ranges(g.c_in, -(-g.c_in // chunk))):
            rname = f"{g.name}#relay{k}"
            part = copy.copy(g)
            part.name = f"{g.name}#part{k}"
            part.src_c0, part.src_c1 = g.src_c0 + a, g.src_c0 + b
            part.node_c0 = g.node_c0 + a
            part.delay = 0
            relays.append(TiledPopulation(rname, pop.shape, "relay", [part], pop.block,
                                     relay_of=name))
            C = pop.shape[0]
            new_groups.append(TiledGroup(
                name=f"{g.name}#sum{k}", kind="relay_sum", src=rname, src_c0=0, src_c1=C,
                c_out=C, conv_groups=C, ay=Axis(pop.shape[1], pop.shape[1]),
                ax=Axis(pop.shape[2], pop.shape[2]), delay=g.delay, graded=True,
                node=g.node, exact_from=None))
    pop.groups = new_groups
    items = list(net.pops.items())
    i = [n for n, _ in items].index(name)
    net.pops = dict(items[:i] + [(r.name, r) for r in relays] + items[i:])
    return [r.name for r in relays]


def relay_plan(net: TilingView) -> dict[str, list[tuple[int, int]]]:
    """Synapse node -> input-channel ranges of its parts (for :func:`split_graph`)."""
    plan: dict[str, list] = {}
    for p in net.pops.values():
        if p.role == "relay":
            (g,) = p.groups
            if g.node:
                plan.setdefault(g.node, []).append((g.node_c0, g.node_c0 + g.c_in))
    return {k: sorted(v) for k, v in plan.items()}


# ------------------------------------------------------------------ graph-level split
def _part_node(node, a: int, b: int):
    part = copy.deepcopy(node)
    wm = np.array(node.weight_mant, copy=True)
    mask = np.zeros(wm.shape[0] if isinstance(node, ConvTranspose2d) else wm.shape[1], bool)
    mask[a:b] = True
    if isinstance(node, ConvTranspose2d):
        wm[~mask] = 0
    elif isinstance(node, (Conv2d, Linear)):
        wm[:, ~mask] = 0
    else:
        raise TypeError(f"cannot split a {node.op} group")
    part.weight_mant = wm.astype(np.asarray(node.weight_mant).dtype)
    part.weight_exp = 0
    part.delay = 0
    if getattr(part, "weight", None) is not None and isinstance(node, ConvTranspose2d):
        part.weight = np.where(mask[:, None, None, None], node.weight, 0).astype(np.float32)
    elif getattr(part, "weight", None) is not None:
        part.weight = np.where(mask[None, :, None, None] if node.weight.ndim == 4
                               else mask[None, :], node.weight, 0).astype(np.float32)
    return part


def split_graph(graph: Graph, plan: dict[str, list[tuple[int, int]]]) -> Graph:
    """The lowered graph with each planned synapse node split into graded relays (module
    doc). The original populations keep their names."""
    g = graph.copy()
    meta = g.meta.setdefault("relays", {})
    for syn, ranges in plan.items():
        node = g.node(syn)
        (src,) = g.inputs(syn)
        (target,) = g.consumers(syn)
        relays = []
        for k, (a, b) in enumerate(ranges):
            pname, rname = f"{syn}#part{k}", f"{syn}#relay{k}"
            g.add(pname, _part_node(node, a, b), [src])
            g.add(rname, GradedRelay(), [pname])
            relays.append(rname)
        tmp = g.unique_name(f"{syn}#sum")
        g.add(tmp, RelaySum(weight_exp=int(node.weight_exp), delay=int(node.delay or 0)),
              relays)
        g.replace_input(target, syn, tmp)
        g.remove(syn)
        # keep the original name for the relay-sum group
        g.g = _rename(g.g, tmp, syn)
        meta[syn] = {"parts": [list(r) for r in ranges], "relays": relays}
    return g


def _rename(G, old, new):
    H = nx.relabel_nodes(G, {old: new}, copy=True)
    for n in H.nodes:
        H.nodes[n]["inputs"] = [new if i == old else i for i in H.nodes[n]["inputs"]]
    return H
