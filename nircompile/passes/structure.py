"""Structural lowering: pools, max pooling of spikes, constants and non-spiking readouts.

Each pass rewrites an idiom into the lowered contract of :mod:`.lower` (LIF populations fed by
synapse groups) with the same float function; the tests run the float executor before and
after every pass.

* ``canonicalize`` — a ``Linear`` of the last axis of a sample with other axes (PyTorch's
  ``nn.Linear`` of a ``(C, L)`` or ``(C, H, W)`` tensor: the same map on every row) becomes
  the block-diagonal Linear ``kron(I_P, W)`` (bias ``b`` per row) of the flattened sample,
  its output reshaped back to ``(..., N_out)`` (an :class:`IndexMap` the dense composition
  takes in; an Output reads the flat values, the same in C order): exact, each output is
  the same sum; ``LPPool2d(norm_type=1)`` becomes ``SumPool2d``; ``AdaptiveAvgPool2d``
  with ``H % Ho == W % Wo == 0`` becomes ``AvgPool2d(H // Ho, W // Wo)`` (the same windows);
  ``x + c`` (:class:`AddConstant`) after a synapse (or a sum of synapses) goes into that
  synapse's bias, before a Linear it becomes ``W @ c`` added to the Linear's bias; in
  ``-syn(x) + c`` the sign first goes into the synapse's weights and bias (exact), in
  ``syn(x) * v + c`` the factor (as ``fold-scale`` folds it), and ``bn(x) + c`` is the norm
  with bias ``b + c``.
* ``lower-maxpool`` — ``MaxPool2d`` of binary spikes is the OR of each window,
  ``max_w s = (sum_w s > 0.5)``: a ``SumPool2d`` group into a :class:`Relay` population named
  like the pool (exact, also with padding: ``-inf`` and ``0`` padding give the same OR). In the
  aligned schedule the relay updates in the same timestep (no extra latency); in the pipelined
  schedule it is one more population on the path and delay balancing accounts for it. A max
  pool of anything else (synaptic currents, the graded input, a sum of spike trains) has no
  exact linear form and is refused, naming the layer.
* ``compose-pools`` — a composition of linear maps is a linear map: ``conv -> pool`` (pool
  padding 0) becomes one convolution with kernel ``d(k1 - 1) + s1(k - 1) + 1`` and stride
  ``s1 * s`` (its bias times the pool's tap sum: an average pool passes it unchanged);
  ``pool -> conv`` becomes one convolution with kernel ``s d (k1 - 1) + k``, stride ``s s1``,
  padding ``s p1``, where this is exact (conv padding 0, or a non-overlapping pool tiling the
  input). Each composition is verified on a random float64 input before it is applied.
* ``insert-readout`` — an Output reading a synapse (the classifier head ``fc(x)``; also a sum
  or a channel concatenation of synapse outputs) reads a
  :class:`Readout` population instead: it never spikes, integrates ``I + bias``, and the
  Output returns its per-step input, the value the model returned.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F

from nircompile.errors import UserError
from nircompile.ir import (LIF, Add, AdaptiveAvgPool2d, AddConstant, AvgPool2d, BatchNorm2d,
                           Concat, Conv2d, Flatten, Graph, IndexMap, Input, Linear, LPPool2d,
                           MaxPool2d, Output, Readout, Relay, Scale, SumPool2d)

POOLS = (SumPool2d,)  # AvgPool2d and LPPool2d are subclasses
#: the most weights the block-diagonal form of a Linear applied to several rows may hold
MAX_ROWS_WEIGHTS = 1 << 24


def _bias_of(node, c: int) -> np.ndarray:
    b = getattr(node, "bias", None)
    return np.zeros(c, np.float64) if b is None else np.asarray(b, np.float64)


class Canonicalize:
    """LPPool2d / AdaptiveAvgPool2d / AddConstant to standard nodes (module docstring)."""

    name = "canonicalize"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        changed, done = False, []
        shapes = graph.infer_shapes()
        for n in graph.of_type(Linear):
            (src,) = graph.inputs(n)
            if len(shapes[src]) > 1:
                self._rows_linear(graph, n, src, shapes[src])
                done.append(n)
        if done:
            shapes = graph.infer_shapes()
        for n in graph.of_type(LPPool2d):
            p = graph.node(n)
            graph.g.nodes[n]["node"] = SumPool2d(kernel_size=p.kernel_size, stride=p.stride,
                                                 padding=p.padding)
            done.append(n)
        for n in graph.of_type(AdaptiveAvgPool2d):
            (src,) = graph.inputs(n)
            c, h, w = shapes[src]
            ho, wo = graph.node(n).output_size
            if h % ho == 0 and w % wo == 0:
                k = (h // ho, w // wo)
                graph.g.nodes[n]["node"] = AvgPool2d(kernel_size=k, stride=k)
                done.append(n)
        for n in graph.of_type(AddConstant):
            self._fold_constant(graph, n, shapes)
            done.append(n)
            changed = True
        self.report = {"rewritten": done}
        return graph, bool(done) or changed

    @staticmethod
    def _rows_linear(graph: Graph, n: str, src: str, shape: tuple) -> None:
        """Linear ``n`` of the last axis of ``src`` (per-sample ``shape``) as the Linear of
        the flat sample (module docstring)."""
        node = graph.node(n)
        rows = int(np.prod(shape[:-1]))
        n_out, n_in = node.weight.shape
        if (rows * n_out) * (rows * n_in) > MAX_ROWS_WEIGHTS:
            raise UserError(
                f"{n} (Linear): applied to each of the {rows} rows of its per-sample {shape} "
                f"input it is a dense layer of {rows * n_out} x {rows * n_in} weights (one "
                "copy per row), too large for one synapse group; flatten before it, or apply "
                "it to fewer rows")
        flat = graph.add(graph.unique_name(f"{n}.flat"), Flatten(), [src])
        cons = list(dict.fromkeys(graph.consumers(n)))
        graph.g.nodes[n]["node"] = Linear(
            weight=np.kron(np.eye(rows, dtype=np.float32), node.weight).astype(np.float32),
            bias=None if node.bias is None else np.tile(np.asarray(node.bias, np.float32),
                                                        rows),
            delay=node.delay)
        graph.set_inputs(n, [flat])
        back = graph.add(graph.unique_name(f"{n}.rows"),
                         IndexMap(index=np.arange(rows * n_out, dtype=np.int64).reshape(
                             tuple(shape[:-1]) + (n_out,))), [n])
        for c in cons:        # an Output returns the flat values (the same, in C order)
            if not isinstance(graph.node(c), Output):
                graph.replace_input(c, n, back)
        if not graph.consumers(back):
            graph.remove(back)

    @staticmethod
    def _negated_synapse(graph: Graph, src: str, n: str) -> str:
        """``-syn(x) + c``: the sign goes into the synapse's weights and bias (IEEE negation
        is exact: ``(-W) x + (-b) == -(W x + b)`` bit for bit) so that ``c`` can go into its
        bias; ``src`` itself where it is not a ``Scale(-1)`` read by ``n`` alone of a weighted
        synapse read by the Scale alone."""
        sc = graph.node(src)
        if not isinstance(sc, Scale) or graph.consumers(src) != [n]:
            return src
        value = np.asarray(sc.value)
        (inner,) = graph.inputs(src)
        syn = graph.node(inner)
        if value.size != 1 or float(value.reshape(())) != -1.0 or not syn.is_synapse or \
                isinstance(syn, SumPool2d) or graph.consumers(inner) != [src] or \
                getattr(syn, "weight", None) is None:
            return src
        syn.weight = -syn.weight
        if getattr(syn, "bias", None) is not None:
            syn.bias = -syn.bias
        graph.redirect(src, inner)
        graph.remove(src)
        return inner

    @staticmethod
    def _scaled_synapse(graph: Graph, src: str, n: str, shape) -> str:
        """``syn(x) * v + c`` (``v`` per channel): the factor goes into the synapse's weights
        and bias first, as ``fold-scale`` puts it there (so that ``c`` can go into its bias);
        ``src`` itself where it is not a Scale read by ``n`` alone of a weighted synapse read
        by the Scale alone."""
        from .compose_linear import _WEIGHTED, FoldScale, _per_channel
        sc = graph.node(src)
        if not isinstance(sc, Scale) or graph.consumers(src) != [n]:
            return src
        (inner,) = graph.inputs(src)
        if not isinstance(graph.node(inner), _WEIGHTED) or graph.consumers(inner) != [src]:
            return src
        try:
            v = _per_channel(sc.value, shape, src)
        except UserError:
            return src
        if not FoldScale()._into_source(graph, src, inner, v):
            return src
        graph.redirect(src, inner)
        graph.remove(src)
        return inner

    @staticmethod
    def _fold_constant(graph: Graph, n: str, shapes) -> None:
        (src,) = graph.inputs(n)
        value = np.asarray(graph.node(n).value, np.float64)
        shp = shapes[n]
        per_c = np.broadcast_to(value, shp).reshape(shp[0], -1)
        if not np.all(per_c == per_c[:, :1]):
            raise UserError(f"{n}: the added constant varies within a channel; only a scalar "
                            "or a per-channel constant folds into a bias")
        vc = per_c[:, 0]
        src = Canonicalize._negated_synapse(graph, src, n)
        node = graph.node(src)
        if isinstance(node, BatchNorm2d) and graph.consumers(src) == [n]:
            # bn(z) + c: the constant is the norm's bias plus c (the norm then folds as any)
            node.bias = (np.asarray(node.bias, np.float64) + vc).astype(np.float32)
            graph.redirect(n, src)
            graph.remove(n)
            return
        src = Canonicalize._scaled_synapse(graph, src, n, shp)
        node = graph.node(src)
        if (isinstance(node, SumPool2d) and node.padding == (0, 0)
                and graph.consumers(src) == [n]):
            inner = graph.inputs(src)[0]
            if (graph.node(inner).is_synapse and not isinstance(graph.node(inner), SumPool2d)
                    and graph.consumers(inner) == [src]):
                # pool(z) + c = pool(z + c / taps): every window sums taps * (1 / taps) = 1
                node = graph.node(inner)
                vc = vc / (graph.node(src).tap() * np.prod(graph.node(src).kernel_size))
                src_for_bias = inner
            else:
                src_for_bias = None
        else:
            src_for_bias = src if node.is_synapse and not isinstance(node, SumPool2d) else None
        if src_for_bias is not None and graph.consumers(src) == [n]:
            node.bias = (_bias_of(node, shp[0]) + vc).astype(np.float32)
        elif isinstance(node, Add) and graph.consumers(src) == [n] and all(
                graph.node(i).is_synapse and not isinstance(graph.node(i), SumPool2d)
                and graph.consumers(i) == [src] for i in graph.inputs(src)[:1]):
            first = graph.node(graph.inputs(src)[0])
            first.bias = (_bias_of(first, shp[0]) + vc).astype(np.float32)
        else:
            cons = graph.consumers(n)
            lins = []
            for d in cons:
                nd = graph.node(d)
                if isinstance(nd, Flatten):
                    lins += [(d, x) for x in graph.consumers(d)]
                else:
                    lins.append((None, d))
            if not lins or not all(isinstance(graph.node(lin), Linear) for _, lin in lins):
                raise UserError(f"{n}: adding a constant to {src} ({node.op}) has no exact form "
                                "on the chip except before a Linear or after a synapse; add the "
                                "constant to the layer's bias instead")
            full = np.broadcast_to(value, shp).reshape(-1)
            for _, lin in lins:
                ln = graph.node(lin)
                extra = ln.weight.astype(np.float64) @ full
                ln.bias = (_bias_of(ln, ln.weight.shape[0]) + extra).astype(np.float32)
        graph.redirect(n, src)
        graph.remove(n)


MAXPOOL_CURRENTS = ("refuse", "after-neuron")


def _binary(graph: Graph, n: str) -> bool:
    """Whether ``n`` holds spikes (0/1): a spiking LIF, or a rearrangement of spikes (an
    ``IndexMap``, ``Flatten`` or ``Concat`` of them: a spatial concatenation)."""
    node = graph.node(n)
    if isinstance(node, LIF):
        return not isinstance(node, Readout)
    if isinstance(node, (IndexMap, Flatten, Concat)):
        return all(_binary(graph, i) for i in graph.inputs(n))
    return False


class LowerMaxPool:
    """MaxPool2d of spikes -> SumPool2d + Relay (module docstring).

    ``currents="after-neuron"`` (opt-in approximation, CLI ``--maxpool-currents
    after-neuron``): ``conv -> MaxPool2d -> LIF L`` becomes ``conv -> L' -> OR-pool``, the
    neuron at full resolution (``L.prepool``, L's parameters) and the exact OR of its spikes
    under L's name, so parity compares it with the original L. Not exact: the max of the
    currents is replaced by the max of the spikes of per-pixel neurons."""

    name = "lower-maxpool"

    def __init__(self, currents: str = "refuse"):
        if currents not in MAXPOOL_CURRENTS:
            raise UserError(f"--maxpool-currents {currents!r} is unknown; use one of "
                            f"{', '.join(MAXPOOL_CURRENTS)}")
        self.currents = currents
        self.report = {}

    def _after_neuron(self, graph: Graph, n: str) -> list[str] | None:
        lifs = graph.consumers(n)
        if not lifs or not all(type(graph.node(c)) is LIF and graph.inputs(c) == [n]
                               for c in lifs):
            return None
        (src,) = graph.inputs(n)
        index = mapped_by = None   # an index map of the currents (a ceil-mode pool's edge
        if isinstance(graph.node(src), IndexMap):   # copies): that map of the neuron's spikes
            index, mapped_by = graph.node(src), src
            (src,) = graph.inputs(src)
        mp, done = graph.node(n), []
        for lif in lifs:
            pre = graph.unique_name(f"{lif}.prepool")
            graph.add(pre, copy.deepcopy(graph.node(lif)), [src])
            if index is not None:
                mapped = graph.unique_name(f"{lif}.prepool.map")
                graph.add(mapped, copy.deepcopy(index), [pre])
                pre = mapped
            pool = graph.unique_name(f"{lif}.prepool.sum")
            graph.add(pool, SumPool2d(kernel_size=mp.kernel_size, stride=mp.stride,
                                      padding=mp.padding), [pre])
            graph.g.nodes[lif]["node"] = Relay()
            graph.set_inputs(lif, [pool])
            done.append(lif)
        graph.remove(n)
        if mapped_by is not None:
            graph.remove(mapped_by)
        return done

    def __call__(self, graph: Graph):
        relays, approximated = [], []
        for n in graph.of_type(MaxPool2d):
            (src,) = graph.inputs(n)
            sn = graph.node(src)
            if isinstance(sn, IndexMap) and graph.consumers(src) == [n]:
                sn = graph.node(graph.inputs(src)[0])   # what the index map rearranges
            if self.currents == "after-neuron" and (sn.is_synapse or isinstance(sn, Add)):
                done = self._after_neuron(graph, n)
                if done is not None:
                    relays += done
                    approximated.append(n)
                    continue
            if not _binary(graph, src):
                kind = ("a synaptic current" if sn.is_synapse or isinstance(sn, Add)
                        else "the graded input" if isinstance(sn, Input) else f"a {sn.op}")
                raise UserError(
                    f"{n} (MaxPool2d) reads {src}, {kind}: a max of non-binary values has no "
                    "exact form on the chip; move the pool after the neuron (conv -> LIF -> "
                    "MaxPool2d is exact), use AvgPool2d, or approximate with "
                    "--maxpool-currents after-neuron")
            mp = graph.node(n)
            pool = graph.unique_name(f"{n}.sum")
            graph.add(pool, SumPool2d(kernel_size=mp.kernel_size, stride=mp.stride,
                                      padding=mp.padding), [src])
            graph.g.nodes[n]["node"] = Relay()
            graph.set_inputs(n, [pool])
            relays.append(n)
        self.report = {"relays": relays}
        if approximated:
            self.report["approximated"] = {
                "pools": approximated, "mode": "after-neuron",
                "note": "conv -> MaxPool2d -> LIF deployed as conv -> LIF -> max pool of its "
                        "spikes (not exact); parity compares the pooled spikes with the "
                        "original neuron's"}
        return graph, bool(relays)


def _dilate(w: np.ndarray, d) -> np.ndarray:
    kh, kw = w.shape[2:]
    out = np.zeros(w.shape[:2] + (d[0] * (kh - 1) + 1, d[1] * (kw - 1) + 1), w.dtype)
    out[:, :, ::d[0], ::d[1]] = w
    return out


def _conv_then_pool(conv: Conv2d, pool: SumPool2d) -> Conv2d:
    wd = _dilate(conv.weight.astype(np.float64), conv.dilation)
    D = wd.shape[2:]
    k, s1 = pool.kernel_size, conv.stride
    K = (D[0] + s1[0] * (k[0] - 1), D[1] + s1[1] * (k[1] - 1))
    w = np.zeros(wd.shape[:2] + K)
    for m in range(k[0]):
        for n in range(k[1]):
            w[:, :, s1[0] * m:s1[0] * m + D[0], s1[1] * n:s1[1] * n + D[1]] += wd
    taps = pool.tap() * k[0] * k[1]
    bias = None if conv.bias is None else (conv.bias.astype(np.float64) * taps)
    return Conv2d(weight=(w * pool.tap()).astype(np.float32),
                  bias=None if bias is None else bias.astype(np.float32),
                  stride=(s1[0] * pool.stride[0], s1[1] * pool.stride[1]),
                  padding=conv.padding, groups=conv.groups)


def _pool_then_conv(pool: SumPool2d, conv: Conv2d) -> Conv2d:
    w0 = conv.weight.astype(np.float64)
    k, s, d = pool.kernel_size, pool.stride, conv.dilation
    k1 = w0.shape[2:]
    K = (s[0] * d[0] * (k1[0] - 1) + k[0], s[1] * d[1] * (k1[1] - 1) + k[1])
    w = np.zeros(w0.shape[:2] + K)
    for a in range(k1[0]):
        for b in range(k1[1]):
            r, c = s[0] * d[0] * a, s[1] * d[1] * b
            w[:, :, r:r + k[0], c:c + k[1]] += w0[:, :, a:a + 1, b:b + 1]
    return Conv2d(weight=(w * pool.tap()).astype(np.float32), bias=conv.bias,
                  stride=(s[0] * conv.stride[0], s[1] * conv.stride[1]),
                  padding=(s[0] * conv.padding[0], s[1] * conv.padding[1]),
                  groups=conv.groups)


def _apply(node, x: torch.Tensor) -> torch.Tensor:
    if isinstance(node, Conv2d):
        w = torch.as_tensor(node.weight, dtype=torch.float64)
        b = None if node.bias is None else torch.as_tensor(node.bias, dtype=torch.float64)
        return F.conv2d(x, w, b, node.stride, node.padding, node.dilation, node.groups)
    return F.avg_pool2d(x, node.kernel_size, node.stride, node.padding,
                        divisor_override=1) * node.tap()


def _same(first, second, composite, in_shape) -> bool:
    """Does ``composite`` equal ``second(first(x))`` on a random input (float64)?"""
    x = torch.as_tensor(np.random.default_rng(0).random((1,) + tuple(in_shape)))
    try:
        ref = _apply(second, _apply(first, x))
        got = _apply(composite, x)
    except RuntimeError:
        return False
    if ref.shape != got.shape:
        return False
    return bool(torch.allclose(ref, got, rtol=1e-6, atol=1e-6 * float(ref.abs().max() + 1)))


class ComposePools:
    """``conv -> pool`` and ``pool -> conv`` composed into one convolution (module docstring)."""

    name = "compose-pools"

    def __init__(self):
        self.report = {"composed": []}

    def __call__(self, graph: Graph):
        changed = False
        while self._once(graph):
            changed = True
        return graph, changed

    def _once(self, graph: Graph) -> bool:
        shapes = graph.infer_shapes()
        for pool in graph.of_type(*POOLS):
            node = graph.node(pool)
            (src,) = graph.inputs(pool)
            sn = graph.node(src)
            if (type(sn) is Conv2d and graph.consumers(src) == [pool]
                    and node.padding == (0, 0)):
                comp = _conv_then_pool(sn, node)
                if _same(sn, node, comp, shapes[graph.inputs(src)[0]]):
                    graph.g.nodes[pool]["node"] = comp
                    graph.set_inputs(pool, graph.inputs(src))
                    graph.remove(src)
                    self.report["composed"].append(f"{src}+{pool}")
                    return True
            convs = [d for d in graph.consumers(pool) if type(graph.node(d)) is Conv2d]
            for d in convs:
                comp = _pool_then_conv(node, graph.node(d))
                if _same(node, graph.node(d), comp, shapes[src]):
                    graph.g.nodes[d]["node"] = comp
                    graph.replace_input(d, pool, src)
                    self.report["composed"].append(f"{pool}+{d}")
                    if not graph.consumers(pool):
                        graph.remove(pool)
                    return True
        return False


def _currents(graph: Graph, name: str) -> bool:
    """Whether ``name`` is a synapse's output, or a sum or channel concatenation of such
    (a concatenation of currents read by a population is the sum of its parts in their
    channel ranges: ``lower-concat``)."""
    from nircompile.ir import Concat
    node = graph.node(name)
    if node.is_synapse:
        return True
    return isinstance(node, (Add, Concat)) and all(_currents(graph, i)
                                                   for i in graph.inputs(name))


class InsertReadout:
    """An Output reading a synapse reads a :class:`Readout` population (module docstring)."""

    name = "insert-readout"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        made = []
        for o in graph.output_names():
            (src,) = graph.inputs(o)
            if not _currents(graph, src):
                continue
            name = graph.unique_name(f"{src}.readout")
            graph.add(name, Readout(), [src])
            for c in [c for c in graph.consumers(src) if isinstance(graph.node(c), Output)]:
                graph.replace_input(c, src, name)
            made.append(name)
        self.report = {"readouts": made}
        return graph, bool(made)

