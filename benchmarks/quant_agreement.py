"""Spike agreement of the integer simulator with the folded float graph, per public-zoo case,
with the quantizer's scale search off and on (``nircompile/passes/scale_search.py``).

Each case is built as ``tests/public_zoo/runner.py`` builds it (random weights tuned to
~0.15 spikes per step, two random frames that both calibrate and are measured), compiled
twice in this process (search off, then on) and simulated by the fast engine; the figure is
the mean over spiking populations of the fraction of equal spikes, as the runner reports it.
The last column is the seconds the search added to the quantize pass.

    python benchmarks/quant_agreement.py [--only NAME ...]
    python benchmarks/quant_agreement.py --full-width [--size 320] [--repeat 2]

``--full-width``: instead, the compile time of the full-width BEV detector (random init,
T = 13, no calibration file, as ``benchmarks/compile_full_width.py``), search off and on
alternately in this process, with the quantize pass's seconds and the search's.
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import numpy as np  # noqa: E402

from nircompile.backends.loihi2_sim import build_network, simulate  # noqa: E402
from nircompile.errors import UserError  # noqa: E402
from nircompile.executor import run_float  # noqa: E402
from nircompile.frontends.snntorch_fx import trace  # noqa: E402
from nircompile.passes import pipelines  # noqa: E402
from nircompile.passes.quantize import Quantize  # noqa: E402
from public_zoo import CASES  # noqa: E402
from public_zoo.runner import build  # noqa: E402


def compile_with(g, x, T: int, search: bool):
    """``(CompileResult, Quantize pass)`` of the default pipeline with the search set."""
    made = []

    def quantize(*a, **kw):
        made.append(Quantize(*a, scale_search=search, **kw))
        return made[-1]
    old = pipelines.Quantize
    pipelines.Quantize = partial(quantize)
    try:
        comp = pipelines.compile_graph(g, calib=None, x_default=x, timesteps=T)
    finally:
        pipelines.Quantize = old
    return comp, made[-1]


def agreement(case, search: bool) -> tuple[float, float]:
    """(mean spike agreement, search seconds) of one compile of ``case``."""
    model, x = build(case)
    T = case.timesteps
    comp, q = compile_with(trace(model, case.input_shape), x, T, search)
    net = build_network(comp.graph)
    sim = simulate(net, x, T)
    fl = run_float(comp.folded_graph, x, T)
    spiking = [n for n in net.pops if n not in net.readouts and n in fl.spikes]
    agree = float(np.mean([(fl.spikes[n] == sim.spikes[n]).mean() for n in spiking]))
    return agree, q.search_seconds


def full_width(size: int, repeat: int) -> None:
    import time

    import torch

    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    torch.manual_seed(0)
    g = trace(SpikingBEVDetector(input_size=size), (11, size, size))
    x = np.random.default_rng(0).random((1, 11, size, size), dtype=np.float32)
    for _ in range(repeat):
        for search in (False, True):
            t0 = time.perf_counter()
            comp, q = compile_with(g, x, 13, search)
            total = time.perf_counter() - t0
            sec = {r["name"]: r["seconds"] for r in comp.report["passes"]}["quantize"]
            sel = q.report.get("scale_search", {})
            print(f"search {'on ' if search else 'off'}: compile {total:.2f} s, quantize pass "
                  f"{sec:.2f} s, search {q.search_seconds:.2f} s "
                  f"{ {k: v for k, v in sel.items() if k != 'method'} }", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="case names to run")
    ap.add_argument("--full-width", action="store_true", help="time the full-width detector")
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--repeat", type=int, default=2)
    a = ap.parse_args()
    if a.full_width:
        full_width(a.size, a.repeat)
        return
    print(f"{'case':40s} {'default':>8s} {'search':>8s} {'delta':>7s} {'search s':>9s}")
    rows = []
    for c in CASES:
        if a.only and c.name not in a.only:
            continue
        try:
            before, _ = agreement(c, False)
            after, sec = agreement(c, True)
        except UserError as exc:
            print(f"{c.name:40s} refused: {str(exc).splitlines()[0][:60]}")
            continue
        rows.append((before, after))
        print(f"{c.name:40s} {before:8.3f} {after:8.3f} {after - before:+7.3f} {sec:9.3f}",
              flush=True)
    if rows:
        b, s = np.array(rows).T
        print(f"{'mean':40s} {b.mean():8.3f} {s.mean():8.3f} {s.mean() - b.mean():+7.3f}")
        print(f"cases >= 0.9: default {int((b >= 0.9).sum())}/{len(b)}, "
              f"search {int((s >= 0.9).sum())}/{len(s)}")


if __name__ == "__main__":
    main()
