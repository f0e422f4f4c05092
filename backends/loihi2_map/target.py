"""``--target loihi2``: compile, map onto Loihi-2-style chips, write the bundle + mapping.

Steps: (1) take the quantized graph the driver compiled (``compiled.graph``) and build the
one lowered network (:func:`nircompile.lowered.build_network`, as the simulator does);
(2) write the integer bundle with ``ctx.bundle_writer`` (the CLI hands over the loihi2-sim
bundle writer; this backend does not import another backend); (3) map the lowered network
(:func:`.mapper.map_network`) with firing rates from an earlier simulator run in the report
(``layers[].firing_rate``), else ``--firing-rates`` (per block), else the default rate;
(4) write ``mapping.json`` and ``core_map.png``, add ``report["mapping"]``; (5) ``--fit SYSTEM``
adds ``report["mapping"]["fit"]``. ``--strict``: any core over a limit is an error (exit 2).
"""

from __future__ import annotations

import time

from nircompile.errors import OptionError, UserError
from nircompile.firing_rates import load_firing_rates
from nircompile.lowered import build_network
from nircompile.options import OPTIONS
from nircompile.reports.progress import status
from nircompile.reports.tables import table
from nircompile.target_contract import Needs, Target

from . import artifact, fit as fitmod, profile as profmod
from .mapper import cores_over_limits, map_network, performance
from .place import best_placement


def _rates(ctx, net, block_rates) -> tuple[dict[str, float], str]:
    """Firing rate per population of the lowered network ``net`` and a note of the sources."""
    measured, measured_src = ctx.measured_rates, ctx.rates_source or "simulator"
    if measured is None:
        layers = ctx.report.get("layers") or []
        measured = {r["name"]: float(r["firing_rate"]) for r in layers
                    if isinstance(r, dict) and "firing_rate" in r}
    elif not any(p in measured for p in net.pops):
        raise OptionError("rates_from", ctx.options.rates_from, "names none of this network's "
                          "populations; measure the rates on the same model")
    d = profmod.default_rate()
    rates, src = {}, set()
    for p in net.pops:
        if p in measured:
            rates[p] = measured[p]; src.add(measured_src)  # noqa: E702
        elif block_rates and net.block_of(p) in block_rates:
            rates[p] = block_rates[net.block_of(p)]; src.add("--firing-rates")  # noqa: E702
        else:
            rates[p] = d; src.add(f"default {d}")  # noqa: E702
    return rates, ", ".join(sorted(src)) or f"default {d}"


def _system_for(prof, n_cores: int, wanted: str | None) -> str:
    if wanted:
        return wanted
    for name, s in sorted(prof.systems.items(), key=lambda kv: kv[1]["chips"]):
        if n_cores <= s["chips"] * prof.usable_cores:
            return name
    return max(prof.systems, key=lambda k: prof.systems[k]["chips"])


def run(ctx, compiled) -> int:
    o = ctx.options
    prof = profmod.load(o.profile)
    fit_sys = o.fit
    if fit_sys and fit_sys not in prof.systems:
        raise OptionError("fit", fit_sys, f"is not a system of profile {prof.name}; use one "
                          f"of {', '.join(sorted(prof.systems))}")
    fr = o.firing_rates
    block_rates = load_firing_rates(fr) if fr else None   # a bad file fails before any work
    graph = compiled.graph
    net = build_network(graph)
    if ctx.bundle_writer is not None:
        ctx.bundle_writer(graph, ctx.out)
    rates, rate_src = _rates(ctx, net, block_rates)
    t0 = time.perf_counter()
    # first pass sizes the system, the placement uses it
    with status(ctx.console, f"loihi2: mapping {len(net.pops)} populations "
                             "(tiling and placement search)"):
        m = map_network(net, prof, rates, "hala-point", ctx.timesteps)
        system = _system_for(prof, m.n_cores, None)
        if system != "hala-point":
            m.placement, m.traffic = best_placement(m.net, m.tilings, prof, system, m.rates)
            m.perf = performance(m.net, m.tilings, m.placement, m.traffic, m.rates, prof,
                                 ctx.timesteps)
    elapsed = time.perf_counter() - t0
    ctx.timer.add("mapping", elapsed)
    refused = m.lava.get("_unmappable", {}).get("message") if isinstance(m.lava, dict) else None
    if refused:
        ctx.warn(f"loihi2 (profile {prof.name}): {refused}; the mapping below is this "
                 "project's partitioner under the same profile (fan-in relays), which Lava's "
                 "compiler would not produce")
    bad = cores_over_limits(m)
    if bad:
        msg = "loihi2 mapping over a per-core limit: " + "; ".join(bad[:5])
        if o.strict:
            raise UserError(msg)
        ctx.warn(msg)
    if prof.graded_payload_bits == 0 and any(p.role == "relay" for p in m.net.pops.values()):
        ctx.warn(f"loihi2: profile {prof.name} has binary spikes only; the fan-in relays of "
                 "this mapping forward graded partial sums (a Loihi 2 feature)")
    artifact.write_mapping(m, ctx.out.file("mapping.json"))
    picture = artifact.core_map_png(m, ctx.out.file("core_map.png"))
    sec = artifact.report_section(m, ctx.timesteps, rate_src)
    sec["core_map"] = {"file": "core_map.png", **picture}
    _estimates(m, sec)
    sec["seconds"]["total_mapping"] = round(elapsed, 3)
    if fit_sys:
        with ctx.timer.phase("fit search"):
            sec["fit"] = fitmod.fit(ctx, prof, fit_sys, m.n_cores)
    ctx.report["mapping"] = sec
    if ctx.console is not None:
        _print(ctx.console, sec)
    return 0


BASIS = {"lava": "predicted for Lava's Loihi 2 compiler (partitioner lava, calibrated to "
                 "lava-dl's per-core tables: benchmarks/map_vs_lava.py)",
         "search": "this project's own partitioner at the profile's hardware limits"}


def _estimates(m, sec) -> None:
    """Both core counts, labelled: what Lava's compiler is predicted to use and the best
    this project's partitioner reaches under the hardware limits; per layer Lava's
    predicted tile. ``totals`` (cores, chips, placement, latency, energy) follow the
    profile's ``partitioner`` (``basis``)."""
    per_chip = m.prof.usable_cores
    chips = lambda n: -(-n // per_chip) if n else None  # noqa: E731
    sec["basis"] = m.basis
    sec["estimates"] = {
        "basis": m.basis, "basis_label": BASIS[m.basis],
        "lava_predicted": {"cores": m.lava_cores, "chips": chips(m.lava_cores),
                           "label": BASIS["lava"]},
        "own_best": {"cores": m.own_best_cores or None, "chips": chips(m.own_best_cores),
                     "label": BASIS["search"]},
    }
    if "_unmappable" in m.lava:
        sec["estimates"]["lava_predicted"]["unmappable"] = m.lava["_unmappable"]
    for row in sec["layers"]:
        li = m.lava.get(row["name"])
        if li:
            row["lava_tile_whc"], row["lava_cores"] = li["tile_whc"], li["cores"]
            row["lava_binding"] = li["binding"]
            row["lava_utilisation"] = li["utilisation"]
            if m.basis == "lava":   # the tiles are Lava's: show use of Lava's budgets
                row["hardware_utilisation"] = row["utilisation"]
                row["utilisation"] = li["utilisation"]


def _print(console, sec) -> None:
    rows = [[r["name"], "x".join(map(str, r["shape"])), "x".join(map(str, r["tile"])),
             r["cores"], r["lower_bound_cores"], round(r["ratio"], 2),
             r["lava_binding"] if sec["basis"] == "lava" else r["binding_resource"],
             round(max(r["utilisation"].values()), 3)] for r in sec["layers"]]
    table(f"Loihi mapping ({sec['profile']}, {sec['system']}, "
          f"{sec['axon_model'].split(' ')[0]} axons, tiles: {sec['basis']})",
          ["layer", "shape", "tile", "cores", "lower bound", "ratio", "binding", "max util"],
          rows, console)
    e, t = sec["estimates"], sec["totals"]
    other = e["own_best" if e["basis"] == "lava" else "lava_predicted"]
    table("Core estimates (the totals below follow the first row)",
          ["estimate", "cores", "chips"],
          [[e["basis_label"], t["cores"], t["chips"]],
           [other["label"], other["cores"], other["chips"]]], console)
    t = sec["totals"]
    table("Mapping totals", ["cores", "chips", "systems", "relay populations"],
          [[t["cores"], t["chips"], t["systems"], t["relay_populations"]]], console)
    r = lambda n, d: round(n / d, 3) if d else None  # noqa: E731
    rows = [("demand sum, network as given", "lower_bound_cores_unsplit"),
            ("coupled, any relay structure", "any_relays_lower_bound_cores"),
            ("demand sum, with its relays", "lower_bound_cores"),
            ("coupled, with its relays", "coupled_lower_bound_cores"),
            ("coupled, without relays", "coupled_lower_bound_cores_unsplit")]
    table("Lower bounds (cores; docs/mapping.md)", ["bound", "cores", "achieved / bound"],
          [[label, t[k], r(t["cores"], t[k])] for label, k in rows], console)
    tr = sec["traffic_per_step"]
    table("Spike traffic per step", ["within core", "between cores", "between chips",
                                     "from host", "E-W hops", "N-S hops"],
          [[tr["within_core"], tr["between_cores"], tr["between_chips"], tr["from_host"],
            tr["hops_ew"], tr["hops_ns"]]], console)
    p = sec["performance"]
    table(f"Time and energy ({p['model']})", ["step us", "frame ms", "fps", "uJ/frame"],
          [[p["step_time_us"], p["frame_time_ms"], p["fps"] or 0.0,
            p["energy_per_frame_uJ"]]], console)
    if "fit" in sec:
        console.print(f"fit: {sec['fit'].get('summary', '')}")


TARGET = Target(
    "loihi2", "core and chip mapping (mapping.json, core_map.png, time and energy)",
    Needs.QUANTIZED, run,
    options=tuple(OPTIONS[n] for n in ("firing_rates", "fit", "rates_from")),
    services=frozenset({"family", "bundle_writer", "lower_member"}),
    outputs=("mapping.json", "core_map.png", "network.json", "weights.npz"))
