"""Parity of the integer simulation against the float models (spike variant).

References: (i) the traced float model with its original GroupNorm (``ctx.graph``), (ii) the
folded float model (after GN/BN folding and lowering, before quantization). LIF names are
unchanged by lowering, so layers are matched by name. Metrics come from
:mod:`nircompile.passes.fidelity` (per-layer spike agreement, output-rate MAE, keypoint
detection agreement: matched centres, precision/recall/F1).
"""

from __future__ import annotations

import numpy as np

import torch

from nircompile.executor import FloatExecutor, as_batch
from nircompile.passes.fidelity import SpikeTally, fidelity_from, keypoint_layer


def _compare(graph, x, timesteps: int, sim_spikes, output_lifs, kp, device) -> dict:
    """Run the float ``graph`` step by step and compare each step with the simulator's at
    once (neither float spike history is kept: on the full-width detector it is 720 MB)."""
    (inp,) = [graph.node(n) for n in graph.input_names()]
    ex = FloatExecutor(graph, device)
    xt = as_batch(x, inp.shape).to(ex.device)
    names = [n for n in graph.lif_names() if n in sim_spikes]
    tally, kp_ref = SpikeTally(), []
    for t in range(timesteps):
        vals = ex.step(xt, keep=set(names))
        for n in names:
            r = vals[n].to(torch.uint8).cpu().numpy()
            tally.add(n, r, sim_spikes[n][t])
            if n == kp:
                kp_ref.append(r)
        del vals
    kp_pair = (np.stack(kp_ref), sim_spikes[kp]) if kp_ref else None
    return fidelity_from(tally.result(), output_lifs, kp_pair)


def readout_parity(graph, x, timesteps: int, sim_values: dict[str, np.ndarray],
                   device: str = "cpu") -> dict:
    """Non-spiking readouts: the float ``graph``'s Output values ``[T, B, ...]`` against the
    simulator's per-step readout values (``readout_values``), per Output name:
    ``max_abs_error`` and ``rel_error`` (max |error| over max |float value|),
    ``sum_rel_error`` (the same for the readout summed over time), and
    ``argmax_agreement``: the fraction of samples whose time-summed readout has the same
    largest entry (the classification)."""
    (inp,) = [graph.node(n) for n in graph.input_names()]
    ex = FloatExecutor(graph, device)
    xt = as_batch(x, inp.shape).to(ex.device)
    names = [o for o in graph.output_names() if o in sim_values]
    ref = {o: [] for o in names}
    for _ in range(timesteps):
        vals = ex.step(xt, keep=set(names))
        for o in names:
            ref[o].append(vals[o].cpu().numpy())
    out = {}
    for o in names:
        r, q = np.stack(ref[o]).astype(np.float64), np.asarray(sim_values[o], np.float64)
        err = float(np.max(np.abs(r - q))) if r.size else 0.0
        span = float(np.max(np.abs(r))) if r.size else 0.0
        rs, qs = r.sum(0).reshape(r.shape[1], -1), q.sum(0).reshape(q.shape[1], -1)
        sspan = float(np.max(np.abs(rs))) if rs.size else 0.0
        serr = float(np.max(np.abs(rs - qs))) if rs.size else 0.0
        out[o] = {"max_abs_error": err, "rel_error": err / span if span else 0.0,
                  "sum_rel_error": serr / sspan if sspan else 0.0,
                  "argmax_agreement": float(np.mean(rs.argmax(1) == qs.argmax(1)))}
    return out


def parity_report(sim_spikes: dict[str, np.ndarray], graph, folded, x, timesteps: int,
                  output_lifs: list[str], threshold: float | None, device: str = "cpu") -> dict:
    """``sim_spikes``: aligned-equivalent trains ``[T, B, ...]`` of every population."""
    kp = keypoint_layer(graph)
    refs = {"float_groupnorm": graph}
    if folded is not None:
        refs["float_folded"] = folded
    out = {"references": {}, "output_layers": list(output_lifs), "keypoint_layer": kp}
    for key, g in refs.items():
        rep = _compare(g, x, timesteps, sim_spikes, output_lifs, kp, device)
        rep["layers_compared"] = len(rep["per_layer"])
        out["references"][key] = rep
    basis = "float_folded" if "float_folded" in out["references"] else "float_groupnorm"
    metric = out["references"][basis]["summary"]["mean_agreement"]
    out["verdict_basis"] = f"mean per-layer spike agreement vs {basis}"
    out["agreement"] = metric
    out["threshold"] = threshold
    if threshold is None:
        out["passed"] = None
        out["verdict"] = "no --parity-threshold given"
    else:
        out["passed"] = bool(metric is not None and metric >= threshold)
        worst = out["references"][basis]["summary"].get("worst_layer")
        out["verdict"] = (f"spike agreement {metric:.4f} {'>=' if out['passed'] else '<'} "
                          f"threshold {threshold} ({basis}; worst layer {worst})")
    return out
