"""Structural node types: pooling variants, constants and the two special populations.

These are separate from :mod:`.nodes` so neuron work and structure work do not collide; all
of them are registered in :data:`NODE_TYPES` (JSON round trip) on import.

* :class:`LPPool2d` (``norm_type=1`` only): ``y = sign(z) * relu(|z|)`` with
  ``z = avg_pool2d(x) * (kh * kw)``, PyTorch's formula, i.e. a sum pool; the lowering turns
  it into :class:`SumPool2d`.
* :class:`AdaptiveAvgPool2d`: PyTorch ``adaptive_avg_pool2d`` at the fixed input size of the
  graph (window ``[floor(i * H / Ho), ceil((i + 1) * H / Ho))``); a linear map. Lowered to an
  :class:`AvgPool2d` when ``H % Ho == 0`` (same numbers), else folded into the Flatten ->
  Linear that reads it.
* :class:`MaxPool2d`: PyTorch ``max_pool2d`` (``-inf`` padding). Of binary spikes it is the
  OR of the window, ``(sum pool > 0)``: lowered to a :class:`SumPool2d` into a :class:`Relay`.
* :class:`AddConstant`: ``y = x + value`` (a float scalar or a per-channel array).
* :class:`Relay`: a LIF population that emits ``s = I > 0.5`` each step, no memory
  (``beta = 0``, zero reset, threshold ``0.5``); fed by a sum pool of spikes it is the OR.
* :class:`MembraneOutput`: an Output returning a LIF's membrane ``m[t]`` (``spk, mem =
  lif(x); return mem``), the integer targets return ``v``.
* :class:`Readout`: a population that never spikes and integrates its input,
  ``m[t] = m[t-1] + I[t] + bias`` (``beta = 1``); its per-step value ``I[t] + bias`` is what
  an Output reading it returns (the model's non-spiking last layer).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .nodes import LIF, NODE_TYPES, Node, Output, SumPool2d, _pair


@dataclass(eq=False)
class LPPool2d(SumPool2d):
    """PyTorch ``nn.LPPool2d(norm_type=1)``: a sum pool (see module docstring)."""

    norm_type: float = 1.0

    def check(self, in_shapes):
        msgs = super().check(in_shapes)
        if float(self.norm_type) != 1.0:
            msgs.append(f"norm_type={self.norm_type} is not linear (only norm_type=1 is a sum "
                        "pool)")
        return msgs


@dataclass(eq=False)
class AdaptiveAvgPool2d(Node):
    """PyTorch ``nn.AdaptiveAvgPool2d(output_size)`` (module docstring)."""

    output_size: tuple[int, int] = (1, 1)

    def __post_init__(self):
        self.output_size = _pair(self.output_size)

    def output_shape(self, in_shapes):
        return (in_shapes[0][0],) + tuple(self.output_size)

    def check(self, in_shapes):
        if len(in_shapes[0]) != 3:
            return [f"expects a (C, H, W) input, got {in_shapes[0]}"]
        return []


@dataclass(eq=False)
class MaxPool2d(Node):
    """PyTorch ``nn.MaxPool2d`` (no dilation, ``ceil_mode=False``)."""

    kernel_size: tuple[int, int] = (2, 2)
    stride: tuple[int, int] = (2, 2)
    padding: tuple[int, int] = (0, 0)

    def __post_init__(self):
        self.kernel_size, self.stride = _pair(self.kernel_size), _pair(self.stride)
        self.padding = _pair(self.padding)

    def output_shape(self, in_shapes):
        c, h, w = in_shapes[0]
        k, s, p = self.kernel_size, self.stride, self.padding
        return (c, (h + 2 * p[0] - k[0]) // s[0] + 1, (w + 2 * p[1] - k[1]) // s[1] + 1)

    def check(self, in_shapes):
        if len(in_shapes[0]) != 3:
            return [f"expects a (C, H, W) input, got {in_shapes[0]}"]
        return []


@dataclass(eq=False)
class AddConstant(Node):
    """``y = x + value``; ``value`` a float32 array of shape ``()`` or broadcastable."""

    value: np.ndarray = None


@dataclass(eq=False)
class Relay(LIF):
    """Memoryless threshold population ``s = I > 0.5`` (module docstring)."""

    takes_start_state: ClassVar[bool] = False

    def __post_init__(self):
        self.beta = np.asarray(0.0, np.float32) if self.beta is None else self.beta
        self.threshold = (np.asarray(0.5, np.float32) if self.threshold is None
                          else self.threshold)
        self.reset = "zero"


@dataclass(eq=False)
class Readout(LIF):
    """Non-spiking integrating output population (module docstring)."""

    takes_start_state: ClassVar[bool] = False

    def __post_init__(self):
        self.beta = np.asarray(1.0, np.float32)
        self.threshold = np.asarray(np.inf, np.float32)
        self.reset = "subtract"


@dataclass(eq=False)
class MembraneOutput(Output):
    """Graph output of a LIF's membrane: ``y[t] = m[t]``, the membrane after the update of
    step ``t`` and before that step's reset (what snnTorch returns as ``mem``)."""


STRUCTURE_TYPES = (LPPool2d, AdaptiveAvgPool2d, MaxPool2d, AddConstant, Relay, Readout,
                   MembraneOutput)
NODE_TYPES.update({cls.__name__: cls for cls in STRUCTURE_TYPES})
