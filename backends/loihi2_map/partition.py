"""Partitioning: cut every population into tiles that fit one core, with as few cores as
possible.

Search space per population ``(C, H, W)``: channel blocks ``nc``, row blocks ``bh``, column
blocks ``bw``, each over the sizes ``ceil(n / k)`` (the only sizes that give distinct block
counts). For every combination the per-core usage is bounded by the product of per-axis maxima
(:mod:`.cost`; output axons exactly over the channel blocks); the feasible combination with the
lowest objective wins: tiles plus ``lam`` x the output axons it makes its producers need, in
cores (:func:`choose_tiling`), ties broken by fewer tiles, the fewest input axons in total
(less halo, less traffic), then by larger channel blocks. Populations are cut in reverse
topological order so that a population's output-axon need (which depends on how its consumers
are cut) is known when it is cut. Every chosen tiling is then checked tile by tile with the
exact usage.
"""

from __future__ import annotations

import copy

import numpy as np

from .cost import (ChanFan, Tiling, block_fanout, axis_stats, axon_chan_stats, block_sums, chan_fanout,
                   consumer_fanout, entry_bits, lower_bound, max_channel_block, pop_axons)
from .fanin import split_population
from .network import TilingView, TiledPopulation


def _cands(n: int) -> np.ndarray:
    return np.array(sorted({-(-n // k) for k in range(1, n + 1)}), np.int64)


def _winmax(v: np.ndarray, b: int) -> int:
    return int(block_sums(v, b).max())


class NoFit(Exception):
    """Even a single neuron's tile exceeds a per-core limit (``resource``, ``need``)."""

    def __init__(self, pop: str, resource: str, need: int, limit: int):
        self.pop, self.resource, self.need, self.limit = pop, resource, need, limit
        super().__init__(f"{pop}: one-neuron tile needs {need:,} {resource} > {limit:,}")


def _out_axon_bound(fanouts, ncs, bhs, bws, loops=(), C: int = 0, prof=None) -> np.ndarray:
    """Upper bound of the output axons of every tile, per (nc, bh, bw) candidate: exact over
    the channel blocks (consumers that read disjoint channel ranges, such as fan-in relays,
    do not add up), the per-axis maximum over rows and columns of each consumer. ``loops``:
    the population's recurrent groups (it reads itself), whose destination tiles are the
    candidate tiling's own: their fan-out is counted per candidate (``C`` channels)."""
    out = np.zeros((len(ncs), len(bhs), len(bws)), np.int64)
    if not fanouts and not loops:
        return out
    sp = []
    for fc, fy, fx in fanouts:
        my = np.array([_winmax(fy, int(b)) for b in bhs], np.int64)
        mx = np.array([_winmax(fx, int(b)) for b in bws], np.int64)
        sp.append(my[:, None] * mx[None, :])
    sl = []
    for g in loops:
        my = np.array([_winmax(block_fanout(g.ay, int(b)), int(b)) for b in bhs], np.int64)
        mx = np.array([_winmax(block_fanout(g.ax, int(b)), int(b)) for b in bws], np.int64)
        sl.append((g, my[:, None] * mx[None, :]))
    for i, n in enumerate(ncs):
        acc = None
        terms = [(fc.blocks(int(n)), s2) for (fc, _, _), s2 in zip(fanouts, sp)]
        terms += [(ChanFan(g, int(n), C, pop_axons(g, prof)).blocks(int(n)), s2)
                  for g, s2 in sl]
        for bs, s2 in terms:
            if not bs.any():
                continue
            term = bs[:, None, None] * s2[None]
            acc = term if acc is None else acc + term
        if acc is not None:
            out[i] = acc.max(0)
    return out


def induced_out_axons(g, ncs, bhs, bws, prof) -> np.ndarray:
    """Output-axon entries a tiling of the reading population adds to ``g``'s source, per
    (nc, bh, bw) candidate: every source neuron needs one entry per tile that reads it, and
    the count factorises, ``sum_c fc * sum_y fy * sum_x fx``. With population axons every
    source pixel needs one per reading tile; the source's own channel blocks are not known
    yet, so the channel factor is that of one source block (the reader's channel blocks)."""
    if pop_axons(g, prof):
        sc = np.array([-(-g.c_out // int(n)) for n in ncs], np.int64)
    else:
        sc = np.array([int(chan_fanout(g, int(n)).sum()) for n in ncs], np.int64)
    sy = np.array([int(block_fanout(g.ay, int(b)).sum()) for b in bhs], np.int64)
    sx = np.array([int(block_fanout(g.ax, int(b)).sum()) for b in bws], np.int64)
    return sc[:, None, None] * sy[None, :, None] * sx[None, None, :]


def choose_tiling(pop: TiledPopulation, fanouts, prof, lam: float = 0.0,
                  mapped_sources=frozenset()) -> Tiling:
    """Exhaustive search over (nc, bh, bw), vectorised over all combinations at once.

    Objective: tiles + ``lam`` x (output-axon entries the tiling makes its mapped sources
    need) / (output axons per core). With ``lam = 0`` the fewest tiles win; ``lam > 0``
    prefers coarser channel blocks and larger tiles that keep the producers' fan-out, and
    so their core count, down (the producers are cut after their consumers)."""
    C, H, W = pop.shape
    lim = prof.limits()
    ncs, bhs, bws = _cands(C), _cands(H), _cands(W)
    n_tiles = ((-(-C // ncs))[:, None, None] * (-(-H // bhs))[None, :, None]
               * (-(-W // bws))[None, None, :])
    NC, BH, BW = ncs[:, None, None], bhs[None, :, None], bws[None, None, :]
    neurons = NC * BH * BW
    in_ax = np.zeros(n_tiles.shape, np.int64)
    syn = np.zeros(n_tiles.shape, np.int64)
    for g in pop.groups:
        inch = np.array([axon_chan_stats(g, int(n), prof).max() for n in ncs], np.int64)
        sy = [axis_stats(g.ay, int(b)) for b in bhs]
        sx = [axis_stats(g.ax, int(b)) for b in bws]
        wy = np.array([int(w.max()) for w, _ in sy], np.int64)
        wx = np.array([int(w.max()) for w, _ in sx], np.int64)
        in_ax += inch[:, None, None] * wy[None, :, None] * wx[None, None, :]
        eb = entry_bits(g, prof)
        if prof.conv_weight_sharing:
            syn += (ncs * g.cin_per_group * g.ay.k * g.ax.k * eb)[:, None, None]
        else:
            ty = np.array([int(t.max()) for _, t in sy], np.int64)
            tx = np.array([int(t.max()) for _, t in sx], np.int64)
            syn += ((ncs * g.cin_per_group * eb)[:, None, None] * ty[None, :, None]
                    * tx[None, None, :])
    loops = [g for g in pop.groups if g.src == pop.name]    # recurrent: reads itself
    out_ax = _out_axon_bound(fanouts, ncs, bhs, bws, loops, C, prof)
    maxd = max((g.delay for g in pop.groups), default=0)
    ok = neurons <= lim["neurons"]
    for r, v in (("input_axons", in_ax), ("output_axons", out_ax), ("synapse_bits", syn)):
        if lim[r]:
            ok &= v <= lim[r]
    if lim["memory_bits"]:
        mem = (neurons * prof.neuron_state_bits + syn + in_ax * prof.input_axon_bits
               + out_ax * prof.output_axon_bits
               + neurons * maxd * prof.dendrite_accumulator_bits)
        ok &= mem <= lim["memory_bits"]
    if not ok.any():
        for r, v in (("neurons", neurons), ("input_axons", in_ax), ("output_axons", out_ax),
                     ("synapse_bits", syn)):
            if lim[r] and int(v[0, 0, 0]) > lim[r]:
                raise NoFit(pop.name, r, int(v[0, 0, 0]), lim[r])
        raise NoFit(pop.name, "memory_bits", 0, lim["memory_bits"] or 0)
    cost = n_tiles.astype(np.float64)
    if lam and lim["output_axons"]:
        for g in pop.groups:
            if g.src in mapped_sources:
                induced = induced_out_axons(g, ncs, bhs, bws, prof)
                cost = cost + lam * induced / lim["output_axons"]
    idx = np.nonzero(ok.ravel())[0]
    nt = n_tiles.ravel()[idx]
    cv = cost.ravel()[idx]
    ia = nt * in_ax.ravel()[idx]
    ncv = np.broadcast_to(NC, n_tiles.shape).ravel()[idx]
    bwv = np.broadcast_to(BW, n_tiles.shape).ravel()[idx]
    i = idx[np.lexsort((-bwv, -ncv, ia, nt, cv))[0]]
    ci, yi, xi = np.unravel_index(i, n_tiles.shape)
    return Tiling(pop, int(ncs[ci]), int(bhs[yi]), int(bws[xi]))


RELAY_K = (2, 3, 4, 6, 8, 12, 16, 24, 32)
PRODUCER_WEIGHT = 2.0   # default lam (best of 0..6 on the full-width detector, docs/mapping.md)


def _objective(new: dict[str, Tiling], lam: float, mapped, prof) -> float:
    """Tiles of ``new`` plus ``lam`` x the output axons they make the populations outside
    ``new`` need, in cores (see :func:`choose_tiling`)."""
    cost = float(sum(t.n_tiles for t in new.values()))
    A = prof.limits()["output_axons"]
    if not lam or not A:
        return cost
    for t in new.values():
        for g in t.pop.groups:
            if g.src in mapped and g.src not in new:
                induced = induced_out_axons(g, [t.nc], [t.bh], [t.bw], prof)
                cost += lam * float(induced[0, 0, 0]) / A
    return cost


def _try_split(net: TilingView, name: str, K: int, fan, tilings, prof, relay_all=False,
               lam: float = 0.0):
    """Tile ``name`` split into ``K`` input-channel parts: (objective, trial network,
    tilings of ``name`` and its relays)."""
    pops = dict(net.pops)
    pops[name] = copy.copy(net.pops[name])
    pops[name].groups = list(pops[name].groups)
    trial = TilingView(pops=pops, outputs=net.outputs)
    cmax = max((g.c_in for g in pops[name].groups if g.conv_groups == 1), default=0)
    if cmax < 2:
        return None
    relays = split_population(trial, name, -(-cmax // K), relay_all)
    if not relays:
        return None
    cons = trial.consumers()
    src = frozenset(p.name for p in trial.mapped())
    new = {name: choose_tiling(trial.pops[name], fan, prof, lam, src)}
    tl = dict(tilings)
    tl.update(new)
    for r in relays:
        fan_r = consumer_fanout(trial.pops[r], cons[r], tl, prof)
        new[r] = choose_tiling(trial.pops[r], fan_r, prof, lam, src)
    return _objective(new, lam, src, prof), trial, new


def partition(net: TilingView, prof, relays: str = "auto", log=None,
              lam: float = PRODUCER_WEIGHT) -> dict[str, Tiling]:
    """Tilings of every mapped population (reverse topological order, see module doc).

    ``relays``: ``auto`` splits fan-in with graded relays where the smallest tile does not fit
    and, on chips with graded spikes, wherever it lowers the population's core count by more
    than 10 %; ``needed`` only where the smallest tile does not fit; ``off`` never (a
    population that cannot fit raises :class:`NoFit`). ``net`` gains the relay populations.
    """
    tilings: dict[str, Tiling] = {}
    graded = (prof.graded_payload_bits or 0) > 0
    for name in [p.name for p in reversed(net.mapped())]:
        pop = net.pops[name]
        cons = net.consumers()
        fan = consumer_fanout(pop, cons[name], tilings, prof)
        mapped = frozenset(p.name for p in net.mapped())
        try:
            t = choose_tiling(pop, fan, prof, lam, mapped)
        except NoFit:
            if relays == "off" or pop.role != "lif":
                raise
            t = None
        best = (_objective({name: t}, lam, mapped, prof) if t else None, None,
                {name: t} if t else None)
        # relays pay off where tiles are far above the bound, or (lam > 0) where the weights
        # force several channel blocks, whose fan-out the producers pay for
        want = pop.role == "lif" and relays != "off" and (
            t is None or (relays == "auto" and graded and (
                t.n_tiles > 1.5 * lower_bound(pop, cons[name], prof)["cores"]
                or (lam and max_channel_block(pop, prof) < pop.shape[0]))))
        if want:
            for K, rall in [(k, False) for k in RELAY_K]:
                try:
                    r = _try_split(net, name, K, fan, tilings, prof, rall, lam)
                except NoFit:
                    continue
                if r and (best[0] is None or r[0] < 0.9 * best[0]):
                    best = r
        if best[0] is None:
            raise NoFit(name, "input_axons", 0, prof.input_axons_per_core)
        if best[1] is not None:
            net.pops = best[1].pops
            if log is not None:
                n_new = sum(x.n_tiles for x in best[2].values())
                log.append(f"{name}: fan-in split into {len(best[2]) - 1} graded relays "
                           f"({n_new:,} cores{'' if t is None else f' instead of {t.n_tiles:,}'})")
        tilings.update(best[2])
    order = [p.name for p in net.mapped()]
    return {n: tilings[n] for n in order}
