"""Fast simulator (torch), equal to :mod:`.reference` bit for bit.

Layout: populations are kept channels-last (``[B, H, W, C]``, ``[B, N]`` for 1-D), spikes
as int8, ``v`` (and ``u`` unless ``du = 4095``, where ``u[t] = wrap24(a[t] << 6)`` carries
nothing over) as int32. Only the current spikes (and, pipelined, the few past steps a
delayed group still needs) are kept. A recurrent group reads its population's spikes of the
previous step from the same history. Populations with a neuron variant the numba kernels do not
implement (bias into ``u``, immediate or refractory reset, per-channel ``du``/``dv``) run the
int64 torch neuron update.

Why it is exact (see ``docs/semantics.md``): every synapse group's output before its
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
* merged concatenations (:func:`concat_kernel`): one ``qconv`` for the groups a lowered
  concatenation leaves when their exponent is ``>= 0`` (then the shifted sums add).

The exponent shift, the wrap of ``u``, decays (``sign(x) * ((|x| f) >> decay_bits)``) and
the clamp are integer operations with the network's bit widths (``Network.bits``), done in one fused numba pass per population and chunk of
steps (:mod:`.lif_kernel`) or, without numba / on CUDA, with int64 torch ops.

Order: the aligned schedule of a feed-forward network runs population by population over
all steps, a spatial population band of output rows by band: the bands run as a wavefront
on the simulator's thread pool, each as soon as the source rows it reads are done (see
:meth:`FastSimulator._run_layers`); recurrent networks and the
pipelined schedule run step by step. Other savings: the graded first layer sees the same
frame at every step and is computed once; step by step, a group whose source emitted no
spike is skipped (its output is zero); ``auto`` picks the faster exact method per group by
timing both on a realistic spike map.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
import torch.nn.functional as F

from nircompile.geometry import axis_fanout_conv, axis_fanout_convt
from nircompile.intsem import encode_input, shift
from nircompile.ir import AvgPool2d, Conv2d, ConvTranspose2d, Linear, SumPool2d
from nircompile.lowered import Group, Network, group_bound

from . import lif_kernel
from .result import SimResult
from .schedule import lags
from .threads import ThreadChooser
from .wavefront import Wavefront

_HAS_QCONV = hasattr(torch.ops, "onednn") and hasattr(torch.ops.onednn, "qconv2d_pointwise")

F32_EXACT = 2 ** 24
I32_EXACT = 2 ** 31
F64_EXACT = 2 ** 53
SWITCH_MARGIN = 1.5   # another method must be this much faster than the preferred one
AUTO_MEASURE_MACS = 20_000_000   # groups smaller than this use the default without timing
MEASURE_STEPS = 8     # steps in the batch of a band timed by GroupKernel.choose


def fanout(g: Group):
    """``(rows, cols, per_channel)``: a spike at input pixel ``(h, w)`` drives
    ``rows[h] * cols[w] * per_channel`` synapses (borders and stride included); for a 1-D
    source ``rows`` is None and every input drives ``per_channel`` synapses."""
    node = g.node
    if isinstance(node, Linear):
        return None, None, int(node.weight_mant.shape[0])
    (_, h, w), (co, ho, wo) = g.in_shape, g.out_shape
    if isinstance(node, Conv2d):
        kh, kw = node.weight_mant.shape[2:]
        r = axis_fanout_conv(h, ho, kh, node.stride[0], node.padding[0], node.dilation[0])
        c = axis_fanout_conv(w, wo, kw, node.stride[1], node.padding[1], node.dilation[1])
        return r, c, co // node.groups
    if isinstance(node, ConvTranspose2d):
        kh, kw = node.weight_mant.shape[2:]
        r = axis_fanout_convt(h, ho, kh, node.stride[0], node.padding[0], node.dilation[0])
        c = axis_fanout_convt(w, wo, kw, node.stride[1], node.padding[1], node.dilation[1])
        return r, c, node.weight_mant.shape[1]
    kh, kw = node.kernel_size
    r = axis_fanout_conv(h, ho, kh, node.stride[0], node.padding[0], 1)
    c = axis_fanout_conv(w, wo, kw, node.stride[1], node.padding[1], 1)
    return r, c, 1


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
        self.candidates = self._candidates()
        self.auto = method == "auto"        # the method is ours to choose
        if method == "auto" or method not in self.candidates:
            method = self.candidates[0] if method == "auto" else self._fallback(method)
        self.method = method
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
        return c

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
                 padding=None):
        """``x``: source values channels-last (int8 spikes, or the float64 graded frame).
        Returns the output channels-last; with ``raw`` a ``qconvt`` output stays a
        :class:`PhaseOutput` (the neuron kernel reads it in place). ``padding`` replaces the
        node's (a band of rows whose vertical padding :meth:`rows` made explicit)."""
        m = method or self.method
        node, w = self.node, self._w(m)
        pad = tuple(padding if padding is not None else getattr(node, "padding", (0, 0)))
        B = x.shape[0]
        if isinstance(node, Linear):
            x2 = x.reshape(B, -1)
            if m == "intmm":
                return torch._int_mm(x2.to(torch.int8).contiguous(), w)
            y = x2.to(w.dtype) @ w.T
            return y if m == "f32" else y.to(self.out_dtype)
        if m == "pool":
            xf = x.to(torch.float32).permute(0, 3, 1, 2)
            y = F.avg_pool2d(xf, node.kernel_size, node.stride, pad, divisor_override=1)
            return (y.permute(0, 2, 3, 1) * w).contiguous()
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

    def rows(self, x: torch.Tensor, r0: int, r1: int):
        """Output rows ``[r0, r1)`` of the group (all of ``x``'s batch), equal to rows
        ``[r0, r1)`` of :meth:`__call__` (``raw``): the input rows they read, with the
        vertical zero padding made explicit. ``x``: the whole source, channels-last."""
        if isinstance(self.node, ConvTranspose2d):
            i0, i1 = self._span(r0, r1)
            return self(x[:, i0:i1], raw=True)
        return self.rows_cat([x], r0, r1)

    def rows_cat(self, xs: list[torch.Tensor], r0: int, r1: int):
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
        return self(buf, raw=True, padding=(0, self.node.padding[1]))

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

    def _timing_call(self, x):
        """``run(method)``: the call :meth:`choose` times. A group that can compute a band of
        rows is timed on one band as the layer-at-a-time run computes it (``MEASURE_STEPS``
        steps as the batch, output rows within ``BAND_BYTES``: oneDNN's fastest method for a
        band is not the fastest for the whole map), any other group on the whole map ``x``."""
        step = self.row_step()
        if step is None or len(self.g.src_shape) != 3:
            return lambda m: self(x, m, raw=True)
        co, ho, wo = self.g.out_shape
        rows = max(step, min(ho, BAND_BYTES // (MEASURE_STEPS * wo * co * 4)) // step * step)
        # the source rows the band reads, the same spike map at every step
        i1 = self.in_rows(0, rows)[1]
        xb = x[:, :i1].expand((MEASURE_STEPS,) + tuple(x[:, :i1].shape[1:])).contiguous()

        def run(m):
            keep, self.method = self.method, m
            try:
                self.rows(xb, 0, rows)
            finally:
                self.method = keep
        return run

    def choose(self, measure: bool, density: float = 0.1, seed: int = 0,
               band: bool = False) -> dict:
        """Verify every candidate against ``intmm`` (where it applies, else ``f64``) on a
        random spike map (a candidate that is not bit-exact here is dropped), then, when
        ``measure``, keep the fastest (min of three timed calls, see :meth:`_timing_call`;
        ``band``: the group's population runs in bands); the other methods' prepared weights
        are dropped."""
        if band and self.auto and "qconv_split" in self.candidates:
            # on a band oneDNN's single call is the faster one (measured: 15-30% on 240 and
            # 496 outputs at 40-80 rows); blocks pay off on whole large maps
            c = [m for m in self.candidates if m != "qconv"]
            c.insert(c.index("qconv_split"), "qconv")
            self.candidates = c
            if self.method == "qconv_split":
                self.method = "qconv"
        info = {"candidates": list(self.candidates), "method": self.method}
        if self.g.graded or len(self.candidates) < 2:
            return info
        gen = torch.Generator().manual_seed(seed)
        shp = (1,) + tuple(self.g.src_shape[1:]) + (self.g.src_shape[0],) \
            if len(self.g.src_shape) == 3 else (1,) + tuple(self.g.src_shape)
        x = (torch.rand(shp, generator=gen) < density).to(torch.int8).to(self.device)
        # the reference: intmm where it applies (int32 accumulation, exact by the bound
        # check; its int8 im2col is an eighth of the float64 one), else f64
        base = "intmm" if "intmm" in self.candidates else "f64"
        ref = self(x, base).to(torch.int64)
        ok = [m for m in self.candidates if m in (base, "f64")
              or torch.equal(self(x, m).to(torch.int64), ref)]
        del ref
        self.candidates = ok
        times = {}
        if measure:
            run = self._timing_call(x)
            for m in ok:
                if m == "f64" and len(ok) > 1:
                    continue
                best = float("inf")
                for _ in range(3):             # the first includes oneDNN's setup
                    t0 = time.perf_counter()
                    run(m)
                    best = min(best, time.perf_counter() - t0)
                    # far slower than the preferred one even with its setup: no more calls
                    if times and best > 4 * SWITCH_MARGIN * times[ok[0]]:
                        break
                times[m] = best
            best = min(times, key=times.get)
            first = ok[0]
            # switch away from the preferred (first) candidate only for a clear win: timings
            # on a shared machine are noisy
            if first in times and times[best] * SWITCH_MARGIN > times[first]:
                best = first
            self.method = best
        elif self.method not in ok:
            self.method = ok[0]
        info.update(method=self.method, candidates=ok,
                    times_s={k: round(v, 5) for k, v in times.items()})
        self._prep = {m: w for m, w in self._prep.items() if m == self.method}
        return info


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


def _copy_into(dst: np.ndarray, src: np.ndarray) -> None:
    dst[...] = src


def _wait(future) -> None:
    """The result of a :meth:`FastSimulator._submit` future (None: it ran at once)."""
    if future is not None:
        future.result()


_THREAD = threading.local()


def _scratch(shape: tuple, dtype, slot: str = "input") -> torch.Tensor:
    """A ``shape`` view of this thread's reusable buffer ``slot`` (contents undefined; valid
    until the thread's next call for the slot): a band's input rows (``input``) or recorded
    ``v`` (``vmem``), which a fresh allocation per band would page-fault in again every
    time. The buffer grows to the largest request."""
    n = int(np.prod(shape)) * torch.empty((), dtype=dtype).element_size()
    bufs = _THREAD.__dict__.setdefault("scratch", {})
    buf = bufs.get(slot)
    if buf is None or buf.numel() < n:
        buf = bufs[slot] = torch.empty(n, dtype=torch.uint8)
    return buf[:n].view(dtype).view(shape)


def _one_omp_thread() -> None:
    """Pool-thread initializer: this thread's OpenMP (and torch intra-op) thread count is 1.
    (``torch.set_num_threads`` sets the calling thread's OpenMP count; the run restores the
    caller's setting when it ends.)"""
    torch.set_num_threads(1)


def _channels_last(a: np.ndarray) -> np.ndarray:
    """A per-neuron parameter ``(C, H, W)`` in the engine's channels-last layout ``(H, W, C)``
    (a 1-D population's ``(N,)`` unchanged)."""
    return np.moveaxis(a, 0, -1) if a.ndim == 3 else a


def _decay_t(x: torch.Tensor, f, bits: int) -> torch.Tensor:
    if torch.is_tensor(f):
        f = f.to(x.device)       # per channel: the last axis (channels-last)
    ax = x.abs()
    r = (ax * f) >> bits
    return torch.where(x < 0, -r, r)


def _as_input(a, steps: int):
    """``(y, kh, kw)``: a group output for ``steps`` steps (batch ``steps * B``) as a 2-D
    ``[steps, M]`` tensor in its own layout (phase layout when ``kh x kw > 1``)."""
    if isinstance(a, PhaseOutput):
        return a.y.reshape(steps, -1), a.kh, a.kw
    return a.reshape(steps, -1), 1, 1


def _ranges(n: int, parts: int, min_size: int = 1) -> list[tuple[int, int]]:
    """``[0, n)`` as at most ``parts`` contiguous ranges of near-equal size (each at least
    ``min_size`` long, except a shorter whole)."""
    k = max(1, min(parts, n // max(1, min_size)))
    cuts = [n * i // k for i in range(k + 1)]
    return [(a, b) for a, b in zip(cuts, cuts[1:]) if b > a] or [(0, n)]


def _mat(a: torch.Tensor, rows: int) -> np.ndarray:
    """``a`` as a ``[rows, -1]`` numpy view of the same memory (torch's ``view`` raises rather
    than copy: the kernels write into it)."""
    return a.view(rows, -1).numpy()


def _dense_step(y, kh, kw, t, shp) -> torch.Tensor:
    """Step ``t`` (or the only step) of a 2-D input as a dense int64 ``shp`` tensor."""
    row = y[t if y.shape[0] > 1 else 0]
    if kh == kw == 1:
        return row.reshape(shp).to(torch.int64)
    B, H, W, C = shp
    return (row.view(B, H // kh, W // kw, kh, kw, C).permute(0, 1, 3, 2, 4, 5)
            .reshape(shp).to(torch.int64))


class BufferPool:
    """Reusable CPU buffers for the layer-at-a-time run (spike trains, neuron state).

    A buffer of hundreds of MB that is freed goes back to the operating system and its
    pages are faulted in (and zeroed) again by the next allocation; the run keeps freed
    buffers here instead and hands out the smallest free one that is large enough (at most
    twice the size asked for). The pool outlives a run, so the next run of the same simulator
    reuses its buffers (a full-width detector frame faulted in about 130k pages with a fresh
    pool each run, about 400 now); :meth:`FastSimulator.release` empties it. No result refers to a
    pooled buffer (spike trains and readouts are copied out).

    With ``keep=False`` (a simulator for one run, like the main job's) a returned buffer is
    kept only while a request still to come in this run (:meth:`expect`) can take it, and
    the pool is emptied when the run ends: the memory of finished populations is not held
    beside the results."""

    def __init__(self, keep: bool = True):
        self.keep = keep
        self.free: list[torch.Tensor] = []
        self.wanted: list[int] = []       # byte sizes still to be asked for (keep=False)

    def expect(self, sizes) -> None:
        """The byte sizes the rest of this run will ask for (used when ``keep=False``)."""
        self.wanted = list(sizes)

    def get(self, shape, dtype, zero: bool = False) -> torch.Tensor:
        n = int(np.prod(shape)) * torch.empty((), dtype=dtype).element_size()
        if n in self.wanted:
            self.wanted.remove(n)
        fits = [i for i, b in enumerate(self.free) if n <= b.numel() <= 2 * n]
        if fits:
            buf = self.free.pop(min(fits, key=lambda i: self.free[i].numel()))
        else:
            buf = torch.empty(n, dtype=torch.uint8)
        t = buf[:n].view(dtype).view(shape)
        return t.zero_() if zero else t

    def put(self, t: torch.Tensor | None) -> None:
        """Return a tensor from :meth:`get` (its whole buffer) to the pool (``keep=False``:
        only if a request still to come can take it)."""
        if t is not None and t.device.type == "cpu":
            # the whole storage: ``t._base`` of a dtype view can be the truncated
            # ``buf[:n]``, which would shrink the buffer by every round trip
            nb = t.untyped_storage().nbytes()
            if self.keep or any(w <= nb <= 2 * w for w in self.wanted):
                self.free.append(torch.empty(0, dtype=torch.uint8).set_(t.untyped_storage()))

    def end_run(self) -> None:
        """A run ended: with ``keep=False`` the pool is emptied."""
        if not self.keep:
            self.free.clear()
            self.wanted = []


NEURON_KERNELS = ("auto", "numba", "torch")
PLAIN_DIRECT = 3                    # group outputs the plain neuron kernel reads in place
STEP_BUDGET_BYTES = 256 * 2 ** 20   # layer-at-a-time: working set of one population's chunk
BAND_BYTES = 8 * 2 ** 20            # layer-at-a-time: synapse outputs of one band of rows
WINDOW = 3                          # layer-at-a-time: populations in flight at once,
WINDOW_BYTES = 128 * 2 ** 20        # more than two only while their buffers stay within this


@dataclasses.dataclass
class _OpenPop:
    """A population of the layer-at-a-time run from its allocation to its close: state
    ``st`` (``v``, ``u``), spikes ``S`` (int8 ``[steps, B, ...]``), recorded ``v`` and, run in
    bands, ``band = (rows, tc)``, the spike counts ``pix`` (int32 ``[steps, H * W]``, summed
    over the batch), the result's spike train and ``v`` record its band tasks copy their
    rows into (uint8 and int32 ``[steps, B, C, H, W]``, or None), the summed ``(spikes, saturations, wraps)`` of its
    finished band tasks, how many tasks are left and its pooled buffers' bytes."""
    n: str
    band: tuple | None
    st: dict
    S: torch.Tensor
    vm_all: torch.Tensor | None
    pix: torch.Tensor | None = None
    train: np.ndarray | None = None
    vmem: np.ndarray | None = None
    bytes: int = 0
    tot: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3, np.int64))
    left: int = 0


@dataclasses.dataclass
class _LayerRun:
    """What one layer-at-a-time run shares between its populations: readers left per
    population, open spike trains and per-pixel counts by population, the graded groups'
    outputs and events, the result's trains, ``v`` records and counts, pending copies out,
    the open populations, each population's ``(rows, tc)`` (None: run whole) and whether
    its rows spiked per step (bool ``[steps, H]``)."""
    B: int
    steps: int
    readers: dict
    spikes: dict
    pixsum: dict
    const: dict
    const_events: dict
    trains: dict
    vmems: dict
    counts: dict
    copy_out: dict
    open: dict
    bands: dict = dataclasses.field(default_factory=dict)
    rowany: dict = dataclasses.field(default_factory=dict)


class FastSimulator:
    """Build once per network (kernels, method choice), then :meth:`run` per frame batch.

    ``neuron_kernel``: ``auto``/``numba`` (the compiled update of :mod:`.lif_kernel`; the
    torch ops when numba is missing) or ``torch`` (int64 torch ops, also used on CUDA). The
    kernel used is :attr:`neuron_kernel`; a CPU run on the torch ops adds a line to
    :attr:`warnings` (the target puts it into the report). ``threads``: threads of the
    synapse and neuron kernels; default: torch's count, but at most the cores idle when a run
    starts (:mod:`.threads`; :attr:`threads` is the last run's count). ``layered=False`` runs the aligned
    schedule step by step even where it could run layer by layer (same results).
    ``keep_buffers``: keep the layer-at-a-time run's buffers for the next run (faster repeated
    runs); False for a simulator that runs once (less memory beside the results)."""

    def __init__(self, net: Network, device: str = "cpu", method: str = "auto",
                 measure: bool | None = None, neuron_kernel: str = "auto",
                 threads: int | None = None, layered: bool = True, keep_buffers: bool = True):
        self.net, self.device = net, torch.device(device)
        self.layered = layered
        self.kernels = {n: GroupKernel(g, net.encoding_bits, self.device, method)
                        for n, g in net.groups.items()}
        if neuron_kernel not in NEURON_KERNELS:
            raise ValueError(f"neuron_kernel must be one of {NEURON_KERNELS}, got "
                             f"{neuron_kernel!r}")
        self.warnings: list[str] = []
        if self.device.type != "cpu":
            self.neuron_kernel = "torch"
        elif neuron_kernel != "torch" and lif_kernel.available():
            self.neuron_kernel = "numba"
        else:
            self.neuron_kernel = "torch"
            why = ("forced (neuron_kernel='torch')" if neuron_kernel == "torch"
                   else "numba is not installed (pip install numba)")
            self.warnings.append(f"loihi2-sim: the neuron update runs as int64 torch ops, "
                                 f"{why}; results are identical, the simulation is several "
                                 "times slower")
        self.fixed_threads = threads
        self.threads = threads or torch.get_num_threads()
        self._pool, self._pool_threads = None, 0
        self._chooser = ThreadChooser()
        self.buffers = BufferPool(keep_buffers)
        self.bits = bits = net.bits
        self.wid = lif_kernel.widths(bits)
        self.params = {}
        a_bound = {n: 0 for n in net.pops}       # bound of |sum_g shift(A_g, e_g)| per population
        for gname, g in net.groups.items():
            if g.target in a_bound:
                b, e = self.kernels[gname].bound, int(g.exp)
                a_bound[g.target] += b << e if e >= 0 else -(-b >> -e)
        for n, p in net.pops.items():
            q = p.q
            neuron = p.per_neuron(q.vth_mant) or p.per_neuron(q.bias_mant)
            if neuron:   # per-neuron threshold or bias: the torch update, channels-last
                theta = _channels_last(p.neuron_param(q.vth_mant) << bits.state_shift)
                bias = _channels_last(p.neuron_param(q.bias_mant) << int(q.bias_exp))
            else:
                theta = p.channel_param(q.vth_mant) << bits.state_shift
                bias = p.channel_param(q.bias_mant) << int(q.bias_exp)
            self.params[n] = {
                "theta": np.ascontiguousarray(theta, np.int64),
                "bias": np.ascontiguousarray(bias, np.int64),
                "theta_t": torch.as_tensor(np.ascontiguousarray(theta), dtype=torch.int64),
                "bias_t": torch.as_tensor(np.ascontiguousarray(bias), dtype=torch.int64),
                **self._decays(p),
                "subtract": p.node.reset == "subtract", "zero": p.node.reset == "zero",
                # bias into u, immediate or refractory reset, per-channel decays: the torch
                # neuron update (the numba kernels implement the plain CUBA update)
                "plain": not getattr(q, "bias_to_u", False)
                and getattr(p.node, "reset_delay", True) and p.node.reset != "refractory"
                and lif_kernel.fits_int64(bits),
            }
            prm = self.params[n]
            prm["per_channel"] = prm["per_channel"] or neuron
            # the int32 kernel where its arithmetic is exact for this population
            prm["int32"] = prm["plain"] and not prm["per_channel"] and lif_kernel.fits_int32(
                bits, a_bound[n], int(np.abs(theta).max(initial=0)),
                int(np.abs(bias).max(initial=0)), int(prm["fv"]))
            if prm["int32"]:
                prm["theta_l"] = lif_kernel.tile(theta, p.shape[0]).astype(np.int32)
                prm["bias_l"] = lif_kernel.tile(bias, p.shape[0]).astype(np.int32)

        if measure is None:
            measure = method == "auto"
        self._choose_methods(method, measure)

    def _choose_methods(self, method: str, measure: bool) -> None:
        """Pick each group's exact method (:meth:`GroupKernel.choose`; a group of a
        population that runs in bands is timed on a band) and build the merged convolutions
        of concatenations (:func:`concat_kernel`, used by the band run only)."""
        net = self.net
        self.method_info = {}
        for n, k in self.kernels.items():
            big = int(np.prod(net.groups[n].out_shape)) * (
                k.wm[0].size if k.wm.ndim else 1) > AUTO_MEASURE_MACS
            band = self._bandable(net.groups[n].target)
            self.method_info[n] = k.choose(measure and big, band=band) \
                if (big or method == "auto") else k.choose(False, band=band)
        # per population: the groups the band run computes as one convolution
        # (concat_kernel), as [(kernel, [group names])]
        self.concat = {}
        if self.device.type == "cpu":
            for n, p in net.pops.items():
                if not self._bandable(n):
                    continue
                sets = {}
                for gname in p.groups:
                    key = concat_key(net.groups[gname])
                    if key is not None:
                        sets.setdefault(key, []).append(gname)
                for names in sets.values():
                    k = concat_kernel([net.groups[m] for m in names], net.encoding_bits,
                                      self.device)
                    if k is not None:
                        k.choose(measure, band=True)
                        self.concat.setdefault(n, []).append((k, names))

    def release(self) -> None:
        """Free the buffers and threads kept for the next run (:class:`BufferPool`, the
        thread pool and its threads' scratch buffers)."""
        self.buffers.free.clear()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    # -- helpers ------------------------------------------------------------------------------
    def _decays(self, p) -> dict:
        """``fu``/``fv`` decay factors (``2**decay_bits - du - 1``, ``2**decay_bits - dv``):
        ints, or ``(C,)`` int64 tensors for per-channel ``du``/``dv`` (those populations run
        the torch neuron update)."""
        out = {}
        one = self.bits.decay_one
        for key, d, off in (("fu", p.q.du, 1), ("fv", p.q.dv, 0)):
            a = np.asarray(d, np.int64).reshape(-1)
            if a.size == 1:
                out[key] = one - (int(a[0]) + off)
            elif p.per_neuron(a):
                out[key] = torch.as_tensor(np.ascontiguousarray(
                    _channels_last(one - (p.neuron_param(a) + off))), dtype=torch.int64)
            else:
                out[key] = torch.as_tensor(one - (p.channel_param(a) + off), dtype=torch.int64)
        out["keep_u"] = bool(np.any(np.asarray(out["fu"]) != 0))
        out["per_channel"] = not isinstance(out["fu"], int) or not isinstance(out["fv"], int)
        return out

    def _numba_ok(self, n) -> bool:
        prm = self.params[n]
        return self.neuron_kernel == "numba" and prm["plain"] and not prm["per_channel"]

    @staticmethod
    def _nhwc_shape(shape):
        return (shape[1], shape[2], shape[0]) if len(shape) == 3 else tuple(shape)

    @staticmethod
    def _to_ir(a: torch.Tensor) -> np.ndarray:
        """channels-last ``[..., B, H, W, C]`` -> IR layout ``[..., B, C, H, W]`` numpy."""
        if a.dim() >= 4 and a.dim() - 4 in (0, 1):
            a = a.movedim(-1, -3)
        return a.cpu().numpy()

    def feedforward(self) -> bool:
        """Whether every synapse group reads the graded input or an earlier population (no
        recurrent group): then the aligned schedule runs layer by layer over all steps."""
        order = {n: i for i, n in enumerate(self.net.pops)}
        return all(g.graded or (g.src in order and order[g.src] < order.get(g.target, -1))
                   for g in self.net.groups.values())

    def _update(self, n, inputs, st, s_out, vmem):
        """Neuron update of population ``n`` over ``Tc = s_out.shape[0]`` steps.

        ``inputs``: ``(y, kh, kw, exp)`` per active synapse group (``y`` 2-D, see
        :func:`_as_input`); ``st``: ``v`` (int32), ``u`` (int32 or None), ``s`` (int8 spikes of
        the step before, or None), updated in place; ``s_out`` int8 ``[Tc, B, ...]`` and
        ``vmem`` (int32, same shape, or None) are written. Returns ``(pix, spikes,
        saturations, wraps)`` with ``pix`` int32 ``[Tc, npix]`` spikes per pixel and step."""
        if self._numba_ok(n):
            return self._update_numba(n, inputs, st, s_out, vmem)
        return self._update_torch(n, inputs, st, s_out, vmem)

    def _update_numba(self, n, inputs, st, s_out, vmem, rows: int | None = None,
                      split: bool = True, pix: np.ndarray | None = None,
                      fresh: bool = False):
        """:meth:`_update` with the numba kernels; ``rows``: ``st``, ``s_out``, ``vmem`` and
        the inputs hold a band of that many rows of one frame (see :meth:`_band_task`).
        ``split``: the pixels are divided among the simulator's threads (one serial kernel call
        per thread on its own pixel range); a band is one call (the bands run in parallel).
        ``pix``: an int32 ``[Tc, npix]`` array (a view) to write the spike counts into.
        ``fresh``: ``v`` starts at 0 (a band's first steps): zeroed here (by the int32 kernel
        chunk by chunk, in cache)."""
        p, prm = self.net.pops[n], self.params[n]
        C = p.shape[0]
        v = st["v"]
        nel = v.numel()
        npix, Tc = nel // C, s_out.shape[0]
        hout, wout = (p.shape[1], p.shape[2]) if len(p.shape) == 3 else (1, 1)
        if rows is not None:
            hout = rows
        keep_u = prm["fu"] != 0
        if keep_u and st["u"] is None:
            st["u"] = torch.zeros_like(v)
        u = st["u"].numpy().reshape(-1) if keep_u else np.zeros(1, np.int32)
        s0 = st["s"].numpy().reshape(-1) if st["s"] is not None else np.zeros(nel, np.int8)
        if pix is None:
            pix = np.empty((Tc, npix), np.int32)
        if not inputs:
            inputs = [(torch.zeros((1, nel), dtype=torch.int32), 1, 1, 0)]
        vn, so = v.numpy().reshape(-1), _mat(s_out, Tc)
        # the int32 kernel (no u state, no readout, bounds checked) reads up to PLAIN_DIRECT
        # groups in place, the general int64 one the first; any more are summed (shifted)
        # into acc first, range by range
        i32 = not keep_u and vmem is None and prm["int32"]
        if fresh and not i32:
            v.zero_()
        direct, rest = (inputs[:PLAIN_DIRECT], inputs[PLAIN_DIRECT:]) if i32 \
            else (inputs[:1], inputs[1:])
        adt = np.int32 if i32 else np.int64
        acc = np.empty((Tc, nel), adt) if rest else np.zeros((1, 1), adt)
        xs = [y.numpy() for y, _, _, _ in direct]
        if i32:
            geo = np.array([(kh, kw, e) for _, kh, kw, e in direct]
                           + [(1, 1, 0)] * (PLAIN_DIRECT - len(direct)), np.int64)
            xs += [xs[0]] * (PLAIN_DIRECT - len(xs))
            k32 = lif_kernel.plain32(*(int(w) for w in self.wid))
            s_flat, s_stride = lif_kernel.flat_rows(so)
            scales = np.ldexp(np.float32(1), geo[:, 2].astype(np.int32)).astype(np.float32)
        vm = _mat(vmem, Tc) if vmem is not None else np.zeros((1, 1), np.int32)

        def part(p0, p1):
            stats = np.zeros(3, np.int64)
            for k, (y, kh, kw, e) in enumerate(rest):
                lif_kernel.accumulate(acc, y.numpy(), kh, kw, e, hout, wout, C, k == 0, p0, p1)
            if i32:
                k32(xs[0], xs[1], xs[2], geo, scales, len(direct), acc, bool(rest), hout, wout,
                    C, vn, s0, prm["subtract"], prm["zero"], prm["theta_l"], prm["bias_l"],
                    prm["fv"], s_flat, s_stride, Tc, pix, stats, p0, p1, fresh)
            else:
                _, kh, kw, exp = direct[0]
                lif_kernel.lif_steps(
                    xs[0], kh, kw, exp, acc, bool(rest), hout, wout, C, vn, u, prm["fu"], s0,
                    prm["subtract"], prm["zero"], prm["theta"], prm["bias"], prm["fv"], so,
                    vm, vmem is not None, pix, stats, p0, p1, self.wid)
            return stats

        ranges = _ranges(npix, self.threads if split else 1, max(1, lif_kernel.CHUNK // C))
        stats = sum(self._parallel(part, ranges))
        st["s"] = s_out[-1]
        return torch.from_numpy(pix), int(stats[0]), int(stats[1]), int(stats[2])

    def _submit(self, fn, *args):
        """``fn(*args)`` on the pool (a future) or, without one, now (None)."""
        if self._pool is None:
            fn(*args)
            return None
        return self._pool.submit(fn, *args)

    def _parallel(self, fn, items) -> list:
        """``[fn(*item) for item in items]``, on the simulator's thread pool when it has more
        than one thread (the kernels release the GIL) and there is more than one item."""
        if self._pool is None or len(items) < 2:
            return [fn(*it) for it in items]
        return list(self._pool.map(lambda it: fn(*it), items))

    def _update_torch(self, n, inputs, st, s_out, vmem):
        p, prm, bw = self.net.pops[n], self.params[n], self.bits
        v = st["v"]
        shp, dev = tuple(v.shape), v.device
        C = p.shape[0]
        npix = v.numel() // C
        theta, bias = prm["theta_t"].to(dev), prm["bias_t"].to(dev)
        to_u = bool(getattr(p.q, "bias_to_u", False))
        delayed = bool(getattr(p.node, "reset_delay", True))
        pix = torch.empty((s_out.shape[0], npix), dtype=torch.int32, device=dev)
        sp = sat = wr = 0
        for t in range(s_out.shape[0]):
            a = torch.zeros(shp, dtype=torch.int64, device=dev)
            for y, kh, kw, e in inputs:
                a += shift(_dense_step(y, kh, kw, t, shp), e)
            s_prev = st["s"]
            r = (v.to(torch.int64) > theta) if not delayed else None   # immediate reset
            pre_u = a << bw.state_shift
            if to_u:
                pre_u += bias
            if prm["keep_u"] and st["u"] is not None:
                pre_u += _decay_t(st["u"].to(torch.int64), prm["fu"], bw.decay_bits)
            half = bw.state_modulus // 2
            uu = ((pre_u + half) & (bw.state_modulus - 1)) - half
            wr += int((uu != pre_u).sum())
            st["u"] = uu.to(torch.int32) if prm["keep_u"] else None
            pv = _decay_t(v.to(torch.int64), prm["fv"], bw.decay_bits) + uu + (0 if to_u else bias)
            if prm["subtract"]:
                if r is not None:
                    pv -= theta * r.to(torch.int64)
                elif s_prev is not None:
                    pv -= theta * s_prev.to(torch.int64)
            vmax = bw.v_max
            vv = pv.clamp(-vmax, vmax)
            sat += int((vv != pv).sum())
            if p.node.reset == "refractory" and s_prev is not None:
                vv = vv.masked_fill(s_prev.to(torch.bool), 0)
            s = vv > theta
            if vmem is not None:
                vmem[t].copy_(vv.to(torch.int32))
            if prm["zero"]:
                vv = vv.masked_fill(s, 0)
            if r is not None:        # immediate reset (snnTorch reset_delay=False)
                vv = (vv - (s.to(torch.int64) - r.to(torch.int64)) * theta).clamp(-vmax, vmax)
            v.copy_(vv.to(torch.int32))
            s_out[t].copy_(s.to(torch.int8))
            st["s"] = s_out[t]
            pix[t] = s.reshape(npix, C).sum(1, dtype=torch.int32)
            sp += int(pix[t].sum())
        return pix, sp, sat, wr

    def _graded(self, q, B):
        """The graded groups' outputs (the same frame every step) and events per step."""
        qt = torch.as_tensor(q, dtype=torch.float64)
        if qt.dim() == 4:
            qt = qt.permute(0, 2, 3, 1)
        qt = qt.contiguous().to(self.device)
        in_pix_sum = (qt != 0).sum(-1, dtype=torch.int32).sum(0).cpu()
        const, const_events = {}, {}
        for gname, g in self.net.groups.items():
            if g.graded:
                k = self.kernels[gname]
                const[gname] = k(qt, "f64" if k.bound >= F32_EXACT else "f32", raw=True)
                const_events[gname] = k.events(in_pix_sum)
        return const, const_events

    def _new_state(self, shp):
        return {"v": torch.zeros(shp, dtype=torch.int32, device=self.device), "u": None,
                "s": None}

    @staticmethod
    def _pix_sum(pix, pix_shape):
        """Per-step spike counts per pixel summed over the batch: ``[Tc, H, W]`` or
        ``[Tc, 1]``."""
        pix = pix.view((pix.shape[0],) + tuple(pix_shape))
        if pix.dim() > 2:
            return pix.sum(1).cpu()
        return pix.sum(1).reshape(-1, 1).cpu()

    # -- run ----------------------------------------------------------------------------------
    @torch.no_grad()
    def run(self, x, timesteps: int, schedule: str = "aligned", keep_spikes=True,
            record_vmem=None, progress=None) -> SimResult:
        """Simulate frames ``x`` ``[B, *input_shape]``. ``keep_spikes``: True (all
        populations), False/None (Output populations only) or a list of names;
        ``record_vmem``: True or a list of populations whose pre-reset ``v`` to return.

        The aligned schedule of a feed-forward network runs layer by layer (each population
        over all steps, a synapse group's steps as one batch); otherwise step by step."""
        net = self.net
        if not self.fixed_threads:
            self._chooser.start()        # the load is measured while the run sets up
        lag, latency, depth, steps = lags(net, schedule, timesteps)
        q = encode_input(x, net.encoding_bits)
        B = q.shape[0]
        names = list(net.pops)
        out_lifs = set(net.outputs.values())
        keep = set(names) if keep_spikes is True else set(keep_spikes or []) | out_lifs
        rec = set(names) if record_vmem is True else set(record_vmem or [])
        counts = {"pops": {n: {"spikes": 0, "saturations": 0, "wraps": 0, "neuron_steps": 0}
                           for n in names},
                  "groups": {g: {"events": 0, "steps_active": 0} for g in net.groups}}
        trains = {n: np.zeros((steps, B) + tuple(net.pops[n].shape), np.uint8) for n in keep}
        vmems = {n: np.zeros((steps, B) + tuple(net.pops[n].shape), np.int32) for n in rec}
        old_torch = torch.get_num_threads()
        top = self._top_threads = self.fixed_threads or old_torch
        layered = schedule == "aligned" and self.layered and self.feedforward()
        # the layer-at-a-time run does not wait for the load sample: it starts on the
        # previous choice (or the default) and settles when the sample is complete
        # (_settle_threads); the step-by-step run's parallel regions wait for it
        self._deciding = False
        if self.fixed_threads:
            self.threads = self.fixed_threads
        elif layered:
            got = self._chooser.poll(old_torch)
            self._deciding = got is None
            self.threads = got or self._chooser.provisional(old_torch)
        else:
            self.threads = self._chooser.choose(old_torch)
        if self.threads != old_torch:
            torch.set_num_threads(self.threads)
        # each pool thread runs its oneDNN calls on one thread: oneDNN (OpenMP) reads the
        # calling thread's own OpenMP thread count, which is the core count in a new thread.
        # The pool (as many threads as the run may use) is kept for the next run with the
        # same count (its threads keep their scratch buffers)
        if self._pool is not None and self._pool_threads != top:
            self._pool.shutdown()
            self._pool = None
        if self._pool is None and top > 1:
            self._pool = ThreadPoolExecutor(top, initializer=_one_omp_thread)
            self._pool_threads = top
        try:
            if layered:
                self._run_layers(q, steps, trains, vmems, counts, progress)
            else:
                self._run_steps(q, schedule, lag, steps, trains, vmems, counts, progress)
        finally:
            if torch.get_num_threads() != old_torch:
                torch.set_num_threads(old_torch)
        res = SimResult(schedule=schedule, steps=steps, timesteps=timesteps, latency=latency,
                        depth=depth, engine="fast", output_lif=dict(net.outputs),
                        methods={n: k.method for n, k in self.kernels.items()})
        res.spikes = trains
        res.vmem = vmems
        res.outputs = {o: res.spikes[l] for o, l in net.outputs.items()}
        res.counts = counts
        return res

    def _settle_threads(self, wf: Wavefront | None, wait: bool) -> None:
        """Once the load sample of a run that started on a provisional thread count is
        complete (with ``wait``: after sleeping the rest of it), use the chosen count from
        now on: the wavefront's workers and torch's threads of this thread."""
        if not self._deciding:
            return
        n = self._chooser.choose(self._top_threads) if wait \
            else self._chooser.poll(self._top_threads)
        if n is None:
            return
        self._deciding = False
        if n != self.threads:
            self.threads = n
            torch.set_num_threads(n)
            if wf is not None:
                wf.set_workers(n)

    def _count_events(self, counts, gname, t0, t1, pixsum, const_events) -> None:
        """Add group ``gname``'s synaptic events and active steps of steps ``[t0, t1)``."""
        g, c = self.net.groups[gname], counts["groups"][gname]
        ev = [const_events[gname]] * (t1 - t0) if g.graded else \
            self.kernels[gname].events_steps(pixsum[g.src][t0:t1])
        c["events"] += sum(ev)
        c["steps_active"] += sum(int(e > 0) for e in ev)

    def _count(self, counts, n, sp, sat, wr, neurons):
        c = counts["pops"][n]
        c["spikes"] += sp
        c["saturations"] += sat
        c["wraps"] += wr
        c["neuron_steps"] += neurons

    def _chunk(self, n, B, steps) -> int:
        """Steps per chunk of a population in the layer-at-a-time run: its synapse outputs,
        state, spikes and the im2col copies of ``intmm`` groups stay within
        ``STEP_BUDGET_BYTES``."""
        p = self.net.pops[n]
        N = int(np.prod(p.shape))
        per_step = N * (4 * len(p.groups) + 8 * max(0, len(p.groups) - 1) + 2)
        for gname in p.groups:
            k = self.kernels[gname]
            if k.method == "intmm" and isinstance(k.node, Conv2d):
                kh, kw = k.node.weight_mant.shape[2:]
                per_step += kh * kw * k.g.in_shape[0] * int(np.prod(k.g.out_shape[1:]))
        return int(max(1, min(steps, STEP_BUDGET_BYTES // max(1, B * per_step))))

    def _bandable(self, n) -> bool:
        """Whether population ``n`` runs in bands of rows in the layer-at-a-time run: a 2-D
        population with synapse groups, the numba neuron kernel, and every group able to
        compute a band of rows on its own (:meth:`GroupKernel.row_step`)."""
        p = self.net.pops.get(n)
        return (p is not None and len(p.shape) == 3 and bool(p.groups) and self._numba_ok(n)
                and all(self.net.groups[g].graded or self.kernels[g].row_step() is not None
                        for g in p.groups))

    def _band(self, n, B, steps) -> tuple[int, int] | None:
        """``(rows, steps)`` per band of population ``n`` in the layer-at-a-time run (its
        synapse outputs for that many rows and steps stay within ``BAND_BYTES``, so the neuron
        update reads them from cache), or None when the population runs whole: a 1-D
        population, the torch neuron update, or a group that cannot compute a band of rows."""
        if not self._bandable(n):
            return None
        p = self.net.pops[n]
        C, H, W = p.shape
        step, row_bytes = 1, 0
        merged = {m for _, names in self.concat.get(n, ()) for m in names[1:]}
        for gname in p.groups:
            k, g = self.kernels[gname], self.net.groups[gname]
            if not g.graded:
                if gname in merged:          # computed with the set's first group
                    continue
                rs = k.row_step()
                step = step * rs // math.gcd(step, rs)
                row_bytes += W * C * 4
                if k.method == "intmm" and isinstance(k.node, Conv2d):
                    kh, kw = k.node.weight_mant.shape[2:]
                    row_bytes += kh * kw * k.g.in_shape[0] * W
        row_bytes = max(1, row_bytes * B)
        tc = int(max(1, min(steps, BAND_BYTES // (step * row_bytes))))
        rows = max(step, BAND_BYTES // (tc * row_bytes) // step * step)
        per_thread = -(-H // max(1, self.threads * step)) * step   # a band for every thread
        return int(min(rows, per_thread)), tc

    def _band_task(self, op: "_OpenPop", t0, t1, src, r0, r1, rowany, const) -> np.ndarray:
        """Band task of population ``op``: output rows ``[r0, r1)`` over steps ``[t0, t1)``.
        It computes those rows of every group (:meth:`GroupKernel.rows`, one oneDNN thread)
        and at once their neuron update, so the synapse outputs are read from cache. Its
        source rows and the same rows' previous steps must be done (the wavefront's
        dependencies, :meth:`_open`). Same integer operations as the whole population at
        once. ``src``: the groups' source spikes of these steps (batch ``steps * B``);
        ``rowany[pop]``: whether a row of a population spiked, per step (bool ``[steps,
        H]``: this task writes its own). Returns ``(spikes, saturations, wraps)``."""
        net, n = self.net, op.n
        p = net.pops[n]
        W = p.shape[2]
        B = op.S.shape[1]
        st = op.st
        Tc = t1 - t0

        def busy(s, i0, i1) -> bool:
            """Whether rows ``[i0, i1)`` of source ``s`` hold a spike in these steps."""
            return bool(rowany[s][t0:t1, i0:i1].any())

        concat = self.concat.get(n, [])
        in_set = {m: names[0] for _, names in concat for m in names}
        outs = {}
        # source rows without a spike in all these steps give zero: not computed
        # (computing only some of the steps was measured slower: a new oneDNN
        # primitive per batch size, plus the scatter)
        for k, names in concat:             # merged groups: one convolution
            i0, i1 = k.in_rows(r0, r1)
            if any(busy(net.groups[m].src, i0, i1) for m in names):
                outs[names[0]] = k.rows_cat([src[m] for m in names], r0, r1)
        for gname, x in src.items():
            if gname in in_set:
                continue
            k = self.kernels[gname]
            i0, i1 = k.in_rows(r0, r1)
            if busy(net.groups[gname].src, i0, i1):
                outs[gname] = k.rows(x, r0, r1)
        res = np.zeros(3, np.int64)
        pix_all = op.pix.numpy()
        for b in range(B):
            inputs = []
            for gname in p.groups:
                g = net.groups[gname]
                if g.graded:
                    inputs.append((const[gname][b, r0:r1].reshape(1, -1), 1, 1, g.exp))
                    continue
                if in_set.get(gname, gname) != gname:   # in its set's first group
                    continue
                if gname not in outs:          # silent source rows: zero input
                    continue
                y = outs[gname]
                if isinstance(y, PhaseOutput):
                    inputs.append((y.y.view(Tc, B, -1)[:, b], y.kh, y.kw, g.exp))
                else:
                    inputs.append((y.view(Tc, B, -1)[:, b], 1, 1, g.exp))
            part = {"v": st["v"][b, r0:r1],
                    "u": None if st["u"] is None else st["u"][b, r0:r1],
                    "s": op.S[t0 - 1, b, r0:r1] if t0 else None}
            # recorded v: this band's rows in scratch, copied into the result below
            vm = None if op.vmem is None else \
                _scratch((Tc, r1 - r0) + tuple(op.S.shape[3:]), torch.int32, "vmem")
            # every band writes its counts of every step (the batch's first sample
            # overwrites, the others add)
            pix_band = pix_all[t0:t1, r0 * W:r1 * W]
            pix, *c = self._update_numba(n, inputs, part, op.S[t0:t1, b, r0:r1], vm,
                                         rows=r1 - r0, split=False,
                                         pix=pix_band if b == 0 else None,
                                         fresh=t0 == 0)    # v is not zeroed beforehand
            if b:
                pix_band += pix.numpy()
            if vm is not None:
                op.vmem[t0:t1, b, :, r0:r1] = np.moveaxis(vm.numpy(), -1, 1)
            res += c
        rowany[n][t0:t1, r0:r1] = pix_all[t0:t1, r0 * W:r1 * W].reshape(Tc, r1 - r0, W).any(2)
        if op.train is not None:              # these rows of the result, IR layout
            op.train[t0:t1, :, :, r0:r1] = np.moveaxis(
                op.S[t0:t1, :, r0:r1].numpy(), -1, 2).view(np.uint8)
        return res

    def _run_chunks(self, n, tc, spikes, pixsum, const, const_events, st, S, vm_all, counts):
        """Population ``n`` over all steps, ``tc`` steps at a time, each synapse group's
        steps as one call over the whole population. Returns the spikes per step and pixel
        (summed over the batch)."""
        net, p = self.net, self.net.pops[n]
        steps = S.shape[0]
        pix_all = []
        for t0 in range(0, steps, tc):
            t1 = min(steps, t0 + tc)
            inputs = []
            for gname in p.groups:
                g = net.groups[gname]
                self._count_events(counts, gname, t0, t1, pixsum, const_events)
                if g.graded:
                    inputs.append((*_as_input(const[gname], 1), g.exp))
                else:
                    src = spikes[g.src][t0:t1]
                    x = src.reshape((-1,) + tuple(src.shape[2:]))
                    inputs.append((*_as_input(self.kernels[gname](x, raw=True), t1 - t0),
                                   g.exp))
            vm = vm_all[t0:t1] if vm_all is not None else None
            pix, sp, sat, wr = self._update(n, inputs, st, S[t0:t1], vm)
            del inputs
            self._count(counts, n, sp, sat, wr, (t1 - t0) * st["v"].numel())
            pix_all.append(self._pix_sum(pix, tuple(S.shape[1:-1])))
        return torch.cat(pix_all)

    def _run_layers(self, q, steps, trains, vmems, counts, progress):
        """Aligned schedule, feed-forward network: every population over all steps (a
        synapse group's steps as one batch). Populations with bands (:meth:`_band`) run as
        a wavefront of band tasks (:mod:`.wavefront`): a band starts when the source rows it
        reads are done, so up to ``WINDOW`` consecutive populations are in flight; any other
        population runs whole (:meth:`_run_chunks`), alone. A source's spikes (int8
        ``[steps, B, ...]`` channels-last) are freed after its last reader."""
        net = self.net
        B = q.shape[0]
        const, const_events = self._graded(q, B)
        readers = {n: 0 for n in net.pops}
        for g in net.groups.values():
            if not g.graded:
                readers[g.src] += 1
        names = list(net.pops)
        bands = {n: self._band(n, B, steps) for n in names}       # once per run
        sizes = {n: self._buffer_bytes(n, B, steps, bands[n]) for n in names}
        if not self.buffers.keep:
            self.buffers.expect(b for n in names for b in sizes[n])
        ctx = _LayerRun(B, steps, readers, {}, {}, const, const_events, trains, vmems,
                        counts, {}, {})
        wf = Wavefront(self._pool, self.threads)
        opened: deque = deque()
        nxt = done_steps = 0
        try:
            while opened or nxt < len(names):
                # open populations ahead (a whole one only alone)
                while nxt < len(names) and len(opened) < WINDOW:
                    band = bands[names[nxt]]
                    if opened and (band is None or opened[-1].band is None):
                        break
                    need = sum(sizes[names[nxt]])
                    # beyond the next population only within WINDOW_BYTES (memory)
                    if len(opened) >= 2 and need + sum(o.bytes for o in opened) > WINDOW_BYTES:
                        break
                    opened.append(self._open(ctx, wf, nxt, names[nxt], band))
                    opened[-1].bytes = need
                    nxt += 1
                op = opened[0]
                self._settle_threads(wf, wait=op.band is None)
                if op.band is None:              # nothing else is open
                    pix = ctx.pixsum[op.n] = self._run_chunks(
                        op.n, self._chunk(op.n, B, steps), ctx.spikes, ctx.pixsum, const,
                        const_events, op.st, op.S, op.vm_all, counts)
                    ctx.rowany[op.n] = pix.reshape(pix.shape[0], pix.shape[1], -1) \
                        .any(-1).numpy()
                    op.left = 0
                else:
                    for key, res in wf.step():
                        o = ctx.open[key[0]]
                        if res is not None:
                            o.tot += res
                        o.left -= 1
                while opened and opened[0].left == 0:
                    self._close(ctx, opened.popleft())
                    if progress is not None:
                        while done_steps < (nxt - len(opened)) * steps // len(names):
                            progress()
                            done_steps += 1
        finally:
            wf.drain()
            for f in ctx.copy_out.values():
                _wait(f)
            self.buffers.end_run()

    def _buffer_bytes(self, n, B, steps, band) -> list[int]:
        """Byte sizes of the pooled buffers :meth:`_open` asks for population ``n``: ``v``,
        spikes, and run in bands (``band``, from :meth:`_band`) ``u`` (when kept) and the
        per-pixel counts."""
        p = self.net.pops[n]
        N = B * int(np.prod(p.shape))
        out = [4 * N, steps * N]
        if band is not None:
            if self.params[n]["fu"] != 0:
                out.append(4 * N)
            out.append(4 * steps * int(np.prod(p.shape[1:])))
        return out

    def _open(self, ctx: "_LayerRun", wf: Wavefront, index: int, n: str, band):
        """Allocate population ``n``'s state and spikes and, with ``band = (rows, tc)``, add
        its band tasks to ``wf``: task ``(n, k, j)`` is chunk ``k`` of ``tc`` steps of band
        ``j`` of ``rows`` output rows, after the same band's previous chunk and the source
        tasks whose rows and steps it reads (a source that runs whole is done by now)."""
        net, B, steps = self.net, ctx.B, ctx.steps
        p = net.pops[n]
        shp = (B,) + self._nhwc_shape(p.shape)
        # a band run zeroes each band's rows of v itself (in parallel)
        st = {"v": self.buffers.get(shp, torch.int32, zero=band is None), "u": None,
              "s": None}
        S = self.buffers.get((steps,) + shp, torch.int8)
        # recorded v: a band run writes its rows into the result itself
        vm_all = torch.empty((steps,) + shp, dtype=torch.int32) \
            if n in ctx.vmems and band is None else None
        op = _OpenPop(n, band, st, S, vm_all, left=1,
                      train=ctx.trains.get(n) if band is not None else None,
                      vmem=ctx.vmems.get(n) if band is not None else None)
        if ctx.readers[n]:
            ctx.spikes[n] = S
        ctx.open[n] = op
        ctx.bands[n] = band
        if band is None:
            return op
        rows, tc = band
        C, H, W = p.shape
        if self.params[n]["fu"] != 0:
            st["u"] = self.buffers.get(shp, torch.int32, zero=True)
        op.pix = self.buffers.get((steps, H * W), torch.int32)
        ctx.pixsum[n] = op.pix.view(steps, H, W)
        ctx.rowany[n] = np.zeros((steps, H), bool)
        op.left = 0
        for k, t0 in enumerate(range(0, steps, tc)):
            t1 = min(steps, t0 + tc)
            src = {}
            for gname in p.groups:
                g = net.groups[gname]
                if not g.graded:
                    a = ctx.spikes[g.src][t0:t1]
                    src[gname] = a.reshape((-1,) + tuple(a.shape[2:]))
            for j, r0 in enumerate(range(0, H, rows)):
                r1 = min(H, r0 + rows)
                deps = [(n, k - 1, j)] if k else []
                for gname in src:
                    sb = ctx.bands[net.groups[gname].src]
                    i0, i1 = self.kernels[gname].in_rows(r0, r1)
                    if sb is None or i1 <= i0:
                        continue
                    srows, stc = sb
                    deps += [(net.groups[gname].src, ks, js)
                             for ks in range(t0 // stc, (t1 - 1) // stc + 1)
                             for js in range(i0 // srows, (i1 - 1) // srows + 1)]
                wf.add((n, k, j), (index, k, j), self._band_task, op, t0, t1, src, r0, r1,
                       ctx.rowany, ctx.const, deps=deps)
                op.left += 1
        # the synaptic events of its groups, once its sources' counts are complete (on a
        # worker: the main thread keeps starting tasks)
        nk, nj = k + 1, j + 1
        wf.add((n, "events"), (index, nk, nj), self._events_task, ctx, n,
               deps=[(n, a, b) for a in range(nk) for b in range(nj)]
               + [(net.groups[gname].src, "events") for gname in src])
        op.left += 1
        return op

    def _events_task(self, ctx: "_LayerRun", n: str) -> None:
        """Count the synaptic events of population ``n``'s groups over all steps."""
        for gname in self.net.pops[n].groups:
            self._count_events(ctx.counts, gname, 0, ctx.steps, ctx.pixsum, ctx.const_events)

    def _close(self, ctx: "_LayerRun", op: "_OpenPop") -> None:
        """Population ``op`` is done (and every earlier one): count its events, copy its
        spikes out, return its buffers and those of sources it was the last reader of."""
        net, n, steps = self.net, op.n, ctx.steps
        p = net.pops[n]
        if op.band is not None:
            self._count(ctx.counts, n, *(int(v) for v in op.tot), steps * op.st["v"].numel())
        elif n in ctx.trains:      # the copy out runs beside the next populations' bands
            ctx.copy_out[n] = self._submit(_copy_into, ctx.trains[n], self._to_ir(op.S))
        if op.vm_all is not None:
            ctx.vmems[n][:] = self._to_ir(op.vm_all)
        self.buffers.put(op.st["v"])
        self.buffers.put(op.st["u"])
        del ctx.open[n]
        if not ctx.readers[n]:
            _wait(ctx.copy_out.pop(n, None))
            self.buffers.put(op.S)
            self.buffers.put(ctx.pixsum.pop(n))
        for gname in p.groups:
            g = net.groups[gname]
            if not g.graded:
                ctx.readers[g.src] -= 1
                if ctx.readers[g.src] == 0:
                    _wait(ctx.copy_out.pop(g.src, None))
                    self.buffers.put(ctx.spikes.pop(g.src, None))
                    self.buffers.put(ctx.pixsum.pop(g.src, None))

    def _run_steps(self, q, schedule, lag, steps, trains, vmems, counts, progress):
        """Any schedule and network, one timestep after the other: each population sees the
        spikes of step ``t - lag`` of its sources (kept in a short history)."""
        net = self.net
        B = q.shape[0]
        names = list(net.pops)
        const, const_events = self._graded(q, B)
        maxlag = {n: 0 for n in names}
        for gname, g in net.groups.items():
            if not g.graded:
                maxlag[g.src] = max(maxlag[g.src], lag[gname])
        hist = {n: deque(maxlen=max(1, maxlag[n])) for n in names}   # (spikes|None, pix)
        state = {n: self._new_state((B,) + self._nhwc_shape(net.pops[n].shape)) for n in names}
        for t in range(steps):
            cur = {}
            for n in names:
                p = net.pops[n]
                st = state[n]
                shp = tuple(st["v"].shape)
                if schedule == "pipelined" and t < p.start_offset:     # held at rest
                    cur[n] = (None, None)                 # its spike history stays 0
                    continue
                inputs = []
                for gname in p.groups:
                    g = net.groups[gname]
                    tau = t - lag[gname]
                    if tau < 0:
                        continue
                    if g.graded:
                        inputs.append((*_as_input(const[gname], 1), g.exp))
                        ev = const_events[gname]
                    else:
                        if lag[gname] == 0:
                            s_src, pix = cur[g.src]
                        else:
                            h = hist[g.src]
                            k = lag[gname] - 1
                            s_src, pix = h[k] if k < len(h) else (None, None)
                        if s_src is None:
                            continue
                        kern = self.kernels[gname]
                        ev = kern.events(pix)
                        inputs.append((*_as_input(kern(s_src, raw=True), 1), g.exp))
                        del s_src
                    c = counts["groups"][gname]
                    c["events"] += ev
                    c["steps_active"] += int(ev > 0)
                s = torch.empty((1,) + shp, dtype=torch.int8, device=self.device)
                vm = torch.empty((1,) + shp, dtype=torch.int32) if n in vmems else None
                pix, sp, sat, wr = self._update(n, inputs, st, s, vm)
                del inputs
                st["s"] = s[0] if sp else None
                self._count(counts, n, sp, sat, wr, s.numel())
                cur[n] = (s[0] if sp else None, self._pix_sum(pix, shp[:-1])[0])
                if n in trains:
                    trains[n][t] = self._to_ir(s[0])
                if vm is not None:
                    vmems[n][t] = self._to_ir(vm[0])
            for n in names:
                if maxlag[n] > 0:
                    hist[n].appendleft(cur[n])
            if progress is not None:
                progress()
