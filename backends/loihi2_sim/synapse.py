"""Synapse group kernels: one group's exact integer output (before its exponent),
channels-last, by one of several methods; bands of output rows; merged concatenations.


Why each method is exact (see ``docs/semantics.md``): every synapse group's output before its
exponent is an integer sum ``sum_i w_i s_i`` with int8 mantissas and integer inputs. Each
method computes it exactly:

* ``intmm``: int8 im2col x int8 weights with ``torch._int_mm`` (int32 accumulation; the
  bound ``sum |w| * max|s|`` per output is checked to be below 2**31);
* ``f32``: float32 convolution (channels_last). Every product and every partial sum, in
  whatever order the library adds them, is an integer of magnitude at most
  ``B_g = max_out sum |w_mant| * max|s|``; when ``B_g < 2**24`` every such integer is exactly
  representable in float32, so every rounding step is exact and the result equals the
  integer sum. The bound is checked per group at build time, and the measured candidate is
  also compared against ``intmm`` on a random spike map before it is chosen;
* ``f64``: the same in float64 (``B_g < 2**53``), the fallback for everything else;
* ``qconv``: oneDNN's int8 convolution (uint8 spikes x int8 weights, int32 accumulation,
  float32 output with unit scales): the output is the integer sum converted to float32, exact
  under the same ``B_g < 2**24`` bound. ``qconv_split`` runs it per block of at most 128
  output channels (oneDNN is several times slower on some wide outputs, measured here for
  240 channels at 80 x 80); each block is the same integer sum of its channels;
* ``qconvt``: a transposed convolution whose stride equals its kernel (``kh x kw``, no
  padding) writes every output pixel from exactly one tap, so it is one 1x1 ``qconv`` with
  ``kh*kw*C`` outputs (:class:`PhaseOutput`); the neuron kernel reads that layout in place
  (depth-to-space indexing, no copy);
* pooling: float32 sum pooling of binary spikes (counts <= kh*kw) times the scalar mantissa;
  of the graded input frame, in float32 below the ``B_g < 2**24`` bound, else in float64;
* merged concatenations (:func:`concat_kernel`): one ``qconv`` for the groups a lowered
  concatenation leaves when their exponent is ``>= 0`` (then the shifted sums add);
* ``events`` (:mod:`.event_kernel`, numba): only the synapses of the inputs that spiked,
  int8 weight rows added in int32 (partial sums in int16 over at most 255 rows), exact for
  ``B_g < 2**31`` like ``intmm``; for binary inputs of ``Conv2d`` (groups 1), ``Linear`` and
  stride-equals-kernel transposed convolutions. It counts the call's spikes first and
  computes the call with its dense method ``events_dense`` instead when their density is
  above ``events_max`` (both set by the method choice, where the event kernel was timed
  faster).

Which method a group uses is chosen in :mod:`.methods`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
import torch.nn.functional as F

from nircompile.ir import AvgPool2d, Conv2d, ConvTranspose2d, Linear, SumPool2d
from nircompile.lowered import Group, group_bound

from . import event_kernel
from .buffers import _scratch
from .events import fanout

_HAS_QCONV = hasattr(torch.ops, "onednn") and hasattr(torch.ops.onednn, "qconv2d_pointwise")

F32_EXACT = 2 ** 24
I32_EXACT = 2 ** 31
F64_EXACT = 2 ** 53

QCONV_BLOCK = 128   # output channels per oneDNN call in ``qconv_split``


class PhaseOutput:
    """A stride-equals-kernel transposed convolution's output in its phase layout ``y``
    ``[B, Hin, Win, kh * kw * C]`` (channel ``(i * kw + j) * C + c``): output pixel
    ``(oh, ow)`` is tap ``(oh % kh, ow % kw)`` of input pixel ``(oh // kh, ow // kw)``."""

    def __init__(self, y: torch.Tensor, kh: int, kw: int):
        self.y, self.kh, self.kw = y, kh, kw
        self.dtype = y.dtype

    def dense(self) -> torch.Tensor:
        B, H, W, KC = self.y.shape
        C = KC // (self.kh * self.kw)
        return (self.y.view(B, H, W, self.kh, self.kw, C).permute(0, 1, 3, 2, 4, 5)
                .reshape(B, H * self.kh, W * self.kw, C))


class GroupKernel:
    """Computes one synapse group's integer output (before the exponent), channels-last."""

    def __init__(self, g: Group, bits: int, device, method: str = "auto"):
        self.g, self.device = g, device
        self.node = node = g.node
        self.bound = group_bound(g, bits)
        self.out_dtype = torch.int32 if self.bound < I32_EXACT else torch.int64
        wm = np.asarray(node.weight_mant).astype(np.int64)
        self.is_pool = isinstance(node, (SumPool2d, AvgPool2d))
        if isinstance(node, Linear) and len(g.src_shape) == 3 and g.flatten:
            # the IR flattens C-order (C, H, W); our sources are (H, W, C)
            c, h, w = g.src_shape
            wm = wm.reshape(-1, c, h, w).transpose(0, 2, 3, 1).reshape(wm.shape[0], -1)
        self.wm = wm
        # the int8 methods (oneDNN, _int_mm) need mantissas within int8 (weight_bits <= 8)
        self.int8_ok = bool(wm.size == 0 or (wm.min() >= -128 and wm.max() <= 127))
        # the "events" method: its dense method and the highest spike density it runs at
        # (above it a call runs events_dense; set by methods.choose)
        self.events_dense, self.events_max = None, 0.0
        self.candidates = self._candidates()
        self.auto = method == "auto"        # the method is ours to choose
        if method == "auto" or method not in self.candidates:
            method = self.candidates[0] if method == "auto" else self._fallback(method)
        self.method = method
        if method == "events":            # asked for: at every density
            self.events_dense, self.events_max = self.candidates[0], 1.0
        self._prep = {}
        r, c, per = fanout(g)
        self.fan_rows = None if r is None else torch.as_tensor(r, dtype=torch.float64)
        self.fan_cols = None if c is None else torch.as_tensor(c, dtype=torch.float64)
        self.fan_per = per

    def _fallback(self, method):
        return self.candidates[0]

    def _candidates(self) -> list[str]:
        node, g = self.node, self.g
        if self.is_pool:
            return ["pool"]
        c = []
        qok = (not g.graded and self.bound < F32_EXACT and self.device.type == "cpu"
               and _HAS_QCONV and self.int8_ok)
        if qok and isinstance(node, Conv2d):
            # blocks first: never much slower, up to 2.5x faster (240 channels at 80 x 80)
            if node.groups == 1 and node.weight_mant.shape[0] > QCONV_BLOCK:
                c.append("qconv_split")
            c.append("qconv")
        if qok and self._stride_is_kernel():
            c.append("qconvt")
        if not g.graded and self.bound < I32_EXACT and self.int8_ok:
            if isinstance(node, Linear):
                c.append("intmm")
            elif isinstance(node, Conv2d) and node.groups == 1:
                c.append("intmm")
            elif self._stride_is_kernel():
                c.append("intmm")
        if self.bound < F32_EXACT:
            c.append("f32")
        if self.bound < F64_EXACT:
            c.append("f64")
        if not c:
            raise ValueError(f"{g.name}: |sum| bound {self.bound} too large for exact methods")
        if self._events_ok():
            c.append("events")             # last: never the default, only timed
        return c

    def _events_ok(self) -> bool:
        """Whether the event kernel covers this group: binary (spike) input, int8
        mantissas, the bound within int32, on the CPU with numba, and a ``Linear``, a
        ``Conv2d`` with ``groups = 1`` or a stride-equals-kernel transposed convolution."""
        node = self.node
        return (not self.g.graded and self.int8_ok and self.bound < I32_EXACT
                and self.device.type == "cpu" and event_kernel.available()
                and (isinstance(node, Linear)
                     or (isinstance(node, Conv2d) and node.groups == 1)
                     or self._stride_is_kernel()))

    @property
    def dense_method(self) -> str:
        """The method a call computes densely with: :attr:`events_dense` for ``events``."""
        return self.events_dense if self.method == "events" else self.method

    def choice(self) -> str:
        """The method as one string: ``events:<dense method>:<events_max>`` or the name."""
        if self.method == "events":
            return f"events:{self.events_dense}:{self.events_max!r}"
        return self.method

    def set_choice(self, text: str) -> bool:
        """Use the method of :meth:`choice` ``text`` when every method in it is one of this
        group's candidates; returns whether it was used."""
        name, _, rest = str(text).partition(":")
        if name != "events":
            if name not in self.candidates:
                return False
            self.method = name
            return True
        dense, _, dmax = rest.partition(":")
        try:
            dmax = float(dmax)
        except ValueError:
            return False
        if "events" not in self.candidates or dense not in self.candidates \
                or dense == "events" or not 0.0 <= dmax <= 1.0:
            return False
        self.method, self.events_dense, self.events_max = "events", dense, dmax
        return True

    def _stride_is_kernel(self) -> bool:
        node = self.node
        return (isinstance(node, ConvTranspose2d) and node.groups == 1
                and tuple(node.stride) == tuple(node.weight_mant.shape[2:])
                and tuple(node.padding) == (0, 0) and tuple(node.output_padding) == (0, 0)
                and tuple(node.dilation) == (1, 1))

    @staticmethod
    def _qpack(wm: np.ndarray, stride, padding, dilation, groups):
        co = wm.shape[0]
        ws = torch.ones(co, dtype=torch.float32)
        wz = torch.zeros(co, dtype=torch.int64)
        packed = torch.ops.onednn.qconv_prepack(
            torch.as_tensor(np.ascontiguousarray(wm), dtype=torch.int8), ws, 1.0, 0,
            list(stride), list(padding), list(dilation), groups, None)
        return packed, ws, wz

    @staticmethod
    def _qrun(xu, pk, stride, padding, dilation, groups):
        packed, ws, wz = pk
        return torch.ops.onednn.qconv2d_pointwise(
            xu, 1.0, 0, packed, ws, wz, None, list(stride), list(padding), list(dilation),
            groups, 1.0, 0, torch.float32, "none", [], "")

    # weights per method (lazily, on the device) --------------------------------------------
    def _w(self, method):
        if method in self._prep:
            return self._prep[method]
        node, wm, dev = self.node, self.wm, self.device
        if method == "intmm":
            if isinstance(node, Linear):
                w = torch.as_tensor(wm.T.copy(), dtype=torch.int8)
            elif isinstance(node, Conv2d):
                co, ci, kh, kw = wm.shape
                w = torch.as_tensor(wm.transpose(2, 3, 1, 0).reshape(kh * kw * ci, co).copy(),
                                    dtype=torch.int8)
            else:
                ci, co, kh, kw = wm.shape
                w = torch.as_tensor(wm.transpose(0, 2, 3, 1).reshape(ci, kh * kw * co).copy(),
                                    dtype=torch.int8)
        elif method == "pool":
            w = float(wm.reshape(-1)[0])
        elif method == "events":
            if isinstance(node, Linear):                 # [1, 1, K, O]
                wt = wm.T[None, None]
            elif isinstance(node, Conv2d):               # [kh, kw, C, Co]
                wt = wm.transpose(2, 3, 1, 0)
            else:                                        # phase layout, a 1x1 conv
                ci, co, kh, kw = wm.shape
                wt = wm.transpose(0, 2, 3, 1).reshape(ci, kh * kw * co)[None, None]
            w = event_kernel.event_weight(wt)
        elif method == "qconv":
            w = self._qpack(wm, node.stride, node.padding, node.dilation, node.groups)
        elif method == "qconv_split":
            co = wm.shape[0]
            nb = -(-co // QCONV_BLOCK)
            size = -(-co // nb)
            w = [self._qpack(wm[a:a + size], node.stride, node.padding, node.dilation, 1)
                 for a in range(0, co, size)]
        elif method == "qconvt":
            ci, co, kh, kw = wm.shape
            w = self._qpack(wm.transpose(2, 3, 1, 0).reshape(kh * kw * co, ci, 1, 1),
                            (1, 1), (0, 0), (1, 1), 1)
        else:
            dt = torch.float32 if method == "f32" else torch.float64
            w = torch.as_tensor(wm, dtype=dt)
            if w.dim() == 4:
                w = w.contiguous(memory_format=torch.channels_last)
        w = w.to(dev) if isinstance(w, torch.Tensor) else w
        self._prep[method] = w
        return w

    def __call__(self, x: torch.Tensor, method: str | None = None, raw: bool = False,
                 padding=None, spikes: int | None = None):
        """``x``: source values channels-last (int8 spikes, or the float64 graded frame).
        Returns the output channels-last; with ``raw`` a ``qconvt`` output stays a
        :class:`PhaseOutput` (the neuron kernel reads it in place). ``padding`` replaces the
        node's (a band of rows whose vertical padding :meth:`rows` made explicit).
        ``spikes``: the number of spikes in ``x`` when the caller knows it (the ``events``
        method then needs no count to decide)."""
        m = method or self.method
        node, w = self.node, self._w(m)
        pad = tuple(padding if padding is not None else getattr(node, "padding", (0, 0)))
        B = x.shape[0]
        if m == "events":
            return self._events(x, w, raw, pad, spikes)
        if isinstance(node, Linear):
            x2 = x.reshape(B, -1)
            if m == "intmm":
                return torch._int_mm(x2.to(torch.int8).contiguous(), w)
            y = x2.to(w.dtype) @ w.T
            return y if m == "f32" else y.to(self.out_dtype)
        if self.is_pool:
            # sum pooling times the scalar mantissa: float32 for spikes ("pool") and for a
            # graded frame within the float32 bound ("f32"), float64 above it ("f64")
            dt = torch.float64 if m == "f64" else torch.float32
            xf = x.to(dt).permute(0, 3, 1, 2)
            y = F.avg_pool2d(xf, node.kernel_size, node.stride, pad, divisor_override=1)
            return (y.permute(0, 2, 3, 1) * float(self.wm.reshape(-1)[0])).contiguous()
        if m in ("qconv", "qconv_split", "qconvt"):
            xu = x.view(torch.uint8).permute(0, 3, 1, 2)
            if m == "qconvt":
                kh, kw = node.weight_mant.shape[2:]
                y = self._qrun(xu, w, (1, 1), (0, 0), (1, 1), 1).permute(0, 2, 3, 1)
                ph = PhaseOutput(y.contiguous(), kh, kw)
                return ph if raw else ph.dense()
            if m == "qconv":
                y = self._qrun(xu, w, node.stride, pad, node.dilation, node.groups)
            else:
                y = torch.cat([self._qrun(xu, pk, node.stride, pad, node.dilation, 1)
                               for pk in w], 1)
            return y.permute(0, 2, 3, 1).contiguous()
        if m == "intmm":
            y = self._intmm_conv(x, w, pad)
            return y if raw or not isinstance(y, PhaseOutput) else y.dense()
        xf = x.to(w.dtype).permute(0, 3, 1, 2)
        if isinstance(node, Conv2d):
            y = F.conv2d(xf, w, None, node.stride, pad, node.dilation, node.groups)
        else:
            y = F.conv_transpose2d(xf, w, None, node.stride, node.padding,
                                   node.output_padding, node.groups, node.dilation)
        y = y.permute(0, 2, 3, 1)
        return (y if m == "f32" else y.to(self.out_dtype)).contiguous()

    def _events(self, x, w, raw, pad, spikes=None):
        """The ``events`` method (:mod:`.event_kernel`): int32 output channels-last (a
        transposed convolution's phase layout, :class:`PhaseOutput`, with ``raw``). A call
        whose spike density is above :attr:`events_max` runs :attr:`events_dense` instead,
        decided from ``spikes`` (the caller's count of the spikes in ``x``) when given, else
        from a count of ``x``; the kernel itself always counts ``x`` (it sizes its lists)."""
        node = self.node
        size = x.numel()
        if spikes is not None and spikes > self.events_max * size:
            return self(x, self.events_dense, raw=raw, padding=pad)
        xn = np.ascontiguousarray(x.to(torch.int8).numpy())
        n = event_kernel.count(xn)
        if n > self.events_max * size:
            return self(x, self.events_dense, raw=raw, padding=pad)
        one = ((1, 1), (0, 0), (1, 1))
        if isinstance(node, Linear):
            B = xn.shape[0]
            y = event_kernel.conv_events(xn.reshape(B, 1, 1, -1), w, (1, 1), self.wm.shape[0],
                                         *one, (1, 1), n)
            return torch.from_numpy(y.reshape(B, -1))
        if isinstance(node, ConvTranspose2d):
            ci, co, kh, kw = self.wm.shape
            B, H, W, _ = xn.shape
            y = event_kernel.conv_events(xn, w, (1, 1), kh * kw * co, *one, (H, W), n)
            ph = PhaseOutput(torch.from_numpy(y), kh, kw)
            return ph if raw else ph.dense()
        co, _, kh, kw = self.wm.shape
        B, H, W, _ = xn.shape
        (sh, sw), (ph_, pw), (dh, dw) = node.stride, pad, node.dilation
        ho = (H + 2 * ph_ - dh * (kh - 1) - 1) // sh + 1
        wo = (W + 2 * pw - dw * (kw - 1) - 1) // sw + 1
        return torch.from_numpy(event_kernel.conv_events(
            xn, w, (kh, kw), co, node.stride, pad, node.dilation, (ho, wo), n))

    def _intmm_conv(self, x, w, pad):
        node = self.node
        B, H, W, C = x.shape
        if isinstance(node, ConvTranspose2d):
            kh, kw = node.weight_mant.shape[2:]
            y = torch._int_mm(x.reshape(-1, C), w)
            return PhaseOutput(y.view(B, H, W, -1), kh, kw)
        kh, kw = node.weight_mant.shape[2:]
        (sh, sw), (ph, pw), (dh, dw) = node.stride, pad, node.dilation
        ho = (H + 2 * ph - dh * (kh - 1) - 1) // sh + 1
        wo = (W + 2 * pw - dw * (kw - 1) - 1) // sw + 1
        if (kh, kw, sh, sw, ph, pw) == (1, 1, 1, 1, 0, 0):
            cols = x.reshape(-1, C)
        else:
            xp = F.pad(x, (0, 0, pw, pw, ph, ph)) if (ph or pw) else x
            taps = [xp[:, dh * m:dh * m + sh * (ho - 1) + 1:sh,
                       dw * n:dw * n + sw * (wo - 1) + 1:sw, :]
                    for m in range(kh) for n in range(kw)]
            cols = torch.stack(taps, dim=3).reshape(B * ho * wo, kh * kw * C)
            del taps, xp
        return torch._int_mm(cols, w).view(B, ho, wo, -1)

    # bands of output rows (the layer-at-a-time run computes a population band by band) -----
    def row_step(self) -> int | None:
        """Output rows a band of :meth:`rows` must be a multiple of (a stride-equals-kernel
        transposed convolution: its kernel height), or None when this group cannot compute a
        band of rows on its own (``Linear``, other transposed convolutions)."""
        node = self.node
        if isinstance(node, (Conv2d, SumPool2d, AvgPool2d)):
            return 1
        if self._stride_is_kernel():
            return int(node.weight_mant.shape[2])
        return None

    def _span(self, r0: int, r1: int) -> tuple[int, int]:
        """The source rows ``[i0, i1)`` that output rows ``[r0, r1)`` read, padding rows
        included (``i0 < 0``, ``i1 > H`` at the borders)."""
        node = self.node
        if isinstance(node, ConvTranspose2d):        # stride == kernel: one input row each
            kh = int(node.weight_mant.shape[2])
            return r0 // kh, r1 // kh
        kh, dh = ((int(node.weight_mant.shape[2]), int(node.dilation[0]))
                  if isinstance(node, Conv2d) else (int(node.kernel_size[0]), 1))
        sh, ph = int(node.stride[0]), int(node.padding[0])
        return r0 * sh - ph, (r1 - 1) * sh - ph + dh * (kh - 1) + 1

    def in_rows(self, r0: int, r1: int) -> tuple[int, int]:
        """:meth:`_span` within the source."""
        i0, i1 = self._span(r0, r1)
        return max(0, i0), min(self.g.src_shape[1], i1)

    def rows(self, x: torch.Tensor, r0: int, r1: int, spikes: int | None = None):
        """Output rows ``[r0, r1)`` of the group (all of ``x``'s batch), equal to rows
        ``[r0, r1)`` of :meth:`__call__` (``raw``): the input rows they read, with the
        vertical zero padding made explicit. ``x``: the whole source, channels-last.
        ``spikes``: see :meth:`__call__` (those rows' spikes)."""
        if isinstance(self.node, ConvTranspose2d):
            i0, i1 = self._span(r0, r1)
            return self(x[:, i0:i1], raw=True, spikes=spikes)
        return self.rows_cat([x], r0, r1, spikes=spikes)

    def rows_cat(self, xs: list[torch.Tensor], r0: int, r1: int, spikes: int | None = None):
        """:meth:`rows` with the sources ``xs`` (whole, channels-last, one spatial shape) side
        by side along channels as the input (one source, or a :func:`concat_kernel`'s): the
        band's input rows are copied into this thread's scratch buffer, vertical padding rows
        zeroed."""
        i0, i1 = self._span(r0, r1)
        N, H, W = xs[0].shape[:3]
        a, b = max(i0, 0), min(i1, H)
        buf = _scratch((N, i1 - i0, W, sum(int(x.shape[3]) for x in xs)), xs[0].dtype)
        if a > i0:
            buf[:, :a - i0].zero_()
        if i1 > b:
            buf[:, b - i0:].zero_()
        c = 0
        for x in xs:
            buf[:, a - i0:b - i0, :, c:c + x.shape[3]] = x[:, a:b]
            c += int(x.shape[3])
        return self(buf, raw=True, padding=(0, self.node.padding[1]), spikes=spikes)

    def events(self, pix_count: torch.Tensor) -> int:
        """Synapses driven this step, from the per-pixel spike counts (summed over batch and
        channels) of the source: ``sum_hw count[h, w] * rows[h] * cols[w] * per``."""
        return self.events_steps(pix_count[None])[0]

    def events_steps(self, pix: torch.Tensor) -> list[int]:
        """:meth:`events` of every step of ``pix`` (``[steps, ...]``) in one call: per step
        ``(count @ cols) @ rows`` in float64, exact (integers far below 2**53)."""
        T = pix.shape[0]
        if self.fan_rows is None:
            return [int(v) * self.fan_per for v in pix.reshape(T, -1).sum(1).tolist()]
        e = (pix.to(torch.float64) @ self.fan_cols) @ self.fan_rows
        return [int(round(v)) * self.fan_per for v in e.tolist()]


def concat_key(g: Group) -> tuple | None:
    """What groups merged by :func:`concat_kernel` share (geometry, exponent, delay, the
    sources' spatial shape), or None for a group that is never merged."""
    n = g.node
    if (not isinstance(n, Conv2d) or g.graded or g.recurrent or g.flatten
            or len(g.src_shape) != 3 or n.groups != 1 or g.exp < 0):
        return None
    return (tuple(np.shape(n.weight_mant)[2:]), tuple(n.stride), tuple(n.padding),
            tuple(n.dilation), g.exp, g.delay, tuple(g.src_shape[1:]))


def concat_kernel(groups: list[Group], bits: int, device) -> GroupKernel | None:
    """One oneDNN convolution for synapse groups into one population that differ only in
    their source (what a lowered concatenation leaves): ``Conv2d`` of one geometry, one
    exponent ``e >= 0``, spiking sources of one spatial shape. Its weights are the groups'
    mantissas side by side along input channels, its input the sources' channels (in the
    order of ``groups``, see :meth:`GroupKernel.rows_cat`): ``sum_g A_g`` in one call.
    Exact for the population's input: ``sum_g (A_g << e) == (sum_g A_g) << e``; with
    ``e < 0`` the floors differ, so those groups are not merged. None when the groups do not
    qualify or the merged bound leaves no int8 oneDNN method."""
    if len(groups) < 2:
        return None
    g0 = groups[0]
    n0 = g0.node
    if concat_key(g0) is None or any(concat_key(g) != concat_key(g0) for g in groups):
        return None
    ws = [g.node.weight for g in groups]
    node = dataclasses.replace(
        n0, bias=None, weight_mant=np.concatenate([g.mant() for g in groups], axis=1),
        weight=None if any(w is None for w in ws) else np.concatenate(ws, axis=1))
    ci = sum(int(g.src_shape[0]) for g in groups)
    shape = (ci,) + tuple(g0.src_shape[1:])
    merged = dataclasses.replace(g0, name="+".join(g.name for g in groups), node=node,
                                 src="+".join(g.src for g in groups), in_shape=shape,
                                 src_shape=shape)
    k = GroupKernel(merged, bits, device)
    return k if k.method in ("qconv", "qconv_split") else None
