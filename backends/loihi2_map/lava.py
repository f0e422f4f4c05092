"""Predict the tiles Lava's Loihi 2 compiler makes (the ``lava`` partitioner).

Lava's compiler (the partitioner behind ``Loihi2HwCfg``, not public) prints its per-core
distribution in the lava-dl notebooks (repository ``lava-nc/lava-dl``,
``tutorials/lava/lib/dl/netx/``: ``pilotnet_snn/benchmark.ipynb``,
``pilotnet_sdnn/benchmark.ipynb``, ``yolo_kp/run.ipynb``, ``oxford/run.ipynb``,
``mnist/run.ipynb``). Read together, the tables and the partitioner's log lines show a cost
database of per-core budgets and a partitioner that splits a layer until no budget is
violated; this module reproduces that. The budgets are profile constants
(``lava_*`` in ``nircompile/profiles/loihi2.json``, each with the table it was measured from).

Per layer (one neuron group; Lava gave every layer its own cores in all five tables):

* **Dense** layers (every synapse group a ``Linear``): the neurons are cut into ``k`` equal
  parts, starting at ``k = 1``; while a part violates a budget, ``k`` is multiplied by
  ``floor(max ratio) + 1`` (the log's ``Final max_ratio``: PilotNet's 2,560 -> 100 layer
  went 1 -> 6 -> 12 cores on synapse-memory ratios 5.12 and 1.07; MNIST's 784 -> 128 layer
  1 -> 3 on 2.03).
* **Convolutional** layers: the tile starts as the whole layer with its width rounded up to
  a power of two (PilotNet's 20-wide conv5 was cut to 16 + 4 columns, so 32 columns were
  costed); output channels are halved while the kernel slice overflows synaptic memory
  (YOLO-KP's 3x3 layers over 256 input channels hold 64 output channels per core); then
  width, then height, then channels are halved (ceil) until the tile fits. Lava's own tile
  shapes differ in the split between width and height, not in the core counts of any table
  (``benchmarks/map_vs_lava.py`` prints both).
* A budget is strict: a tile exactly at it is split again (PilotNet conv4 and conv5 tiles of
  16 x 4 x 64 and 32 x 2 x 64 = 4,096 neurons were halved to 2,048).

Per-tile costs, in Lava's units:

* neurons = tile width (power of two) x height x channels;
* synapse memory units = sum over groups of weight rows x units per row, a weight row being
  one (input channel, kernel tap) or one dense input; a row of ``n`` output neurons costs
  ``ceil(n x u)``, ``u`` = ``lava_dense_units_per_synapse`` for dense groups and
  ``lava_conv_units_per_weight`` for convolutions and pools (both depend on the trained
  weights in Lava, which compresses them; the constants are fits to the tables);
* input axons = the dense group's inputs (PilotNet's dense layer: 2,560 AxonIn), 1 per
  convolutional group (Lava's conv cores show 1-2 AxonIn);
* axon-map entries = one per neuron of the tile read by a dense group (Lava: 1,280 entries
  for PilotNet conv5's 2,048-neuron tiles feeding 12 dense cores, so not one per destination
  core), and per pixel one per destination tile reading it through a conv or pool group
  (the population-axon estimate, 0.6-1.1x Lava's AxonMap on PilotNet, see
  ``docs/mapping.md``);
* neuron groups = 1 per core.
"""

from __future__ import annotations

import math

import numpy as np

from .cost import Tiling, block_fanout
from .network import TiledGroup, TilingView, TiledPopulation
from .partition import NoFit

BUDGETS = ("neurons", "synapse_units", "input_axons", "axon_map", "neuron_groups")


def budgets(prof) -> dict[str, int]:
    """Per-core budgets of Lava's cost database (profile ``lava_*`` constants)."""
    return {"neurons": int(prof.lava_neurons_per_core),
            "synapse_units": int(prof.lava_synapse_memory_units_per_core),
            "input_axons": int(prof.lava_input_axons_per_core),
            "axon_map": int(prof.lava_axon_map_entries_per_core),
            "neuron_groups": int(prof.lava_neuron_groups_per_core)}


def is_dense(pop: TiledPopulation) -> bool:
    return bool(pop.groups) and all(g.kind == "linear" for g in pop.groups)


def _pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


def _rows(g: TiledGroup, tc: int) -> int:
    """Weight rows of ``g`` a tile of ``tc`` output channels stores: (input channel,
    kernel tap) pairs of the conv groups the tile's channels belong to."""
    opg = max(1, g.c_out // g.conv_groups)
    touched = min(g.conv_groups, -(-tc // opg))
    return touched * g.cin_per_group * g.ay.k * g.ax.k


def synapse_units(pop: TiledPopulation, tc: int, prof) -> int:
    """Synapse-memory units of a tile of ``tc`` output channels (module doc)."""
    total = 0
    for g in pop.groups:
        opg = max(1, g.c_out // g.conv_groups)
        u = prof.lava_dense_units_per_synapse if g.kind == "linear" \
            else prof.lava_conv_units_per_weight
        total += _rows(g, tc) * math.ceil(min(tc, opg) * u - 1e-9)
    return int(total)


def input_axons(pop: TiledPopulation) -> int:
    return int(sum(g.c_in * g.ay.k * g.ax.k if g.kind == "linear" else 1
                   for g in pop.groups))


def tile_cost(pop: TiledPopulation, tw: int, th: int, tc: int, prof) -> dict[str, int]:
    """Costs of one tile (``tw`` columns, ``th`` rows, ``tc`` channels), axon map aside."""
    return {"neurons": tw * th * tc, "synapse_units": synapse_units(pop, tc, prof),
            "input_axons": input_axons(pop), "neuron_groups": 1}


def _violations(cost: dict, lim: dict) -> dict[str, float]:
    """Ratio of every violated (strict) budget."""
    return {k: v / lim[k] for k, v in cost.items() if v >= lim[k]}


def _dense(pop: TiledPopulation, prof, lim) -> tuple[int, int, int]:
    C = pop.shape[0]
    k = 1
    while True:
        tc = -(-C // k)
        bad = _violations(tile_cost(pop, 1, 1, tc, prof), lim)
        if not bad:
            return 1, 1, tc
        if tc == 1:
            r = max(bad, key=bad.get)
            raise NoFit(pop.name, f"Lava {r}", int(tile_cost(pop, 1, 1, 1, prof)[r]), lim[r])
        k *= int(max(bad.values())) + 1


#: spatial halving orders: ``width`` (PilotNet's tables: width only, then height) and
#: ``height2x`` (height when it exceeds twice the width, else width: 7 of YOLO-KP's 10 tiles)
ORDERS = ("width", "height2x")


def _halve(tw: int, th: int, tc: int) -> tuple[int, int, int]:
    """Lava's next smaller tile: halve the width, else the height, else the channels."""
    if tw > 1:
        return tw // 2, th, tc
    if th > 1:
        return tw, -(-th // 2), tc
    return tw, th, -(-tc // 2)


def _conv(pop: TiledPopulation, prof, lim, order: str = "width") -> tuple[int, int, int]:
    C, H, W = pop.shape
    tw, th, tc = _pow2(W), H, C
    while tc > 1 and synapse_units(pop, tc, prof) >= lim["synapse_units"]:
        tc = -(-tc // 2)
    while _violations(tile_cost(pop, tw, th, tc, prof), lim):
        if order == "height2x" and th > 1 and (th > 2 * tw or tw == 1):
            th = -(-th // 2)
        elif (tw, th, tc) != (1, 1, 1):
            tw, th, tc = _halve(tw, th, tc)
        else:
            bad = _violations(tile_cost(pop, 1, 1, 1, prof), lim)
            r = max(bad, key=bad.get)
            raise NoFit(pop.name, f"Lava {r}", int(tile_cost(pop, 1, 1, 1, prof)[r]), lim[r])
    return tw, th, tc


def _tiling(pop: TiledPopulation, tile: tuple[int, int, int]) -> Tiling:
    tw, th, tc = tile
    C, H, W = pop.shape
    return Tiling(pop, min(tc, C), min(th, H), min(tw, W))


def axon_map(net: TilingView, name: str, tilings: dict[str, Tiling], lava_tiles) -> int:
    """Axon-map entries of the fullest tile of ``name`` (module doc); a recurrent group (the
    population reading itself) is one of its readers."""
    tw, th, tc = lava_tiles[name]
    pix = tw * th
    total = 0
    for qname, g in net.consumers(loops=True)[name]:
        if qname not in tilings:
            continue
        t = tilings[qname]
        dst_c = -(-g.c_out // t.nc) if g.conv_groups == 1 else 1
        if g.kind == "linear":
            total += tw * th * tc
        else:
            fy = int(np.max(block_fanout(g.ay, t.bh))) if g.ay.n_in else 1
            fx = int(np.max(block_fanout(g.ax, t.bw))) if g.ax.n_in else 1
            total += pix * fy * fx * dst_c
    return total


def partition(net: TilingView, prof, order: str = "width"
              ) -> tuple[dict[str, Tiling], dict[str, dict]]:
    """``(tilings, info)``: Lava's predicted tiling of every mapped population and, per
    population, its Lava tile ``(W, H, C)``, cores, costs and binding budget. ``order``: the
    spatial halving order (:data:`ORDERS`; ``width`` reproduces every table's core counts)."""
    lim = budgets(prof)
    tiles: dict[str, tuple[int, int, int]] = {}
    for p in net.mapped():
        tiles[p.name] = _dense(p, prof, lim) if is_dense(p) else _conv(p, prof, lim, order)
    tilings = {n: _tiling(net.pops[n], t) for n, t in tiles.items()}
    # the axon map depends on the consumers' tiles: split producers that overflow it
    for p in reversed(net.mapped()):
        while axon_map(net, p.name, tilings, tiles) >= lim["axon_map"]:
            if tiles[p.name] == (1, 1, 1):
                raise NoFit(p.name, "Lava axon_map", axon_map(net, p.name, tilings, tiles),
                            lim["axon_map"])
            tiles[p.name] = _halve(*tiles[p.name])
            tilings[p.name] = _tiling(p, tiles[p.name])
    info = {}
    for n, (tw, th, tc) in tiles.items():
        p = net.pops[n]
        c = tile_cost(p, tw, th, tc, prof)
        c["axon_map"] = axon_map(net, n, tilings, tiles)
        util = {k: c[k] / lim[k] for k in BUDGETS}
        info[n] = {"tile_whc": [tw, th, tc], "cores": tilings[n].n_tiles,
                   "rule": "dense" if is_dense(p) else "conv", "cost": c,
                   "utilisation": util, "binding": max(util, key=util.get)}
    return tilings, info
