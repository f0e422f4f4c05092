"""The mapper's tiling view of a lowered network: populations (what occupies neurons) and
synapse groups, geometry only (no weights): a :class:`TilingView` of :class:`TiledPopulation`
and :class:`TiledGroup` (named apart from the lowered network's ``Network``, ``Population``
and ``Group``, which carry the weights).

:func:`from_lowered` derives it from the one lowered network of the core
(:class:`nircompile.lowered.Network`, built by :func:`nircompile.lowered.build_network` from the
compiled graph, as for the simulator): the Input is a host-fed population, each LIF
population is a population, each of its synapse groups (concatenations, biases and
pool -> linear are already lowered by the passes) is one group reading the whole of one
source population. The view is the partitioner's working copy: :mod:`.fanin` adds relay
populations to it (a mapping decision, see ``docs/architecture.md``); the lowered network is
never changed. Benchmarks that describe published networks by their geometry alone
(``benchmarks/map_vs_lava.py``) build the view directly.

Every group is described by separable geometry: a channel rule (dense, or ``groups`` G) and one
:class:`Axis` per spatial axis (kernel, stride, padding, dilation, transposed). A ``Linear``
is a convolution whose kernel covers its whole (flattened) source; 1-D populations have shape
``(N, 1, 1)``. Pools are depthwise (G = C). A ``relay_sum`` group is the identity from a relay
population (depthwise 1x1, graded, see :mod:`.fanin`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from nircompile import lowered
from nircompile.errors import UserError
from nircompile.geometry import Axis, spatial_axes
from nircompile.ir import Conv2d, ConvTranspose2d, Linear, SumPool2d


@dataclass
class TiledGroup:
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
    def from_json(d: dict) -> "TiledGroup":
        d = dict(d)
        d["ay"], d["ax"] = Axis(**d["ay"]), Axis(**d["ax"])
        return TiledGroup(**d)


@dataclass
class TiledPopulation:
    name: str
    shape: tuple[int, int, int]      # (C, H, W); 1-D populations are (N, 1, 1)
    role: str = "lif"                # input | lif | relay
    groups: list[TiledGroup] = field(default_factory=list)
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
class TilingView:
    pops: dict[str, TiledPopulation]      # in topological order (inputs first)
    outputs: list[str] = field(default_factory=list)   # populations read by Output nodes

    def mapped(self) -> list[TiledPopulation]:
        """Populations that occupy neuro cores (everything but the host-fed inputs)."""
        return [p for p in self.pops.values() if p.role != "input"]

    def consumers(self, loops: bool = False) -> dict[str, list[tuple[str, TiledGroup]]]:
        """Per population, the ``(reader, group)`` pairs that read it. A recurrent group (a
        population reading itself) is listed only with ``loops``: its spikes need output
        axons toward the population's own tiles like any other reader's, but its fan-out
        depends on the tiling being chosen (``partition.choose_tiling`` counts it per
        candidate; the final usage, with every tiling known, reads it here)."""
        out: dict[str, list] = {n: [] for n in self.pops}
        for p in self.pops.values():
            for g in p.groups:
                if loops or g.src != p.name:
                    out[g.src].append((p.name, g))
        return out

    def to_json(self) -> dict:
        return {"outputs": self.outputs,
                "populations": [p.to_json() for p in self.pops.values()]}


def _shape3(s) -> tuple[int, int, int]:
    s = tuple(int(v) for v in s)
    if len(s) == 3:
        return s
    if len(s) == 1:
        return (s[0], 1, 1)
    raise UserError(f"the mapper handles (C, H, W) and (N,) tensors, got shape {s}")


_KINDS = ((ConvTranspose2d, "convt"), (Conv2d, "conv"), (SumPool2d, "pool"))  # AvgPool incl.


def _group(g: lowered.Group, src_shape: tuple[int, int, int],
           out_shape: tuple[int, int, int]) -> TiledGroup:
    """The view of one lowered synapse group (reading every channel of its source)."""
    node, cs = g.node, src_shape[0]
    common = dict(name=g.name, src=g.src, src_c0=0, src_c1=cs, c_out=out_shape[0],
                  delay=g.delay, graded=g.graded, node=None if g.recurrent else g.name)
    if isinstance(node, Linear):
        # flatten(C, H, W) -> linear == a convolution whose kernel covers the whole source
        _, hs, ws = src_shape
        return TiledGroup(kind="linear", conv_groups=1, ay=Axis(hs, 1, hs), ax=Axis(ws, 1, ws),
                     **common)
    kind = next((k for cls, k in _KINDS if isinstance(node, cls)), None)
    if kind is None:
        raise UserError(f"{g.name}: {node.op} is not a synapse the mapper knows")
    ay, ax = spatial_axes(node, src_shape, out_shape)
    return TiledGroup(kind=kind, conv_groups=cs if kind == "pool" else int(node.groups),
                 ay=ay, ax=ax, **common)


def from_lowered(net: lowered.Network) -> TilingView:
    """The tiling view of ``net`` (module doc). Population blocks follow
    :meth:`nircompile.lowered.Network.block_of`; a recurrent group (``LIF.recurrent``) is a
    group from the population to itself that cannot be split into relays (``node`` None)."""
    pops: dict[str, TiledPopulation] = {
        net.input: TiledPopulation(net.input, _shape3(net.input_shape), "input", block="input")}
    for name, p in net.pops.items():
        pops[name] = TiledPopulation(name, _shape3(p.shape), "lif", block=net.block_of(name))
    for name, p in net.pops.items():
        pop = pops[name]
        pop.groups = [_group(net.groups[gn], pops[net.groups[gn].src].shape, pop.shape)
                      for gn in p.groups]
    outs = list(dict.fromkeys(net.outputs.values()))
    return TilingView(pops=pops, outputs=outs)
