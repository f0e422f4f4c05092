"""Time the deployment passes on the full-width BEV detector (target: < 30 s).

Builds ``SpikingBEVDetector()`` (random init), traces it at ``--size`` (default 320) and runs
``compile_graph`` (BN/GN folding with calibration, lowering, quantization, limit checks)
with T = ``--timesteps`` (default 13) and no calibration file (the documented default).
Prints the time of each phase and, last, ``compile_s: X``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--width", type=float, default=1.0)
    ap.add_argument("--timesteps", type=int, default=13)
    ap.add_argument("--profile", default="loihi2")
    a = ap.parse_args()
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    from nircompile.frontends.snntorch_fx import trace
    from nircompile.passes.pipelines import compile_graph
    torch.manual_seed(0)
    t0 = time.perf_counter()
    model = SpikingBEVDetector(width=a.width, input_size=a.size)
    graph = trace(model, (11, a.size, a.size))
    t1 = time.perf_counter()
    x = np.random.default_rng(0).random((1, 11, a.size, a.size), dtype=np.float32)
    res = compile_graph(graph, calib=None, x_default=x, timesteps=a.timesteps,
                        profile=a.profile)
    t2 = time.perf_counter()
    print(f"trace_s: {t1 - t0:.2f}")
    print(f"passes: {', '.join(res.passes_run)}")
    print(f"violations: {len(res.violations)}")
    g = res.report.get("guard", {})
    print("guard_s: lowering {:.2f} (crop {}), parameters {:.2f}".format(
        g.get("lowering", {}).get("seconds", 0.0), g.get("lowering", {}).get("frame_shape"),
        g.get("parameters", {}).get("seconds", 0.0)))
    print(f"compile_s: {t2 - t1:.2f}")


if __name__ == "__main__":
    main()
