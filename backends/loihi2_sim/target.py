"""``--target loihi2-sim``: compile (fold, lower, quantize), simulate bit-accurately, report.

Report sections: ``schedule``, ``layers`` (per population: name, block, neurons,
firing_rate, synaptic_events, graded_macs, macs_paper, connections, saturations, wraps),
``groups`` (per synapse group), ``blocks``, ``totals``, ``energy``, ``parity``, ``outputs``,
``simulation``. Files: ``network.json`` + ``weights.npz`` (bundle, ``docs/bundle.md``),
``spikes.npz`` with ``--save-spikes`` (LIF path -> uint8 ``[T, B, ...]``, aligned steps).
Returns 3 when parity is below ``--parity-threshold``.

Flow (:func:`flow`): the shared pipeline, plus ``balance-delays`` for the pipelined schedule
(run by the pass manager, so ``--dump-ir``/``--stop-after`` see it). Engine: the fast engine,
with the bit widths the network was quantized for (``--profile``).
"""

from __future__ import annotations

import gc
import time

import numpy as np

from nircompile.context import RunContext
from nircompile.errors import UserError
from nircompile.lowered import build_network
from nircompile.options import OPTIONS
from nircompile.passes.calibrate import torch_threads
from nircompile.reports.progress import progress_bar, status
from nircompile.target_contract import Needs, Target

from .accounting import account
from .bundle import write_bundle
from .energy import energy_report
from .parity import parity_report, readout_errors, readout_parity
from .reference_run import ParityRuns, channels_last
from .schedule import depths


def flow(options) -> tuple[str, ...]:
    """The passes this target adds to the shared pipeline (after quantize): the pipelined
    schedule needs balanced delays."""
    return ("balance-delays",) if options.schedule == "pipelined" else ()


def make_engine(net, device: str = "cpu", **kw) -> FastSimulator:
    """The simulator of a run: the fast engine (it takes the network's bit widths)."""
    from .fast import FastSimulator
    return FastSimulator(net, device=device, **kw)


def _release_freed_memory() -> None:
    """Collect garbage, so that what the simulation left is free before parity. The freed
    blocks stay with the allocator, for the reference runs' next steps to reuse: handing
    them back to the kernel (glibc ``malloc_trim``) cost 0.4 s and a page fault per 4 KiB
    reused on the full-width detector."""
    gc.collect()


def _compiled(ctx: RunContext, res):
    """``(quantized graph, folded graph, report of balance-delays or None)`` of the driver's
    pipeline result ``res`` (compiled with :func:`flow`)."""
    steps = flow(ctx.options)
    missing = [p for p in steps if p not in res.passes_run]
    if missing:
        raise UserError(f"--stop-after {ctx.options.stop_after} stops the passes before "
                        f"{', '.join(missing)}, which --schedule {ctx.options.schedule} needs "
                        f"to simulate; stop after {steps[-1]} (or drop --stop-after)")
    return res.graph, res.folded_graph, res.report.get("flow", {}).get("balance-delays")


def start(ctx: RunContext) -> ParityRuns:
    """Before the pass pipeline: the float reference run of the traced graph (parity's
    ``float_groupnorm``) on a thread of its own, on the core the calibration passes leave
    idle (:mod:`.reference_run`); it keeps its first ``ctx.check_steps`` steps for the
    driver's trace check, finished after the passes (``ParityRuns.traced_steps``). The
    folded graph's run starts before the simulation where memory has room for three runs
    (the two references then take turns on the core the simulation leaves, step by step),
    else once the simulation has released its memory."""
    runs = ParityRuns(ctx.x, ctx.timesteps, ctx.options.device, ctx.graph,
                      ctx.options.max_memory, ctx.check_steps)
    runs.start("float_groupnorm", ctx.graph)
    return runs


def run(ctx: RunContext, compiled) -> int:
    o = ctx.options
    T = ctx.timesteps
    qgraph, folded, bal = _compiled(ctx, compiled)
    runs = ctx.started if isinstance(ctx.started, ParityRuns) else ParityRuns(
        ctx.x, T, o.device)
    schedule = o.schedule
    net = build_network(qgraph)
    dep = depths(net)
    depth = max((dep[n] for n in net.pops), default=0)
    sched = {"schedule": schedule, "depth": depth,
             "output_depth": {o: dep[l] for o, l in net.outputs.items()}}
    if schedule == "pipelined":
        sched.update(max_delay_used=bal["max_delay_used"], steps_per_frame=T + bal["depth"],
                     delays={k: v for k, v in bal["delays"].items() if v})
    else:
        sched["steps_per_frame"] = T
    sched["pipelined_steps_per_frame"] = T + depth
    device = o.device
    if runs.both_beside:     # the folded graph's run too, taking turns with the other
        runs.start("float_folded", folded)
    t0 = time.perf_counter()
    with status(ctx.console, "loihi2-sim: building the simulator"), \
            torch_threads(runs.free_cores()):
        sim = make_engine(net, device=device, keep_buffers=False)     # one run
    t_build = time.perf_counter() - t0
    ctx.timer.add("simulator build", t_build)
    for w in sim.warnings:
        ctx.warn(w)
    out_lifs = list(dict.fromkeys(net.outputs.values()))
    with progress_bar(ctx.console, f"loihi2-sim ({schedule}): steps",
                      sched["steps_per_frame"]) as advance:
        t0 = time.perf_counter()
        res = sim.run(ctx.x, T, schedule, keep_spikes=True, record_vmem=out_lifs,
                      progress=advance, max_threads=runs.free_cores())
        t_sim = time.perf_counter() - t0
    ctx.timer.add("simulation", t_sim)
    kernel_used, threads_used = sim.neuron_kernel, sim.threads
    sim.release()    # its buffers, threads and weights are not needed for parity (peak
    del sim          # memory)
    runs.start("float_folded", folded)   # (if not yet) beside the accounting and the other run
    B = int(ctx.x.shape[0])
    acc = account(net, res)
    ctx.report["schedule"] = sched
    ctx.report["layers"] = [{k: r[k] for k in (
        "name", "block", "neurons", "firing_rate", "spikes", "synaptic_events", "graded_macs",
        "macs_paper", "connections", "saturations", "wraps", "groups")} for r in acc["layers"]]
    ctx.report["groups"] = acc["groups"]
    ctx.report["blocks"] = acc["blocks"]
    ctx.report["totals"] = {**acc["totals"], "batch": B}
    ctx.report["energy"] = energy_report(acc, T, B, o.firing_rates)
    window = {n: res.window(n) for n in net.pops}
    outputs = {
        o: {"population": l, "shape": list(net.pops[l].shape),
            "mean_rate": float(window[l].mean()),
            "vmem_final_mean": float(res.vmem[l][res.latency[l] + T - 1].mean()),
            "vmem_readout": "pre-reset v of the last aligned step (integer units)"}
        for o, l in net.outputs.items()}
    vals = None
    if net.value_outputs():
        from nircompile.lowered import output_values
        vals = {name: output_values(net, name, res.window(pop, "vmem"))
                for name, pop in net.value_outputs().items()}
    res.vmem = {}    # only its last step was needed (peak memory: parity comes next)
    _release_freed_memory()
    with ctx.timer.phase("bundle writing"):     # while the references still run
        write_bundle(qgraph, ctx.out)
    runs.main_waits = True        # the references now get the main thread's core too
    with status(ctx.console, "parity: running the float model"):
        par = parity_report(window, ctx.graph, folded, ctx.x, T, out_lifs,
                            o.parity_threshold, device, timer=ctx.timer, runs=runs.runs)
    for key, r in runs.runs.items():
        ctx.timer.add_background(f"float reference run {key}", r.seconds)
    if vals is not None:
        par["readouts"] = {
            "method": "per-step value of each non-spiking output: a readout's (v[t] - v[t-1]) "
                      "/ (64 S), a membrane output's v[t] / (64 S), against the float model's "
                      "output"}
        for key, g in (("float_groupnorm", ctx.graph), ("float_folded", folded)):
            if g is None:
                continue
            r = runs.runs[key]
            par["readouts"][key] = (readout_errors(r.values, vals) if set(vals) <= set(r.values)
                                    else readout_parity(g, ctx.x, T, vals, device,
                                                        channels_last(key)))
    ctx.report["parity"] = par
    ctx.report["outputs"] = outputs
    ctx.report["simulation"] = {"engine": res.engine or "fast", "device": device,
                                "build_s": round(t_build, 3), "simulate_s": round(t_sim, 3),
                                "steps": res.steps, "neuron_kernel": kernel_used,
                                "threads": threads_used, "methods": res.methods}
    if o.save_spikes:
        ctx.out.write_npz("spikes.npz", {n: np.ascontiguousarray(v, np.uint8)
                                         for n, v in window.items()})
    if ctx.console is not None:
        _print(ctx, acc, sched, par)
    return 3 if par["passed"] is False else 0


def _print(ctx, acc, sched, par):
    from nircompile.reports.tables import table
    cols = ["name", "block", "neurons", "firing_rate", "synaptic_events", "macs_paper",
            "connections", "saturations", "wraps"]
    table("loihi2-sim: populations", cols, [[r[c] for c in cols] for r in acc["layers"]],
          ctx.console)
    bcols = ["firing_rate", "synaptic_events", "graded_macs", "macs_paper", "connections"]
    table("Blocks", ["block"] + bcols, [[b] + [v[c] for c in bcols]
                                        for b, v in acc["blocks"].items()], ctx.console)
    e = ctx.report["energy"]
    pm, cm, l1 = e["paper_model"], e["counted"], e["loihi1"]
    table("Energy per frame (uJ)", ["model", "E_SNN", "E_CNN", "ratio", "source"], [
        ["paper model", pm["e_snn_uj"], pm["e_cnn_uj"], pm["ratio"] or 0.0, pm["rates_source"]],
        ["counted events", cm["e_snn_uj"], cm["e_cnn_uj"], cm["ratio"] or 0.0, "this run"],
        ["Loihi 1 per-op", l1["total_uj"], "", "", "Davies 2018 (pre-silicon)"]], ctx.console)
    rows = []
    for k, r in par["references"].items():
        s = r["summary"]
        kp = r.get("keypoints", {})
        rows.append([k, s.get("mean_agreement"), s.get("min_agreement"),
                     s.get("output_rate_mae") or 0.0, kp.get("f1", "")])
    table("Parity (spike agreement)", ["reference", "mean", "min", "output_rate_mae",
                                       "keypoint_f1"], rows, ctx.console)
    ctx.console.print(f"schedule {sched['schedule']}: depth {sched['depth']}, "
                      f"{sched['steps_per_frame']} steps per frame; parity: {par['verdict']}")


TARGET = Target(
    "loihi2-sim", "bit-exact integer simulation, parity against the float model",
    Needs.QUANTIZED, run, flow=flow, start=start,
    options=tuple(OPTIONS[n] for n in ("save_spikes", "schedule", "device", "firing_rates",
                                      "parity_threshold")),
    outputs=("network.json", "weights.npz", "spikes.npz"))
