"""What a simulation returns (both engines return the same structure)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SimResult:
    """Result of :func:`nircompile.backends.loihi2_sim.simulate`.

    ``steps`` timesteps were simulated: ``timesteps`` for the aligned schedule,
    ``timesteps + depth`` for the pipelined one. ``latency[pop]`` is the step offset of a
    population against the aligned schedule (0 when aligned): pipelined step
    ``t + latency[pop]`` equals aligned step ``t``. Arrays are ``[steps, B, *shape]`` in the
    IR's axis order (``C, H, W``; the fast engine's spike trains of such populations are
    views of channels-last memory, :func:`ir_train`): ``spikes`` uint8 (populations asked for), ``vmem`` int32
    pre-reset ``v`` (populations asked for), ``outputs`` (Output name -> spikes of its LIF).
    ``counts["pops"][name]``: ``spikes``, ``saturations`` (``v`` clamped), ``wraps`` (``u``
    wrapped), ``neuron_steps`` (neurons x steps updated); ``counts["groups"][name]``:
    ``events`` (synapses driven by non-zero inputs, summed over steps), ``steps_active``.
    """

    schedule: str
    steps: int
    timesteps: int
    latency: dict[str, int]
    depth: int
    spikes: dict[str, np.ndarray] = field(default_factory=dict)
    vmem: dict[str, np.ndarray] = field(default_factory=dict)
    outputs: dict[str, np.ndarray] = field(default_factory=dict)
    counts: dict = field(default_factory=lambda: {"pops": {}, "groups": {}})
    output_lif: dict[str, str] = field(default_factory=dict)
    engine: str = ""
    methods: dict[str, str] = field(default_factory=dict)

    def window(self, name: str, which: str = "spikes") -> np.ndarray:
        """The ``timesteps`` steps of a population (or Output) that correspond to aligned
        steps ``0 .. T-1``."""
        if which == "outputs":
            lat = self.latency[self.output_lif[name]]
            a = self.outputs[name]
        else:
            lat = self.latency[name]
            a = getattr(self, which)[name]
        return a[lat:lat + self.timesteps]


def ir_train(steps: int, B: int, shape: tuple, dtype=np.uint8) -> np.ndarray:
    """Zeros ``[steps, B, *shape]`` in the IR's axis order. A ``(C, H, W)`` population's
    array is a view of channels-last memory ``[steps, B, H, W, C]``, the order the fast
    engine computes spikes in: copying a population's spikes in is then a plain copy, not a
    transposition (about a second per frame of the full-width detector), and a float
    reference run channels-last compares with it in the same order."""
    if len(shape) == 3:
        C, H, W = shape
        return np.moveaxis(np.zeros((steps, B, H, W, C), dtype), -1, 2)
    return np.zeros((steps, B) + tuple(shape), dtype)
