"""Benchmark: the simulator's default thread choice beside a busy process.

    python benchmarks/sim_threads_contention.py [--size 128] [--width 0.5] [--timesteps 13]
                                                [--rounds 3] [--no-busy]

Compiles the BEV detector (random init, torch seed 0) and times one frame of the fast
simulator with 1 thread, with 2 threads and with the default (``threads=None``: torch's
count, but at most the cores idle when the run starts), alternating, ``--rounds`` frames
each; the fastest frame of each counts. Unless ``--no-busy`` a second process spins on one
core meanwhile. The last line gives the three times and default / 1 thread (<= 1 is the
goal: the default is never slower than one thread).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=128)
    p.add_argument("--width", type=float, default=0.5)
    p.add_argument("--timesteps", type=int, default=13)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--no-busy", action="store_true", help="no competing busy process")
    a = p.parse_args(argv)
    from nircompile.backends.loihi2_sim import build_network
    from nircompile.backends.loihi2_sim.fast import FastSimulator
    from nircompile.examples.bev_detector.model import SpikingBEVDetector, block_of
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.passes.pipelines import compile_graph

    S, T = a.size, a.timesteps
    torch.manual_seed(0)
    model = SpikingBEVDetector(width=a.width, input_size=S, timesteps=T).eval()
    x = np.random.default_rng(0).random((1, 11, S, S), dtype=np.float32)
    g = trace(model, (11, S, S))
    g.meta["blocks"] = {n: block_of(n) or n.split(".")[0] for n in g.names()}
    net = build_network(compile_graph(g, calib=None, x_default=x, timesteps=T).graph)
    sims = {"1 thread": FastSimulator(net, threads=1, measure=False),
            "2 threads": FastSimulator(net, threads=2, measure=False),
            "default": FastSimulator(net, measure=False)}
    for s in sims.values():
        s.run(x, 1, keep_spikes=False)               # warm-up (kernel compile or cache load)
    spin = None if a.no_busy else subprocess.Popen([sys.executable, "-c", "while True: pass"])
    best = {k: float("inf") for k in sims}
    try:
        time.sleep(0.5)
        for r in range(a.rounds):
            for k, s in sims.items():
                t0 = time.perf_counter()
                s.run(x, T, keep_spikes=False)
                dt = time.perf_counter() - t0
                best[k] = min(best[k], dt)
                print(f"round {r + 1}, {k}: {dt:.3f} s per frame ({s.threads} threads used)",
                      flush=True)
    finally:
        if spin is not None:
            spin.kill()
            spin.wait()
    load = "beside a busy process" if spin is not None else "no extra load"
    print(f"detector width {a.width}, {S} x {S}, T={T}, {load}: "
          + ", ".join(f"{k} {v:.3f} s" for k, v in best.items())
          + f"; default / 1 thread {best['default'] / best['1 thread']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
