"""``--target loihi2-sim``: bit-accurate integer simulator of the Loihi-2-style target.

Public API (semantics in ``docs/semantics.md``, bundle format in ``docs/bundle.md``)::

    simulate(graph, x, timesteps, schedule="aligned", engine="fast", device="cpu", ...)
        -> SimResult
    balance_delays(graph) -> dict           # pipelined schedule: delays + start offsets
    write_bundle(graph, out) / load_bundle(dir) -> Graph

Both engines take the bit widths from the network (``Network.bits``, from the profile the
graph was quantized with).
"""

from __future__ import annotations

from nircompile.lowered import Network, NotLowered, build_network, output_values, readout_values

from .bundle import load_bundle, write_bundle
from .result import SimResult
from .schedule import balance_delays

def simulate(graph, x, timesteps: int, schedule: str = "aligned", engine: str = "fast",
             device: str = "cpu", method: str = "auto", keep_spikes=True, record_vmem=None,
             progress=None, simulator=None) -> SimResult:
    """Simulate a lowered, quantized graph (or a :class:`Network`) on frames ``x``
    (``[B, *input_shape]`` or ``input_shape``, float; encoded with ``Input.encoding_bits``).

    ``schedule``: ``aligned`` (T steps, snnTorch timing) or ``pipelined`` (T + depth steps,
    one step per synapse group plus its ``delay``; run :func:`balance_delays` first).
    ``engine``: ``fast`` (torch, :mod:`.fast`) or ``reference`` (numpy, :mod:`.reference`);
    both give identical results; ``fast`` raises ``ValueError`` for a network whose bit
    widths it does not implement (:func:`fast_engine_problem`). ``method``: fast-path
    synapse method ``auto``, ``intmm``, ``f32`` or ``f64`` (where exact). ``keep_spikes``:
    True (every population), False (Output populations only) or a list; ``record_vmem``: True
    or a list of populations.
    ``simulator``: a prebuilt :class:`.fast.FastSimulator` to reuse.
    """
    import numpy as np
    net = graph if isinstance(graph, Network) else build_network(graph)
    from nircompile.executor import frames_view
    x = frames_view(np.asarray(x, dtype=np.float32), net.input_shape)
    if engine == "reference":
        from .reference import simulate_reference
        res = simulate_reference(net, x, timesteps, schedule, record_vmem)
        if keep_spikes is not True:
            keep = set(keep_spikes or []) | set(net.outputs.values())
            res.spikes = {k: v for k, v in res.spikes.items() if k in keep}
        return res
    if engine != "fast":
        raise ValueError(f"engine must be 'fast' or 'reference', got {engine!r}")
    from .fast import FastSimulator
    sim = simulator or FastSimulator(net, device=device, method=method, keep_buffers=False)
    valued = net.value_outputs()
    if valued and record_vmem is not True:
        record_vmem = list(record_vmem or []) + list(valued.values())
    res = sim.run(x, timesteps, schedule, keep_spikes, record_vmem, progress)
    for o, lif in valued.items():  # readouts and membrane outputs: the value is v
        res.outputs[o] = net.as_output(o, res.vmem[lif])
    return res


__all__ = ["simulate", "balance_delays", 
           "write_bundle", "load_bundle", "build_network", "readout_values", "output_values",
           "Network", "NotLowered", "SimResult"]
