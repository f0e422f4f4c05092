"""Placement of tiles on cores, chips and systems, and spike traffic per timestep.

Placement: tiles are numbered (core ids) in topological order of their populations, and
within a population in spatial raster order with channel blocks fastest. They are laid out in
slot order: slot ``k`` is chip ``k // usable_cores``, position ``k % usable_cores`` of a
boustrophedon (snake) walk over the chip's ``rows x cols`` mesh, so consecutive slots are
mesh neighbours; chips are likewise snaked over the system's chip grid, and systems are
stacked. One tile per core (a core never holds two populations).

Slot order (``regions`` R): the image plane is cut into ``R x R`` regions, snaked over; a
region takes the tiles of every layer whose centre lies in it, in topological order (R = 1:
the core-id order, each layer on its own run of chips). Every layer shares the image's
coordinates (a stride-2 layer covers the same area with half the pixels), so a tile and the
tiles that read it tend to share a region, and so a chip. :func:`best_placement` tries
``R = 1 .. ceil(sqrt(chips)) + 1`` and keeps the one with the fewest mesh hops per step
(full-width detector: R = 4, messages between chips 4.21e7 -> 2.59e7 per step, hops
4.39e9 -> 1.93e9, at rate 0.1).

Traffic: a spike of source neuron ``n`` is one message to every destination core that reads
``n`` (the output-axon model of :mod:`.cost`). Messages per step = firing rate of the source x
the number of (neuron, destination core) pairs, split into within-core (0 here: one tile per
core), between cores of one chip (with east-west and north-south mesh hops) and between chips
(hops counted over the combined grid of all chips, chip links being not public), plus the
host's graded input messages.
"""

from __future__ import annotations

import numpy as np

from nircompile.geometry import tap_matrix

from .cost import Tiling, chan_stats, starts
from .network import TiledGroup, TilingView


def snake(local: np.ndarray, rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    r = local // cols
    c = local % cols
    c = np.where(r % 2 == 1, cols - 1 - c, c)
    return r, c


class Placement:
    """Core ``k``: population, block index, chip, mesh position, global grid position."""

    def __init__(self, net: TilingView, tilings: dict[str, Tiling], prof, system: str,
                 regions: int = 1):
        self.prof = prof
        sysinfo = prof.systems[system]
        self.system = system
        self.chips_per_system = int(sysinfo["chips"])
        grid_r, grid_c = sysinfo["grid"]
        self.base: dict[str, int] = {}
        k = 0
        for name, t in tilings.items():
            self.base[name] = k
            k += t.n_tiles
        self.n_cores = k
        rows, cols = prof.mesh
        self.regions = int(regions)
        idx = self._slots(tilings, k, self.regions) if self.regions > 1 else np.arange(k)
        self.chip = idx // prof.usable_cores
        self.row, self.col = snake(idx % prof.usable_cores, rows, cols)
        sys_i = self.chip // self.chips_per_system
        cr, cc = snake(self.chip % self.chips_per_system, grid_r, grid_c)
        self.system_index = sys_i
        self.chip_row, self.chip_col = cr, cc
        self.gy = (sys_i * grid_r + cr) * rows + self.row
        self.gx = cc * cols + self.col
        self.n_chips = int(self.chip.max()) + 1 if k else 0
        self.n_systems = -(-self.n_chips // self.chips_per_system) if k else 0

    @staticmethod
    def _slots(tilings: dict[str, Tiling], n: int, R: int) -> np.ndarray:
        """Slot of every core id with ``R x R`` regions (module doc)."""
        region = np.zeros(n, np.int64)
        layer = np.zeros(n, np.int64)
        k = 0
        for li, t in enumerate(tilings.values()):
            C, H, W = t.pop.shape
            ci, yi, xi = np.meshgrid(np.arange(t.nb[0]), np.arange(t.nb[1]),
                                     np.arange(t.nb[2]), indexing="ij")
            ids = k + (yi * t.nb[2] + xi) * t.nb[0] + ci        # core_of
            cy = (np.minimum(H, yi * t.bh + t.bh) + yi * t.bh) / (2.0 * H)
            cx = (np.minimum(W, xi * t.bw + t.bw) + xi * t.bw) / (2.0 * W)
            ry = np.minimum(R - 1, (cy * R).astype(np.int64))
            rx = np.minimum(R - 1, (cx * R).astype(np.int64))
            rx = np.where(ry % 2 == 1, R - 1 - rx, rx)
            region[ids.ravel()] = (ry * R + rx).ravel()
            layer[ids.ravel()] = li
            k += t.n_tiles
        order = np.lexsort((np.arange(n), layer, region))
        slot = np.empty(n, np.int64)
        slot[order] = np.arange(n)
        return slot

    def core_of(self, t: Tiling, ci, yi, xi):
        """Global core index of tile block indices (arrays broadcast)."""
        nb = t.nb
        return self.base[t.pop.name] + (np.asarray(yi) * nb[2] + np.asarray(xi)) * nb[0] \
            + np.asarray(ci)


def _axis_overlap(ax, dst_b: int, src_b: int) -> np.ndarray:
    """``A[db, sb]`` = source indices of source block ``sb`` read by destination block ``db``."""
    T = tap_matrix(ax)
    W = (np.add.reduceat(T, starts(ax.n_out, dst_b), axis=0) > 0).astype(np.int64)
    return np.add.reduceat(W, starts(ax.n_in, src_b), axis=1)


def _chan_overlap(g: TiledGroup, dst_nc: int, src: Tiling) -> np.ndarray:
    C_src = src.pop.shape[0]
    opg = g.c_out // g.conv_groups
    s = starts(g.c_out, dst_nc)
    e = np.minimum(s + dst_nc, g.c_out)
    j0, j1 = s // opg, (e - 1) // opg
    c = np.arange(g.c_in) // g.cin_per_group
    M = np.zeros((len(s), C_src), np.int64)
    M[:, g.src_c0:g.src_c1] = (c[None, :] >= j0[:, None]) & (c[None, :] <= j1[:, None])
    return np.add.reduceat(M, starts(C_src, src.nc), axis=1)


def traffic(net: TilingView, tilings: dict[str, Tiling], pl: Placement, rates: dict[str, float],
            chunk: int = 2_000_000) -> dict:
    """Messages per timestep and per-core counters (see module doc)."""
    n = pl.n_cores
    out_msgs = np.zeros(n, np.float64)     # messages a core sends per step
    in_msgs = np.zeros(n, np.float64)      # messages a core receives per step
    tot = {"within_core": 0.0, "between_cores": 0.0, "between_chips": 0.0, "from_host": 0.0,
           "hops_ew": 0.0, "hops_ns": 0.0, "chip_hops_ew": 0.0, "chip_hops_ns": 0.0}
    max_lat = 0.0
    t_ew, t_ns = pl.prof.op("hop_ew_ns"), pl.prof.op("hop_ns_ns")
    for dname, dt in tilings.items():
        dpop = net.pops[dname]
        for g in dpop.groups:
            rate = rates.get(g.src, 1.0)
            if g.src not in tilings:  # host input: graded frame every step
                C, H, W = dpop.shape
                Ay = (np.add.reduceat(tap_matrix(g.ay), starts(g.ay.n_out, dt.bh), axis=0)
                      > 0).sum(1)
                Ax = (np.add.reduceat(tap_matrix(g.ax), starts(g.ax.n_out, dt.bw), axis=0)
                      > 0).sum(1)
                m = (chan_stats(g, dt.nc)[:, None, None] * Ay[None, :, None]
                     * Ax[None, None, :]).astype(np.float64) * rate
                ci, yi, xi = np.indices(dt.nb)
                cores = pl.core_of(dt, ci, yi, xi).ravel()
                np.add.at(in_msgs, cores, m.ravel())
                tot["from_host"] += float(m.sum())
                continue
            st = tilings[g.src]
            Ac = _chan_overlap(g, dt.nc, st)
            Ay = _axis_overlap(g.ay, dt.bh, st.bh)
            Ax = _axis_overlap(g.ax, dt.bw, st.bw)
            dc, sc = np.nonzero(Ac)
            dy, sy = np.nonzero(Ay)
            dx, sx = np.nonzero(Ax)
            vyx = (Ay[dy, sy][:, None] * Ax[dx, sx][None, :]).ravel()
            DY = np.repeat(dy, len(dx)); SY = np.repeat(sy, len(dx))  # noqa: E702
            DX = np.tile(dx, len(dy)); SX = np.tile(sx, len(dy))      # noqa: E702
            step = max(1, chunk // max(1, len(vyx)))
            for a in range(0, len(dc), step):
                cdc, csc = dc[a:a + step], sc[a:a + step]
                v = (Ac[cdc, csc][:, None] * vyx[None, :]).ravel() * rate
                d = pl.core_of(dt, cdc[:, None], DY[None, :], DX[None, :]).ravel()
                s = pl.core_of(st, csc[:, None], SY[None, :], SX[None, :]).ravel()
                np.add.at(out_msgs, s, v)
                np.add.at(in_msgs, d, v)
                hew = np.abs(pl.gx[d] - pl.gx[s])
                hns = np.abs(pl.gy[d] - pl.gy[s])
                same_core = d == s
                cross = pl.chip[d] != pl.chip[s]
                tot["within_core"] += float(v[same_core].sum())
                tot["between_cores"] += float(v[~same_core & ~cross].sum())
                tot["between_chips"] += float(v[cross].sum())
                tot["hops_ew"] += float((v * hew).sum())
                tot["hops_ns"] += float((v * hns).sum())
                tot["chip_hops_ew"] += float((v * hew)[cross].sum())
                tot["chip_hops_ns"] += float((v * hns)[cross].sum())
                if len(v):
                    max_lat = max(max_lat, float((hew * t_ew + hns * t_ns).max()))
    return {"totals": tot, "out_msgs": out_msgs, "in_msgs": in_msgs,
            "max_route_latency_ns": max_lat}


def best_placement(net: TilingView, tilings: dict[str, Tiling], prof, system: str,
                   rates: dict[str, float]) -> tuple[Placement, dict]:
    """The placement (and its traffic) with the fewest mesh hops per step over the region
    counts ``R = 1 .. ceil(sqrt(chips)) + 1`` (ties: smaller R)."""
    n = sum(t.n_tiles for t in tilings.values())
    r_max = int(np.ceil(np.sqrt(max(1.0, n / prof.usable_cores)))) + 1
    best = None
    for R in range(1, r_max + 1):
        pl = Placement(net, tilings, prof, system, regions=R)
        tr = traffic(net, tilings, pl, rates)
        hops = tr["totals"]["hops_ew"] + tr["totals"]["hops_ns"]
        if best is None or hops < best[0] - 1e-9:
            best = (hops, pl, tr)
    return best[1], best[2]
