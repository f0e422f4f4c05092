"""``--target float``: run the traced graph in the float32 reference executor.

Report section ``layers``: per LIF population ``name``, ``neurons`` and mean ``firing_rate``
(spikes per neuron per timestep over all frames and steps); ``outputs``: mean of each output.
"""

from __future__ import annotations

import numpy as np

from nircompile.context import RunContext
from nircompile.executor import run_float
from nircompile.options import OPTIONS
from nircompile.reports.progress import progress_bar
from nircompile.reports.tables import table
from nircompile.target_contract import Needs, Target


def spikes_npz(spikes: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``spikes.npz`` content: LIF module path -> uint8 ``[T, B, ...]``."""
    return {k: np.ascontiguousarray(v, dtype=np.uint8) for k, v in spikes.items()}


def run(ctx: RunContext, compiled=None) -> int:
    g = ctx.graph
    with progress_bar(ctx.console, "float reference: timesteps", ctx.timesteps) as advance, \
            ctx.timer.phase("float run"):
        res = run_float(g, ctx.x, ctx.timesteps, device=ctx.options.device, progress=advance)
    shapes = g.infer_shapes()
    layers = [{"name": n, "neurons": int(np.prod(shapes[n])),
               "firing_rate": float(s.mean())} for n, s in res.spikes.items()]
    ctx.report["layers"] = layers
    ctx.report["outputs"] = {n: {"shape": list(v.shape[2:]), "mean": float(v.mean())}
                             for n, v in res.outputs.items()}
    if ctx.options.save_spikes:
        ctx.out.write_npz("spikes.npz", spikes_npz(res.spikes))
    if ctx.console is not None:
        table("Float reference: firing rates", ["layer", "neurons", "firing_rate"],
              [[r["name"], r["neurons"], r["firing_rate"]] for r in layers], ctx.console)
    return 0


TARGET = Target("float", "float32 reference run of the traced graph", Needs.FLOAT, run,
                options=(OPTIONS["save_spikes"], OPTIONS["device"]), outputs=("spikes.npz",))
