"""Composition of the linear nodes that have no synapse form of their own.

Between two neuron populations any composition of linear maps is one linear map; these
passes merge :class:`~nircompile.ir.Scale` and :class:`~nircompile.ir.Upsample` into the
synapse groups next to them, keeping the structured form (conv, transposed conv, dense):

* ``fold-scale`` — ``syn -> Scale(c)`` (c per output channel) multiplies the synapse's
  weight and bias by ``c`` (also through a sum of synapses, and a pool becomes a depthwise
  convolution with taps ``tap * c``); ``spikes -> Scale(c) -> syn`` (snnTorch's
  ``graded_spikes_factor``) multiplies the consumer's weight along its input channels (a
  pool becomes a depthwise convolution); a scaled tensor added to another (``a - spk`` is
  ``a + (-1) * spk``) is a synapse of its own: a depthwise 1x1 convolution (a diagonal
  ``Linear`` for a flat tensor) with weight ``c``, exact, and so is a scaled tensor a neuron
  reads where no synapse computes it (``lif(c * x)`` of the input, a max pool or a neuron's
  spikes: ``snn.Lapicque``'s factors after a ``MaxPool2d``); a factor of a factor is one
  factor, their product (``Lapicque``'s ``R``, ``1 / (R C)``, ``dt`` in a row), and a factor
  of a concatenation is each part's channels of it (into the synapse computing the part,
  or a diagonal synapse per part). A factor
  that varies within a channel, or a scaled tensor feeding anything else, is refused naming
  the node.
* ``lower-reset-none`` — a LIF with ``reset="none"`` whose only consumers are membrane
  outputs (the leaky-integrator readout returning ``mem``) becomes a
  :class:`~nircompile.ir.LeakyReadout` (it never spikes, so it never resets: the same
  membrane; a synaptic current, snnTorch's ``Synaptic``, stays its current memory; a start
  state, NIR ``CubaLI``'s ``v_leak`` read as a start current, stays its start state). A
  reset-free LIF whose spikes are read is refused: the target's neuron always resets after
  a spike.
* ``compose-convs`` — two convolutions with no neuron between them (a depthwise conv into
  a pointwise one, a sum of synapse outputs or a concatenation of currents read by a conv)
  are one convolution where that is exact: the outer conv has padding 0 (or the inner one
  is bias-free and zero past its outputs: every non-zero tap ``t`` in ``[k - 1 - p, p]``
  on each padded axis, e.g. a 1x1, or a zero padding written as an identity depthwise
  conv), both have dilation 1 and the inner stride 1; the kernel
  is the full convolution of the two kernels (``k1 + k2 - 1``), the bias ``b2 + W2 . b1``;
  the outer conv over a sum of synapses is split per branch first. A stride-1 conv after a
  transposed conv is one transposed conv of the same stride, kernel the full convolution of
  the two, padding ``p + kc - 1 - pc``, where the transposed conv is zero past its outputs
  (padding and output padding 0 and no bias, or the conv unpadded). Checked on a random
  float64 input before it is applied; a pair without that form is left to
  ``compose-dense`` (``passes/compose_dense.py``: one explicit matrix, size-bounded).
* ``compose-upsample`` — ``Upsample(s) -> Conv2d`` (stride 1, dilation 1, padding
  ``p <= k - 1``) is one transposed convolution with stride ``s``, kernel ``k + s - 1``,
  padding ``k - 1 - p``: ``W'[t] = sum_{m = p - d}^{p - d + s - 1} W[m]``, ``d = t - (k -
  1 - p)``, per axis; a conv with stride ``s`` after it is a stride-1 conv with the taps of
  each ``s``-block summed; ``Upsample -> Flatten -> Linear`` sums the Linear's weights over
  each copied block. Every composition is checked on a random float64 input before it is
  applied (equal to float32 rounding of the composite weights); a synapse with no such
  composite (a dilated conv, a conv of another stride) is left to ``compose-dense`` (one
  explicit matrix); any other reader is refused naming the layers.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from nircompile.errors import UserError
from nircompile.ir import (LIF, AdaptiveAvgPool2d, Add, Concat, Conv2d, ConvTranspose2d,
                           Flatten, Graph, GraphError, IndexMap, Interpolate, LeakyReadout, Linear,
                           MembraneOutput, Scale, SumPool2d, Upsample)

from .compose_dense import MAX_ENTRIES, ComposeDense
from .fold import _out_channels_of

_WEIGHTED = (Conv2d, ConvTranspose2d, Linear)


def _per_channel(value, shape, where: str) -> np.ndarray:
    """``value`` broadcast to ``shape`` as one factor per channel (axis 0), float64."""
    full = np.broadcast_to(np.asarray(value, np.float64), shape).reshape(shape[0], -1)
    if not np.all(full == full[:, :1]):
        raise UserError(f"{where}: the constant factor varies within a channel; only a scalar "
                        "or a per-channel factor folds into a synapse group")
    return full[:, 0].copy()


def _diagonal_synapse(v: np.ndarray, shape, where: str) -> Conv2d | Linear:
    """The synapse ``y = v[c] * x[c]``: a depthwise 1x1 ``Conv2d`` of a ``(C, H, W)`` tensor,
    a diagonal ``Linear`` of a flat one (``v`` per channel, :func:`_per_channel`; at most
    ``MAX_ENTRIES`` weights, the dense groups' limit)."""
    if len(shape) == 1:
        if len(v) ** 2 > MAX_ENTRIES:
            raise UserError(f"{where}: a scaled flat tensor of {len(v)} values added to another "
                            f"would be a diagonal Linear of {len(v) ** 2} weights (limit "
                            f"{MAX_ENTRIES}); scale the layer that produces it instead")
        return Linear(weight=np.diag(v).astype(np.float32))
    c = len(v)
    return Conv2d(weight=np.asarray(v, np.float32).reshape(c, 1, 1, 1), groups=c)


def _pool_as_conv(pool: SumPool2d, taps: np.ndarray) -> Conv2d:
    """Depthwise convolution equal to ``pool`` with per-channel tap weights ``taps``."""
    kh, kw = pool.kernel_size
    c = len(taps)
    w = np.broadcast_to(np.asarray(taps, np.float64).reshape(c, 1, 1, 1), (c, 1, kh, kw))
    return Conv2d(weight=np.ascontiguousarray(w, np.float32), stride=pool.stride,
                  padding=pool.padding, groups=c)


def _in_channel_factor(node, v: np.ndarray, in_shape) -> object:
    """``node`` reading ``x * v`` (``v`` per input channel, or per feature of a flat input)
    as ``node'`` reading ``x``; None when no form is known."""
    if isinstance(node, Linear):
        full = np.broadcast_to(v.reshape((-1,) + (1,) * (len(in_shape) - 1)), in_shape)
        node.weight = (node.weight.astype(np.float64) * full.reshape(1, -1)).astype(np.float32)
        return node
    if isinstance(node, Conv2d):
        G = node.groups
        co, cig = node.weight.shape[:2]
        idx = (np.arange(co)[:, None] // (co // G)) * cig + np.arange(cig)[None, :]
        node.weight = (node.weight.astype(np.float64)
                       * v[idx][:, :, None, None]).astype(np.float32)
        return node
    if isinstance(node, ConvTranspose2d):
        node.weight = (node.weight.astype(np.float64)
                       * v.reshape(-1, 1, 1, 1)).astype(np.float32)
        return node
    if isinstance(node, SumPool2d):
        return _pool_as_conv(node, node.tap() * v)
    return None


def _power_of_two(value) -> bool:
    v = np.asarray(value, np.float64)
    return bool(np.all((np.abs(np.frexp(v)[0]) == 0.5) | (v == 0)))


def _rounding_factors(graph: Graph) -> set[str]:
    """The factors a synapse's output is multiplied by (``syn -> Scale(c)``, or a chain of
    them) whose fold into the weights rounds differently in float32 (``(W c) x`` is not
    ``c (W x)`` unless ``c`` is a power of two): an exporter that must run as the float graph
    keeps them as nodes. A power-of-two factor after a kept one is merged into it (exact)."""
    keep: set[str] = set()
    for n in list(graph.topo_order()):
        node = graph.node(n)
        if not isinstance(node, Scale):
            continue
        (src,) = graph.inputs(n)
        sn = graph.node(src)
        if src in keep:
            a, b = np.asarray(sn.value, np.float32), np.asarray(node.value, np.float32)
            if (_power_of_two(b) and graph.consumers(src) == [n]
                    and (a.ndim == 0 or b.ndim == 0 or a.shape == b.shape)):
                sn.value = (a * b).astype(np.float32)
                graph.redirect(n, src)
                graph.remove(n)
            else:
                keep.add(n)
        elif (isinstance(sn, _WEIGHTED) and graph.consumers(src) == [n]
              and not _power_of_two(node.value)):
            keep.add(n)
    return keep


class FoldScale:
    """Constant factors into the neighbouring synapse groups (module docstring); those in
    ``keep`` stay nodes."""

    name = "fold-scale"

    def __init__(self, keep=()):
        self.report = {}
        self.keep = set(keep)

    def __call__(self, graph: Graph):
        done = []
        while True:
            pending = [m for m in graph.topo_order() if isinstance(graph.node(m), Scale)
                       and m not in self.keep]
            if not pending:
                break
            shapes = graph.infer_shapes()
            if self._merge_chain(graph, pending, shapes):
                continue
            n = pending[0]
            (src,) = graph.inputs(n)
            v = _per_channel(graph.node(n).value, shapes[n], n)
            if isinstance(graph.node(src), SumPool2d) and graph.consumers(src) == [n]:
                # pool(x) * c = pool(x * c) per channel: the factor goes on to the pool's
                # consumers, so the pool keeps its form (and composes with a conv later)
                try:
                    self._into_consumers(graph, n, src, v, shapes, keep_pools=True)
                except UserError:
                    self._into_source(graph, n, src, v)
            elif not self._into_source(graph, n, src, v):
                # a term of a sum, or a neuron's input: no consumer weights to fold it into
                direct = list(dict.fromkeys(d for d in graph.consumers(n)
                                            if isinstance(graph.node(d), (Add, LIF))))
                if direct:
                    diag = self._diagonal(graph, n, src, v, shapes)
                    for d in direct:
                        graph.replace_input(d, n, diag)
                if graph.consumers(n):
                    self._into_consumers(graph, n, src, v, shapes)
            graph.redirect(n, src)
            graph.remove(n)
            if isinstance(graph.node(src), Concat) and not graph.consumers(src):
                graph.remove(src)     # its parts now feed the diagonal synapses
            done.append(n)
        self.report = {"folded": done}
        return graph, bool(done)

    @staticmethod
    def _diagonal(graph: Graph, n: str, src: str, v, shapes) -> str:
        """The diagonal synapse of ``src * v``; of a concatenation, the concatenation of
        each part's diagonal synapse (its channels of ``v``), which ``lower-concat`` makes
        the sum of widened groups as for any concatenation of currents."""
        parts = graph.inputs(src) if isinstance(graph.node(src), Concat) and len(
            shapes[src]) == 3 else None
        if not parts:
            diag = graph.unique_name(f"{n}.diagonal")
            graph.add(diag, _diagonal_synapse(v, shapes[n], n), [src])
            return diag
        names, off = [], 0
        for p in parts:
            c = shapes[p][0]
            names.append(graph.unique_name(f"{n}.diagonal[{p}]"))
            graph.add(names[-1], _diagonal_synapse(v[off:off + c], shapes[p], n), [p])
            off += c
        cat = graph.unique_name(f"{n}.diagonal")
        graph.add(cat, Concat(), names)
        return cat

    def _merge_chain(self, graph: Graph, pending: list[str], shapes) -> bool:
        """One factor ``b`` of a factor ``a`` read by ``b`` alone made the one factor
        ``a * b`` (per channel, the product in float64 rounded to float32, as every fold
        rounds); False where there is none."""
        for b in pending:
            (a,) = graph.inputs(b)
            if (not isinstance(graph.node(a), Scale) or a in self.keep
                    or graph.consumers(a) != [b]):
                continue
            va = _per_channel(graph.node(a).value, shapes[a], a)
            vb = _per_channel(graph.node(b).value, shapes[b], b)
            shp = (-1,) + (1,) * (len(shapes[a]) - 1)
            graph.node(a).value = (va * vb).astype(np.float32).reshape(shp)
            graph.redirect(b, a)
            graph.remove(b)
            return True
        return False

    def _into_source(self, graph: Graph, n: str, src: str, v) -> bool:
        node = graph.node(src)
        if graph.consumers(src) != [n]:
            return False
        if isinstance(node, _WEIGHTED):
            scale = _out_channels_of(node, len(v))
            node.weight = scale(node.weight.astype(np.float64), v).astype(np.float32)
            if node.bias is not None:
                node.bias = (node.bias.astype(np.float64) * v).astype(np.float32)
            return True
        if isinstance(node, SumPool2d):
            graph.g.nodes[src]["node"] = _pool_as_conv(node, node.tap() * v)
            return True
        if isinstance(node, Add) and all(
                graph.consumers(b) == [src] and isinstance(graph.node(b), _WEIGHTED + (SumPool2d,))
                for b in graph.inputs(src)) and len(set(graph.inputs(src))) == len(
                    graph.inputs(src)):
            for b in graph.inputs(src):
                self._into_source(graph, src, b, v)
            return True
        if isinstance(node, Concat) and len(set(graph.inputs(src))) == len(graph.inputs(src)):
            # c * cat(a, b) = cat(c_a * a, c_b * b): each part's channels of the factor into
            # the synapse that computes the part
            parts = graph.inputs(src)
            shapes = graph.infer_shapes()
            if not all(graph.consumers(b) == [src] and isinstance(
                    graph.node(b), _WEIGHTED + (SumPool2d,)) for b in parts):
                return False
            off = 0
            for b in parts:
                c = shapes[b][0]
                self._into_source(graph, src, b, v[off:off + c])
                off += c
            return True
        return False

    @staticmethod
    def _into_consumers(graph: Graph, n: str, src: str, v, shapes,
                        keep_pools: bool = False) -> None:
        cons = graph.consumers(n)
        if keep_pools and not all(isinstance(graph.node(d), _WEIGHTED) or (
                isinstance(graph.node(d), Flatten)) for d in cons):
            raise UserError(f"{n}: the factor cannot pass the pool {src}")
        for d in cons:
            node = graph.node(d)
            if isinstance(node, SumPool2d) and graph.inputs(d) == [n] and len(cons) == 1:
                # pool(x * c) = pool(x) * c per channel: move the factor past the pool
                after = graph.unique_name(f"{n}.after")
                c = len(v)
                graph.add(after, Scale(value=v.reshape(c, 1, 1).astype(np.float32)), [d])
                for e in [e for e in graph.consumers(d) if e != after]:
                    graph.replace_input(e, d, after)
                continue
            targets = [(d, node, shapes[n])]
            if isinstance(node, Flatten):  # the Linear's columns are the unflattened elements
                targets = [(lin, graph.node(lin), shapes[n]) for lin in graph.consumers(d)]
                if not all(isinstance(t[1], Linear) for t in targets):
                    targets = []
            if not targets:
                raise UserError(f"{n} (a constant factor on {src}) is flattened into "
                                f"{graph.consumers(d)}; only a Linear may read it")
            for name, t, in_shape in targets:
                if len(graph.inputs(name)) != 1 or (
                        not isinstance(node, Flatten) and graph.consumers(n).count(d) != 1):
                    if graph.inputs(name).count(n) > 1 or (
                            not isinstance(node, Flatten) and graph.consumers(n).count(d) != 1):
                        raise UserError(f"{n}: the scaled tensor feeds {name} twice")
                    raise UserError(
                        f"{n} (a constant factor on {src}) feeds {name} ({t.op}) beside other "
                        f"inputs; a factor folds only into a layer it alone feeds: apply it "
                        f"after {name} or in the layer that computes {src}")
                new = _in_channel_factor(t, v, in_shape)
                if new is None:
                    raise UserError(
                        f"{n} (a constant factor, e.g. graded_spikes_factor, on {src}) feeds "
                        f"{name} ({t.op}); it folds only into a Conv2d, ConvTranspose2d, "
                        "Linear or pool reading it, or into the synapse that computes its "
                        "input; the chip's outputs are binary spikes or membranes")
                graph.g.nodes[name]["node"] = new


class LowerResetNone:
    """Reset-free LIFs read only as membranes become leaky readouts (module docstring)."""

    name = "lower-reset-none"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        made = []
        for n in graph.lif_names():
            lif = graph.node(n)
            if type(lif) is not LIF or lif.reset != "none":
                continue
            readers = [c for c in graph.consumers(n)
                       if not isinstance(graph.node(c), MembraneOutput)]
            if readers or lif.recurrent is not None:
                why = (f"its spikes are read by {readers[0]} ({graph.node(readers[0]).op})"
                       if readers else "it has a recurrent synapse")
                raise UserError(
                    f"{n}: reset_mechanism='none' and {why}; the target's neuron always "
                    "resets after a spike, so only a reset-free Leaky whose membrane alone is "
                    "returned (a leaky-integrator readout: return mem) deploys exactly")
            # its start state (a NIR CubaLI's v_leak != 0: a start current) comes along: a
            # readout never spikes, so it starts where the reset-free LIF starts
            graph.g.nodes[n]["node"] = LeakyReadout(beta=lif.beta, bias=lif.bias,
                                                    alpha=lif.alpha, mem_init=lif.mem_init,
                                                    syn_init=lif.syn_init)
            made.append(n)
        self.report = {"readouts": made}
        return graph, bool(made)


def _ranges(k: int, s: int, p: int):
    """Transposed-conv taps of one axis: for each tap ``t`` the conv taps ``m`` it sums."""
    kk, pt = k + s - 1, k - 1 - p
    out = []
    for t in range(kk):
        d = t - pt
        out.append([m for m in range(p - d, p - d + s) if 0 <= m < k])
    return out, kk, pt


def _upsample_conv_transpose(conv: Conv2d, scale) -> ConvTranspose2d | None:
    """``conv(upsample(x, scale))`` (stride 1, dilation 1) as one transposed conv."""
    if conv.stride != (1, 1) or conv.dilation != (1, 1):
        return None
    kh, kw = conv.weight.shape[2:]
    if conv.padding[0] > kh - 1 or conv.padding[1] > kw - 1:
        return None
    rh, KH, ph = _ranges(kh, scale[0], conv.padding[0])
    rw, KW, pw = _ranges(kw, scale[1], conv.padding[1])
    w = conv.weight.astype(np.float64)
    co, cig = w.shape[:2]
    comp = np.zeros((co, cig, KH, KW))
    for a, ms in enumerate(rh):
        for b, ns in enumerate(rw):
            if ms and ns:
                comp[:, :, a, b] = w[:, :, ms][:, :, :, ns].sum(axis=(2, 3))
    G = conv.groups
    cog = co // G
    # conv layout [Co, Ci/G] -> transposed layout [Ci, Co/G], per group
    wt = comp.reshape(G, cog, cig, KH, KW).transpose(0, 2, 1, 3, 4).reshape(G * cig, cog, KH, KW)
    return ConvTranspose2d(weight=wt.astype(np.float32), bias=conv.bias, stride=scale,
                           padding=(ph, pw), groups=G)


def _upsample_strided_conv(conv: Conv2d, scale) -> Conv2d | None:
    """``conv(upsample(x, s))`` with conv stride ``s`` (dilation 1) as a stride-1 conv."""
    if tuple(conv.stride) != tuple(scale) or conv.dilation != (1, 1):
        return None
    axes = []
    for a, k in enumerate(conv.weight.shape[2:]):
        s, p = scale[a], conv.padding[a]
        deltas = [(m - p) // s for m in range(k)]
        lo = min(deltas)
        axes.append((deltas, lo, max(deltas) - lo + 1))
    (dh, loh, KH), (dw, low, KW) = axes
    w = conv.weight.astype(np.float64)
    comp = np.zeros(w.shape[:2] + (KH, KW))
    for m, a in enumerate(dh):
        for n, b in enumerate(dw):
            comp[:, :, a - loh, b - low] += w[:, :, m, n]
    return Conv2d(weight=comp.astype(np.float32), bias=conv.bias, padding=(-loh, -low),
                  groups=conv.groups)


def _apply(node, x: torch.Tensor) -> torch.Tensor:
    """``node`` (Conv2d or ConvTranspose2d) on ``x`` in float64."""
    w = torch.as_tensor(node.weight.astype(np.float64))
    b = None if node.bias is None else torch.as_tensor(node.bias.astype(np.float64))
    if isinstance(node, ConvTranspose2d):
        return F.conv_transpose2d(x, w, b, node.stride, node.padding, node.output_padding,
                                  node.groups, node.dilation)
    return F.conv2d(x, w, b, node.stride, node.padding, node.dilation, node.groups)


def _same(up: Upsample, conv, comp, in_shape) -> bool:
    """Whether ``comp(x) == conv(upsample(x))`` on a random float64 input of ``in_shape``."""
    x = torch.as_tensor(np.random.default_rng(0).standard_normal((2,) + tuple(in_shape)))
    a = _apply(conv, F.interpolate(x, scale_factor=up.scale, mode="nearest"))
    b = _apply(comp, x)
    # the composite's weights are float32 sums of float32 weights: equal to float32 rounding
    tol = 1e-5 * float(a.abs().max()) if a.numel() else 0.0
    return a.shape == b.shape and bool(torch.allclose(a, b, rtol=0.0, atol=max(tol, 1e-12)))


def _conv_then_upsample(conv: Conv2d, scale) -> ConvTranspose2d | None:
    """``upsample(conv(x))`` (nearest, factor ``s`` per axis) as one transposed convolution,
    None where it has no such form. Per axis, output ``s*q + r`` of the upsampled conv is
    ``sum_m W[m] x[q + m - p]``; a transposed conv of stride ``s``, kernel ``s*K`` and
    padding ``P = s*(K - 1 - p)`` gives ``sum_t w[s*(q - t) + r + P] x[t]``, so with ``t = q
    + m - p`` its tap ``s*(K - 1 - m) + r`` is ``W[m]`` for every ``r < s`` (``p <= K - 1``,
    stride 1, dilation 1). Weights are copied, not summed: exact; the bias is the conv's."""
    if conv.stride != (1, 1) or conv.dilation != (1, 1):
        return None
    (sh, sw) = scale
    O, cpg, kh, kw = conv.weight.shape
    ph, pw = conv.padding
    if ph > kh - 1 or pw > kw - 1:
        return None
    G = conv.groups
    C, opg = cpg * G, O // G
    w = np.zeros((C, opg, sh * kh, sw * kw), np.float32)
    for co in range(O):
        j = co // opg
        for m in range(kh):
            for n in range(kw):
                a, b = sh * (kh - 1 - m), sw * (kw - 1 - n)
                w[j * cpg:(j + 1) * cpg, co - j * opg, a:a + sh, b:b + sw] = \
                    conv.weight[co, :, m, n][:, None, None]
    return ConvTranspose2d(weight=w, bias=conv.bias, stride=(sh, sw),
                           padding=(sh * (kh - 1 - ph), sw * (kw - 1 - pw)), groups=G)


def _same_after(conv: Conv2d, up: Upsample, comp, in_shape) -> bool:
    """Whether ``comp(x) == upsample(conv(x))`` on a random float64 input of ``in_shape``."""
    x = torch.as_tensor(np.random.default_rng(0).standard_normal((2,) + tuple(in_shape)))
    a = F.interpolate(_apply(conv, x), scale_factor=up.scale, mode="nearest")
    b = _apply(comp, x)
    tol = 1e-5 * float(a.abs().max()) if a.numel() else 0.0
    return a.shape == b.shape and bool(torch.allclose(a, b, rtol=0.0, atol=max(tol, 1e-12)))


class ComposeUpsample:
    """Nearest upsampling composed into the synapse that reads it (module docstring); on
    the chip's pipeline (``strict``) also the upsampling of a convolution's output (a
    current read by a neuron or a sum) into that convolution, as one transposed conv
    (:func:`_conv_then_upsample`)."""

    name = "compose-upsample"

    def __init__(self, strict: bool = True):
        self.strict = strict  # False: leave what has no composite form (NIR export)
        self.report = {}

    def __call__(self, graph: Graph):
        done = []
        for u in graph.of_type(Upsample):
            shapes = graph.infer_shapes()
            (src,) = graph.inputs(u)
            up = graph.node(u)
            if self.strict and self._after_conv(graph, u, src, shapes):
                done.append(f"{src}+{u}")
                continue
            for d in list(graph.consumers(u)):
                node = graph.node(d)
                comp = None
                if type(node) is Conv2d and graph.inputs(d) == [u]:
                    for make in (_upsample_conv_transpose, _upsample_strided_conv):
                        cand = make(node, up.scale)
                        if cand is not None and _same(up, node, cand, shapes[src]):
                            comp = cand
                            break
                    if comp is not None:
                        graph.g.nodes[d]["node"] = comp
                        graph.replace_input(d, u, src)
                        done.append(f"{u}+{d}")
                        continue
                elif isinstance(node, Flatten):
                    self._into_linear(graph, u, d, shapes)
                    done.append(f"{u}+{d}")
                    continue
                if not self.strict or node.is_synapse or isinstance(node, LIF):
                    # a synapse reading it: compose-dense makes the pair one matrix; a
                    # neuron reading it (the upsampling of spikes, or of a current this
                    # pass could not compose into its conv): the chain from the spike
                    # source is one dense group there
                    continue
                raise UserError(
                    f"{u} (nearest upsampling x{up.scale}) feeds {d} ({node.op}) with no "
                    "structured composite form (supported: a Conv2d of stride 1 with padding "
                    "below its kernel size, a Conv2d of stride equal to the factor, a Flatten "
                    "into a Linear; a channel concatenation in between is split first)")
            if not graph.consumers(u):
                graph.remove(u)
        self.report = {"composed": done}
        return graph, bool(done)

    @staticmethod
    def _after_conv(graph: Graph, u: str, src: str, shapes) -> bool:
        """Compose ``u`` into the Conv2d ``src`` it upsamples when no reader of ``u`` is a
        synapse or a Flatten (those compose with ``u`` themselves); the conv stays where
        something else reads it."""
        conv = graph.node(src)
        if type(conv) is not Conv2d or any(
                graph.node(d).is_synapse or isinstance(graph.node(d), Flatten)
                for d in graph.consumers(u)):
            return False
        comp = _conv_then_upsample(conv, graph.node(u).scale)
        (x,) = graph.inputs(src)
        if comp is None or not _same_after(conv, graph.node(u), comp, shapes[x]):
            return False
        graph.g.nodes[u]["node"] = comp
        graph.set_inputs(u, [x])
        if not graph.consumers(src) and src not in graph.output_names():
            graph.remove(src)
        return True

    @staticmethod
    def _into_linear(graph: Graph, u: str, flat: str, shapes) -> None:
        (src,) = graph.inputs(u)
        c, h, w = shapes[src]
        sh, sw = graph.node(u).scale
        for lin in graph.consumers(flat):
            ln = graph.node(lin)
            if not isinstance(ln, Linear):
                raise UserError(f"{u} (nearest upsampling) is flattened into {lin} ({ln.op}); "
                                "only a Linear may read it")
            wt = ln.weight.astype(np.float64).reshape(-1, c, h, sh, w, sw).sum(axis=(3, 5))
            ln.weight = wt.reshape(ln.weight.shape[0], -1).astype(np.float32)
        fl = graph.unique_name(f"{flat}.src")
        graph.add(fl, Flatten(), [src])
        for lin in graph.consumers(flat):
            graph.replace_input(lin, flat, fl)
        graph.remove(flat)


def _conv_then_conv(a: Conv2d, c: Conv2d) -> Conv2d | None:
    """``c(a(x))`` as one convolution (module docstring), None where it has no such form."""
    if a.dilation != (1, 1) or c.dilation != (1, 1) or a.stride != (1, 1):
        return None
    if c.padding != (0, 0) and not _zero_beyond_its_outputs(a, c.padding):
        return None
    wa = a.weight.astype(np.float64)
    wc = c.weight.astype(np.float64)
    ga, gc = a.groups, c.groups
    wa_full = _dense_groups(wa, ga)            # [M, Ci, ka, ka]
    wc_full = _dense_groups(wc, gc)            # [O, M, kc, kc]
    kah, kaw = wa.shape[2:]
    kch, kcw = wc.shape[2:]
    # y = corr(corr(x, Wa), Wc): the kernel is sum_m (Wa[m, i] "full conv" Wc[o, m])
    x = torch.as_tensor(wa_full.transpose(1, 0, 2, 3))              # [Ci, M, ka, ka]
    k = torch.as_tensor(np.flip(wc_full, axis=(2, 3)).copy())      # true convolution
    comp = F.conv2d(x, k, padding=(kch - 1, kcw - 1)).numpy()     # [Ci, O, ka+kc-1, ...]
    w = comp.transpose(1, 0, 2, 3)
    bias = None
    if a.bias is not None or c.bias is not None:
        bc = np.zeros(w.shape[0]) if c.bias is None else c.bias.astype(np.float64)
        ba = np.zeros(wa_full.shape[0]) if a.bias is None else a.bias.astype(np.float64)
        bias = (bc + wc_full.sum(axis=(2, 3)) @ ba).astype(np.float32)
    return Conv2d(weight=w.astype(np.float32), bias=bias, stride=c.stride,
                  padding=(a.padding[0] + c.padding[0], a.padding[1] + c.padding[1]))


def _transposed_then_conv(a: ConvTranspose2d, c: Conv2d) -> ConvTranspose2d | None:
    """``c(a(x))``, a stride-1 conv after a transposed conv, as one transposed conv (stride
    ``s`` of ``a``), None where it has no such form. Per axis ``a(x)[o] = sum_i x[i] W[o - s
    i + p]`` and ``c`` reads ``a(x)`` zero-padded by ``pc``; where ``a`` is zero past its
    outputs (padding and output padding 0, no bias, or ``pc = 0``) the composite is ``sum_i
    x[i] K[o - s i + p']`` with ``K = W * flip(Wc)`` (the full convolution, kernel ``k + kc -
    1``) and ``p' = p + kc - 1 - pc`` (``>= 0``: ``pc <= kc - 1``); the bias ``bc + Wc . b``
    (``pc = 0`` only). Checked on a random input by the caller."""
    if a.dilation != (1, 1) or c.dilation != (1, 1) or c.stride != (1, 1) or c.groups != 1:
        return None
    kch, kcw = c.weight.shape[2:]
    for ax, (pc, kc) in enumerate(zip(c.padding, (kch, kcw))):
        if pc > kc - 1:
            return None
        if pc and (a.padding[ax] or a.output_padding[ax]):
            return None
    if c.padding != (0, 0) and a.bias is not None and np.any(a.bias):
        return None
    ci, og = a.weight.shape[:2]
    w = np.zeros((ci, og * a.groups) + a.weight.shape[2:], np.float64)
    for k in range(ci):
        g = k // (ci // a.groups)
        w[k, g * og:(g + 1) * og] = a.weight[k]
    wc = c.weight.astype(np.float64)
    K = F.conv2d(torch.as_tensor(w), torch.as_tensor(wc), padding=(kch - 1, kcw - 1)).numpy()
    bias = None
    if a.bias is not None or c.bias is not None:
        bc = np.zeros(wc.shape[0]) if c.bias is None else c.bias.astype(np.float64)
        ba = np.zeros(w.shape[1]) if a.bias is None else a.bias.astype(np.float64)
        bias = (bc + wc.sum(axis=(2, 3)) @ ba).astype(np.float32)
    pad = tuple(a.padding[ax] + kc - 1 - c.padding[ax] for ax, kc in enumerate((kch, kcw)))
    return ConvTranspose2d(weight=K.astype(np.float32), bias=bias, stride=a.stride,
                           padding=pad, output_padding=a.output_padding)


def _zero_beyond_its_outputs(a: Conv2d, outer_padding) -> bool:
    """Whether ``a`` (stride 1, dilation 1), evaluated past its own outputs over a zero
    extension of its input, is zero there on every axis the outer conv pads: then the outer
    conv's zero padding of ``a(x)`` is what the composite conv computes from the padding of
    ``x``. It holds when ``a`` has no bias and every non-zero tap ``t`` of a kernel of size
    ``k`` with padding ``p`` lies in ``[k - 1 - p, p]`` per padded axis: a bias-free 1x1 with
    no padding, a zero padding written as an identity depthwise conv (its taps shift an
    uneven padding), a "full" convolution (``p >= k - 1``)."""
    if a.bias is not None and np.any(a.bias):
        return False
    nz = np.any(a.weight != 0, axis=(0, 1))
    for ax, pc in enumerate(outer_padding):
        if not pc:
            continue
        k, p = a.weight.shape[2 + ax], a.padding[ax]
        taps = np.flatnonzero(np.any(nz, axis=1 - ax))
        if len(taps) and (taps.min() < k - 1 - p or taps.max() > p):
            return False
    return True


def _dense_groups(w: np.ndarray, groups: int) -> np.ndarray:
    """A grouped conv weight ``[O, C/G, kh, kw]`` as the ungrouped ``[O, C, kh, kw]``."""
    if groups == 1:
        return w
    o, cg = w.shape[:2]
    out = np.zeros((o, cg * groups) + w.shape[2:], w.dtype)
    og = o // groups
    for g in range(groups):
        out[g * og:(g + 1) * og, g * cg:(g + 1) * cg] = w[g * og:(g + 1) * og]
    return out


def _same_convs(a: Conv2d, c: Conv2d, comp: Conv2d, in_shape) -> bool:
    x = torch.as_tensor(np.random.default_rng(0).standard_normal((2,) + tuple(in_shape)))
    ref, got = _apply(c, _apply(a, x)), _apply(comp, x)
    tol = 1e-5 * float(ref.abs().max()) if ref.numel() else 0.0
    return ref.shape == got.shape and bool(torch.allclose(ref, got, rtol=0.0,
                                                          atol=max(tol, 1e-12)))


class ComposeConvs:
    """Two convolutions with no neuron between them as one (module docstring)."""

    name = "compose-convs"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        done = []
        changed = True
        while changed:
            changed = False
            shapes = graph.infer_shapes()
            for d in graph.of_type(Conv2d):
                if type(graph.node(d)) is not Conv2d or len(graph.inputs(d)) != 1:
                    continue
                (src,) = graph.inputs(d)
                sn = graph.node(src)
                if isinstance(sn, Add) and graph.consumers(src) == [d] and all(
                        type(graph.node(b)) is Conv2d and graph.consumers(b) == [src]
                        for b in graph.inputs(src)):
                    self._split_over_sum(graph, d, src)
                    changed = True
                    break
                if type(sn) not in (Conv2d, ConvTranspose2d) or graph.consumers(src) != [d]:
                    continue
                comp = (_conv_then_conv(sn, graph.node(d)) if type(sn) is Conv2d
                        else _transposed_then_conv(sn, graph.node(d)))
                if comp is None or not _same_convs(sn, graph.node(d), comp,
                                                   shapes[graph.inputs(src)[0]]):
                    continue  # no single-conv form: compose-dense makes it one matrix
                graph.g.nodes[d]["node"] = comp
                graph.set_inputs(d, graph.inputs(src))
                graph.remove(src)
                done.append(f"{src}+{d}")
                changed = True
                break
        self.report = {"composed": done}
        return graph, bool(done)

    @staticmethod
    def _split_over_sum(graph: Graph, d: str, add: str) -> None:
        """``c(a + b) = c(a) + c(b)``: one copy of ``c`` per branch, their sum feeds on."""
        import copy
        node = graph.node(d)
        parts = []
        for k, b in enumerate(graph.inputs(add)):
            name = graph.unique_name(f"{d}[{b}]")
            part = copy.deepcopy(node)
            if k:
                part.bias = None
            graph.add(name, part, [b])
            parts.append(name)
        graph.set_inputs(add, parts)
        graph.redirect(d, add)
        graph.remove(d)


def exact_linear_forms(graph: Graph) -> Graph:
    """``graph`` with constant factors folded, nearest upsampling composed where a
    composite synapse exists and index-map chains (and adaptive average pools that do not
    tile their input) composed into dense groups (exact; what is left keeps its node), for
    exporters that read the float graph (NIR)."""
    if graph.of_type(Scale):
        graph, _ = FoldScale(keep=_rounding_factors(graph))(graph)
    if graph.of_type(Upsample):
        graph, _ = ComposeUpsample(strict=False)(graph)
    if graph.of_type(IndexMap) or graph.of_type(Interpolate) or graph.of_type(
            AdaptiveAvgPool2d):
        try:
            graph, _ = ComposeDense(upsampling=False)(graph.copy())
        except (UserError, GraphError):
            # a chain with no dense form, or one whose flat population would meet a
            # spatial one (a Concat of a sliced branch): the exporter names the index
            # map it cannot hold
            pass
    return graph
