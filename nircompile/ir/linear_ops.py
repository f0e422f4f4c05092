"""Per-sample linear nodes with no synapse form of their own: constant scales and nearest
upsampling. Lowering composes them into the synapse groups next to them
(``passes/compose_linear.py``); the float executor runs them as written, so a traced graph
computes exactly what the model's own forward computes.

* :class:`Scale`: ``y = x * value`` (``value`` a float32 scalar ``()`` or an array that
  broadcasts to the per-sample shape, e.g. ``(C, 1, 1)``); snnTorch's
  ``graded_spikes_factor``, ``snn.Lapicque``'s input factors ``R``, ``1 / (R C)``, ``dt``,
  and ``x * c`` in a forward.
* :class:`Upsample`: PyTorch ``nn.Upsample(mode="nearest")`` / ``F.interpolate(...,
  mode="nearest")`` with integer factors: ``y[c, i, j] = x[c, i // sh, j // sw]``.
* :class:`IndexMap`: a per-sample gather, ``y.flat[k] = x.flat[index.flat[k]]`` (C order,
  ``index`` int64 of the output's per-sample shape): reshapes, ``nn.Unflatten``, permutes and
  transposes of non-batch axes, slicing and integer indexing of non-batch axes. It has no
  synapse form of its own; ``passes/compose_dense.py`` composes it with the linear maps
  around it into one dense synapse group.
* :class:`Interpolate`: PyTorch's bilinear resampling (``nn.Upsample(mode="bilinear")``,
  ``F.interpolate(..., mode="bilinear")``, either ``align_corners``) of a ``(C, H, W)``
  tensor, or the linear one (``mode="linear"``) of a ``(C, 1, L)`` signal: each output value
  a fixed weighted sum of at most four (two) input values of its channel, the weights read
  from the sizes and factors only. The float executor calls ``F.interpolate`` with the
  model's own arguments (bit for bit PyTorch); it has no synapse form of its own (its border
  clamps the positions: a replicate padding, an index map), so ``passes/compose_dense.py``
  composes it with the linear maps around it into one dense synapse group.
* :class:`LeakyReadout`: a population that never spikes and only leaks and integrates,
  ``m[t] = clamp(beta, 0, 1) * m[t-1] + I[t] + bias`` (snnTorch ``reset_mechanism="none"``
  when only ``mem`` is read: the leaky-integrator readout).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from .nodes import NODE_TYPES, Node, _pair
from .structure import Readout


@dataclass(eq=False)
class Scale(Node):
    """``y = x * value`` (module docstring)."""

    value: np.ndarray = None

    def check(self, in_shapes):
        try:
            np.broadcast_shapes(np.shape(self.value), tuple(in_shapes[0]))
        except ValueError:
            return [f"scale of shape {np.shape(self.value)} does not broadcast to {in_shapes[0]}"]
        return []


@dataclass(eq=False)
class Upsample(Node):
    """Nearest upsampling by integer factors ``scale`` (rows, columns) of a ``(C, H, W)``."""

    scale: tuple[int, int] = (2, 2)

    def __post_init__(self):
        self.scale = _pair(self.scale)

    def output_shape(self, in_shapes):
        c, h, w = in_shapes[0]
        return (c, h * self.scale[0], w * self.scale[1])

    def check(self, in_shapes):
        if len(in_shapes[0]) != 3:
            return [f"expects a (C, H, W) input, got {in_shapes[0]}"]
        if min(self.scale) < 1:
            return [f"scale factors must be >= 1, got {self.scale}"]
        return []


@dataclass(eq=False)
class IndexMap(Node):
    """Per-sample gather (module docstring); ``index`` holds flat input positions."""

    index: np.ndarray = None

    def __post_init__(self):
        self.index = np.asarray(self.index, np.int64)

    def output_shape(self, in_shapes):
        return tuple(int(v) for v in self.index.shape)

    def check(self, in_shapes):
        n = int(np.prod(in_shapes[0]))
        if self.index.ndim == 0 or self.index.size == 0:
            return [f"an index map needs a non-empty per-sample output, got {self.index.shape}"]
        if int(self.index.min()) < 0 or int(self.index.max()) >= n:
            return [f"index map positions must lie in [0, {n}) for input {in_shapes[0]}"]
        return []

    def is_flatten(self, in_shape) -> bool:
        """Whether this is a plain C-order flatten of ``in_shape`` (a :class:`Flatten`)."""
        n = int(np.prod(in_shape))
        return self.index.ndim == 1 and self.index.size == n and bool(
            np.array_equal(self.index, np.arange(n)))


@dataclass(eq=False)
class Interpolate(Node):
    """Bilinear or linear resampling (module docstring): ``F.interpolate(x, size=size if
    scale is None else None, scale_factor=scale, mode=mode, align_corners=align_corners,
    recompute_scale_factor=recompute)``; ``size`` is the output's ``(H, W)`` (a signal's
    ``(1, L)``) either way, ``scale`` one factor per resampled axis."""

    size: tuple[int, int] = (1, 1)
    mode: str = "bilinear"
    align_corners: bool = False
    scale: tuple[float, float] | None = None
    recompute: bool | None = None

    def __post_init__(self):
        self.size = tuple(int(v) for v in self.size)
        if self.scale is not None:
            self.scale = tuple(float(v) for v in self.scale)

    def output_shape(self, in_shapes):
        return (in_shapes[0][0],) + tuple(self.size)

    def check(self, in_shapes):
        if len(in_shapes[0]) != 3:
            return [f"expects a (C, H, W) input, got {in_shapes[0]}"]
        return []

    def apply(self, x):
        """The resampling of ``x`` (a torch tensor ``[B, C, H, W]``; ``mode="linear"``: a
        signal ``[B, C, 1, L]``, resampled as the ``[B, C, L]`` PyTorch was given) as PyTorch
        computes it."""
        import torch.nn.functional as F
        signal = self.mode == "linear"
        size = None if self.scale is not None else (self.size[1:] if signal else self.size)
        y = F.interpolate(x[:, :, 0] if signal else x, size=size, scale_factor=self.scale,
                          mode=self.mode, align_corners=self.align_corners,
                          recompute_scale_factor=self.recompute)
        return y[:, :, None] if signal else y


@dataclass(eq=False)
class LeakyReadout(Readout):
    """Non-spiking leaky integrator (module docstring); ``beta`` is kept."""

    leaky: ClassVar[bool] = True   # the quantizer keeps its decay (a Readout's is 0)
    #: a start state ``mem_init`` / ``syn_init`` (NIR CubaLI's ``v_leak`` as a start current)
    takes_start_state: ClassVar[bool] = True

    def __post_init__(self):
        self.threshold = np.asarray(np.inf, np.float32)
        self.reset = "subtract"
        if self.beta is None:
            self.beta = np.asarray(1.0, np.float32)


LINEAR_OP_TYPES = (Scale, Upsample, IndexMap, Interpolate, LeakyReadout)
NODE_TYPES.update({cls.__name__: cls for cls in LINEAR_OP_TYPES})
