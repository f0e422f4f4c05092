"""Parity of the integer simulation against the float models (spike variant).

References: (i) the traced float model with its original GroupNorm (``ctx.graph``), (ii) the
folded float model (after GN/BN folding and lowering, before quantization). LIF names are
unchanged by lowering, so layers are matched by name. Metrics come from
:mod:`nircompile.passes.fidelity` (per-layer spike agreement, output-rate MAE, keypoint
detection agreement: matched centres, precision/recall/F1).
"""

from __future__ import annotations

import numpy as np

from nircompile.executor import run_float
from nircompile.passes.fidelity import fidelity_report, keypoint_layer


def parity_report(sim_spikes: dict[str, np.ndarray], graph, folded, x, timesteps: int,
                  output_lifs: list[str], threshold: float | None, device: str = "cpu") -> dict:
    """``sim_spikes``: aligned-equivalent trains ``[T, B, ...]`` of every population."""
    kp = keypoint_layer(graph)
    refs = {"float_groupnorm": graph}
    if folded is not None:
        refs["float_folded"] = folded
    out = {"references": {}, "output_layers": list(output_lifs), "keypoint_layer": kp}
    for key, g in refs.items():
        ref = run_float(g, x, timesteps, device=device).spikes
        rep = fidelity_report(ref, sim_spikes, output_lifs, kp)
        del ref                   # one reference's spike history alive at a time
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
