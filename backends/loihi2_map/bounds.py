"""A lower bound on the cores of any mapping of a network, whatever fan-in relays it uses.

:func:`.cost.coupled_lower_bound` bounds one network structure. The partitioner may insert
graded relays (:mod:`.fanin`), which change the structure: a relay adds neurons but lowers the
fan-out its sources pay for. :func:`relay_free_bound` bounds every structure of that family at
once: each dense group of each LIF population is either read by the population itself or
split into input-channel parts of any size ``p``, each read by one relay population.

Argument (see ``docs/mapping.md``). For a population ``X`` with demands ``D_r`` and per-core
capacities ``cap_r``, its cores are at least ``max_r D_r / cap_r >= sum_r a_r D_r / cap_r`` for
any weights ``a_r >= 0`` summing to 1. Give every original population such weights (over
neurons, input axons, synapse bits and output axons) and count its output-axon demand where
it arises, in the population (or relay) that reads it. The total then separates into one term
per reading population and its choice of relays, each minimised on its own; relays are
counted with their own coupled bound. Every choice of weights gives a valid bound; the weights
are improved by coordinate ascent over one-hot choices and the best bound found is returned.
The population's own coupled replication uses an upper bound of its channel block (its direct
groups only), which can only lower the bound.
"""

from __future__ import annotations

import copy
import itertools

import numpy as np

from nircompile.geometry import Axis, tap_matrix

from .cost import RESOURCES, axon_channels, coupled_lower_bound, entry_bits, max_channel_block
from .fanin import part_ranges
from .network import TiledGroup, TilingView, TiledPopulation

WEIGHTED = ("neurons", "input_axons", "synapse_bits", "output_axons")


def _used(g: TiledGroup) -> int:
    return int((tap_matrix(g.ay).sum(0) > 0).sum()) * int((tap_matrix(g.ax).sum(0) > 0).sum())


def _splittable(g: TiledGroup) -> bool:
    return g.conv_groups == 1 and g.c_in >= 2 and g.kind != "relay_sum"


def _relay_terms(q: TiledPopulation, g: TiledGroup, p: int, prof) -> tuple[float, int, int] | None:
    """Parts of size ``p`` of group ``g``: (sum of the relays' coupled bounds, output-axon
    entries the relays make ``g``'s source need, number of relays); None if a relay cannot
    hold even one channel."""
    C = q.shape[0]
    lb, induced, n = 0.0, 0, 0
    sizes: dict[int, int] = {}
    for a, b in part_ranges(g.c_in, -(-g.c_in // p)):
        sizes[b - a] = sizes.get(b - a, 0) + 1
    for size, count in sizes.items():      # parts of one size are alike
        a, b = 0, size
        part = copy.copy(g)
        part.src_c0, part.src_c1, part.delay = g.src_c0 + a, g.src_c0 + b, 0
        r = TiledPopulation(f"{q.name}#bound", q.shape, "relay", [part])
        nc = max_channel_block(r, prof)
        if nc == 0:
            return None
        rsum = TiledGroup(name="sum", kind="relay_sum", src=r.name, src_c0=0, src_c1=C, c_out=C,
                     conv_groups=C, ay=Axis(q.shape[1], q.shape[1]),
                     ax=Axis(q.shape[2], q.shape[2]), graded=True)
        lb += count * coupled_lower_bound(r, [(q.name, rsum)], {r.name: nc, q.name: 1},
                                          prof)["cores"]
        induced += count * axon_channels(part, prof) * _used(g) * -(-C // nc)
        n += count
    return lb, induced, n


class _Choices:
    """Per LIF population: every split set ``S`` of its dense groups with the demands that do
    not depend on the weights; per split group the candidate part sizes."""

    def __init__(self, q: TiledPopulation, prof):
        self.q = q
        C, H, W = q.shape
        lim = prof.limits()
        self.cap = lim
        dense = [i for i, g in enumerate(q.groups) if _splittable(g)] if q.role == "lif" else []
        self.relay = {}
        for i in dense:
            g = q.groups[i]
            sizes = sorted({-(-g.c_in // k) for k in range(2, g.c_in + 1)})
            opts = [(p, _relay_terms(q, g, p, prof)) for p in sizes]
            self.relay[i] = [(p, t) for p, t in opts if t is not None]
        self.sets = []
        for r in range(len(dense) + 1):
            for S in itertools.combinations(dense, r):
                if any(not self.relay[i] for i in S):
                    continue
                direct = [g for i, g in enumerate(q.groups) if i not in S]
                view = TiledPopulation(q.name, q.shape, q.role, direct)
                nc = max_channel_block(view, prof) if direct else C
                if nc == 0:
                    continue
                per = []          # per direct group: (source, input-axon entries, syn bits)
                for g in direct:
                    rep = -(-(g.c_out // g.conv_groups) // nc)
                    taps = g.ay.k * g.ax.k if prof.conv_weight_sharing else \
                        int(tap_matrix(g.ay).sum()) * int(tap_matrix(g.ax).sum())
                    per.append((g.src, axon_channels(g, prof) * _used(g) * rep,
                                C * g.cin_per_group * taps * entry_bits(g, prof)))
                self.sets.append((S, per))
        self.npix = H * W
        self.sum_bits = entry_bits(TiledGroup(name="s", kind="relay_sum", src="", src_c0=0,
                                         src_c1=1, c_out=1, conv_groups=1, ay=Axis(1, 1),
                                         ax=Axis(1, 1)), prof)

    def cost(self, a: dict[str, dict[str, float]], mapped) -> float:
        """The population's term of the bound under weights ``a`` (minimised over choices)."""
        q, lim = self.q, self.cap
        C = q.shape[0]
        aq = a[q.name]

        def src_w(name):
            return a[name]["output_axons"] / lim["output_axons"] \
                if name in mapped and lim["output_axons"] else 0.0

        best = np.inf
        base = aq["neurons"] * q.neurons / lim["neurons"] if lim["neurons"] else 0.0
        for S, per in self.sets:
            c = base
            for src, in_ax, syn in per:
                c += aq["input_axons"] * in_ax / lim["input_axons"] if lim["input_axons"] else 0
                c += aq["synapse_bits"] * syn / lim["synapse_bits"] if lim["synapse_bits"] else 0
                c += src_w(src) * in_ax
            for i in S:
                g = q.groups[i]
                c += min(lb + src_w(g.src) * ind
                         + (aq["input_axons"] * n * C * self.npix / lim["input_axons"]
                            if lim["input_axons"] else 0)
                         + (aq["synapse_bits"] * n * C * self.sum_bits / lim["synapse_bits"]
                            if lim["synapse_bits"] else 0)
                         for _, (lb, ind, n) in self.relay[i])
            best = min(best, c)
        return float(best)


def relay_free_bound(net: TilingView, prof, rounds: int = 3) -> dict:
    """``{"cores": bound, "weights": {population: binding resource}}`` for ``net`` as given
    (no relays yet); valid for any relay structure of the family in the module doc.
    ``cores`` is None when some population cannot be mapped whatever the relays."""
    lim = prof.limits()
    pops = [p for p in net.mapped() if p.role != "relay"]
    mapped = frozenset(p.name for p in pops)
    choices = {p.name: _Choices(p, prof) for p in pops}
    res = [r for r in WEIGHTED if lim[r]]
    # start from each population's own binding resource in the relay-free structure
    cons = net.consumers()
    ncmax = {p.name: max_channel_block(p, prof) for p in pops}
    pick = {}
    for p in pops:
        b = coupled_lower_bound(p, cons[p.name], {k: max(1, v) for k, v in ncmax.items()},
                                prof)["binding"]
        pick[p.name] = b if b in res else "neurons"

    def total(pk):
        a = {n: {r: float(r == pk[n]) for r in RESOURCES} for n in pk}
        return sum(ch.cost(a, mapped) for ch in choices.values())

    best = total(pick)
    for _ in range(rounds):
        improved = False
        for n in pick:
            for r in res:
                if r == pick[n]:
                    continue
                trial = dict(pick)
                trial[n] = r
                t = total(trial)
                if t > best + 1e-9:
                    best, pick, improved = t, trial, True
        if not improved:
            break
    return {"cores": int(np.ceil(best - 1e-9)) if np.isfinite(best) else None,
            "weights": pick}
