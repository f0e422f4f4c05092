"""The lowered network: populations and synapse groups with their integer arrays, built once
from a lowered, quantized IR graph (the last step of the shared pipeline).

Every integer consumer takes it: both simulator engines (``backends/loihi2_sim``), the ONNX
export, the bundle writer and the loihi2 mapper (which derives its tiling view,
``backends/loihi2_map/network.py``, from it); none of them re-parses the graph.
:func:`at_input_shape` gives the same network for another frame size (the ``--fit`` search).

Contract of the lowered graph (``nircompile.passes``): only ``Input``, ``Output``, ``LIF``,
synapse nodes (``Conv2d``, ``ConvTranspose2d``, ``Linear``, ``SumPool2d``, ``AvgPool2d``) and
``Flatten`` (only between a LIF/Input and a Linear). A LIF's ``recurrent`` synapse becomes the
group ``<lif>.recurrent`` from the population to itself (it reads the previous step's spikes
in both schedules). Every synapse node has one input (Input,
LIF or Flatten), no float bias, and integer ``weight_mant``/``weight_exp``; every LIF reads
one or more synapse nodes (its synapse groups) and carries a ``LIFQuant``; Outputs read LIFs;
``Input.encoding_bits`` is set. :func:`build_network` checks all of it and names the node
that breaks it.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field

import numpy as np

from nircompile.errors import UserError
from nircompile.intsem import LOIHI2, BitWidths, input_levels
from nircompile.ir import (LIF, AvgPool2d, Conv2d, ConvTranspose2d, Flatten, Graph, Input,
                           SYNAPSE_TYPES, Linear, MembraneOutput, Output, Readout, SumPool2d)

UNIT = float(1 << LOIHI2.state_shift)   #: one unit of synaptic input in state units (64)
#: ``graph.meta`` key of the bit widths the graph was quantized for (the quantizer sets it)
WIDTHS_META = "bit_widths"


def graph_widths(graph: Graph) -> BitWidths:
    """The bit widths recorded in a quantized graph (the loihi2 defaults when none are)."""
    return BitWidths.from_profile(graph.meta.get(WIDTHS_META) or {})


class NotLowered(UserError):
    """The graph is not a lowered, quantized graph the simulator can run."""


@dataclass
class Group:
    """One synapse group: ``node`` (the IR synapse node) from ``src`` into ``target``."""

    name: str
    node: object
    src: str                 # an Input or LIF name (a Flatten in between is folded in)
    target: str              # the LIF population
    flatten: bool = False    # source passes through a Flatten (Linear only)
    in_shape: tuple = ()     # per-sample shape the synapse node sees (after Flatten)
    src_shape: tuple = ()    # per-sample shape of the source population / input
    out_shape: tuple = ()
    graded: bool = False     # source is the graded Input (MACs) rather than binary spikes
    recurrent: bool = False  # the population's own spikes of the previous step (LIF.recurrent)

    @property
    def kind(self) -> str:
        return type(self.node).__name__

    @property
    def delay(self) -> int:
        return int(self.node.delay or 0)

    @property
    def exp(self) -> int:
        return int(self.node.weight_exp)

    def mant(self) -> np.ndarray:
        return np.asarray(self.node.weight_mant)


@dataclass
class Population:
    name: str
    node: LIF
    shape: tuple
    groups: list[str] = field(default_factory=list)

    @property
    def q(self):
        return self.node.quant

    @property
    def start_offset(self) -> int:
        return int(self.node.start_offset or 0)

    def neuron_param(self, a, dtype=np.int64) -> np.ndarray:
        """A ``(1,)``, ``(C,)`` or per-neuron (the population's shape) parameter as an array
        that broadcasts to the population shape: ``(C, 1, 1)`` per channel, the full shape per
        neuron."""
        a = np.asarray(a, dtype=dtype)
        if a.size == int(np.prod(self.shape)) and a.size != self.shape[0]:
            return a.reshape(self.shape)
        return self.channel_param(a, dtype).reshape((-1,) + (1,) * (len(self.shape) - 1))

    @property
    def has_start_state(self) -> bool:
        """Whether the population starts at a state other than ``u = v = 0``
        (``LIFQuant.v_init`` / ``u_init``: a NIR neuron with ``v_reset != 0``)."""
        q = self.q
        return any(a is not None and np.any(np.asarray(a))
                   for a in (getattr(q, "v_init", None), getattr(q, "u_init", None)))

    def start_state(self, batch: int, widths: BitWidths = LOIHI2):
        """``(u0, v0, s0)``, int64 ``[batch, *shape]``: the state the integer neuron
        (``intsem.lif_step``) starts each run from, the integer form of the float model's
        ``m[-1] = mem_init``, ``c[-1] = syn_init`` and ``r[0] = mem_init > threshold``:
        ``u0 = u_init``, ``s0 = v_init > theta`` (the reset flag of the first step; it is no
        spike: no synapse reads it) and ``v0 = v_init``, 0 where ``s0`` for the zero reset
        (whose ``v`` is zeroed at the spike step itself). All zeros without a start state."""
        shape = (int(batch),) + tuple(self.shape)
        q = self.q
        zero = np.zeros(shape, np.int64)
        u0, v0 = (zero.copy() if a is None else
                  np.broadcast_to(self.neuron_param(a), shape).astype(np.int64)
                  for a in (getattr(q, "u_init", None), getattr(q, "v_init", None)))
        theta = self.neuron_param(q.vth_mant) << widths.state_shift
        s0 = (v0 > theta).astype(np.int64)
        if self.node.reset == "zero":
            v0 = np.where(s0 > 0, 0, v0)
        return u0, v0, s0

    def per_neuron(self, a) -> bool:
        """Whether ``a`` holds one value per neuron (not per channel or per population)."""
        n = int(np.size(a))
        return n == int(np.prod(self.shape)) and n != self.shape[0]

    def channel_param(self, a, dtype=np.int64) -> np.ndarray:
        """A ``(C,)`` or ``(1,)`` parameter broadcast to ``(C,)`` (C = shape[0])."""
        a = np.asarray(a, dtype=dtype).reshape(-1)
        c = self.shape[0]
        if a.size == 1:
            return np.full(c, a[0], dtype=dtype)
        if a.size != c:
            raise NotLowered(f"{self.name}: per-channel parameter has {a.size} values for {c} "
                             "channels")
        return a


@dataclass
class Network:
    graph: Graph
    input: str
    input_shape: tuple
    encoding_bits: int
    pops: dict[str, Population]          # topological order
    groups: dict[str, Group]             # topological order
    outputs: dict[str, str]              # Output name -> LIF name
    blocks: dict[str, str] = field(default_factory=dict)
    bits: BitWidths = LOIHI2             # the widths the graph was quantized for

    @property
    def input_scale(self) -> float:
        """The Input's ``scale``: frames are encoded as ``x / scale`` (power of two)."""
        return float(self.graph.node(self.input).scale)

    @property
    def input_signed(self) -> bool:
        """Whether the Input's graded spikes carry a sign (:class:`~nircompile.ir.Input`)."""
        return bool(getattr(self.graph.node(self.input), "signed", False))

    @property
    def readouts(self) -> list[str]:
        """Non-spiking output populations (:class:`Readout`): their value is ``v``."""
        return [n for n, p in self.pops.items() if isinstance(p.node, Readout)]

    @property
    def membrane_outputs(self) -> list[str]:
        """Outputs that return their population's membrane ``v`` (:class:`MembraneOutput`)."""
        return [o for o in self.outputs if isinstance(self.graph.node(o), MembraneOutput)]

    def value_outputs(self) -> dict[str, str]:
        """Output -> population, for the outputs whose value is ``v`` (readouts, membranes)."""
        return {o: p for o, p in self.outputs.items()
                if p in self.readouts or o in self.membrane_outputs}

    def output_shape(self, o: str) -> tuple | None:
        """The per-sample shape Output ``o`` returns its population's values in (a C-order
        reshape, :attr:`~nircompile.ir.Output.shape`), or None: the population's own."""
        shp = getattr(self.graph.node(o), "shape", None)
        return None if shp is None else tuple(int(v) for v in shp)

    def as_output(self, o: str, a):
        """A population's ``[steps, B, ...]`` array as Output ``o`` returns it."""
        shp = self.output_shape(o)
        return a if shp is None else a.reshape(tuple(a.shape[:2]) + shp)

    def groups_from(self, src: str) -> list[Group]:
        return [g for g in self.groups.values() if g.src == src]

    def block_of(self, name: str) -> str:
        return block_of(self.blocks, name)


def refuse_start_states(net: Network, target: str) -> None:
    """One :class:`UserError` naming the populations with a start state
    (:attr:`Population.has_start_state`) for a target that starts every neuron at 0."""
    bad = [n for n, p in net.pops.items() if p.has_start_state]
    if bad:
        raise UserError(
            f"{', '.join(bad)}: the neuron starts at a state other than 0 (a NIR neuron with "
            "v_reset != 0 starts at v = 0, -v_reset from its reset state; a CubaLIF's or "
            f"CubaLI's v_leak != 0 is a start current); --target {target} starts every neuron "
            "at 0: use --target loihi2-sim, onnx, float or nir, or re-export the model with "
            "v_reset = 0 (and a CubaLIF or CubaLI with v_leak = 0)")


def block_of(blocks: dict, name: str) -> str:
    """Paper block of a node; a split/renamed node (``db1.pool.conv.1``, ``..#g0``) maps to the
    block of its longest known dotted prefix, else the first path component."""
    if name in blocks and blocks[name]:
        return blocks[name]
    base = re.sub(r"(\[.*\]|#.*)$", "", name)
    if base in blocks and blocks[base]:
        return blocks[base]
    parts = base.split(".")
    for k in range(len(parts), 0, -1):
        b = blocks.get(".".join(parts[:k]))
        if b:
            return b
    return parts[0]


def readout_values(pop: Population, v: np.ndarray, unit: float = UNIT) -> np.ndarray:
    """Per-step float value of a readout population from its integer ``v`` ``[T, B, ...]``:
    the readout integrates (``dv = 0``), so step ``t`` added ``v[t] - v[t-1]``, which is
    ``64 * S * (I[t] + bias)`` in the population scale ``S`` (per channel; ``unit`` = 64 is
    ``2**state_shift`` of the network's widths)."""
    v = np.asarray(v, np.float64)
    d = np.diff(v, axis=0, prepend=np.zeros_like(v[:1]))
    S = np.asarray(pop.q.scale, np.float64).reshape((-1,) + (1,) * (len(pop.shape) - 1))
    return (d / (unit * S)).astype(np.float32)


def membrane_values(pop: Population, v: np.ndarray, unit: float = UNIT) -> np.ndarray:
    """Float membrane ``m ~ v / (64 S)`` of a population from its integer pre-reset ``v``."""
    S = np.asarray(pop.q.scale, np.float64).reshape((-1,) + (1,) * (len(pop.shape) - 1))
    return (np.asarray(v, np.float64) / (unit * S)).astype(np.float32)


def output_values(net: "Network", o: str, v: np.ndarray) -> np.ndarray:
    """Float value of Output ``o`` from its population's integer ``v``: a readout's per-step
    input (:func:`readout_values`) or a membrane output's membrane (:func:`membrane_values`)."""
    pop = net.pops[net.outputs[o]]
    unit = float(1 << net.bits.state_shift)
    return (membrane_values(pop, v, unit) if o in net.membrane_outputs else
            readout_values(pop, v, unit) if pop.name in net.readouts else
            membrane_values(pop, v, unit))


def build_network(graph: Graph) -> Network:
    problems: list[str] = []
    shapes = graph.infer_shapes()
    inputs = graph.input_names()
    if len(inputs) != 1:
        raise NotLowered(f"the simulator needs exactly one Input node, the graph has {inputs}")
    inp = inputs[0]
    widths = graph_widths(graph)
    bits = graph.node(inp).encoding_bits
    if bits is None:
        problems.append(f"{inp} (Input): encoding_bits is not set (graph not quantized)")
    pops: dict[str, Population] = {}
    groups: dict[str, Group] = {}
    outputs: dict[str, str] = {}
    for name in graph.topo_order():
        node = graph.node(name)
        ins = graph.inputs(name)
        if isinstance(node, Input):
            continue
        if isinstance(node, Output):
            if not isinstance(graph.node(ins[0]), LIF):
                problems.append(f"{name} (Output): reads {ins[0]}, not a LIF")
            outputs[name] = ins[0]
        elif isinstance(node, Flatten):
            if not isinstance(graph.node(ins[0]), (LIF, Input)):
                problems.append(f"{name} (Flatten): input {ins[0]} is not a LIF or Input")
            if any(not isinstance(graph.node(c), Linear) for c in graph.consumers(name)):
                problems.append(f"{name} (Flatten): feeds something other than Linear")
        elif isinstance(node, SYNAPSE_TYPES):
            src, flat = ins[0], False
            if isinstance(graph.node(src), Flatten):
                flat, src = True, graph.inputs(src)[0]
            if not isinstance(graph.node(src), (LIF, Input)):
                problems.append(f"{name} ({node.op}): input {ins[0]} is not a LIF, Input or "
                                "Flatten")
                continue
            if getattr(node, "bias", None) is not None:
                problems.append(f"{name} ({node.op}): has a float bias (lowering moves biases "
                                "into the LIF)")
            if node.weight_mant is None or node.weight_exp is None:
                problems.append(f"{name} ({node.op}): weight_mant/weight_exp not set "
                                "(graph not quantized)")
                continue
            cons = graph.consumers(name)
            if len(cons) != 1 or not isinstance(graph.node(cons[0]), LIF):
                problems.append(f"{name} ({node.op}): must feed exactly one LIF, feeds {cons}")
                continue
            wm = np.asarray(node.weight_mant)
            lo, hi = widths.weight_mant_min, widths.weight_mant_max
            if wm.size and (wm.min() < lo or wm.max() > hi):
                problems.append(f"{name} ({node.op}): weight_mant outside {lo}..{hi} "
                                f"({widths.weight_bits} bit)")
            if not 0 <= int(node.delay or 0) <= widths.max_delay:
                problems.append(f"{name} ({node.op}): delay {node.delay} outside "
                                f"0..{widths.max_delay}")
            groups[name] = Group(name=name, node=node, src=src, target=cons[0], flatten=flat,
                                 in_shape=shapes[ins[0]], src_shape=shapes[src],
                                 out_shape=shapes[name],
                                 graded=isinstance(graph.node(src), Input))
        elif isinstance(node, LIF):
            bad = [i for i in ins if not isinstance(graph.node(i), SYNAPSE_TYPES)]
            if bad:
                problems.append(f"{name} (LIF): inputs {bad} are not synapse groups")
            if node.quant is None:
                problems.append(f"{name} (LIF): no LIFQuant (graph not quantized)")
            pops[name] = Population(name=name, node=node, shape=shapes[name], groups=list(ins))
            rec = node.recurrent
            if rec is not None:
                gname = f"{name}.recurrent"
                if rec.weight_mant is None or rec.weight_exp is None:
                    problems.append(f"{gname}: weight_mant/weight_exp not set (graph not "
                                    "quantized)")
                elif getattr(rec, "bias", None) is not None:
                    problems.append(f"{gname}: has a float bias (quantization moves it into "
                                    "the LIF)")
                else:
                    groups[gname] = Group(name=gname, node=rec, src=name, target=name,
                                          in_shape=shapes[name], src_shape=shapes[name],
                                          out_shape=shapes[name], recurrent=True)
                    pops[name].groups.append(gname)
        else:
            problems.append(f"{name} ({node.op}): not allowed in a lowered graph (fold/lower "
                            "it first)")
    if problems:
        raise NotLowered("graph is not lowered for loihi2-sim: " + "; ".join(problems[:8])
                         + (f" (+{len(problems) - 8} more)" if len(problems) > 8 else ""))
    return Network(graph=graph, input=inp, input_shape=shapes[inp], encoding_bits=int(bits),
                   pops=pops, groups=groups, outputs=outputs,
                   blocks=dict(graph.meta.get("blocks") or {}), bits=widths)


def at_input_shape(net: Network, shape) -> Network:
    """The lowered network of ``net.graph`` fed frames of per-sample ``shape`` instead (a
    convolutional network runs unchanged on another frame size). Shapes are re-inferred by
    :func:`build_network` on a graph that shares every node except the Input with
    ``net.graph`` (no array is copied; ``net`` is unchanged). A layer that cannot take the
    shape (a Linear whose flattened input changes size) raises
    :class:`nircompile.ir.graph.GraphError`."""
    g = Graph(net.graph.g.copy(), dict(net.graph.meta))
    inp = copy.copy(net.graph.node(net.input))
    inp.shape = tuple(int(v) for v in shape)
    g.g.nodes[net.input]["node"] = inp
    return build_network(g)


def group_bound(g: Group, bits: int) -> int:
    """Upper bound of ``|sum_i w_i * s_i|`` over any subset of the terms of one output of group
    ``g`` (so of every partial sum): ``max over outputs of sum |w_mant|`` times the largest
    input value (1 for spikes, ``2**bits - 1`` for the graded input)."""
    return int(weight_abs_fanin(g)) * (input_levels(bits) if g.graded else 1)


def weight_abs_fanin(g: Group) -> int:
    node, w = g.node, np.abs(g.mant().astype(np.int64))
    if isinstance(node, (SumPool2d, AvgPool2d)):
        kh, kw = node.kernel_size
        return int(w.reshape(-1)[0]) * kh * kw
    if isinstance(node, Conv2d):
        return int(w.reshape(w.shape[0], -1).sum(1).max(initial=0))
    if isinstance(node, ConvTranspose2d):
        # an output pixel receives at most every tap of every input channel of its group
        return int(w.transpose(1, 0, 2, 3).reshape(w.shape[1], -1).sum(1).max(initial=0))
    if isinstance(node, Linear):
        return int(w.sum(1).max(initial=0))
    raise TypeError(node)
