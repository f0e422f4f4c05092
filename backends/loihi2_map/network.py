"""The mapper's view of a network: populations (what occupies neurons) and synapse groups.

Built from either graph form:

* the lowered quantized graph (Input, LIF, synapse nodes, Flatten): each LIF is a population,
  each synapse node feeding it is one group with one source population;
* a traced float graph: each ``synapse -> (BatchNorm/GroupNorm/Add) -> LIF`` stage is a
  population; a synapse reading a ``Concat`` is split into one group per concatenated source
  (exactly what the lowering pass does); a synapse reading another synapse (``pool -> flatten
  -> linear``) is composed into one group whose receptive field covers both.

Every group is described by separable geometry: a channel rule (dense, or ``groups`` G) and one
:class:`Axis` per spatial axis (kernel, stride, padding, dilation, transposed). A ``Linear``
is a convolution whose kernel covers its whole (flattened) source; 1-D populations have shape
``(N, 1, 1)``. Pools are depthwise (G = C). A ``relay_sum`` group is the identity from a relay
population (depthwise 1x1, graded, see :mod:`.fanin`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from nircompile.errors import UserError
from nircompile.geometry import Axis, spatial_axes, tap_matrix  # noqa: F401 (cost, place)
from nircompile.ir import (LIF, Add, BatchNorm2d, Concat, Conv2d, ConvTranspose2d,
                           Flatten, Graph, GroupNorm, Input, Linear, SumPool2d)


@dataclass
class Group:
    """One synapse group into a population.

    ``src`` population, reading its channels ``[src_c0, src_c1)`` (``c_in`` of them);
    ``conv_groups`` G: output channel ``co`` reads input channels of its group only;
    ``ay``/``ax`` spatial axes; ``kind``: conv | convt | linear | pool | relay_sum;
    ``graded``: the source sends graded payloads (the Input frame, relays) - each arriving
    payload is a multiply (MAC), otherwise an accumulate; ``node``/``node_c0``: the IR synapse
    node and the first of its input channels this group covers (for graph transforms).
    """

    name: str
    kind: str
    src: str
    src_c0: int
    src_c1: int
    c_out: int
    conv_groups: int
    ay: Axis
    ax: Axis
    delay: int = 0
    graded: bool = False
    node: str | None = None
    node_c0: int = 0
    exact_from: list[str] | None = None  # relay_sum: the relay populations it sums

    @property
    def c_in(self) -> int:
        return self.src_c1 - self.src_c0

    @property
    def cin_per_group(self) -> int:
        return self.c_in // self.conv_groups

    def to_json(self) -> dict:
        d = asdict(self)
        d["ay"], d["ax"] = asdict(self.ay), asdict(self.ax)
        return d

    @staticmethod
    def from_json(d: dict) -> "Group":
        d = dict(d)
        d["ay"], d["ax"] = Axis(**d["ay"]), Axis(**d["ax"])
        return Group(**d)


@dataclass
class Population:
    name: str
    shape: tuple[int, int, int]      # (C, H, W); 1-D populations are (N, 1, 1)
    role: str = "lif"                # input | lif | relay
    groups: list[Group] = field(default_factory=list)
    block: str = ""
    relay_of: str | None = None      # relay: the population it feeds

    @property
    def neurons(self) -> int:
        return int(np.prod(self.shape))

    def to_json(self) -> dict:
        return {"name": self.name, "shape": list(self.shape), "role": self.role,
                "block": self.block, "relay_of": self.relay_of,
                "groups": [g.to_json() for g in self.groups]}


@dataclass
class Network:
    pops: dict[str, Population]      # in topological order (inputs first)
    outputs: list[str] = field(default_factory=list)   # populations read by Output nodes
    source: str = "lowered"          # lowered | float

    def mapped(self) -> list[Population]:
        """Populations that occupy neuro cores (everything but the host-fed inputs)."""
        return [p for p in self.pops.values() if p.role != "input"]

    def consumers(self) -> dict[str, list[tuple[str, Group]]]:
        out: dict[str, list] = {n: [] for n in self.pops}
        for p in self.pops.values():
            for g in p.groups:
                if g.src != p.name:   # a recurrent group's axons stay within its own tiles
                    out[g.src].append((p.name, g))
        return out

    def to_json(self) -> dict:
        return {"source": self.source, "outputs": self.outputs,
                "populations": [p.to_json() for p in self.pops.values()]}


def _shape3(s) -> tuple[int, int, int]:
    s = tuple(int(v) for v in s)
    if len(s) == 3:
        return s
    if len(s) == 1:
        return (s[0], 1, 1)
    raise UserError(f"the mapper handles (C, H, W) and (N,) tensors, got shape {s}")


_PASS = (BatchNorm2d, GroupNorm)


def _group_of_node(graph, shapes, name, node, src, src_shape, c0, c1, flat_from):
    """Group of synapse ``node`` reading source channels ``[c0, c1)`` of ``src``."""
    out = _shape3(shapes[name])
    cs, hs, ws = src_shape
    delay = int(getattr(node, "delay", 0) or 0)
    if isinstance(node, Linear):
        # flatten(C,H,W) -> linear == conv with a kernel over the whole source
        return Group(name=name, kind="linear", src=src, src_c0=c0, src_c1=c1, c_out=out[0],
                     conv_groups=1, ay=Axis(hs, 1, hs), ax=Axis(ws, 1, ws), delay=delay,
                     node=name, node_c0=0)
    kinds = ((ConvTranspose2d, "convt"), (Conv2d, "conv"), (SumPool2d, "pool"))  # Avg incl.
    kind = next((k for cls, k in kinds if isinstance(node, cls)), None)
    if kind is not None:
        ay, ax = spatial_axes(node, src_shape, out)
        return Group(name=name, kind=kind, src=src, src_c0=c0, src_c1=c1, c_out=out[0],
                     conv_groups=c1 - c0 if kind == "pool" else int(node.groups),
                     ay=ay, ax=ax, delay=delay, node=name)
    raise UserError(f"{name}: {node.op} is not a synapse the mapper knows")


def _compose(a: Axis, b: Axis) -> Axis:
    """Receptive field of ``b`` applied after ``a`` (both plain convolutions)."""
    if a.transposed or b.transposed or a.d != 1 or b.d != 1:
        raise UserError("the mapper cannot compose transposed/dilated synapses without a LIF "
                        "in between; run the lowering passes first")
    return Axis(a.n_in, b.n_out, a.k + (b.k - 1) * a.s, a.s * b.s, a.p + b.p * a.s)


def _sources(graph: Graph, shapes, name: str, pops) -> list[tuple[str, int, int]]:
    """Source segments ``(population, c0, c1)`` a synapse input resolves to."""
    node = graph.node(name)
    if name in pops:
        return [(name, 0, _shape3(shapes[name])[0])]
    if isinstance(node, Concat):
        return [seg for i in graph.inputs(name) for seg in _sources(graph, shapes, i, pops)]
    if isinstance(node, (Flatten,) + _PASS):
        return _sources(graph, shapes, graph.inputs(name)[0], pops)
    raise UserError(f"{name} ({node.op}) feeds a synapse but is not a population, concat or "
                    "flatten; the mapper needs the lowered graph or plain conv stages")


def _synapse_groups(graph, shapes, syn: str, pops) -> list[Group]:
    node = graph.node(syn)
    (inp,) = graph.inputs(syn)
    # chain of synapses with no LIF in between (float graphs): compose receptive fields
    cur = inp
    while isinstance(graph.node(cur), (Flatten,) + _PASS):
        cur = graph.inputs(cur)[0]
    if graph.node(cur).is_synapse and cur not in pops:
        inner = _synapse_groups(graph, shapes, cur, pops)
        outer = _group_of_node(graph, shapes, syn, node, cur, _shape3(shapes[cur]), 0,
                               _shape3(shapes[cur])[0], None)
        res = []
        for g in inner:
            dense = outer.conv_groups == 1 or g.conv_groups == 1
            res.append(Group(name=f"{syn}<{g.name}", kind=outer.kind, src=g.src,
                             src_c0=g.src_c0, src_c1=g.src_c1, c_out=outer.c_out,
                             conv_groups=1 if dense else g.conv_groups,
                             ay=_compose(g.ay, outer.ay), ax=_compose(g.ax, outer.ax),
                             delay=g.delay + outer.delay, graded=g.graded, node=None))
        return res
    segs = _sources(graph, shapes, inp, pops)
    groups = []
    off = 0
    for src, c0, c1 in segs:
        n = c1 - c0
        if len(segs) > 1 and not isinstance(node, (Conv2d, ConvTranspose2d)):
            raise UserError(f"{syn}: {node.op} over a concatenation is not supported by the "
                            "mapper; lower the graph first")
        if len(segs) > 1 and getattr(node, "groups", 1) != 1:
            raise UserError(f"{syn}: grouped convolution over a concatenation is not supported")
        g = _group_of_node(graph, shapes, syn, node, src, _shape3(shapes[src]), c0, c1, None)
        if len(segs) > 1:
            g.name = f"{syn}[{off}:{off + n}]"
        g.node_c0 = off
        g.graded = pops[src].role in ("input", "relay")
        groups.append(g)
        off += n
    return groups


def _lif_synapses(graph: Graph, lif: str) -> list[str]:
    res, stack = [], list(graph.inputs(lif))
    while stack:
        n = stack.pop(0)
        node = graph.node(n)
        if node.is_synapse:
            res.append(n)
        elif isinstance(node, _PASS + (Add,)):
            stack = list(graph.inputs(n)) + stack
        else:
            raise UserError(f"LIF {lif} is fed by {n} ({node.op}); the mapper expects synapse "
                            "groups (optionally through normalization)")
    return res


def from_graph(graph: Graph) -> Network:
    """Build the mapper's network from a lowered or a traced float graph."""
    shapes = graph.infer_shapes()
    blocks = graph.meta.get("blocks") or {}
    pops: dict[str, Population] = {}
    lowered = True
    for name in graph.topo_order():
        node = graph.node(name)
        if isinstance(node, Input):
            pops[name] = Population(name, _shape3(shapes[name]), "input", block="input")
        elif isinstance(node, LIF):
            pops[name] = Population(name, _shape3(shapes[name]), "lif",
                                    block=blocks.get(name, name.split(".")[0]))
        elif isinstance(node, (Concat, Add, BatchNorm2d, GroupNorm)):
            lowered = False
    for name, pop in pops.items():
        if pop.role != "lif":
            continue
        for syn in _lif_synapses(graph, name):
            pop.groups += _synapse_groups(graph, shapes, syn, pops)
        rec = graph.node(name).recurrent
        if rec is not None:   # LIF.recurrent: a group from the population to itself
            rn = f"{name}.recurrent"
            g = _group_of_node(graph, {rn: shapes[name]}, rn, rec, name, pop.shape, 0,
                               pop.shape[0], None)
            g.node = None     # not a graph node (it cannot be split into graded relays)
            pop.groups.append(g)
    outs = []
    for o in graph.output_names():
        src = graph.inputs(o)[0]
        if src in pops and src not in outs:
            outs.append(src)
    return Network(pops=pops, outputs=outs, source="lowered" if lowered else "float")
