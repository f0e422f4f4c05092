"""``mapping.json`` (the artifact), its stand-alone verifier, the report section and the PNG.

``mapping.json`` (sorted keys, no timestamps: byte-identical across runs):

* ``format``: ``nircompile-loihi2-mapping/1``; ``profile``: name and every constant with its
  source/assumption; ``limits``: per-core limits enforced (``null``: not enforced);
* ``network``: every population (``shape``, ``role`` lif/relay, ``groups`` with source, source
  channel range, channel rule ``conv_groups``, per-axis geometry ``ay``/``ax``
  ``{n_in, n_out, k, s, p, d, transposed}``, ``delay``);
* ``cores``: one entry per used core: ``core``, ``system``, ``chip``, ``mesh`` [row, col] on
  the chip, ``chip_grid`` [row, col] in the system, ``population``, ``channels``/``rows``/
  ``cols`` half-open ranges of the tile, ``usage`` of each resource;
* ``totals``: cores, chips, systems, lower bound;
* ``basis``: ``lava`` (tiles predicted for Lava's compiler, held to Lava's budgets, recorded
  under ``lava``: ``budgets`` and per population ``tile_whc`` and ``cost``) or ``search``
  (the own partitioner's tiles, held to ``limits``).

:func:`verify` recomputes every core's usage from the file alone and returns the problems.
"""

from __future__ import annotations

import json

import numpy as np

from nircompile.geometry import Axis, tap_matrix

from .cost import POPULATION_KINDS, RESOURCES
from .lava import budgets as lava_budgets
from .network import TiledGroup

FORMAT = "nircompile-loihi2-mapping/1"


def mapping_json(m) -> dict:
    pl = m.placement
    cores = []
    for name, t in m.tilings.items():
        u = m.usage[name]
        for (ci, yi, xi), (c0, c1, y0, y1, x0, x1) in t.tiles():
            k = int(pl.core_of(t, ci, yi, xi))
            cores.append({
                "core": k, "system": int(pl.system_index[k]), "chip": int(pl.chip[k]),
                "mesh": [int(pl.row[k]), int(pl.col[k])],
                "chip_grid": [int(pl.chip_row[k]), int(pl.chip_col[k])],
                "population": name, "channels": [c0, c1], "rows": [y0, y1], "cols": [x0, x1],
                "usage": {r: int(u[r][ci, yi, xi]) for r in RESOURCES},
            })
    cores.sort(key=lambda c: c["core"])
    return {
        "format": FORMAT,
        "profile": {"name": m.prof.name, "constants": {
            k: {kk: vv for kk, vv in v.items() if kk != "from"}
            for k, v in m.prof.constants.items()}},
        "limits": m.prof.limits(),
        "system": {"name": pl.system, "chips_per_system": pl.chips_per_system},
        "network": m.net.to_json(),
        "tilings": {n: {"nc": t.nc, "bh": t.bh, "bw": t.bw, "blocks": list(t.nb),
                        "first_core": pl.base[n]} for n, t in m.tilings.items()},
        "cores": cores,
        "totals": {"cores": pl.n_cores, "chips": pl.n_chips, "systems": pl.n_systems,
                   "lower_bound_cores": m.lower_bound_cores},
        "basis": m.basis,
        "lava": {"budgets": lava_budgets(m.prof),
                 "tiles": {n: {"tile_whc": i["tile_whc"], "cost": i["cost"]}
                           for n, i in m.lava.items() if not n.startswith("_")}},
    }


def write_mapping(m, path) -> None:
    with open(path, "w") as fh:
        json.dump(mapping_json(m), fh, sort_keys=True, separators=(",", ":"))
        fh.write("\n")


# ---------------------------------------------------------------- stand-alone verifier
def _axis_sets(ax: Axis, o0: int, o1: int) -> tuple[int, int]:
    T = tap_matrix(ax)[o0:o1]
    return int((T.sum(0) > 0).sum()), int(T.sum())


def usage_from_artifact(doc: dict) -> dict[int, dict[str, int]]:
    """Recompute every core's usage from ``mapping.json`` content alone."""
    consts = {k: v["value"] for k, v in doc["profile"]["constants"].items()}
    pops = {p["name"]: p for p in doc["network"]["populations"]}
    groups = {n: [TiledGroup.from_json(g) for g in p["groups"]] for n, p in pops.items()}
    by_pop: dict[str, list[dict]] = {}
    for c in doc["cores"]:
        by_pop.setdefault(c["population"], []).append(c)

    def popax(g):  # one axon per source pixel, channel as atom (see cost.pop_axons)
        return bool(consts.get("population_axons")) and g.kind in POPULATION_KINDS

    res = {}
    for c in doc["cores"]:
        name = c["population"]
        (c0, c1), (y0, y1), (x0, x1) = c["channels"], c["rows"], c["cols"]
        n = (c1 - c0) * (y1 - y0) * (x1 - x0)
        in_ax = syn = 0
        for g in groups[name]:
            opg, ipg = g.c_out // g.conv_groups, g.cin_per_group
            inch = 1 if popax(g) else ((c1 - 1) // opg - c0 // opg + 1) * ipg
            wy, ty = _axis_sets(g.ay, y0, y1)
            wx, tx = _axis_sets(g.ax, x0, x1)
            in_ax += inch * wy * wx
            eb = consts["weight_bits"] + (consts["delay_bits"] if g.delay else 0) \
                + consts["synapse_entry_overhead_bits"]
            stored = ((c1 - c0) * ipg * g.ay.k * g.ax.k if consts["conv_weight_sharing"]
                      else (c1 - c0) * ipg * ty * tx)
            syn += stored * eb
        out_ax = 0
        for qname, qgroups in groups.items():
            for g in qgroups:
                if g.src != name:
                    continue
                lo, hi = max(c0, g.src_c0), min(c1, g.src_c1)
                if lo >= hi:
                    continue
                for d in by_pop.get(qname, []):
                    (d0, d1), (e0, e1), (f0, f1) = d["channels"], d["rows"], d["cols"]
                    opg, ipg = g.c_out // g.conv_groups, g.cin_per_group
                    j0, j1 = d0 // opg, (d1 - 1) // opg
                    rc = np.arange(lo, hi) - g.src_c0
                    nch = int(((rc // ipg >= j0) & (rc // ipg <= j1)).sum())
                    if popax(g):
                        nch = min(nch, 1)
                    Ty = tap_matrix(g.ay)[e0:e1].sum(0) > 0
                    Tx = tap_matrix(g.ax)[f0:f1].sum(0) > 0
                    out_ax += nch * int(Ty[y0:y1].sum()) * int(Tx[x0:x1].sum())
        maxd = max((g.delay for g in groups[name]), default=0)
        mem = (n * consts["neuron_state_bits"] + syn + in_ax * consts["input_axon_bits"]
               + out_ax * consts["output_axon_bits"]
               + n * maxd * consts["dendrite_accumulator_bits"])
        res[c["core"]] = {"neurons": n, "input_axons": in_ax, "output_axons": out_ax,
                          "synapse_bits": syn, "memory_bits": mem}
    return res


def verify(doc: dict) -> list[str]:
    """Problems: a core over a limit (``limits`` for the ``search`` basis; Lava's budgets,
    strict, for the ``lava`` basis), a recorded usage that differs from the recomputed one,
    a core that is not on a usable position, a neuron covered twice or never."""
    lava = doc.get("basis") == "lava"
    lim = {} if lava else doc["limits"]
    consts = {k: v["value"] for k, v in doc["profile"]["constants"].items()}
    probs = []
    rec = usage_from_artifact(doc)
    seen = set()
    for c in doc["cores"]:
        k = c["core"]
        r, col = c["mesh"]
        local = r * consts["mesh"][1] + (col if r % 2 == 0 else consts["mesh"][1] - 1 - col)
        if local >= consts["usable_cores"] or (c["chip"], r, col) in seen:
            probs.append(f"core {k}: mesh position {c['mesh']} unusable or taken")
        seen.add((c["chip"], r, col))
        for res in RESOURCES:
            if rec[k][res] != c["usage"][res]:
                probs.append(f"core {k}: recorded {res} {c['usage'][res]} != {rec[k][res]}")
            if lim.get(res) and rec[k][res] > lim[res]:
                probs.append(f"core {k}: {res} {rec[k][res]:,} > limit {lim[res]:,}")
    if lava:
        bud = doc["lava"]["budgets"]
        for n, t in doc["lava"]["tiles"].items():
            probs += [f"{n}: Lava {r} {v:,} >= budget {bud[r]:,}"
                      for r, v in t["cost"].items() if v >= bud[r]]
    cover: dict[str, int] = {}
    for c in doc["cores"]:
        (c0, c1), (y0, y1), (x0, x1) = c["channels"], c["rows"], c["cols"]
        cover[c["population"]] = cover.get(c["population"], 0) + \
            (c1 - c0) * (y1 - y0) * (x1 - x0)
    for p in doc["network"]["populations"]:
        if p["role"] != "input" and cover.get(p["name"], 0) != int(np.prod(p["shape"])):
            probs.append(f"{p['name']}: tiles cover {cover.get(p['name'], 0)} of "
                         f"{int(np.prod(p['shape']))} neurons")
    return probs


# ------------------------------------------------------------------------------ report
def report_section(m, timesteps: int, rate_source: str) -> dict:
    lim = m.prof.limits()
    layers = []
    for name, t in m.tilings.items():
        u, b, cb = m.usage[name], m.bounds[name], m.coupled[name]
        pop = m.net.pops[name]
        util = {r: float(u[r].mean() / lim[r]) for r in RESOURCES if lim[r]}
        layers.append({"name": name, "role": pop.role, "block": pop.block,
                       "shape": list(pop.shape), "neurons": pop.neurons,
                       "tile": [t.nc, t.bh, t.bw], "cores": t.n_tiles,
                       "lower_bound_cores": b["cores"], "binding_resource": b["binding"],
                       "ratio": t.n_tiles / b["cores"],
                       "coupled_lower_bound_cores": cb["cores"],
                       "coupled_binding_resource": cb["binding"],
                       "ratio_coupled": t.n_tiles / cb["cores"], "utilisation": util,
                       "rate": m.rates.get(name)})
    pl, T = m.placement, m.traffic["totals"]
    perf = {k: v for k, v in m.perf.items() if k != "core_ns"}
    lb, clb = m.lower_bound_cores, m.coupled_lower_bound_cores
    return {
        "profile": m.prof.name, "system": pl.system,
        "axon_model": ("population (conv, transposed conv, pool: one axon per source pixel; "
                       "linear, relay sum: one per neuron)"
                       if getattr(m.prof, "population_axons", False)
                       else "discrete (one axon per source neuron)"),
        "layers": layers,
        "totals": {"cores": pl.n_cores, "chips": pl.n_chips, "systems": pl.n_systems,
                   "system": pl.system, "placement_regions": pl.regions,
                   "neurons": sum(p.neurons for p in m.net.mapped()),
                   "relay_populations": sum(p.role == "relay" for p in m.net.pops.values()),
                   "lower_bound_cores": lb, "ratio": pl.n_cores / lb if lb else None,
                   "lower_bound_cores_unsplit": m.lower_bound_cores_unsplit,
                   "ratio_unsplit": (pl.n_cores / m.lower_bound_cores_unsplit
                                     if m.lower_bound_cores_unsplit else None),
                   "coupled_lower_bound_cores": clb,
                   "ratio_coupled": pl.n_cores / clb if clb else None,
                   "coupled_lower_bound_cores_unsplit": m.coupled_cores_unsplit,
                   "any_relays_lower_bound_cores": m.any_relays_bound,
                   "ratio_any_relays": (pl.n_cores / m.any_relays_bound
                                        if m.any_relays_bound else None),
                   "chips_lower_bound": -(-lb // m.prof.usable_cores)},
        "fan_in_splits": list(m.log),
        "traffic_per_step": {**T, "rates": rate_source},
        "performance": perf,
        "seconds": {k: round(v, 3) for k, v in m.seconds.items()},
        "assumptions": {k: v for k, v in m.prof.constants.items() if v.get("assumption")},
    }


def core_utilisation(m) -> np.ndarray:
    """Per used core: the largest fraction of a per-core limit it uses (over resources)."""
    lim = m.prof.limits()
    util = np.zeros(m.placement.n_cores)
    for name, t in m.tilings.items():
        u = m.usage[name]
        frac = np.max([u[r] / lim[r] for r in RESOURCES if lim[r]], axis=0)
        ci, yi, xi = np.meshgrid(*[np.arange(n) for n in t.nb], indexing="ij")
        util[m.placement.core_of(t, ci, yi, xi).ravel()] = frac.ravel()
    return util


#: layer colours: tab20, tab20b, tab20c (60 distinct), then repeated
def _palette(n: int, plt) -> np.ndarray:
    cols = np.concatenate([plt.get_cmap(c)(np.arange(20)) for c in ("tab20", "tab20b",
                                                                     "tab20c")])
    return cols[np.arange(n) % len(cols)]


#: most pixels a picture gets per side, and the fewest a drawn core may get
MAX_PX, MIN_CORE_PX = 2400, 3


def core_map_png(m, path) -> dict:
    """Draw the mapping: every chip's core mesh, cores coloured by the layer they hold, and
    next to it the same mesh shaded by utilisation (largest fraction of a per-core limit).

    Chips are tiled row-major with a one-core gap; each core gets as many pixels as fit in
    :data:`MAX_PX` (a large model's picture stays big enough to read). When a core would get
    fewer than :data:`MIN_CORE_PX` pixels, each chip is drawn as one cell (the layer holding
    most of its cores, its mean utilisation) and the title says so. Returns the layout
    (``level`` "core" or "chip", ``px_per_cell``, ``chips``, ``layers``)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    pl = m.placement
    rows, cols = m.prof.mesh
    names = list(m.tilings)
    nchips = max(1, pl.n_chips)
    lay = np.zeros(pl.n_cores, int)
    for i, n in enumerate(names):
        lay[pl.base[n]:pl.base[n] + m.tilings[n].n_tiles] = i
    util = core_utilisation(m)
    gc = max(1, int(np.ceil(np.sqrt(nchips * rows / cols))))
    gr = -(-nchips // gc)
    px_core = MAX_PX / max(gc * (cols + 1), gr * (rows + 1) * 2)
    level = "core" if px_core >= MIN_CORE_PX else "chip"
    if level == "core":
        h, w = gr * (rows + 1) - 1, gc * (cols + 1) - 1
        y = (pl.chip // gc) * (rows + 1) + pl.row
        x = (pl.chip % gc) * (cols + 1) + pl.col
        lay_img, util_img = np.full((h, w), -1), np.full((h, w), np.nan)
        lay_img[y, x], util_img[y, x] = lay, util
        px = min(24.0, px_core)
    else:
        gc = max(1, int(np.ceil(np.sqrt(nchips))))
        gr = -(-nchips // gc)
        h, w = gr, gc
        lay_img, util_img = np.full((h, w), -1), np.full((h, w), np.nan)
        for c in range(nchips):
            sel = pl.chip == c
            if sel.any():
                lay_img[c // gc, c % gc] = np.bincount(lay[sel]).argmax()
                util_img[c // gc, c % gc] = util[sel].mean()
        px = min(24.0, MAX_PX / max(w, 2 * h))
    colours = _palette(len(names), plt)
    rgba = np.ones((h, w, 4))
    rgba[..., :3] = 0.93                                     # unused cores: light grey
    used = lay_img >= 0
    rgba[used] = colours[lay_img[used]]
    dpi = 100
    map_w, map_h = max(w * px / dpi, 4.0), max(h * px / dpi, 1.5)
    fig_w = max(2 * map_w + 1.6, 9.0)
    fs = min(2.5, max(1.0, fig_w / 12))          # text grows with the picture
    ncol = max(4, int(fig_w / (2.6 * fs)))
    legend_rows = -(-len(names) // ncol)
    fig_h = map_h + 1.4 * fs + 0.22 * fs * legend_rows
    fig = plt.figure(figsize=(fig_w, fig_h), dpi=dpi)
    top = 1 - 0.9 * fs / fig_h
    legend_h = (0.22 * fs * legend_rows + 0.3 * fs) / fig_h
    ax1 = fig.add_axes([0.02, legend_h + 0.02, 0.46, top - legend_h - 0.06])
    ax2 = fig.add_axes([0.51, legend_h + 0.02, 0.42, top - legend_h - 0.06])
    ax1.imshow(rgba, interpolation="nearest", aspect="equal")
    im = ax2.imshow(np.ma.masked_invalid(util_img), cmap="viridis", vmin=0, vmax=1,
                    interpolation="nearest", aspect="equal")
    ax2.set_facecolor((0.93, 0.93, 0.93))
    cell = "core" if level == "core" else "chip (layer with most cores, mean utilisation)"
    ax1.set_title(f"layer of each {cell.split(' ')[0]}", fontsize=10 * fs)
    ax2.set_title(f"utilisation of each {cell.split(' ')[0]} (largest fraction of a "
                  "per-core limit)", fontsize=10 * fs)
    for ax in (ax1, ax2):
        ax.set_xticks([])
        ax.set_yticks([])
        if px >= 6:   # thin white lines between cells: neighbouring layers stay apart
            ax.set_xticks(np.arange(-0.5, w, 1), minor=True)
            ax.set_yticks(np.arange(-0.5, h, 1), minor=True)
            ax.grid(which="minor", color="white", linewidth=0.6)
            ax.tick_params(which="minor", length=0)
    cax = fig.add_axes([0.945, legend_h + 0.04, 0.012, top - legend_h - 0.1])
    fig.colorbar(im, cax=cax).ax.tick_params(labelsize=8 * fs)
    counts = np.bincount(lay, minlength=len(names))
    handles = [Patch(color=colours[i], label=f"{n} ({counts[i]:,})")
               for i, n in enumerate(names)]
    if handles:
        fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7 * fs,
                   frameon=False, bbox_to_anchor=(0.5, 0.0), title="layer (cores)",
                   title_fontsize=8 * fs)
    mean_u = float(util.mean()) if len(util) else 0.0
    fig.text(0.5, 1 - 0.15 / fig_h,
             f"{m.prof.name} on {pl.system}: {pl.n_cores:,} cores on {pl.n_chips:,} "
             f"chip{'s' if pl.n_chips != 1 else ''} "
             f"({rows}x{cols} mesh each), {len(names)} layers, mean utilisation {mean_u:.0%}",
             ha="center", va="top", fontsize=12 * fs, wrap=True)
    fig.text(0.5, 1 - 0.5 * fs / fig_h, f"one cell per {cell}; chips row-major, separated by a "
             "gap; grey: unused", ha="center", va="top", fontsize=8.5 * fs, color="#444")
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return {"level": level, "px_per_cell": round(float(px), 2), "chips": int(pl.n_chips),
            "layers": len(names), "size_px": [int(fig_w * dpi), int(fig_h * dpi)]}
