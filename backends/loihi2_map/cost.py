"""Resource cost model: what one tile of a population needs on one core.

A tile is a product of ranges: output channels ``[c0, c1)`` x rows ``[y0, y1)`` x columns
``[x0, x1)`` of one population. Per core (every constant from the chip profile):

* ``neurons`` = channels x rows x columns;
* ``input_axons`` = sum over the population's groups of the source neurons the tile reads:
  (input channels its output channels read) x (input rows in the window) x (input columns).
  For a convolution the window of an ``h``-row tile is ``(h - 1)*s + d*(k - 1) + 1`` rows,
  clipped at the borders (padding taps read nothing); for a transposed convolution it is the
  input rows ``i`` with some tap ``s*i + d*m - p`` inside the tile. Exact, from the tap matrix;
* ``output_axons`` = sum over the neurons of the tile of the number of destination tiles
  (cores) that read the neuron, over every consumer group;
* with ``population_axons`` (Loihi 2 profile), conv, transposed-conv and pool groups send a
  pixel's spikes on one axon with the channel as its atom: input axons count window pixels
  (not pixels x channels) and output axons count, per source pixel of the tile, the
  destination tiles that read any of the tile's channels there. Linear and relay-sum groups
  keep one axon per neuron;
* ``synapse_bits`` = stored weight entries x (``weight_bits`` + ``delay_bits`` if the group has
  a delay + ``synapse_entry_overhead_bits``). Entries: with ``conv_weight_sharing`` a
  convolution stores its kernel slice once per core (tile channels x input channels per
  conv group x kh x kw); otherwise one entry per connection (taps inside the input);
* ``memory_bits`` (profiles with a shared SRAM, Loihi 2) = neurons x ``neuron_state_bits`` +
  synapse_bits + input_axons x ``input_axon_bits`` + output_axons x ``output_axon_bits`` +
  neurons x max group delay x ``dendrite_accumulator_bits``.

All quantities factor into channel x row x column terms per group, so the maximum over the
tiles of a tiling is bounded by the product of per-axis maxima (used by the search) and the
exact per-tile value is cheap (used for the artifact).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from nircompile.geometry import Axis, tap_matrix

from .network import TiledGroup, TiledPopulation

RESOURCES = ("neurons", "input_axons", "output_axons", "synapse_bits", "memory_bits")

#: group kinds that use population axons where the profile has ``population_axons``
POPULATION_KINDS = ("conv", "convt", "pool")


def pop_axons(g: TiledGroup, prof) -> bool:
    """Whether ``g``'s spikes travel on population axons (one axon per source pixel, the
    channel as its atom) rather than one axon per source neuron."""
    return bool(getattr(prof, "population_axons", False)) and g.kind in POPULATION_KINDS


def axon_channels(g: TiledGroup, prof) -> int:
    """Input axons one source pixel of ``g`` takes in a tile that reads all of it."""
    return 1 if pop_axons(g, prof) else g.c_in


def starts(n: int, b: int) -> np.ndarray:
    return np.arange(0, n, b)


def lens(n: int, b: int) -> np.ndarray:
    s = starts(n, b)
    return np.minimum(s + b, n) - s


@lru_cache(maxsize=65536)
def axis_stats(ax: Axis, b: int) -> tuple[np.ndarray, np.ndarray]:
    """For output blocks of size ``b``: (input window size, tap count) per block."""
    T = tap_matrix(ax)
    R = np.add.reduceat(T, starts(ax.n_out, b), axis=0)
    return (R > 0).sum(1), R.sum(1)


@lru_cache(maxsize=65536)
def block_fanout(ax: Axis, b: int) -> np.ndarray:
    """For destination blocks of size ``b``: per input index, how many blocks read it."""
    T = tap_matrix(ax)
    R = np.add.reduceat(T, starts(ax.n_out, b), axis=0)
    return (R > 0).sum(0)


def chan_stats(g: TiledGroup, nc: int) -> np.ndarray:
    """Input channels read by each destination channel block of size ``nc``."""
    opg = g.c_out // g.conv_groups
    s = starts(g.c_out, nc)
    e = np.minimum(s + nc, g.c_out)
    return ((e - 1) // opg - s // opg + 1) * g.cin_per_group


def chan_fanout(g: TiledGroup, nc: int) -> np.ndarray:
    """Per source channel of the group (``c_in`` of them): destination blocks reading it."""
    opg = g.c_out // g.conv_groups
    j = np.arange(g.c_in) // g.cin_per_group
    return ((j + 1) * opg - 1) // nc - (j * opg) // nc + 1


def axon_chan_stats(g: TiledGroup, nc: int, prof) -> np.ndarray:
    """Per destination channel block of size ``nc``: input axons per window pixel."""
    c = chan_stats(g, nc)
    return np.ones_like(c) if pop_axons(g, prof) else c


class ChanFan:
    """Output axons toward one consumer group, channel factor: per source channel block of
    size ``nc`` (over the source population's ``C`` channels), the destination tiles at one
    pixel that need an axon from the block. Per neuron (discrete axons): summed over the
    block's channels. Population axons: the destination channel blocks that read any
    channel of the block (one axon per pixel and destination tile)."""

    def __init__(self, g: TiledGroup, dst_nc: int, C: int, population: bool):
        self.g, self.dst_nc, self.C, self.population = g, int(dst_nc), int(C), population
        if not population:
            self.fc = np.zeros(C, np.int64)
            self.fc[g.src_c0:g.src_c1] = chan_fanout(g, dst_nc)

    def blocks(self, nc: int) -> np.ndarray:
        if not self.population:
            return block_sums(self.fc, nc)
        g = self.g
        s = starts(self.C, nc)
        e = np.minimum(s + nc, self.C)
        a = np.maximum(s, g.src_c0) - g.src_c0
        b = np.minimum(e, g.src_c1) - g.src_c0
        ok = a < b
        opg, ipg = g.c_out // g.conv_groups, g.cin_per_group
        lo = (a // ipg) * opg
        hi = ((np.maximum(b, 1) - 1) // ipg + 1) * opg
        n = (hi - 1) // self.dst_nc - lo // self.dst_nc + 1
        return np.where(ok, n, 0).astype(np.int64)


def entry_bits(g: TiledGroup, prof) -> int:
    return int(prof.weight_bits + (prof.delay_bits if g.delay else 0)
               + prof.synapse_entry_overhead_bits)


def block_sums(v: np.ndarray, b: int) -> np.ndarray:
    return np.add.reduceat(v, starts(len(v), b))


class Tiling:
    """A population cut into ``nc`` channels x ``bh`` rows x ``bw`` columns blocks."""

    def __init__(self, pop: TiledPopulation, nc: int, bh: int, bw: int):
        self.pop, self.nc, self.bh, self.bw = pop, int(nc), int(bh), int(bw)
        C, H, W = pop.shape
        self.nb = (-(-C // nc), -(-H // bh), -(-W // bw))

    @property
    def n_tiles(self) -> int:
        return self.nb[0] * self.nb[1] * self.nb[2]

    def tiles(self):
        """Tiles in placement order: spatial raster (rows, then columns), channels fastest.
        Yields ``(ci, yi, xi), (c0, c1, y0, y1, x0, x1)``."""
        C, H, W = self.pop.shape
        for yi in range(self.nb[1]):
            for xi in range(self.nb[2]):
                for ci in range(self.nb[0]):
                    yield (ci, yi, xi), (ci * self.nc, min(C, (ci + 1) * self.nc),
                                         yi * self.bh, min(H, (yi + 1) * self.bh),
                                         xi * self.bw, min(W, (xi + 1) * self.bw))


def consumer_fanout(pop: TiledPopulation, consumers, tilings, prof) -> list[tuple]:
    """Per consumer group reading ``pop``: (:class:`ChanFan`, row, column fan-out count
    vectors over ``pop``'s own rows and columns)."""
    C, H, W = pop.shape
    res = []
    for qname, g in consumers:
        t = tilings[qname]
        fc = ChanFan(g, t.nc, C, pop_axons(g, prof))
        res.append((fc, block_fanout(g.ay, t.bh).astype(np.int64),
                    block_fanout(g.ax, t.bw).astype(np.int64)))
    return res


def tile_usage(t: Tiling, fanouts, prof) -> dict[str, np.ndarray]:
    """Exact usage of every tile of ``t``: arrays of shape ``nb`` (channel, row, col block)."""
    pop = t.pop
    C, H, W = pop.shape
    lc, ly, lx = lens(C, t.nc), lens(H, t.bh), lens(W, t.bw)
    outer = lambda a, b, c: (np.asarray(a, np.int64)[:, None, None]  # noqa: E731
                             * np.asarray(b, np.int64)[None, :, None]
                             * np.asarray(c, np.int64)[None, None, :])
    neurons = outer(lc, ly, lx)
    in_ax = np.zeros(t.nb, np.int64)
    syn = np.zeros(t.nb, np.int64)
    conns = np.zeros(t.nb, np.int64)
    for g in pop.groups:
        wy, ty = axis_stats(g.ay, t.bh)
        wx, tx = axis_stats(g.ax, t.bw)
        in_ax += outer(axon_chan_stats(g, t.nc, prof), wy, wx)
        c = outer(lc * g.cin_per_group, ty, tx)
        conns += c
        if prof.conv_weight_sharing:
            stored = np.broadcast_to((lc * g.cin_per_group * g.ay.k * g.ax.k)[:, None, None],
                                     t.nb)
        else:
            stored = c
        syn += stored * entry_bits(g, prof)
    out_ax = np.zeros(t.nb, np.int64)
    for fc, fy, fx in fanouts:
        out_ax += outer(fc.blocks(t.nc), block_sums(fy, t.bh), block_sums(fx, t.bw))
    maxd = max((g.delay for g in pop.groups), default=0)
    mem = (neurons * prof.neuron_state_bits + syn + in_ax * prof.input_axon_bits
           + out_ax * prof.output_axon_bits + neurons * maxd * prof.dendrite_accumulator_bits)
    return {"neurons": neurons, "input_axons": in_ax, "output_axons": out_ax,
            "synapse_bits": syn, "memory_bits": mem, "connections": conns}


def lower_bound(pop: TiledPopulation, consumers, prof) -> dict:
    """Per resource: total demand of the population and ``demand / per-core capacity``;
    ``cores`` = ceil of the maximum (no tiling can use fewer cores)."""
    C, H, W = pop.shape
    n = pop.neurons
    in_ax = syn = 0
    for g in pop.groups:
        uy = int((tap_matrix(g.ay).sum(0) > 0).sum())
        ux = int((tap_matrix(g.ax).sum(0) > 0).sum())
        in_ax += axon_channels(g, prof) * uy * ux
        if prof.conv_weight_sharing:
            syn += g.c_out * g.cin_per_group * g.ay.k * g.ax.k * entry_bits(g, prof)
        else:
            ty = int(tap_matrix(g.ay).sum())
            tx = int(tap_matrix(g.ax).sum())
            syn += g.c_out * g.cin_per_group * ty * tx * entry_bits(g, prof)
    out_ax = 0
    for _, g in consumers:
        uy = int((tap_matrix(g.ay).sum(0) > 0).sum())
        ux = int((tap_matrix(g.ax).sum(0) > 0).sum())
        out_ax += axon_channels(g, prof) * uy * ux
    maxd = max((g.delay for g in pop.groups), default=0)
    mem = (n * prof.neuron_state_bits + syn + in_ax * prof.input_axon_bits
           + out_ax * prof.output_axon_bits + n * maxd * prof.dendrite_accumulator_bits)
    demand = {"neurons": n, "input_axons": in_ax, "output_axons": out_ax,
              "synapse_bits": syn, "memory_bits": mem}
    lim = prof.limits()
    ratio = {r: demand[r] / lim[r] for r in RESOURCES if lim[r]}
    binding = max(ratio, key=ratio.get)
    return {"demand": demand, "per_core_ratio": ratio, "binding": binding,
            "cores": max(1, int(np.ceil(ratio[binding] - 1e-12)))}


def max_channel_block(pop: TiledPopulation, prof) -> int:
    """The most output channels any tile of ``pop`` that fits one core can hold: a one-pixel
    tile where its input windows are smallest (neurons, synapse memory, input axons; output
    axons are left out, so this is an upper bound). 0 when not even one channel fits."""
    C = pop.shape[0]
    lim = prof.limits()
    nc = np.arange(1, C + 1, dtype=np.int64)
    syn = np.zeros(C, np.int64)
    in_ax = np.zeros(C, np.int64)
    for g in pop.groups:
        wy, ty = axis_stats(g.ay, 1)
        wx, tx = axis_stats(g.ax, 1)
        inch = np.array([axon_chan_stats(g, int(n), prof).min() for n in nc], np.int64)
        in_ax += inch * int(wy.min()) * int(wx.min())
        per = g.ay.k * g.ax.k if prof.conv_weight_sharing else int(ty.min()) * int(tx.min())
        syn += nc * g.cin_per_group * per * entry_bits(g, prof)
    ok = nc <= lim["neurons"]
    if lim["synapse_bits"]:
        ok &= syn <= lim["synapse_bits"]
    if lim["input_axons"]:
        ok &= in_ax <= lim["input_axons"]
    if lim["memory_bits"]:
        ok &= (nc * prof.neuron_state_bits + syn + in_ax * prof.input_axon_bits) \
            <= lim["memory_bits"]
    return int(nc[ok].max()) if ok.any() else 0


def coupled_lower_bound(pop: TiledPopulation, consumers, ncmax: dict[str, int], prof) -> dict:
    """:func:`lower_bound` with the replication no tiling avoids (see ``docs/mapping.md``):
    a tile holds at most ``ncmax`` output channels (:func:`max_channel_block`), so at any
    output pixel the ``opg`` channels that read one input channel span at least
    ``ceil(opg / ncmax)`` tiles. Hence every source neuron read by a consumer needs that
    many output axons, and every input the population reads needs that many input axons
    (one per tile whose window holds it). Valid for any tiling of this network."""
    base = lower_bound(pop, consumers, prof)
    d = dict(base["demand"])
    in_ax = 0
    for g in pop.groups:
        opg = g.c_out // g.conv_groups
        uy = int((tap_matrix(g.ay).sum(0) > 0).sum())
        ux = int((tap_matrix(g.ax).sum(0) > 0).sum())
        in_ax += axon_channels(g, prof) * uy * ux * -(-opg // max(1, ncmax[pop.name]))
    out_ax = 0
    for qname, g in consumers:
        opg = g.c_out // g.conv_groups
        uy = int((tap_matrix(g.ay).sum(0) > 0).sum())
        ux = int((tap_matrix(g.ax).sum(0) > 0).sum())
        out_ax += axon_channels(g, prof) * uy * ux * -(-opg // max(1, ncmax[qname]))
    d["input_axons"] = max(d["input_axons"], in_ax)
    d["output_axons"] = max(d["output_axons"], out_ax)
    maxd = max((g.delay for g in pop.groups), default=0)
    n = pop.neurons
    d["memory_bits"] = (n * prof.neuron_state_bits + d["synapse_bits"]
                        + d["input_axons"] * prof.input_axon_bits
                        + d["output_axons"] * prof.output_axon_bits
                        + n * maxd * prof.dendrite_accumulator_bits)
    lim = prof.limits()
    ratio = {r: d[r] / lim[r] for r in RESOURCES if lim[r]}
    binding = max(ratio, key=ratio.get)
    return {"demand": d, "per_core_ratio": ratio, "binding": binding,
            "cores": max(1, int(np.ceil(ratio[binding] - 1e-12)))}
