"""Calibration runs: the float executor plus statistics taps.

:func:`run_with_stats` runs a graph for ``T`` steps on a batch of frames and, on the samples
selected by ``stats_mask`` (the calibration frames of a combined calibration + held-out batch),
collects

* per GroupNorm node and timestep: per-sample, per-group mean and biased variance of the GN
  input (``gn[name] = {"mean": [T, B, G], "var": [T, B, G]}``);
* per LIF, per channel (axis 1 of ``[B, C, ...]``): ``max_abs_mem`` (max ``|m|``, the membrane
  after the update and before the reset) and ``max_abs_in`` (max ``|I|``, the summed synaptic
  input without the folded bias), the quantities the quantizer's headroom is computed from;
  per LIF, per neuron (the per-sample shape): ``mean_spikes``, the spike rate (spikes per
  neuron per step, averaged over the selected samples and the ``T`` steps), which the
  quantizer's scale search weighs the rounding error of each weight with.

It also returns every LIF's spikes ``[T, B, ...]`` (uint8) for all samples, so one run gives
both statistics (calibration frames) and reference spikes (held-out frames).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch

from nircompile.executor import FloatExecutor, as_batch
from nircompile.geometry import layer_counts
from nircompile.ir import Graph


#: torch threads for calibration / fidelity runs. They are many small steps (cropped frames);
#: measured on the shared 2-core machine under load, 1 thread ran a 4-step full-width run on a
#: 32x32 crop in 0.5 s and 2 threads in 10-15 s (OpenMP spin-waiting when oversubscribed).
CALIB_THREADS = 1


@contextlib.contextmanager
def torch_threads(n: int | None = None):
    """Temporarily run torch with ``n`` intra-op threads (default :data:`CALIB_THREADS`);
    the previous setting is restored."""
    n = CALIB_THREADS if n is None else n
    old = torch.get_num_threads()
    if n and n != old:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if n and n != old:
            torch.set_num_threads(old)


@dataclass
class CalibRun:
    spikes: dict[str, np.ndarray] = field(default_factory=dict)
    gn: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    lif: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


class _StatsExecutor(FloatExecutor):
    def __init__(self, graph: Graph, n_stats: int | None, gn: bool, lif: bool):
        super().__init__(graph)
        self.n_stats, self.want_gn, self.want_lif = n_stats, gn, lif
        self.gn_mean: dict[str, list] = {}
        self.gn_var: dict[str, list] = {}
        self.max_mem: dict[str, torch.Tensor] = {}
        self.max_in: dict[str, torch.Tensor] = {}
        self.spike_sum: dict[str, torch.Tensor] = {}
        self.spike_steps: dict[str, int] = {}

    def _sel(self, t: torch.Tensor) -> torch.Tensor:
        return t if self.n_stats is None else t[:self.n_stats]  # a view: no copy

    def _op_GroupNorm(self, n, node, args, x):
        if self.want_gn:
            xs = self._sel(args[0]).double()
            b = xs.shape[0]
            xs = xs.reshape(b, node.num_groups, -1)
            self.gn_mean.setdefault(n, []).append(xs.mean(-1).numpy())
            self.gn_var.setdefault(n, []).append(xs.var(-1, unbiased=False).numpy())
        return super()._op_GroupNorm(n, node, args, x)

    @staticmethod
    def _chan_max(t: torch.Tensor) -> torch.Tensor:
        dims = tuple(d for d in range(t.dim()) if d != 1)
        return torch.amax(t.abs(), dim=dims)

    def _op_LIF(self, n, node, args, x):
        out = super()._op_LIF(n, node, args, x)
        if self.want_lif:
            cur = args[0]
            for a in args[1:]:
                cur = cur + a
            cur = self.u_in.get(n, cur)   # synaptic current / recurrent input included
            mi = self._chan_max(self._sel(cur))
            mm = self._chan_max(self._sel(self.mem[n]))
            self.max_in[n] = mi if n not in self.max_in else torch.maximum(self.max_in[n], mi)
            self.max_mem[n] = mm if n not in self.max_mem else torch.maximum(self.max_mem[n], mm)
            rate = self._sel(out).double().mean(0)
            self.spike_sum[n] = rate if n not in self.spike_sum else self.spike_sum[n] + rate
            self.spike_steps[n] = self.spike_steps.get(n, 0) + 1
        return out

    def _readout_stats(self, n, args) -> None:
        if self.want_lif:
            cur = args[0]
            for a in args[1:]:
                cur = cur + a
            cur = self.u_in.get(n, cur)   # a current memory's state (what u holds)
            mi = self._chan_max(self._sel(cur))
            mm = self._chan_max(self._sel(self.mem[n]))
            self.max_in[n] = mi if n not in self.max_in else torch.maximum(self.max_in[n], mi)
            self.max_mem[n] = mm if n not in self.max_mem else torch.maximum(self.max_mem[n], mm)

    # every readout type (``Readout`` and its subclasses, each with its own ``_op_``) records
    # its statistics: the quantizer sizes a readout's scale from them alone
    def _op_Readout(self, n, node, args, x):
        out = super()._op_Readout(n, node, args, x)
        self._readout_stats(n, args)
        return out

    def _op_LeakyReadout(self, n, node, args, x):
        out = super()._op_LeakyReadout(n, node, args, x)
        self._readout_stats(n, args)
        return out


def run_with_stats(graph: Graph, x: np.ndarray, timesteps: int, n_stats: int | None = None,
                   gn: bool = True, lif: bool = True, spikes_from: int | None = 0) -> CalibRun:
    """Run ``graph`` on frames ``x`` ``[B, ...]``; statistics from the first ``n_stats``
    samples (all when None). ``spikes``: every LIF's uint8 spikes ``[T, B', ...]`` of the
    samples from ``spikes_from`` on (None: no spikes kept)."""
    (inp,) = [graph.node(n) for n in graph.input_names()]
    xt = as_batch(x, inp.shape)
    B = xt.shape[0]
    ex = _StatsExecutor(graph, n_stats if n_stats is not None and n_stats < B else None, gn, lif)
    lifs = graph.lif_names()
    trains = {n: [] for n in lifs}
    with torch_threads():
        for _ in range(timesteps):
            vals = ex.step(xt)
            if spikes_from is not None:
                for n in lifs:
                    trains[n].append(vals[n][spikes_from:].to(torch.uint8))
            del vals
    run = CalibRun()
    if spikes_from is not None:
        run.spikes = {n: torch.stack(trains[n]).numpy() for n in lifs}
    run.gn = {n: {"mean": np.stack(ex.gn_mean[n]), "var": np.stack(ex.gn_var[n])}
              for n in ex.gn_mean}
    run.lif = {n: {"max_abs_mem": ex.max_mem[n].numpy().astype(np.float64),
                   "max_abs_in": ex.max_in[n].numpy().astype(np.float64)} for n in ex.max_mem}
    for n, tot in ex.spike_sum.items():
        run.lif[n]["mean_spikes"] = (tot / ex.spike_steps[n]).numpy()
    return run


def center_crop(x: np.ndarray, size: int) -> np.ndarray:
    """Central ``size x size`` window of frames ``[B, C, H, W]``."""
    h, w = x.shape[-2:]
    i, j = (h - size) // 2, (w - size) // 2
    return np.ascontiguousarray(x[..., i:i + size, j:j + size])


def graph_accepts(graph: Graph, shape: tuple[int, ...]) -> bool:
    """Whether the graph's shape rules accept a different per-sample input ``shape``."""
    g = graph
    (name,) = g.input_names()
    node = g.node(name)
    old = node.shape
    try:
        node.shape = tuple(shape)
        _, problems = g._infer(stop_on_error=True)
        return not problems
    finally:
        node.shape = old


def synapse_macs_per_step(graph: Graph) -> int:
    """Multiply-accumulates of one timestep with every input non-zero, counted on the
    synapses that exist (the ``connections`` of :func:`nircompile.geometry.layer_counts`,
    summed over the synapse nodes): the cost unit of the calibration budget."""
    shapes = graph.infer_shapes()
    return sum(layer_counts(node, shapes[graph.inputs(n)[0]], shapes[n])[1]
               for n, node in graph.items() if node.is_synapse)


def choose_crop(graph: Graph, frames: int, timesteps: int, runs: int,
                budget_macs: float) -> int | None:
    """Largest square crop (side a multiple of 16, or any side the graph accepts) whose
    calibration cost ``runs * frames * timesteps * MACs(crop)`` fits ``budget_macs``;
    None when the full frame fits (or the input is not an image)."""
    (inp,) = [graph.node(n) for n in graph.input_names()]
    if len(inp.shape) != 3:
        return None
    c, h, w = inp.shape
    full = synapse_macs_per_step(graph)
    if full * frames * timesteps * runs <= budget_macs:
        return None
    per_px = full / (h * w)
    side = int(np.sqrt(budget_macs / (per_px * frames * timesteps * runs)))
    for s in range(min(side, h, w), 0, -1):
        if s % 16 == 0 and graph_accepts(graph, (c, s, s)):
            return s
    for s in range(16, min(h, w), 16):  # nothing fits the budget: the smallest legal crop
        if graph_accepts(graph, (c, s, s)):
            return s
    return None


class _TeacherForced(FloatExecutor):
    """Every spiking population passes the reference spikes downstream and records its own:
    each population sees the reference model's inputs, so its spikes measure its own error
    only (teacher forcing)."""

    def __init__(self, graph: Graph, reference: dict[str, torch.Tensor]):
        super().__init__(graph)
        self.reference, self.t = reference, 0
        self.own: dict[str, list] = {n: [] for n in reference}

    def _op_LIF(self, n, node, args, x):
        out = super()._op_LIF(n, node, args, x)
        ref = self.reference.get(n)
        if ref is None:
            return out
        self.own[n].append(out.to(torch.uint8))
        return ref[self.t].to(out.dtype)


def run_teacher_forced(graph: Graph, x: np.ndarray, timesteps: int,
                       reference: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Spikes ``[T, B, ...]`` (uint8) of every population of ``graph`` named in
    ``reference`` when every such population's input spikes are the reference's (the same
    population names, e.g. a dequantized graph against its float graph)."""
    (inp,) = [graph.node(n) for n in graph.input_names()]
    xt = as_batch(x, inp.shape)
    ref = {n: torch.as_tensor(v) for n, v in reference.items()
           if n in graph.lif_names()}
    ex = _TeacherForced(graph, ref)
    with torch_threads():
        for t in range(timesteps):
            ex.t = t
            ex.step(xt)
    return {n: torch.stack(v).numpy() for n, v in ex.own.items() if v}
