"""Spike agreement of the integer simulator with the folded float graph, per public-zoo case,
with the quantizer's scale search off and on (``nircompile/passes/scale_search.py``).

Each case is built as ``tests/public_zoo/runner.py`` builds it (random weights tuned to
~0.15 spikes per step, two random frames that both calibrate and are measured), compiled
twice in this process (search off, then on) and simulated by the fast engine; the figure is
the mean over spiking populations of the fraction of equal spikes, as the runner reports it.
The last column is the seconds the search added to the quantize pass.

    python benchmarks/quant_agreement.py [--only NAME ...]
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


def agreement(case, search: bool) -> tuple[float, float]:
    """(mean spike agreement, search seconds) of one compile of ``case``."""
    model, x = build(case)
    T = case.timesteps
    g = trace(model, case.input_shape)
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
    net = build_network(comp.graph)
    sim = simulate(net, x, T)
    fl = run_float(comp.folded_graph, x, T)
    spiking = [n for n in net.pops if n not in net.readouts and n in fl.spikes]
    agree = float(np.mean([(fl.spikes[n] == sim.spikes[n]).mean() for n in spiking]))
    return agree, made[-1].search_seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="case names to run")
    a = ap.parse_args()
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
