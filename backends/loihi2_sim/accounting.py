"""Synaptic-operation accounting per population, synapse group and block.

* ``synaptic_events`` of a group: for every non-zero input (a spike, or a non-zero graded
  input pixel), the number of synapses it actually drives (borders, stride and padding
  included), summed over the simulated steps. Counted exactly by both engines; for binary
  groups these are accumulate-only ops (AC), for the graded first layer they are MACs.
* ``macs_paper`` / ``connections``: :func:`nircompile.geometry.layer_counts` per group
  (paper convention ``C_in/groups * k^2 * C_out * H_out * W_out``; true synapses). A layer
  split into several groups (one per concatenated source) sums back to the original layer.
* A population row sums the groups that drive it (its input synapses, the convention of the
  paper's per-layer MAC table) and carries its own spikes, saturations and wraps.
* Blocks: ``graph.meta["blocks"]`` (split groups map to their original layer's block).
"""

from __future__ import annotations

import numpy as np

from nircompile.geometry import layer_counts
from nircompile.lowered import Network



def account(net: Network, res) -> dict:
    """``{"layers", "groups", "blocks", "totals"}`` from a :class:`SimResult`."""
    groups, layers = [], []
    gc = res.counts["groups"]
    for gname, g in net.groups.items():
        macs, conns = layer_counts(g.node, g.in_shape, g.out_shape)
        groups.append({
            "name": gname, "source": g.src, "target": g.target, "kind": g.kind,
            "block": net.block_of(gname), "graded": g.graded,
            "synaptic_events": int(gc[gname]["events"]),
            "events_per_step": gc[gname]["events"] / max(1, res.steps),
            "macs_paper": int(macs), "connections": int(conns),
            "weight_exp": g.exp, "delay": g.delay, "method": res.methods.get(gname, ""),
        })
    by_target: dict[str, list[dict]] = {}
    for row in groups:
        by_target.setdefault(row["target"], []).append(row)
    for n, p in net.pops.items():
        c = res.counts["pops"][n]
        rows = by_target.get(n, [])
        neurons = int(np.prod(p.shape))
        layers.append({
            "name": n, "block": net.block_of(n), "neurons": neurons,
            "firing_rate": c["spikes"] / c["neuron_steps"] if c["neuron_steps"] else 0.0,
            "spikes": int(c["spikes"]),
            "synaptic_events": sum(r["synaptic_events"] for r in rows if not r["graded"]),
            "graded_macs": sum(r["synaptic_events"] for r in rows if r["graded"]),
            "macs_paper": sum(r["macs_paper"] for r in rows),
            "connections": sum(r["connections"] for r in rows),
            "saturations": int(c["saturations"]), "wraps": int(c["wraps"]),
            "neuron_steps": int(c["neuron_steps"]), "groups": [r["name"] for r in rows],
        })
    blocks: dict[str, dict] = {}
    for r in layers:
        b = blocks.setdefault(r["block"], {k: 0 for k in (
            "neurons", "spikes", "neuron_steps", "synaptic_events", "graded_macs",
            "macs_paper", "connections", "saturations", "wraps")})
        for k in b:
            b[k] += r[k]
    for b in blocks.values():
        b["firing_rate"] = b["spikes"] / b["neuron_steps"] if b["neuron_steps"] else 0.0
    keys = ("neurons", "spikes", "neuron_steps", "synaptic_events", "graded_macs",
            "macs_paper", "connections", "saturations", "wraps")
    totals = {k: sum(r[k] for r in layers) for k in keys}
    totals["firing_rate"] = (totals["spikes"] / totals["neuron_steps"]
                             if totals["neuron_steps"] else 0.0)
    totals["steps"] = res.steps
    totals["timesteps"] = res.timesteps
    totals["populations"] = len(layers)
    totals["synapse_groups"] = len(groups)
    return {"layers": layers, "groups": groups, "blocks": blocks, "totals": totals}
