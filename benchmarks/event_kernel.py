"""Benchmark: the event-driven synapse kernel against the dense exact methods, group by group
on the full-width detector, at the spike densities of a real frame and around them.

    python benchmarks/event_kernel.py [--densities 0.05 0.1 0.15 0.2] [--size 320]
                                      [--width 1.0] [--min-gmac 1.0]

Builds the BEV detector as ``benchmarks/sim_vs_snntorch.py`` does (random init, torch seed 0,
thresholds x1.5: firing rates of 0.04-0.18), simulates one frame to get each population's
firing rate, then for every synapse group the event kernel covers (and every merged
concatenation, :func:`nircompile.backends.loihi2_sim.synapse.concat_kernel`) with at least
``--min-gmac`` G multiply-adds per step: one band of output rows as the layer-at-a-time run
computes it (``MEASURE_STEPS`` steps as the batch, :func:`methods.timing_call`), on one
thread (a band task's thread), on random spike maps of each density: the fastest dense exact
method (``qconv``, ``qconv_split``, ``intmm``) and the event kernel, min of three calls each,
taking turns. Per group it prints both times and their ratio ``dense / events`` per density
(above 1: the event kernel is faster), and the group's input firing rate in the frame; the
last line counts the groups where the event kernel is faster at each density.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from _machine import machine_line

DENSE = ("qconv", "qconv_split", "qconvt", "intmm")


def _best(run, m, n=3):
    run(m)                                   # oneDNN's set-up
    t = float("inf")
    for _ in range(n):
        t0 = time.perf_counter()
        run(m)
        t = min(t, time.perf_counter() - t0)
    return t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--densities", type=float, nargs="+", default=[0.05, 0.1, 0.15, 0.2])
    p.add_argument("--size", type=int, default=320)
    p.add_argument("--width", type=float, default=1.0)
    p.add_argument("--timesteps", type=int, default=13)
    p.add_argument("--min-gmac", type=float, default=1.0,
                   help="groups with fewer G multiply-adds per step are left out")
    a = p.parse_args()

    import snntorch as snn

    from nircompile.backends.loihi2_sim import methods
    from nircompile.backends.loihi2_sim.fast import FastSimulator
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.lowered import build_network
    from nircompile.passes.pipelines import compile_graph

    T, S = a.timesteps, a.size
    torch.manual_seed(0)
    model = SpikingBEVDetector(width=a.width, input_size=S, timesteps=T).eval()
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, snn.Leaky):
                mod.threshold.mul_(1.5)
    x = np.random.default_rng(0).random((1, 11, S, S), dtype=np.float32)
    net = build_network(compile_graph(trace(model, (11, S, S)), calib=None, x_default=x,
                                      timesteps=T).graph)
    sim = FastSimulator(net, method_cache=False, measure=False)
    counts = sim.run(x, T, keep_spikes=False).counts["pops"]
    rate = {n: c["spikes"] / max(1, c["neuron_steps"]) for n, c in counts.items()}

    kernels = [(n, k, [net.groups[n].src]) for n, k in sim.kernels.items()]
    for lst in sim.concat.values():
        kernels += [(k.g.name, k, [net.groups[m].src for m in names]) for k, names in lst]
    keep = torch.get_num_threads()
    torch.set_num_threads(1)
    print(f"detector width {a.width}, 11x{S}x{S}, T={T}; one band per group, 1 thread; "
          "times in ms, ratio dense / events", flush=True)
    wins = {d: 0 for d in a.densities}
    shown = 0
    try:
        for name, k, srcs in kernels:
            if "events" not in k.candidates or k.g.graded:
                continue
            co = int(np.prod(k.g.out_shape))
            gmac = co * int(np.prod(k.wm.shape[1:])) / 1e9
            if gmac < a.min_gmac:
                continue
            dense = [m for m in k.candidates if m in DENSE]
            size = {s: int(np.prod(net.pops[s].shape)) for s in srcs}
            src_rate = sum(rate[s] * size[s] for s in srcs) / sum(size.values())
            cells = []
            for d in a.densities:
                run = methods.timing_call(k, methods.spike_map(k, d, 0))
                forced = methods.timing_call(k, methods.spike_map(k, d, 0), force_events=True)
                t_d = min(_best(run, m) for m in dense)
                t_e = _best(forced, "events")
                wins[d] += t_e < t_d
                cells.append(f"{d:g}: {t_d * 1e3:6.1f} / {t_e * 1e3:6.1f} = {t_d / t_e:4.2f}")
            shown += 1
            print(f"{name[:58]:58s} {gmac:5.2f} GMAC/step, frame rate {src_rate:.3f} | "
                  + " | ".join(cells), flush=True)
    finally:
        torch.set_num_threads(keep)
    print(machine_line())
    print(f"event kernel faster than the fastest dense method, of {shown} groups: "
          + ", ".join(f"{wins[d]} at density {d:g}" for d in a.densities))


if __name__ == "__main__":
    main()
