"""The two schedules and delay balancing.

* **aligned** (default, snnTorch's timing): within one timestep every population sees the
  spikes its sources emitted in the same timestep (topological order); ``delay`` and
  ``start_offset`` are ignored. ``T`` steps are simulated.
* **pipelined** (hardware timing, like Lava): a synapse group delivers the spikes of step
  ``t - 1 - delay`` (one step of synaptic latency plus its programmed delay); a recurrent
group (a population's synapses onto itself) reads step ``t - 1`` in both schedules, which is
the same aligned step once the population is shifted by its depth; a population is
  held at rest (``u = v = 0``, no spikes) while ``t < start_offset``. The graded input is the
  same frame at every step ``>= 0``.

:func:`balance_delays` gives every population its depth ``d`` (``d(Input) = 0``,
``d(P) = max over groups (d(src) + 1)``), sets each group's ``delay = d(P) - d(src) - 1``
so that all paths into a population arrive together, and ``start_offset = d(P)`` (held at
rest until its first valid input, like Lava NetX reset offsets). Then pipelined step
``t + d(P)`` equals aligned step ``t`` for every population, bit for bit; a frame of ``T``
steps needs ``T + depth`` steps.
"""

from __future__ import annotations

from nircompile.errors import UserError
from nircompile.intsem import MAX_DELAY


def depths(net) -> dict[str, int]:
    d = {net.input: 0}
    for n, p in net.pops.items():
        d[n] = max(d[net.groups[g].src] + 1 for g in p.groups if not net.groups[g].recurrent)
    return d


def balance_delays(graph, max_delay: int = MAX_DELAY) -> dict:
    """Set synapse ``delay`` and LIF ``start_offset`` of a lowered graph **in place** for the
    pipelined schedule. Returns ``{"depth", "latency": {pop: d}, "delays": {group: delay},
    "max_delay_used"}``; raises :class:`UserError` when a delay would exceed ``max_delay``."""
    from nircompile.lowered import build_network
    net = build_network(graph)
    d = depths(net)
    delays, too_long = {}, []
    for gname, g in net.groups.items():
        if g.recurrent:
            continue             # one step of latency is the recurrence itself: delay 0
        delay = d[g.target] - d[g.src] - 1
        if delay > max_delay:
            too_long.append(f"{gname} ({delay})")
        delays[gname] = delay
    if too_long:
        raise UserError(f"delay balancing needs delays above {max_delay} steps for "
                        f"{', '.join(too_long[:5])}; the hardware field is 6 bit")
    for gname, delay in delays.items():
        graph.node(gname).delay = int(delay)
    for n in net.pops:
        graph.node(n).start_offset = int(d[n])
    lat = {n: d[n] for n in net.pops}
    outs = [net.outputs[o] for o in net.outputs]
    return {"depth": max(lat.values(), default=0), "latency": lat, "delays": delays,
            "max_delay_used": max(delays.values(), default=0),
            "output_depth": {o: lat[net.outputs[o]] for o in net.outputs},
            "balanced": True, "outputs_depth_max": max((lat[l] for l in outs), default=0)}


def lags(net, schedule: str, timesteps: int):
    """``(lag per group, latency per population, depth, steps)`` of a schedule."""
    if schedule == "aligned":
        lag = {g: int(grp.recurrent) for g, grp in net.groups.items()}
        lat = {n: 0 for n in net.pops}
        return lag, lat, 0, int(timesteps)
    if schedule != "pipelined":
        raise UserError(f"unknown schedule {schedule!r}; use aligned or pipelined")
    lag = {g: 1 + grp.delay for g, grp in net.groups.items()}
    lat = {net.input: 0}
    for n, p in net.pops.items():
        lat[n] = max(lat[net.groups[g].src] + lag[g] for g in p.groups
                     if not net.groups[g].recurrent)
    lat.pop(net.input)
    depth = max(lat.values(), default=0)
    return lag, lat, depth, int(timesteps) + depth

