"""Shape and data-movement translation of the snnTorch tracer: reshapes (``flatten``,
``unflatten``, ``view``), index maps (``permute``, ``transpose``, ``x[:, ...]``), nearest
upsampling and adaptive pools from their directives, global mean/sum pools and
``unsqueeze`` / ``squeeze``, and ``torch.cat`` (channels: a :class:`Concat`; a spatial
axis or a flat tensor's features: flat concatenation and an index map). :class:`ReshapeMixin` is a base of the tracer's translator
(``frontends/snntorch_fx.py``): its methods use the translator's ``graph``, ``env``,
``_name``, ``_args`` and ``_fail``."""

from __future__ import annotations

import numpy as np
import torch
import torch.fx as fx
import torch.nn.functional as F
from torch import nn

from nircompile.ir import LIF, Concat, Flatten, IndexMap, Interpolate

from . import snntorch_ops as ops
from . import snntorch_tensor_ops as tensor_ops


def _dim_arg(node: fx.Node, pos: int, name: str, default):
    if len(node.args) > pos:
        return node.args[pos]
    return node.kwargs.get(name, default)


#: tensor methods and functions that only move values (each output value a copy of one
#: input value): :meth:`ReshapeMixin._movement` reads their index map from PyTorch itself
MOVEMENT_METHODS = {"repeat", "expand", "tile", "flip", "fliplr", "flipud", "roll",
                    "repeat_interleave", "movedim", "moveaxis", "narrow"}
MOVEMENT_FUNCTIONS = {torch.flip: "flip", torch.fliplr: "fliplr", torch.flipud: "flipud",
                      torch.roll: "roll", torch.tile: "tile",
                      torch.repeat_interleave: "repeat_interleave", torch.movedim: "movedim",
                      torch.moveaxis: "moveaxis", torch.narrow: "narrow",
                      F.pixel_shuffle: F.pixel_shuffle, F.pixel_unshuffle: F.pixel_unshuffle,
                      F.channel_shuffle: F.channel_shuffle}
#: data-movement modules: each called on the positions as the model calls it
MOVEMENT_MODULES = (nn.PixelShuffle, nn.PixelUnshuffle, nn.ChannelShuffle)


class ReshapeMixin:
    """The translator's reshape, index-map and pool-directive methods."""

    def _movement(self, node: fx.Node, name) -> None:
        """``x.repeat(...)``, ``x.expand(...)``, ``torch.flip`` / ``roll`` / ``tile`` / ... (a
        function of :data:`MOVEMENT_METHODS`), ``F.pixel_shuffle`` and the modules of
        :data:`MOVEMENT_MODULES` (``name`` a callable: called with the positions first):
        each output value is a copy of one input value, so the op applied to the positions
        of a two-sample tensor gives its :class:`IndexMap` (PyTorch's own data movement, bit
        for bit); refused where it mixes or resizes the batch axis or reads a traced
        value."""
        from .snntorch_signal import SizeRef, traced_size   # (it imports this module)
        label = name if isinstance(name, str) else getattr(name, "__name__", None) or \
            type(name).__name__
        where = f"{node.name} ({label})"
        (src,) = self._args(node, 0)
        src_arg = node.args[0]

        def value(a):
            if not isinstance(a, fx.Node):
                return a
            v = self.env.get(a)
            if isinstance(v, SizeRef) and v.dim == 0:
                return 2   # the batch size of the positions below
            if isinstance(v, SizeRef) and v.dim is not None and (
                    t := traced_size(self.traced, v.of, v.dim)) is not None:
                return t
            if isinstance(v, int) and not isinstance(v, bool):
                return v
            self._fail(f"{where}: an argument computed from the input ({a.name}); supported: "
                       "constants and the input's sizes")
        args = [value(a) for a in node.args[1:]]
        kwargs = {k: value(v) for k, v in node.kwargs.items() if k != "input"}
        try:
            tshape = ops._torch_shape(self._shape(src), self._rank(src_arg), where)
        except ValueError as e:
            self._fail(str(e))
        n = int(np.prod(tshape))
        pos = torch.arange(2 * n, dtype=torch.int64).reshape((2,) + tuple(tshape))
        try:
            out = name(pos, *args, **kwargs) if callable(name) else \
                getattr(pos, name)(*args, **kwargs)
        except Exception as e:  # noqa: BLE001 - the model's own call fails on this shape
            self._fail(f"{where}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        if out.dim() < 2 or out.shape[0] != 2 or not bool((out[0] < n).all()) or \
                not torch.equal(out[1], out[0] + n):
            self._fail(f"{where}: moves values across the batch axis (supported: the per-"
                       "sample axes only)")
        try:
            im = ops._gather(out[0].numpy().copy())
        except ValueError as e:
            self._fail(f"{where}: {e}")
        self.env[node] = self.graph.add(self._name(node.name), im, [src])

    def _reshape(self, src: str, new: tuple, where: str) -> str:
        """``src`` reshaped (per sample) to ``new``: itself, a Flatten, or a problem."""
        old = self._shape(src)
        new = ops.as_signal_shape(new)
        if tuple(new) == tuple(old):
            return src
        if int(np.prod(new)) != int(np.prod(old)):
            self._fail(f"{where}: reshaping {old} to {tuple(new)} changes the per-sample size")
        if len(new) == 1:
            return self.graph.add(self._name(where), Flatten(), [src])
        return self.graph.add(self._name(where), ops.reshape_map(old, new), [src])

    def _index_map(self, node: fx.Node, make, *args, **kw) -> None:
        """An :class:`IndexMap` from ``make(shape, *args, where, **kw)`` (ValueError: a
        problem)."""
        (src,) = self._args(node, 0)
        try:
            im = make(self._shape(src), *args, node.name, **kw)
        except ValueError as e:
            self._fail(str(e))
        self.env[node] = self.graph.add(self._name(node.name), im, [src])

    def _nearest_map(self, src: str, rank: int | None, where: str, mode: str, size,
                     scale=None, recompute=None) -> str:
        """PyTorch's nearest resampling (``F.interpolate`` / ``nn.Upsample`` with ``mode=
        "nearest"`` or ``"nearest-exact"``) at a factor or size that is no integer
        upsampling: each output value a copy of one input value, so PyTorch's own
        resampling of the positions (float64, exact integers) gives its :class:`IndexMap`;
        the index each output reads depends on the sizes and factors only."""
        try:
            tshape = ops._torch_shape(self._shape(src), rank, where)
        except ValueError as e:
            self._fail(str(e))
        n = int(np.prod(tshape))
        pos = torch.arange(n, dtype=torch.float64).reshape((1,) + tuple(tshape))
        try:
            out = F.interpolate(pos, size=size, scale_factor=scale, mode=mode,
                                recompute_scale_factor=recompute)
        except Exception as e:  # noqa: BLE001 - the model's own call fails on this shape
            self._fail(f"{where}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        try:
            im = ops._gather(out[0].numpy().astype(np.int64))
        except ValueError as e:
            self._fail(f"{where}: {e}")
        return self.graph.add(self._name(where), im, [src])

    def _interpolate(self, src: str, rank: int | None, where: str, mode: str, size, scale,
                     align_corners: bool, recompute) -> str:
        """PyTorch's bilinear resampling of an image (``mode="linear"``: of a 1-d signal): an
        :class:`Interpolate` holding the model's own arguments, its output size read from
        PyTorch at the input's shape."""
        shp = self._shape(src)
        signal = len(shp) == 3 and shp[1] == 1 and rank == 3
        if mode == "linear" and not signal:
            self._fail(f"{where}: mode='linear' resamples a 1-d (C, L) signal; this input is "
                       f"{shp} (an image takes mode='bilinear')")
        if mode == "bilinear" and (len(shp) != 3 or rank == 3 or shp[1] == 1 and rank != 4):
            self._fail(f"{where}: mode={mode!r} resamples a (C, H, W) image; this input is "
                       f"{shp} (a 1-d signal takes mode='linear')")
        n = 1 if signal else 2
        if scale is not None:
            scale = tuple(scale) if isinstance(scale, (tuple, list)) else (scale,) * n
            size = None
        elif size is not None:
            size = tuple(size) if isinstance(size, (tuple, list)) else (size,) * n
            size = (1,) + size if signal else size
        node = Interpolate(size=(1, 1), mode=mode, align_corners=align_corners,
                           scale=scale, recompute=recompute)
        try:
            if scale is None:
                node.size = tuple(int(v) for v in size)
            out = node.apply(torch.zeros((1,) + tuple(shp)))
        except Exception as e:  # noqa: BLE001 - the model's own call fails on this shape
            self._fail(f"{where}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        node.size = tuple(int(v) for v in out.shape[2:])
        return self.graph.add(self._name(where), node, [src])

    def _directive(self, where: str, ir: tuple, src: str, rank: int | None = None) -> str:
        """The IR of a directive of ``src``; ``rank``: the torch rank of the source where the
        traced step tells it (3: a ``(C, 1, L)`` tensor is a signal ``(C, L)``)."""
        traced_rank = rank
        shp = self._shape(src)
        if rank == 3 and len(shp) == 3 and shp[1] == 1 and ir[0] in ("flatten", "unflatten"):
            shp = (shp[0], shp[2])
        rank = len(shp) + 1  # with the batch axis
        if ir[0] == "flatten":
            start, end = (d % rank for d in ir[1:])
            if start == 0:
                self._fail(f"{where}: flattening the batch axis (start_dim=0) is not supported")
            new = shp[:start - 1] + (int(np.prod(shp[start - 1:end])),) + shp[end:]
            return self._reshape(src, new, where)
        if ir[0] == "unflatten":
            d = ir[1] % rank
            if d == 0:
                self._fail(f"{where}: unflattening the batch axis is not supported")
            sizes = list(ir[2])
            if -1 in sizes:
                k = sizes.index(-1)
                rest = int(np.prod([v for v in sizes if v != -1]))
                sizes[k] = shp[d - 1] // max(rest, 1)
            return self._reshape(src, shp[:d - 1] + tuple(sizes) + shp[d:], where)
        if ir[0] == "nearest_map":
            return self._nearest_map(src, traced_rank, where, *ir[1:])
        if ir[0] == "interpolate":
            return self._interpolate(src, traced_rank, where, *ir[1:])
        if ir[0] in ("upsample", "upsample_size"):
            f = ir[1]
            # a (C, 1, L) tensor is a signal unless the traced step held it as an image of
            # height 1 (rank 4: torch upsamples its height too)
            signal = len(shp) == 3 and shp[1] == 1 and traced_rank != 4
            if ir[0] == "upsample_size":
                size = tuple(f) if isinstance(f, (tuple, list)) else (
                    (f,) if signal else (f, f))
                spatial = shp[2:] if len(size) == 1 else shp[1:]
                if len(size) != len(spatial) or any(int(a) % int(b) for a, b in zip(size,
                                                                                  spatial)):
                    return self._nearest_map(src, traced_rank, where,
                                             ir[2] if len(ir) > 2 else "nearest", ir[1])
                f = tuple(int(a) // int(b) for a, b in zip(size, spatial))
            up = ops.upsample_node(tuple(f), shp, signal)
            if up is None:
                self._fail(f"{where}: nearest upsampling of a {shp} tensor by {f} is not "
                           "supported (supported: (C, H, W) images and (C, L) signals)")
            return self.graph.add(self._name(where), up, [src])
        if ir[0] == "edge_pad":   # nn.ReflectionPad2d, ...: a gather of the input's values
            return self._edge_pad(src, ir[1], ir[2], where)
        if ir[0] == "pool":   # a pool whose options are resolved at the input size
            plan = ops.resolve_pool(ir[1], shp)
            if isinstance(plan, str):
                self._fail(f"{ir[1].where}: {plan}")
            edge, chain = plan
            if edge is not None:
                src = self.graph.add(self._name(f"{where}.edge"), ops.edge_map(shp, edge),
                                     [src])
            for k, node in enumerate(chain):
                src = self.graph.add(self._name(where if k == 0 else f"{where}.divisor"), node,
                                     [src])
            return src
        if ir[0] in ("adaptive_avg", "adaptive_max"):
            if isinstance(pool := ops.adaptive_pool(ir[0] == "adaptive_max", ir[1], shp), str):
                self._fail(f"{where}: {pool}")
            return self.graph.add(self._name(where), pool, [src])
        raise ValueError(ir[0])

    def _float_order(self, note: str) -> None:
        """Record where the traced graph sums in another float32 order than the model does
        (``graph.meta["float_order"]``; the loader puts each into the report's warnings)."""
        self.graph.meta.setdefault("float_order", []).append(note)

    def _global_pool(self, node: fx.Node, kind: str):
        """``x.mean(dims)`` / ``x.sum(dims)`` over the spatial axes (a global pool)."""
        (src,) = self._args(node, 0)
        if node.kwargs.get("dtype") is not None:
            self._fail(f"{node.name}: .{kind}(dtype=...) (the graph computes in float32)")
        try:
            chain = tensor_ops.global_pool(kind, self._shape(src), _dim_arg(node, 1, "dim", None),
                                           bool(_dim_arg(node, 2, "keepdim", False)), node.name,
                                           self._rank(node.args[0]))
        except ValueError as e:
            self._fail(str(e))
        if kind == "sum" and not isinstance(self.graph.node(src), LIF):   # not 0/1 spikes
            self._float_order(f"{node.name} (a sum of non-spike values) is computed by a "
                              f"{chain[0].op}: the same sum, its float32 additions in that "
                              "kernel's order (PyTorch's may differ within float32 rounding)")
        for k, item in enumerate(chain):
            src = self.graph.add(self._name(node.name if k == 0 else f"{node.name}.flatten"),
                                 item, [src])
        self.env[node] = src

    def _resize(self, node: fx.Node, op: str):
        """``x.unsqueeze(d)`` / ``x.squeeze(d)``: a reshape of the same data."""
        (src,) = self._args(node, 0)
        dim = _dim_arg(node, 1, "dim", None)
        if op == "unsqueeze" and not isinstance(dim, int):
            self._fail(f"{node.name}: unsqueeze(dim={dim!r}) (supported: a constant axis)")
        try:
            new = tensor_ops.resize_one_axes(op, self._shape(src), dim, node.name,
                                             self._rank(node.args[0]))
        except ValueError as e:
            self._fail(str(e))
        self.env[node] = self._reshape(src, new, node.name)

    def _concat(self, node: fx.Node, names: list[str], dim) -> str:
        """``torch.cat(names, dim)``: along the channels (``dim=1``) a :class:`Concat`;
        along a spatial axis (an image's H or W, a signal's length) the sources flattened,
        concatenated and gathered back by an :class:`IndexMap` into the concatenated shape:
        the same values in the same places (data movement only, bit for bit)."""
        shapes = [tuple(self._shape(n)) for n in names]
        axis = concat_axis(shapes[0], dim, node.name)
        if isinstance(axis, str):
            self._fail(axis)
        if axis == 0 and len(shapes[0]) != 1 or len(names) == 1:
            return self.graph.add(self._name(node.name), Concat(), names)
        if any(len(s) != len(shapes[0]) or s[:axis] + s[axis + 1:] != shapes[0][:axis] +
               shapes[0][axis + 1:] for s in shapes):
            self._fail(f"{node.name}: torch.cat of shapes {shapes} along dim={dim}: the other "
                       "axes differ")
        if len(shapes[0]) == 1:
            return self.graph.add(self._name(node.name), Concat(), names)
        # each distinct source once in the flat concatenation; the gather reads a source
        # given twice (torch.cat([a, b, a])) from the same place
        flat, start, blocks, offset = [], {}, [], 0
        for n, s in zip(names, shapes):
            if n not in start:
                flat.append(self.graph.add(self._name(f"{node.name}.flat"), Flatten(), [n]))
                start[n], offset = offset, offset + int(np.prod(s))
            blocks.append(start[n] + np.arange(int(np.prod(s)), dtype=np.int64).reshape(s))
        cat = self.graph.add(self._name(f"{node.name}.flat"), Concat(), flat)
        index = np.ascontiguousarray(np.concatenate(blocks, axis=axis))
        return self.graph.add(self._name(node.name), IndexMap(index=index), [cat])


def concat_axis(graph_shape: tuple, dim, where: str) -> int | str:
    """The graph axis of ``torch.cat(..., dim)`` on per-sample tensors of ``graph_shape``
    (0 = channels, or a flat tensor's features), or the problem. A ``(C, 1, L)`` graph
    tensor is a signal ``(C, L)`` or an image of height 1: ``dim=1`` (channels) and
    ``dim=-1`` (the last axis) mean the same on both; other axes are refused as ambiguous."""
    if not isinstance(dim, int):
        return f"{where}: torch.cat with dim={dim!r} (supported: a constant axis)"
    g = tuple(graph_shape)
    if len(g) == 1:
        if dim in (1, -1):
            return 0
        return f"{where}: torch.cat along dim={dim} of flat (batch, {g[0]}) tensors"
    if len(g) == 3 and g[1] == 1 and dim not in (1, -1, 3):
        return (f"{where}: torch.cat along dim={dim} of {g} tensors, which may be signals "
                f"({g[0]}, {g[2]}) or images of height 1 (dim means another axis in each); "
                "write dim=1 for the channels or dim=-1 for the length")
    axis = {1: 0, -3: 0, 2: 1, -2: 1, 3: 2, -1: 2}.get(dim)
    if axis is None:
        return f"{where}: torch.cat along dim={dim} (the batch axis or no axis of {g})"
    return axis
