"""Partitioning: cut every population into tiles that fit one core, with as few cores as
possible.

Search space per population ``(C, H, W)``: channel blocks ``nc``, row blocks ``bh``, column
blocks ``bw``, each over the sizes ``ceil(n / k)`` (the only sizes that give distinct block
counts). For every combination the per-core usage is bounded by the product of per-axis maxima
(:mod:`.cost`); the feasible combination with the fewest tiles wins, ties broken by the fewest
input axons in total (less halo, less traffic), then by larger channel blocks. Populations are
cut in reverse topological order so that a population's output-axon need (which depends on how
its consumers are cut) is known when it is cut. Every chosen tiling is then checked tile by tile
with the exact usage.
"""

from __future__ import annotations

import numpy as np

from nircompile.errors import UserError

from .cost import (RESOURCES, Tiling, axis_fanout, axis_stats, block_sums, chan_fanout,
                   chan_stats, consumer_fanout, entry_bits, lower_bound, tile_usage)
from .network import Network, Population


def _cands(n: int) -> np.ndarray:
    return np.array(sorted({-(-n // k) for k in range(1, n + 1)}), np.int64)


def _winmax(v: np.ndarray, b: int) -> int:
    return int(block_sums(v, b).max())


class NoFit(Exception):
    """Even a single neuron's tile exceeds a per-core limit (``resource``, ``need``)."""

    def __init__(self, pop: str, resource: str, need: int, limit: int):
        self.pop, self.resource, self.need, self.limit = pop, resource, need, limit
        super().__init__(f"{pop}: one-neuron tile needs {need:,} {resource} > {limit:,}")


def _bound(pop, fanouts, prof, ncs, bh, bw) -> dict[str, np.ndarray | int]:
    """Upper bound of per-tile usage for channel blocks ``ncs`` (vector) and ``bh`` x ``bw``."""
    ncs = np.asarray(ncs, np.int64)
    neurons = ncs * bh * bw
    in_ax = np.zeros_like(ncs)
    syn = np.zeros_like(ncs)
    for g in pop.groups:
        wy, ty = axis_stats(g.ay, bh)
        wx, tx = axis_stats(g.ax, bw)
        inch = np.array([chan_stats(g, int(n)).max() for n in ncs], np.int64)
        in_ax = in_ax + inch * int(wy.max()) * int(wx.max())
        if prof.conv_weights_shared:
            stored = ncs * g.cin_per_group * g.ay.k * g.ax.k
        else:
            stored = ncs * g.cin_per_group * int(ty.max()) * int(tx.max())
        syn = syn + stored * entry_bits(g, prof)
    out_ax = np.zeros_like(ncs)
    for fc, fy, fx in fanouts:
        fcm = np.array([_winmax(fc, int(n)) for n in ncs], np.int64)
        out_ax = out_ax + fcm * _winmax(fy, bh) * _winmax(fx, bw)
    maxd = max((g.delay for g in pop.groups), default=0)
    mem = (neurons * prof.neuron_state_bits + syn + in_ax * prof.input_axon_bits
           + out_ax * prof.output_axon_bits + neurons * maxd * prof.dendrite_accumulator_bits)
    return {"neurons": neurons, "input_axons": in_ax, "output_axons": out_ax,
            "synapse_bits": syn, "memory_bits": mem}


def choose_tiling(pop: Population, fanouts, prof) -> Tiling:
    """Exhaustive search over (nc, bh, bw), vectorised over all combinations at once."""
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
        inch = np.array([chan_stats(g, int(n)).max() for n in ncs], np.int64)
        sy = [axis_stats(g.ay, int(b)) for b in bhs]
        sx = [axis_stats(g.ax, int(b)) for b in bws]
        wy = np.array([int(w.max()) for w, _ in sy], np.int64)
        wx = np.array([int(w.max()) for w, _ in sx], np.int64)
        in_ax += inch[:, None, None] * wy[None, :, None] * wx[None, None, :]
        eb = entry_bits(g, prof)
        if prof.conv_weights_shared:
            syn += (ncs * g.cin_per_group * g.ay.k * g.ax.k * eb)[:, None, None]
        else:
            ty = np.array([int(t.max()) for _, t in sy], np.int64)
            tx = np.array([int(t.max()) for _, t in sx], np.int64)
            syn += ((ncs * g.cin_per_group * eb)[:, None, None] * ty[None, :, None]
                    * tx[None, None, :])
    out_ax = np.zeros(n_tiles.shape, np.int64)
    for fc, fy, fx in fanouts:
        mc = np.array([_winmax(fc, int(n)) for n in ncs], np.int64)
        my = np.array([_winmax(fy, int(b)) for b in bhs], np.int64)
        mx = np.array([_winmax(fx, int(b)) for b in bws], np.int64)
        out_ax += mc[:, None, None] * my[None, :, None] * mx[None, None, :]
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
    idx = np.nonzero(ok.ravel())[0]
    nt = n_tiles.ravel()[idx]
    ia = nt * in_ax.ravel()[idx]
    ncv = np.broadcast_to(NC, n_tiles.shape).ravel()[idx]
    bwv = np.broadcast_to(BW, n_tiles.shape).ravel()[idx]
    i = idx[np.lexsort((-bwv, -ncv, ia, nt))[0]]
    ci, yi, xi = np.unravel_index(i, n_tiles.shape)
    return Tiling(pop, int(ncs[ci]), int(bhs[yi]), int(bws[xi]))


RELAY_K = (2, 3, 4, 6, 8, 12, 16, 24, 32)


def _try_split(net: Network, name: str, K: int, fan, tilings, prof, relay_all=False):
    """Tile ``name`` split into ``K`` input-channel parts: (cores, trial network, tilings)."""
    import copy as _copy

    from .fanin import split_population
    pops = dict(net.pops)
    pops[name] = _copy.copy(net.pops[name])
    pops[name].groups = list(pops[name].groups)
    trial = Network(pops=pops, outputs=net.outputs, source=net.source)
    cmax = max((g.c_in for g in pops[name].groups if g.conv_groups == 1), default=0)
    if cmax < 2:
        return None
    relays = split_population(trial, name, -(-cmax // K), relay_all)
    if not relays:
        return None
    cons = trial.consumers()
    new = {name: choose_tiling(trial.pops[name], fan, prof)}
    tl = dict(tilings)
    tl.update(new)
    for r in relays:
        new[r] = choose_tiling(trial.pops[r], consumer_fanout(trial.pops[r], cons[r], tl), prof)
    return sum(t.n_tiles for t in new.values()), trial, new


def partition(net: Network, prof, relays: str = "auto", log=None) -> dict[str, Tiling]:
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
        fan = consumer_fanout(pop, cons[name], tilings)
        try:
            t = choose_tiling(pop, fan, prof)
        except NoFit:
            if relays == "off" or pop.role != "lif":
                raise
            t = None
        best = (t.n_tiles if t else None, None, {name: t} if t else None)
        want = pop.role == "lif" and relays != "off" and (
            t is None or (relays == "auto" and graded
                          and t.n_tiles > 1.5 * lower_bound(pop, cons[name], prof)["cores"]))
        if want:
            for K, rall in [(k, False) for k in RELAY_K]:
                try:
                    r = _try_split(net, name, K, fan, tilings, prof, rall)
                except NoFit:
                    continue
                if r and (best[0] is None or r[0] < 0.9 * best[0]):
                    best = r
        if best[0] is None:
            raise NoFit(name, "input_axons", 0, prof.input_axons_per_core)
        if best[1] is not None:
            net.pops = best[1].pops
            if log is not None:
                log.append(f"{name}: fan-in split into {len(best[2]) - 1} graded relays "
                           f"({best[0]:,} cores{'' if t is None else f' instead of {t.n_tiles:,}'})")
        tilings.update(best[2])
    order = [p.name for p in net.mapped()]
    return {n: tilings[n] for n in order}


def usage_and_bounds(net: Network, tilings: dict[str, Tiling], prof) -> dict[str, dict]:
    """Per population: exact tile usage arrays, the lower bound, and the checks."""
    cons = net.consumers()
    lim = prof.limits()
    res = {}
    for name, t in tilings.items():
        pop = net.pops[name]
        u = tile_usage(t, consumer_fanout(pop, cons[name], tilings), prof)
        lb = lower_bound(pop, cons[name], prof)
        over = [f"{name}: a tile needs {int(u[r].max()):,} {r} > {lim[r]:,}"
                for r in RESOURCES if lim[r] and int(u[r].max()) > lim[r]]
        if over:
            raise UserError("; ".join(over) + " (internal: bound and exact usage disagree)")
        res[name] = {"usage": u, "lower_bound": lb}
    return res
