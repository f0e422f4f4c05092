"""End-to-end mapping: partition, place, traffic, latency and energy, artifact and report.

``map_network(net, prof, rates, system, timesteps)`` -> :class:`Mapping`, for the lowered
network of the core (:class:`nircompile.lowered.Network`, what ``--target loihi2`` maps) or a
tiling view built directly (:mod:`.network`; benchmarks of published geometries).

Latency/energy model (per timestep; every figure is the profile's ``ops`` entry, by default
the Loihi 1 numbers of Davies et al. 2018, pre-silicon, 0.75 V, applied to both chips):

* core time = synaptic events x ``synop_ns`` + neuron updates x (``neuron_active_ns`` x rate +
  ``neuron_inactive_ns`` x (1 - rate)) + messages sent x ``spike_in_tile_ns``;
* step time = slowest core + longest route (E-W hops x ``hop_ew_ns`` + N-S hops x
  ``hop_ns_ns``) + barrier (``barrier_max_ns``; ``barrier_min_ns`` gives the optimistic
  figure); frame = ``timesteps`` steps;
* energy = synaptic events x ``synop_pJ`` + neuron updates x (active/inactive pJ by rate) +
  messages x ``spike_in_tile_pJ`` + hops x ``hop_ew_pJ``/``hop_ns_pJ``.

Synaptic events of a tile = its connections per group x the source's rate (1 for the host's
graded frame and for relays, whose payloads are sent every step: an upper bound).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from nircompile import lowered
from nircompile.geometry import block_taps

from . import lava as lavamod
from .bounds import relay_free_bound
from .cost import (RESOURCES, Tiling, consumer_fanout, coupled_lower_bound, lens,
                   lower_bound, max_channel_block, tile_usage)
from .network import TilingView, from_lowered
from .partition import PRODUCER_WEIGHT, NoFit, partition
from .place import Placement, best_placement


@dataclass
class Mapping:
    net: TilingView
    prof: object
    tilings: dict[str, Tiling]
    usage: dict[str, dict]
    bounds: dict[str, dict]
    placement: Placement
    traffic: dict
    perf: dict
    rates: dict
    log: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    lower_bound_cores_unsplit: int = 0   # lower bound of the network before fan-in relays
    coupled: dict[str, dict] = field(default_factory=dict)   # coupled bound per population
    coupled_cores_unsplit: int = 0       # coupled bound of the network before fan-in relays
    any_relays_bound: int | None = 0     # bounds.relay_free_bound: any relay structure
    basis: str = "search"                # which tiling drives cores/chips/perf: lava | search
    lava: dict[str, dict] = field(default_factory=dict)   # lava.partition info per population
    lava_cores: int = 0                  # cores Lava's compiler is predicted to use
    own_best_cores: int = 0              # the project's partitioner under the hardware limits

    @property
    def n_cores(self) -> int:
        return self.placement.n_cores

    @property
    def lower_bound_cores(self) -> int:
        return sum(b["cores"] for b in self.bounds.values())

    @property
    def coupled_lower_bound_cores(self) -> int:
        return sum(b["cores"] for b in self.coupled.values())


def coupled_bounds(net: TilingView, prof) -> dict[str, dict]:
    """:func:`.cost.coupled_lower_bound` of every mapped population of ``net``."""
    cons = net.consumers()
    ncmax = {p.name: max_channel_block(p, prof) for p in net.mapped()}
    return {p.name: coupled_lower_bound(p, cons[p.name], ncmax, prof) for p in net.mapped()}


def _connections(t: Tiling, g) -> np.ndarray:
    """Synapses of every tile of ``t`` in group ``g`` (:mod:`nircompile.geometry`)."""
    C = t.pop.shape[0]
    ty, tx = block_taps(g.ay, t.bh), block_taps(g.ax, t.bw)
    return ((lens(C, t.nc) * g.cin_per_group)[:, None, None] * ty[None, :, None]
            * tx[None, None, :]).astype(np.float64)


def performance(m_net, tilings, pl, tr, rates, prof, timesteps) -> dict:
    n = pl.n_cores
    syn = np.zeros(n)
    neur = np.zeros(n)
    act = np.zeros(n)
    for name, t in tilings.items():
        pop = m_net.pops[name]
        ci, yi, xi = np.indices(t.nb)
        cores = pl.core_of(t, ci, yi, xi)
        C, H, W = pop.shape
        nn = (lens(C, t.nc)[:, None, None] * lens(H, t.bh)[None, :, None]
              * lens(W, t.bw)[None, None, :]).astype(np.float64)
        r = rates.get(name, 1.0)
        neur[cores.ravel()] += nn.ravel()
        act[cores.ravel()] += (nn * r).ravel()
        for g in pop.groups:
            syn[cores.ravel()] += (_connections(t, g) * rates.get(g.src, 1.0)).ravel()
    o = prof.op
    core_ns = (syn * o("synop_ns") + act * o("neuron_active_ns")
               + (neur - act) * o("neuron_inactive_ns") + tr["out_msgs"] * o("spike_in_tile_ns"))
    slow = int(np.argmax(core_ns)) if n else 0
    route = tr["max_route_latency_ns"]
    step_ns = float(core_ns.max() if n else 0) + route + o("barrier_max_ns")
    step_ns_min = float(core_ns.max() if n else 0) + route + o("barrier_min_ns")
    T = tr["totals"]
    msgs = T["within_core"] + T["between_cores"] + T["between_chips"] + T["from_host"]
    e_pj = {"synaptic": float(syn.sum()) * o("synop_pJ"),
            "neuron": float(act.sum()) * o("neuron_active_pJ")
            + float((neur - act).sum()) * o("neuron_inactive_pJ"),
            "spikes": msgs * o("spike_in_tile_pJ"),
            "hops": T["hops_ew"] * o("hop_ew_pJ") + T["hops_ns"] * o("hop_ns_pJ")}
    step_pj = sum(e_pj.values())
    frame_s = step_ns * timesteps * 1e-9
    return {
        "model": "Loihi 1 per-op figures, Davies et al. 2018 (pre-silicon, 0.75 V)",
        "synaptic_events_per_step": float(syn.sum()),
        "neuron_updates_per_step": float(neur.sum()),
        "active_neurons_per_step": float(act.sum()),
        "slowest_core": slow, "slowest_core_ns": float(core_ns.max() if n else 0),
        "route_latency_ns": route, "barrier_ns": [o("barrier_min_ns"), o("barrier_max_ns")],
        "step_time_us": step_ns / 1e3, "step_time_us_min_barrier": step_ns_min / 1e3,
        "timesteps": timesteps, "frame_time_ms": frame_s * 1e3,
        "fps": (1.0 / frame_s) if frame_s else None,
        "energy_per_step_uJ": step_pj / 1e6, "energy_per_frame_uJ": step_pj * timesteps / 1e6,
        "energy_breakdown_per_frame_uJ": {k: v * timesteps / 1e6 for k, v in e_pj.items()},
        "core_ns": core_ns,
    }


def plan(net: TilingView, prof, relays: str = "auto", log=None,
         lam: float = PRODUCER_WEIGHT, own_best: bool = True):
    """``(tilings, basis, lava_info, lava_cores, own_best_cores)``.

    ``basis`` is the profile's ``partitioner``: ``lava`` takes the tiles Lava's compiler is
    predicted to make (:mod:`.lava`); ``search`` takes this project's partitioner under the
    hardware limits (:func:`.partition.partition`, which may add relay populations to
    ``net``). Both core counts are returned (``own_best=False`` skips the search where the
    basis is ``lava``; its count is then 0)."""
    basis = str(getattr(prof, "partitioner", "search") or "search")
    try:
        lava_t, info = lavamod.partition(net, prof)
        lava_cores = sum(t.n_tiles for t in lava_t.values())
    except NoFit as exc:
        lava_t, info, lava_cores = {}, {"_unmappable": {"population": exc.pop,
                                                        "reason": str(exc)}}, 0
        if basis == "lava":
            # Lava is predicted to refuse: this project's partitioner maps it under the same
            # profile (fan-in relays); the target warns (Mapping.lava["_unmappable"])
            info["_unmappable"]["message"] = (
                f"Lava's compiler is predicted not to map {exc.pop}: one neuron needs "
                f"{exc.need:,} {exc.resource.split()[-1]} >= Lava's budget {exc.limit:,}")
            basis = "search"
    if basis == "lava":
        best = 0
        if own_best:
            trial = TilingView(pops=dict(net.pops), outputs=list(net.outputs))
            try:
                best = sum(t.n_tiles for t in partition(trial, prof, relays=relays,
                                                        lam=lam).values())
            except NoFit:
                best = 0
        return lava_t, basis, info, lava_cores, best
    tilings = partition(net, prof, relays=relays, log=log, lam=lam)
    return tilings, basis, info, lava_cores, sum(t.n_tiles for t in tilings.values())


def map_network(net: lowered.Network | TilingView, prof, rates: dict[str, float],
                system: str = "hala-point", timesteps: int = 13, relays: str = "auto",
                lam: float = PRODUCER_WEIGHT) -> Mapping:
    """Partition, place and cost ``net`` (module doc). A lowered network is mapped through a
    fresh tiling view (:func:`.network.from_lowered`); a view passed in gains the relay
    populations the partitioner adds (``Mapping.net`` is the view either way)."""
    t0 = time.perf_counter()
    if isinstance(net, lowered.Network):
        net = from_lowered(net)
    log: list[str] = []
    cons0 = net.consumers()
    lb0 = sum(lower_bound(p, cons0[p.name], prof)["cores"] for p in net.mapped())
    clb0 = sum(b["cores"] for b in coupled_bounds(net, prof).values())
    anyr = relay_free_bound(net, prof)["cores"] if relays != "off" else clb0
    tilings, basis, linfo, lcores, best = plan(net, prof, relays=relays, log=log, lam=lam)
    t1 = time.perf_counter()
    cons, loops = net.consumers(), net.consumers(loops=True)
    usage, bounds = {}, {}
    for name, t in tilings.items():
        pop = net.pops[name]
        usage[name] = tile_usage(t, consumer_fanout(pop, loops[name], tilings, prof), prof)
        bounds[name] = lower_bound(pop, cons[name], prof)
    rates = dict(rates)
    for p in net.pops.values():
        if p.role == "relay":
            rates[p.name] = 1.0
    t2 = time.perf_counter()
    pl, tr = best_placement(net, tilings, prof, system, rates)
    perf = performance(net, tilings, pl, tr, rates, prof, timesteps)
    t3 = time.perf_counter()
    return Mapping(net, prof, tilings, usage, bounds, pl, tr, perf, rates, log,
                   {"partition": t1 - t0, "usage": t2 - t1, "place_traffic_perf": t3 - t2},
                   lb0, coupled_bounds(net, prof), clb0, anyr, basis, linfo, lcores, best)


def cores_over_limits(m: Mapping) -> list[str]:
    """Every (core, resource) over its per-core limit, from the exact usage. With the
    ``lava`` basis the tiles meet Lava's budgets by construction (:mod:`.lava`); the
    hardware model's assumed limits are then not checked against them."""
    if m.basis == "lava":
        return []
    lim = m.prof.limits()
    bad = []
    for name, u in m.usage.items():
        for r in RESOURCES:
            if lim[r] and int(u[r].max()) > lim[r]:
                bad.append(f"{name}: {r} {int(u[r].max()):,} > {lim[r]:,}")
    return bad
