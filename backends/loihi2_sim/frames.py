"""One compiled network, many frames: the per-frame work of ``nircompile validate``.

:class:`FrameSimulator` is built once per worker process from the compiled graphs (pickled
once) and simulates one frame per :meth:`FrameSimulator.run` call with the same engine,
schedule and parity references as ``--target loihi2-sim`` (:mod:`.target`), returning the
frame's numbers as a flat dict (one CSV row). The quantized graph must come from the
target's flow (:func:`.target.flow`: for the pipelined schedule, delays balanced by the pass
``balance-delays``); the engine is chosen as the target chooses it (:func:`.target.make_engine`).
"""

from __future__ import annotations

import time

import numpy as np

from nircompile.executor import frames_view
from nircompile.lowered import build_network

from .accounting import account
from .parity import parity_report
from .target import flow, make_engine


class FrameSimulator:
    """``qgraph``: the quantized graph as the loihi2-sim target simulates it (compiled with
    the passes of :meth:`flow`); ``graph``: the traced float graph; ``folded``: the folded
    float graph (or None). ``schedule``: aligned or pipelined. ``warnings``: report lines
    (the engine's)."""

    #: the passes the compile of ``qgraph`` must add for ``options.schedule``
    flow = staticmethod(flow)

    def __init__(self, qgraph, graph, folded, timesteps: int, schedule: str = "aligned",
                 device: str = "cpu", net=None, methods: dict | None = None):
        """``net``/``methods``: the lowered network and the engine's method choice
        (:meth:`methods`) of a simulator built before, to build this one without lowering or
        timing again (``qgraph`` is then unused); the results are the same, every method is
        exact."""
        self.net = net if net is not None else build_network(qgraph)
        if schedule == "pipelined" and not any(p.start_offset for p in self.net.pops.values()):
            raise ValueError("the pipelined schedule needs a graph compiled with the "
                             "balance-delays pass (FrameSimulator.flow)")
        if methods is None:
            self.sim = make_engine(self.net, device=device)
        else:
            self.sim = make_engine(self.net, device=device, measure=False)
            _apply_methods(self.sim, methods)
        self.warnings = list(self.sim.warnings)
        self.graph, self.folded = graph, folded
        self.T, self.schedule, self.device = int(timesteps), schedule, device
        self.out_lifs = list(dict.fromkeys(self.net.outputs.values()))

    def methods(self) -> dict:
        """The engine's chosen synapse method per group and per merged concatenation."""
        return {"groups": {n: k.choice() for n, k in self.sim.kernels.items()},
                "concat": {p: [[names, k.choice()] for k, names in ks]
                           for p, ks in getattr(self.sim, "concat", {}).items()}}

    def run(self, x: np.ndarray, keep_outputs: bool = False) -> dict:
        """Simulate frame ``x`` (``[C, H, W]`` or ``[1, C, H, W]`` float32; a 1-d signal
        model's ``[C, L]`` or ``[1, C, L]``, see :func:`nircompile.executor.frames_view`) and compare with
        both float references. Keys: ``agreement`` (mean per-layer spike agreement vs the
        folded float model, the loihi2-sim verdict basis), ``min_layer_agreement`` and
        ``worst_layer``, ``agreement_groupnorm`` (vs the traced float model with its
        GroupNorm), ``output_rate_mae``, ``keypoint_f1`` (None without a keypoint head),
        ``firing_rate`` (spikes / neuron / step over all populations), ``synaptic_events``,
        ``seconds`` (this frame's wall time). With ``keep_outputs``: also ``outputs``, the
        output populations' spikes (uint8 ``[T, 1, ...]``, aligned steps) by name."""
        t0 = time.perf_counter()
        # a 1-d signal model's frames come in its own [C, L] layout: the graph's [C, 1, L]
        x = frames_view(np.asarray(x, np.float32), tuple(self.net.input_shape))
        res = self.sim.run(x, self.T, self.schedule, keep_spikes=True)
        self.sim.release()      # the parity run that follows needs the memory
        window = {n: res.window(n) for n in self.net.pops}
        par = parity_report(window, self.graph, self.folded, x, self.T, self.out_lifs, None,
                            self.device)
        acc = account(self.net, res)
        basis = par["basis"]
        s = par["references"][basis]["summary"]
        kp = par["references"][basis].get("keypoints") or {}
        gn = par["references"].get("float_groupnorm", {}).get("summary", {})
        rec = {"agreement": par["agreement"], "min_layer_agreement": s.get("min_agreement"),
                "worst_layer": s.get("worst_layer"),
                "agreement_groupnorm": gn.get("mean_agreement"),
                "output_rate_mae": s.get("output_rate_mae"), "keypoint_f1": kp.get("f1"),
                "firing_rate": acc["totals"]["firing_rate"],
                "synaptic_events": int(acc["totals"]["synaptic_events"]),
                "seconds": round(time.perf_counter() - t0, 4)}
        if keep_outputs:
            rec["outputs"] = {n: np.ascontiguousarray(window[n], np.uint8)
                              for n in self.out_lifs}
        return rec


def _apply_methods(sim, methods: dict) -> None:
    """Set the methods of :meth:`FrameSimulator.methods` where this engine verified them."""
    for n, m in methods["groups"].items():
        k = sim.kernels.get(n)
        if k is not None:
            k.set_choice(m)
    for p, entries in methods["concat"].items():
        chosen = {tuple(names): m for names, m in entries}
        for k, names in getattr(sim, "concat", {}).get(p, []):
            m = chosen.get(tuple(names))
            if m is not None:
                k.set_choice(m)
