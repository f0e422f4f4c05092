"""The graph container: named nodes on a networkx multigraph with ordered inputs.

A node's inputs are an ordered list of node names (order matters for :class:`Concat`);
each input position is one edge ``(src, dst, key=position)`` of the underlying
``networkx.MultiDiGraph``, so the same source may feed a node twice (``x + x``).
Node names are the source model's module paths (``db1.c1.conv``), so a user can find them.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import networkx as nx

from .nodes import LIF, Input, Node, Output, Shape


class GraphError(ValueError):
    """A graph breaks one or more invariants; ``problems`` lists each as 'node: text'."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        super().__init__("; ".join(self.problems))


@dataclass
class Graph:
    """A dataflow graph of :mod:`nircompile.ir.nodes`, executed once per timestep.

    ``meta`` carries model-level facts (timesteps, block map of layer name -> paper block,
    source description) that passes and reports read.
    """

    g: nx.MultiDiGraph = field(default_factory=nx.MultiDiGraph)
    meta: dict = field(default_factory=dict)

    # construction --------------------------------------------------------------------------
    def add(self, name: str, node: Node, inputs: list[str] | tuple[str, ...] = ()) -> str:
        if name in self.g:
            raise GraphError([f"{name}: a node of that name exists already"])
        self.g.add_node(name, node=node, inputs=list(inputs))
        for k, src in enumerate(inputs):
            self.g.add_edge(src, name, key=k)
        return name

    def set_inputs(self, name: str, inputs: list[str]) -> None:
        """Replace the ordered inputs of ``name``."""
        for src, _, k in list(self.g.in_edges(name, keys=True)):
            self.g.remove_edge(src, name, key=k)
        self.g.nodes[name]["inputs"] = list(inputs)
        for k, src in enumerate(inputs):
            self.g.add_edge(src, name, key=k)

    def remove(self, name: str) -> None:
        self.g.remove_node(name)

    def replace_input(self, name: str, old: str, new: str) -> None:
        self.set_inputs(name, [new if i == old else i for i in self.inputs(name)])

    def redirect(self, old: str, new: str) -> None:
        """Make every consumer of ``old`` read ``new`` instead."""
        for dst in list(self.consumers(old)):
            if dst != new:
                self.replace_input(dst, old, new)

    def unique_name(self, base: str) -> str:
        if base not in self.g:
            return base
        k = 1
        while f"{base}.{k}" in self.g:
            k += 1
        return f"{base}.{k}"

    # queries -------------------------------------------------------------------------------
    def node(self, name: str) -> Node:
        return self.g.nodes[name]["node"]

    def inputs(self, name: str) -> list[str]:
        return list(self.g.nodes[name]["inputs"])

    def consumers(self, name: str) -> list[str]:
        """Distinct nodes reading ``name``, in insertion order."""
        return list(dict.fromkeys(dst for _, dst in self.g.out_edges(name)))

    def __contains__(self, name: str) -> bool:
        return name in self.g

    def __len__(self) -> int:
        return self.g.number_of_nodes()

    def names(self) -> list[str]:
        return list(self.g.nodes)

    def topo_order(self) -> list[str]:
        """Topological order, ties broken by insertion order (deterministic)."""
        pos = {n: i for i, n in enumerate(self.g.nodes)}
        return list(nx.lexicographical_topological_sort(self.g, key=lambda n: pos[n]))

    def items(self):
        for name in self.topo_order():
            yield name, self.node(name)

    def of_type(self, *types) -> list[str]:
        return [n for n in self.topo_order() if isinstance(self.node(n), types)]

    def input_names(self) -> list[str]:
        return [n for n in self.g.nodes if isinstance(self.node(n), Input)]

    def output_names(self) -> list[str]:
        return [n for n in self.g.nodes if isinstance(self.node(n), Output)]

    def lif_names(self) -> list[str]:
        return self.of_type(LIF)

    def copy(self) -> "Graph":
        return copy.deepcopy(self)

    # shapes and invariants -----------------------------------------------------------------
    def infer_shapes(self) -> dict[str, Shape]:
        """Per-sample output shape of every node; raises :class:`GraphError` on a bad node."""
        shapes, problems = self._infer(stop_on_error=True)
        if problems:
            raise GraphError(problems)
        return shapes

    def _infer(self, stop_on_error: bool) -> tuple[dict[str, Shape], list[str]]:
        shapes: dict[str, Shape] = {}
        problems: list[str] = []
        for name in self.topo_order():
            node = self.node(name)
            ins = self.inputs(name)
            if any(i not in shapes for i in ins):
                continue  # an input already failed
            in_shapes = [shapes[i] for i in ins]
            msgs = node.check(in_shapes) if (ins or node.arity == 0) else []
            if msgs:
                problems += [f"{name} ({node.op}): {m}" for m in msgs]
                if stop_on_error:
                    return shapes, problems
                continue
            try:
                shapes[name] = tuple(int(s) for s in node.output_shape(in_shapes))
            except Exception as exc:  # a shape rule tripping over a malformed node
                problems.append(f"{name} ({node.op}): cannot infer shape: {exc}")
        return shapes, problems

    def verify(self) -> list[str]:
        """Every broken invariant, each as 'node (Op): problem'. Empty list: the graph is valid.

        Checked: acyclic; inputs recorded equal the edges; arity; at least one Input and one
        Output; Output nodes have no consumers; every node reaches an Output; shapes infer.
        """
        undefined = [n for n in self.g.nodes if "node" not in self.g.nodes[n]]
        if undefined:
            return [f"{n}: referenced as an input of {self.consumers(n)} but never defined"
                    for n in undefined]
        problems: list[str] = []
        if not nx.is_directed_acyclic_graph(self.g):
            cycle = nx.find_cycle(self.g)
            return [f"graph has a cycle through {[e[0] for e in cycle]}"]
        if not self.input_names():
            problems.append("graph has no Input node")
        if not self.output_names():
            problems.append("graph has no Output node")
        for name in self.g.nodes:
            data = self.g.nodes[name]
            node, ins = data["node"], data["inputs"]
            edges = sorted((k, s) for s, _, k in self.g.in_edges(name, keys=True))
            if [s for _, s in edges] != ins:
                problems.append(f"{name} ({node.op}): recorded inputs {ins} differ from edges")
            if node.arity is not None and len(ins) != node.arity:
                problems.append(f"{name} ({node.op}): needs {node.arity} input(s), has {len(ins)}")
            if node.arity is None and not ins:
                problems.append(f"{name} ({node.op}): has no inputs")
            if isinstance(node, Output) and self.consumers(name):
                problems.append(f"{name} (Output): has consumers {self.consumers(name)}")
        if problems:
            return problems
        outs = set(self.output_names())
        reach = set(outs)      # one backward search per Output (linear in the graph size)
        for o in outs:
            reach |= nx.ancestors(self.g, o)
        for name in self.g.nodes:
            if name not in reach:
                problems.append(f"{name} ({self.node(name).op}): does not reach any Output")
        problems += self._infer(stop_on_error=False)[1]
        return problems

    def check(self) -> None:
        """Raise :class:`GraphError` listing every problem :meth:`verify` finds."""
        problems = self.verify()
        if problems:
            raise GraphError(problems)
