"""snnTorch frontend: 1-d signals and the torch rank of their tensors.

A per-sample ``(C, L)`` signal is the graph's ``(C, 1, L)``, the shape of an image of height
1 as well; where an operation means different things on the two, the traced step tells
which: :func:`torch_values` runs a copy of the step once on a zero frame (only where such a
form needs it: a forward of the model costs time) and gives each fx node's torch shape.

* ``F.conv1d``, ``F.conv_transpose1d``, ``F.avg_pool1d``, ``F.max_pool1d``,
  ``F.adaptive_avg_pool1d``, ``F.adaptive_max_pool1d`` of a signal: the 2-d forms with a
  ``(1, k)`` kernel, by the same functions of :mod:`.snntorch_ops` as ``nn.Conv1d``,
  ``nn.ConvTranspose1d``, ``nn.AvgPool1d``, ``nn.MaxPool1d``, ``nn.AdaptiveAvgPool1d`` and
  ``nn.AdaptiveMaxPool1d`` (PyTorch computes the 1-d forms through the 2-d kernels);
  ``F.conv_transpose2d``: :class:`~nircompile.ir.ConvTranspose2d` as the module. The
  weight of a functional convolution is a model tensor (or computed from model tensors:
  the tracer's constants). A 1-d layer (module or function) of a tensor that is not a
  signal is refused by name.
* a 2-d pool (``nn.MaxPool2d``, ``nn.AvgPool2d``, ``nn.LPPool2d``, the adaptive 2-d pools
  and their functions) of a signal: PyTorch reads the 3-d ``[B, C, L]`` as one unbatched
  image with ``B`` channels, so the pool runs over the ``(C, L)`` plane, the channels too:
  the graph's ``(C, 1, L)`` reshaped to the one-channel image ``(1, C, L)``, pooled, and
  the ``(1, C', L')`` result reshaped to the signal ``(C', 1, L')``. Where the step cannot
  run, a pool that reads the two readings differently is refused by name.
* the torch rank of a ``(C, 1, L)`` tensor for ``transpose``, ``x[:, ...]``,
  ``squeeze`` / ``unsqueeze`` and ``mean`` / ``sum`` (:meth:`SignalMixin._rank`), and the
  sizes of non-batch axes (``x.shape[1]``, ``x.size(2)``) and integer arithmetic on them
  as the traced numbers (constants of the step) in reshape sizes.
* ``nn.Linear`` / ``F.linear`` over the last axis of a tensor whose other per-sample axes
  are all 1 (a ``(1, C)`` row): the Linear of the flat sample, reshaped back.

:class:`SignalMixin` is a base of the tracer's translator (``frontends/snntorch_fx.py``):
its methods use the translator's ``graph``, ``gm``, ``input_shape``, ``env``,
``_traced``, ``_args``, ``_attr``, ``_shape``, ``_conv_input``, ``_directive`` and
``_fail``.
"""

from __future__ import annotations

import copy
import operator
import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import nn

from nircompile.ir import ConvTranspose2d, Flatten

from . import snntorch_ops as ops
from .snntorch_modules import np_array
from .snntorch_reshape import _dim_arg

#: the 2-d pools :meth:`SignalMixin._pool2d` reads (as PyTorch does, also of a signal)
POOLS_2D = (nn.MaxPool2d, nn.AvgPool2d, nn.LPPool2d, nn.AdaptiveAvgPool2d,
            nn.AdaptiveMaxPool2d)
#: the 1-d layers that read a ``(C, L)`` signal alone (:meth:`SignalMixin._signal_only`)
MODULES_1D = (nn.Conv1d, nn.ConvTranspose1d, nn.AvgPool1d, nn.MaxPool1d,
              nn.AdaptiveAvgPool1d, nn.AdaptiveMaxPool1d)
#: the functions :meth:`SignalMixin._signal_function` translates -> does it read a signal
FUNCTIONS = {F.conv1d: True, F.conv_transpose1d: True, F.avg_pool1d: True,
             F.max_pool1d: True, F.adaptive_avg_pool1d: True, F.adaptive_max_pool1d: True,
             F.conv_transpose2d: False}


#: integer arithmetic on sizes (``x.shape[1] * x.shape[2]``): folded to the traced number
_SIZE_OPS = {operator.mul: operator.mul, operator.add: operator.add,
             operator.sub: operator.sub, operator.floordiv: operator.floordiv}


@dataclass(frozen=True)
class SizeRef:
    """``x.size(dim)`` / ``x.shape[dim]`` (``dim`` None: the whole size) of the fx node
    ``of`` (a non-batch axis is a constant of the step: its traced size)."""

    dim: int | None
    of: object = None


class SignalMixin:
    """The translator's functional 1-d layers and transposed convolutions."""

    def _signal_function(self, node: fx.Node, base: str) -> str:
        """The IR output of a call of one of :data:`FUNCTIONS`."""
        t, where = node.target, node.name
        problems: list[str] = []
        arg = lambda pos, name, default: _dim_arg(node, pos, name, default)  # noqa: E731
        if t in (F.conv1d, F.conv_transpose1d, F.conv_transpose2d):
            from .snntorch_matmul import linear_weight_problem
            if bad := linear_weight_problem(node, arg(1, "weight", None), arg(2, "bias", None),
                                            self._weight_of, f"F.{t.__name__}"):
                self._fail(bad)
            w = self._attr(node.args[1] if len(node.args) > 1 else node.kwargs.get("weight"))
            b = self._attr(arg(2, "bias", None))
            if t is F.conv1d:
                ir = ops.conv1d(w, b, arg(3, "stride", 1), arg(4, "padding", 0),
                                arg(5, "dilation", 1), arg(6, "groups", 1), "zeros", where,
                                problems)
            elif t is F.conv_transpose1d:
                ir = ops.conv_transpose1d(w, b, arg(3, "stride", 1), arg(4, "padding", 0),
                                          arg(5, "output_padding", 0), arg(6, "groups", 1),
                                          arg(7, "dilation", 1), "zeros", where, problems)
            else:
                ir = ConvTranspose2d(weight=np_array(w), bias=np_array(b),
                                     stride=arg(3, "stride", 1), padding=arg(4, "padding", 0),
                                     output_padding=arg(5, "output_padding", 0),
                                     groups=arg(6, "groups", 1), dilation=arg(7, "dilation", 1))
        elif t is F.avg_pool1d:
            ir = ops.avg_pool1d(arg(1, "kernel_size", None), arg(2, "stride", None),
                                arg(3, "padding", 0), arg(4, "ceil_mode", False),
                                arg(5, "count_include_pad", True), where, problems)
        elif t is F.max_pool1d:
            ir = ops.max_pool1d(arg(1, "kernel_size", None), arg(2, "stride", None),
                                arg(3, "padding", 0), arg(4, "dilation", 1),
                                arg(5, "ceil_mode", False), arg(6, "return_indices", False),
                                where, problems)
        else:
            ir = ops.adaptive_pool1d(t is F.adaptive_max_pool1d, arg(1, "output_size", None),
                                     arg(2, "return_indices", False), where, problems)
        if ir is None:
            self._fail(problems[0])
        # a zero padding before a convolution folds into its padding (as before F.conv2d)
        src, ir = self._conv_input(node, ir, where)
        if FUNCTIONS[t]:
            self._signal_only(src, where)
        if isinstance(ir, tuple):
            return self._directive(where, ir, src)
        return self.graph.add(base, ir, [src])

    @property
    def traced(self) -> dict:
        """:func:`torch_values` of the step, computed once, where a form needs it (a run of
        the step costs a forward of the model: images never need it)."""
        if self._traced is None:
            self._traced = torch_values(self.gm, self.input_shape)
        return self._traced

    def _size_arithmetic(self, node: fx.Node) -> bool:
        """``a * b`` / ``+`` / ``-`` / ``//`` of sizes of non-batch axes and Python ints: the
        traced number (a constant of the step; True when handled)."""
        if node.op != "call_function" or node.target not in _SIZE_OPS or node.kwargs:
            return False
        vals = []
        for a in node.args:
            v = self.env.get(a) if isinstance(a, fx.Node) else a
            if isinstance(v, SizeRef) and v.dim not in (None, 0):
                v = traced_size(self.traced, v.of, v.dim)
            if not isinstance(v, int) or isinstance(v, bool):
                return False
            vals.append(v)
        if len(vals) != 2:
            return False
        self.env[node] = _SIZE_OPS[node.target](*vals)
        return True

    def _rank(self, arg) -> int | None:
        """The torch rank (batch axis included) of the fx value ``arg`` in the traced step
        where its graph shape ``(C, 1, L)`` may be a signal or an image of height 1; None
        otherwise or where unknown."""
        name = self.env.get(arg) if isinstance(arg, fx.Node) else None
        if not isinstance(name, str) or len(shp := self._shape(name)) != 3 or shp[1] != 1:
            return None
        shape = self.traced.get(arg.name)
        return len(shape) if isinstance(shape, tuple) else None

    def _linear(self, src: str, ir, name: str, where: str) -> str:
        """``nn.Linear`` / ``F.linear`` of ``src`` (PyTorch: over its last axis). Of a tensor
        whose other per-sample axes are all 1 (``x.permute(0, 2, 1)`` of a globally pooled
        ``(C, 1)`` signal: ``(1, C)``) that is the Linear of the flat sample, its output
        reshaped back to ``(1, ..., n)``; of any other multi-axis tensor the Linear of its
        last axis (the IR's, as PyTorch's; the lowering makes it a block-diagonal dense
        layer of the flat sample)."""
        shp = self._shape(src)
        if len(shp) > 1 and int(np.prod(shp[:-1])) == 1:
            flat = self.graph.add(self._name(f"{where}.flat"), Flatten(), [src])
            out = self.graph.add(name, ir, [flat])
            n = int(ir.weight.shape[0])
            return self.graph.add(self._name(f"{where}.rows"),
                                  ops.reshape_map((n,), tuple(shp[:-1]) + (n,)), [out])
        return self.graph.add(name, ir, [src])

    def _signal_only(self, src: str, where: str) -> None:
        """A 1-d layer reads a ``(C, L)`` signal (the graph's ``(C, 1, L)``): refused
        otherwise (PyTorch reads flat ``[B, N]`` features as one unbatched signal)."""
        shp = self._shape(src)
        if not (len(shp) == 3 and shp[1] == 1):
            self._fail(f"{where}: a 1-d layer of a per-sample {shp} tensor (supported: a "
                       "(C, L) signal)")

    def _pool2d(self, node: fx.Node, ir, where: str, name: str | None = None) -> str:
        """The IR output of the 2-d pool ``ir`` (a node, or an adaptive pool's directive) of
        ``node``'s first input: on a signal, the pool of its ``(C, L)`` plane."""
        (src,) = self._args(node, 0)
        shp = self._shape(src)
        if not self._reads_signal(node.args[0], shp, ir, where):
            if isinstance(ir, tuple):
                return self._directive(where, ir, src)
            return self.graph.add(name or self._name(where), ir, [src])
        plane = self.graph.add(self._name(f"{where}.plane"),
                               ops.reshape_map(shp, (1, shp[0], shp[2])), [src])
        out = self._directive(where, ir, plane) if isinstance(ir, tuple) else \
            self.graph.add(name or self._name(where), ir, [plane])
        _, oh, ow = self._shape(out)
        return self.graph.add(self._name(f"{where}.signal"),
                              ops.reshape_map((1, oh, ow), (oh, 1, ow)), [out])

    def _reads_signal(self, arg, shp: tuple, ir, where: str) -> bool:
        """Whether a 2-d pool reads a 3-d torch tensor ``[B, C, L]`` (graph ``(C, 1, L)``)."""
        if len(shp) != 3 or shp[1] != 1:
            return False
        shape = self.traced.get(arg.name) if isinstance(arg, fx.Node) else None
        if isinstance(shape, tuple):
            return len(shape) == 3
        pool = ir[1] if isinstance(ir, tuple) and ir[0] == "pool" else ir
        if not isinstance(pool, tuple) and (pool.kernel_size[0], pool.stride[0],
                                            pool.padding[0]) == (1, 1, 0):
            return False   # both readings pool the length alone
        self._fail(f"{where}: a 2-d pool of a per-sample {shp} tensor pools over the channels "
                   "of a (C, L) signal (PyTorch reads a 3-d tensor as one unbatched image) "
                   "but over the height of an image of height 1, and the step could not be "
                   "run to tell which; use nn.MaxPool1d / nn.AvgPool1d for a signal")


def torch_values(gm: fx.GraphModule, input_shape) -> dict[str, tuple | int]:
    """What the traced step computes at each fx node, by name: a tensor's torch shape (batch
    axis first) or an int (a size read from a shape), from one run of a copy of the step
    (its neurons' state and attributes untouched) on a zero frame of two samples; empty
    where the step does not run."""
    out: dict[str, tuple | int] = {}

    class _Record(fx.Interpreter):
        def run_node(self, n):
            r = super().run_node(n)
            if isinstance(r, torch.Tensor):
                out[n.name] = tuple(r.shape)
            elif isinstance(r, int) and not isinstance(r, bool):
                out[n.name] = r
            return r

    try:
        g = copy.deepcopy(gm)
        with torch.no_grad(), warnings.catch_warnings(), torch.random.fork_rng():
            warnings.simplefilter("ignore")
            _Record(g).run(torch.zeros((2,) + tuple(input_shape)))
    except Exception:  # noqa: BLE001 - any failure only means the values are unknown
        return {}
    return out


def traced_size(values: dict, tensor, dim) -> int | None:
    """The traced torch size of axis ``dim`` of the fx node ``tensor``, None for the batch
    axis (it varies) or where unknown."""
    shape = values.get(tensor.name) if isinstance(tensor, fx.Node) else None
    if not isinstance(shape, tuple) or not isinstance(dim, int) or not \
            -len(shape) <= dim < len(shape) or dim % len(shape) == 0:
        return None
    return int(shape[dim])
