"""Fast simulator (torch), equal to :mod:`.reference` bit for bit.

Layout: populations are kept channels-last (``[B, H, W, C]``, ``[B, N]`` for 1-D), spikes
as int8, ``v`` (and ``u`` unless ``du = 4095``, where ``u[t] = wrap24(a[t] << 6)`` carries
nothing over) as int32. Only the current spikes (and, pipelined, the few past steps a
delayed group still needs) are kept. A recurrent group reads its population's spikes of the
previous step from the same history. Populations with a neuron variant the C kernel does not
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
  padding) writes every output pixel from exactly one tap, so it is ``kh*kw`` independent
  1x1 ``qconv`` (one per tap); the neuron kernel reads the per-tap outputs in place
  (depth-to-space indexing, no copy);
* pooling: float32 sum pooling of binary spikes (counts <= kh*kw) times the scalar mantissa.

The exponent shift, the 24-bit wrap, decays (``sign(x) * ((|x| f) >> 12)`` in int64) and
the clamp are integer operations, done in one fused C pass per population
(:mod:`._ckernel`) or, without a C compiler / on CUDA, with int64 torch ops.

Other savings: the graded first layer sees the same frame at every step and is computed
once; a group whose source emitted no spike this step is skipped (its output is zero);
``auto`` picks the faster exact method per group by timing both on a realistic spike map.
"""

from __future__ import annotations

import ctypes
import time
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F

from nircompile.ir import AvgPool2d, Conv2d, ConvTranspose2d, Linear, SumPool2d
from nircompile.reports.static import axis_fanout_conv, axis_fanout_convt

from . import _ckernel
from .network import Group, Network, encode_input, group_bound, shift
from .result import SimResult
from .schedule import lags

_HAS_QCONV = hasattr(torch.ops, "onednn") and hasattr(torch.ops.onednn, "qconv2d_pointwise")

F32_EXACT = 2 ** 24
I32_EXACT = 2 ** 31
F64_EXACT = 2 ** 53
AUTO_MEASURE_MACS = 20_000_000
SWITCH_MARGIN = 1.5   # another method must be this much faster than the preferred one   # groups smaller than this use the default without timing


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
    """A stride-equals-kernel transposed convolution's output as its ``kh*kw`` per-tap maps
    (each ``[B, Hin, Win, C]`` float32): output pixel ``(oh, ow)`` is tap
    ``(oh % kh, ow % kw)`` at ``(oh // kh, ow // kw)``."""

    dtype = torch.float32

    def __init__(self, phases: list[torch.Tensor], kh: int, kw: int):
        self.phases, self.kh, self.kw = phases, kh, kw

    def dense(self) -> torch.Tensor:
        B, H, W, C = self.phases[0].shape
        y = torch.stack(self.phases).view(self.kh, self.kw, B, H, W, C)
        return y.permute(2, 3, 0, 4, 1, 5).reshape(B, H * self.kh, W * self.kw, C)


def _dense(a):
    return a.dense() if isinstance(a, PhaseOutput) else a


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
        self.candidates = self._candidates()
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
               and _HAS_QCONV)
        if qok and isinstance(node, Conv2d):
            # blocks first: never much slower, up to 2.5x faster (240 channels at 80 x 80)
            if node.groups == 1 and node.weight_mant.shape[0] > QCONV_BLOCK:
                c.append("qconv_split")
            c.append("qconv")
        if qok and self._stride_is_kernel():
            c.append("qconvt")
        if not g.graded and self.bound < I32_EXACT:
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
            kh, kw = wm.shape[2:]
            w = [self._qpack(wm[:, :, i, j].T[:, :, None, None], (1, 1), (0, 0), (1, 1), 1)
                 for i in range(kh) for j in range(kw)]
        else:
            dt = torch.float32 if method == "f32" else torch.float64
            w = torch.as_tensor(wm, dtype=dt)
            if w.dim() == 4:
                w = w.contiguous(memory_format=torch.channels_last)
        w = w.to(dev) if isinstance(w, torch.Tensor) else w
        self._prep[method] = w
        return w

    def __call__(self, x: torch.Tensor, method: str | None = None, raw: bool = False):
        """``x``: source values channels-last (int8 spikes, or the float64 graded frame).
        Returns the output channels-last; with ``raw`` a ``qconvt`` output stays a
        :class:`PhaseOutput` (the neuron kernel reads it in place)."""
        m = method or self.method
        node, w = self.node, self._w(m)
        B = x.shape[0]
        if isinstance(node, Linear):
            x2 = x.reshape(B, -1)
            if m == "intmm":
                return torch._int_mm(x2.to(torch.int8).contiguous(), w)
            y = x2.to(w.dtype) @ w.T
            return y if m == "f32" else y.to(self.out_dtype)
        if m == "pool":
            xf = x.to(torch.float32).permute(0, 3, 1, 2)
            y = F.avg_pool2d(xf, node.kernel_size, node.stride, node.padding,
                             divisor_override=1)
            return (y.permute(0, 2, 3, 1) * w).contiguous()
        co, ho, wo = self.g.out_shape
        if m in ("qconv", "qconv_split", "qconvt"):
            xu = x.view(torch.uint8).permute(0, 3, 1, 2)
            if m == "qconvt":
                kh, kw = node.weight_mant.shape[2:]
                ph = PhaseOutput([self._qrun(xu, pk, (1, 1), (0, 0), (1, 1), 1)
                                  .permute(0, 2, 3, 1).contiguous() for pk in w], kh, kw)
                return ph if raw else ph.dense()
            if m == "qconv":
                y = self._qrun(xu, w, node.stride, node.padding, node.dilation, node.groups)
            else:
                y = torch.cat([self._qrun(xu, pk, node.stride, node.padding, node.dilation, 1)
                               for pk in w], 1)
            return y.permute(0, 2, 3, 1).contiguous()
        if m == "intmm":
            return self._intmm_conv(x, w, ho, wo)
        xf = x.to(w.dtype).permute(0, 3, 1, 2)
        if isinstance(node, Conv2d):
            y = F.conv2d(xf, w, None, node.stride, node.padding, node.dilation, node.groups)
        else:
            y = F.conv_transpose2d(xf, w, None, node.stride, node.padding,
                                   node.output_padding, node.groups, node.dilation)
        y = y.permute(0, 2, 3, 1)
        return (y if m == "f32" else y.to(self.out_dtype)).contiguous()

    def _intmm_conv(self, x, w, ho, wo):
        node = self.node
        B, H, W, C = x.shape
        if isinstance(node, ConvTranspose2d):
            kh, kw = node.weight_mant.shape[2:]
            y = torch._int_mm(x.reshape(-1, C), w)
            co = w.shape[1] // (kh * kw)
            return (y.view(B, H, W, kh, kw, co).permute(0, 1, 3, 2, 4, 5)
                    .reshape(B, H * kh, W * kw, co))
        kh, kw = node.weight_mant.shape[2:]
        (sh, sw), (ph, pw), (dh, dw) = node.stride, node.padding, node.dilation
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

    def events(self, pix_count: torch.Tensor) -> int:
        """Synapses driven this step, from the per-pixel spike counts (summed over batch and
        channels) of the source: ``sum_hw count[h, w] * rows[h] * cols[w] * per``."""
        if self.fan_rows is None:
            return int(pix_count.sum()) * self.fan_per
        cm = pix_count.to(torch.float64)
        return int(round(float(self.fan_rows @ cm @ self.fan_cols))) * self.fan_per

    def choose(self, measure: bool, density: float = 0.1, seed: int = 0) -> dict:
        """Verify every candidate against ``f64`` on a random spike map (a candidate that is
        not bit-exact here is dropped), then, when ``measure``, keep the fastest (min of two
        timed calls after a warm-up)."""
        info = {"candidates": list(self.candidates), "method": self.method}
        if self.g.graded or len(self.candidates) < 2:
            return info
        gen = torch.Generator().manual_seed(seed)
        shp = (1,) + tuple(self.g.src_shape[1:]) + (self.g.src_shape[0],) \
            if len(self.g.src_shape) == 3 else (1,) + tuple(self.g.src_shape)
        x = (torch.rand(shp, generator=gen) < density).to(torch.int8).to(self.device)
        ref = self(x, "f64").to(torch.int64)
        ok = [m for m in self.candidates if m == "f64"
              or torch.equal(self(x, m).to(torch.int64), ref)]
        self.candidates = ok
        times = {}
        if measure:
            for m in ok:
                if m == "f64" and len(ok) > 1:
                    continue
                best = float("inf")
                for _ in range(2):
                    t0 = time.perf_counter()
                    self(x, m, raw=True)
                    best = min(best, time.perf_counter() - t0)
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
        return info


def _decay_t(x: torch.Tensor, f) -> torch.Tensor:
    if torch.is_tensor(f):
        f = f.to(x.device)       # per channel: the last axis (channels-last)
    ax = x.abs()
    r = (ax * f) >> 12
    return torch.where(x < 0, -r, r)


class FastSimulator:
    """Build once per network (kernels, method choice), then :meth:`run` per frame batch."""

    def __init__(self, net: Network, device: str = "cpu", method: str = "auto",
                 measure: bool | None = None, use_ckernel: bool | None = None,
                 threads: int | None = None):
        self.net, self.device = net, torch.device(device)
        self.kernels = {n: GroupKernel(g, net.encoding_bits, self.device, method)
                        for n, g in net.groups.items()}
        if measure is None:
            measure = method == "auto"
        self.method_info = {}
        for n, k in self.kernels.items():
            big = int(np.prod(net.groups[n].out_shape)) * (
                k.wm[0].size if k.wm.ndim else 1) > AUTO_MEASURE_MACS
            self.method_info[n] = k.choose(measure and big) if (big or method == "auto") \
                else k.choose(False)
        if use_ckernel is None:
            use_ckernel = self.device.type == "cpu"
        self.lib = _ckernel.load() if use_ckernel and self.device.type == "cpu" else None
        self.threads = threads or torch.get_num_threads()
        self.small = 1 << 16   # neurons below which the C kernel runs single-threaded
        self.params = {}
        for n, p in net.pops.items():
            q = p.q
            theta = p.channel_param(q.vth_mant) << 6
            bias = p.channel_param(q.bias_mant) << int(q.bias_exp)
            # bound of |a| (sum of the shifted group bounds): int32 arithmetic is exact
            # when |64 a| + 2**23 < 2**31 and the group outputs fit in int32
            bound_a = 0
            for gn in p.groups:
                k = self.kernels[gn]
                e = net.groups[gn].exp
                bound_a += (k.bound << e) if e >= 0 else -((-k.bound) >> (-e))
            self.params[n] = {
                "theta": torch.as_tensor(theta, dtype=torch.int64),
                "bias": torch.as_tensor(bias, dtype=torch.int64),
                "theta32": torch.as_tensor(theta, dtype=torch.int32),
                "bias32": torch.as_tensor(bias, dtype=torch.int32),
                **self._decays(p),
                "narrow": 64 * bound_a + 2 ** 23 < 2 ** 31,
            }

    # -- helpers ------------------------------------------------------------------------------
    @staticmethod
    def _decays(p) -> dict:
        """``fu``/``fv`` decay factors: ints, or ``(C,)`` int64 tensors for per-channel
        ``du``/``dv`` (those populations run the torch neuron update)."""
        out = {}
        for key, d, off in (("fu", p.q.du, 1), ("fv", p.q.dv, 0)):
            a = np.asarray(d, np.int64).reshape(-1)
            if a.size == 1:
                out[key] = 4096 - (int(a[0]) + off)
            else:
                out[key] = torch.as_tensor(4096 - (p.channel_param(a) + off), dtype=torch.int64)
        out["keep_u"] = bool(np.any(np.asarray(out["fu"]) != 0))
        out["per_channel"] = not isinstance(out["fu"], int) or not isinstance(out["fv"], int)
        return out

    @staticmethod
    def _nhwc_shape(shape):
        return (shape[1], shape[2], shape[0]) if len(shape) == 3 else tuple(shape)

    @staticmethod
    def _to_ir(a: torch.Tensor) -> np.ndarray:
        """channels-last -> IR layout (B, C, H, W) numpy."""
        if a.dim() == 4:
            a = a.permute(0, 3, 1, 2)
        return a.cpu().numpy()

    def _lif(self, n, As, exps, st, pix_shape, vmem_out):
        """One neuron update; returns (spikes int8, pixel counts int32 [B, H, W] or [B])."""
        p, prm = self.net.pops[n], self.params[n]
        C = p.shape[0]
        v, u, s_prev = st["v"], st["u"], st["s"]
        s_out = torch.empty_like(v, dtype=torch.int8)
        npix = v.numel() // C
        # bias into u / immediate reset (docs/semantics.md) run in the torch update below
        plain = not getattr(p.q, "bias_to_u", False) and getattr(p.node, "reset_delay", True) \
            and not prm["per_channel"] and p.node.reset != "refractory"
        if plain and self.lib is not None and all(a.dtype in (torch.int32, torch.float32)
                                                  for a in As):
            pix = torch.empty(npix, dtype=torch.int32)
            stats = torch.zeros(3, dtype=torch.int64)
            keep_u = prm["fu"] != 0
            use32 = not keep_u and vmem_out is None and prm["narrow"]
            in_place = use32 and len(pix_shape) == 3     # lif_step32 reads per-tap outputs
            ph = [(a, e) for a, e in zip(As, exps) if in_place and isinstance(a, PhaseOutput)]
            fl = [(_dense(a), e) for a, e in zip(As, exps)
                  if a.dtype == torch.float32 and not (in_place and isinstance(a, PhaseOutput))]
            it = [(a, e) for a, e in zip(As, exps) if a.dtype == torch.int32]
            pf = (ctypes.c_void_p * max(1, len(fl)))(*[a.data_ptr() for a, _ in fl])
            pi = (ctypes.c_void_p * max(1, len(it)))(*[a.data_ptr() for a, _ in it])
            ef = torch.tensor([e for _, e in fl] or [0], dtype=torch.int32)
            ei = torch.tensor([e for _, e in it] or [0], dtype=torch.int32)
            pp = [t.data_ptr() for a, _ in ph for t in a.phases]
            pph = (ctypes.c_void_p * max(1, len(pp)))(*pp)
            eph = torch.tensor([e for _, e in ph] or [0], dtype=torch.int32)
            kph = torch.tensor([k for a, _ in ph for k in (a.kh, a.kw)] or [0, 0],
                               dtype=torch.int32)
            u_new = torch.empty_like(v) if keep_u else None
            nt = self.threads if v.numel() > self.small else 1
            if use32:
                H_out, W_out = (pix_shape[1], pix_shape[2]) if len(pix_shape) == 3 else (1, 1)
                self.lib.lif_step32(
                    npix, C, len(fl), pf, ef.data_ptr(), len(it), pi, ei.data_ptr(),
                    len(ph), pph, eph.data_ptr(), kph.data_ptr(), H_out, W_out,
                    v.data_ptr(), s_prev.data_ptr() if s_prev is not None else None,
                    s_out.data_ptr(), prm["theta32"].data_ptr(), prm["bias32"].data_ptr(),
                    prm["fv"], int(p.node.reset == "subtract"), int(p.node.reset == "zero"),
                    pix.data_ptr(), stats.data_ptr(), nt)
            else:
                self.lib.lif_step(
                    npix, C, len(fl), pf, ef.data_ptr(), len(it), pi, ei.data_ptr(),
                    u.data_ptr() if (keep_u and u is not None) else None,
                    u_new.data_ptr() if keep_u else None, v.data_ptr(),
                    s_prev.data_ptr() if s_prev is not None else None, s_out.data_ptr(),
                    prm["theta"].data_ptr(), prm["bias"].data_ptr(), prm["fu"], prm["fv"],
                    int(p.node.reset == "subtract"), int(p.node.reset == "zero"),
                    vmem_out.data_ptr() if vmem_out is not None else None, pix.data_ptr(),
                    stats.data_ptr(), nt)
            st["u"] = u_new
            del pf, pi, fl, it, ph, pph
            sp, sat, wr = (int(x) for x in stats)
        else:
            dev = v.device
            a = torch.zeros(v.shape, dtype=torch.int64, device=dev)
            for A, e in zip(As, exps):
                a += shift(_dense(A).to(torch.int64), e)
            theta, bias = prm["theta"].to(dev), prm["bias"].to(dev)
            to_u = not plain and getattr(p.q, "bias_to_u", False)
            delayed = getattr(p.node, "reset_delay", True)
            r = (v.to(torch.int64) > theta) if not delayed else None
            pre_u = a * 64
            if to_u:
                pre_u += bias
            if prm["keep_u"] and u is not None:
                pre_u += _decay_t(u.to(torch.int64), prm["fu"])
            uu = ((pre_u + 2 ** 23) & (2 ** 24 - 1)) - 2 ** 23
            wr = int((uu != pre_u).sum())
            st["u"] = uu.to(torch.int32) if prm["keep_u"] else None
            pv = _decay_t(v.to(torch.int64), prm["fv"]) + uu + (0 if to_u else bias)
            if p.node.reset == "subtract":
                if r is not None:
                    pv -= theta * r.to(torch.int64)
                elif s_prev is not None:
                    pv -= theta * s_prev.to(torch.int64)
            vmax = 2 ** 23 - 1
            vv = pv.clamp(-vmax, vmax)
            sat = int((vv != pv).sum())
            if p.node.reset == "refractory" and s_prev is not None:
                vv = vv.masked_fill(s_prev.to(torch.bool), 0)
            s = vv > theta
            if vmem_out is not None:
                vmem_out.copy_(vv.to(torch.int32))
            if p.node.reset == "zero":
                vv = vv.masked_fill(s, 0)
            if r is not None:        # immediate reset (snnTorch reset_delay=False)
                vv = (vv - (s.to(torch.int64) - r.to(torch.int64)) * theta).clamp(-vmax, vmax)
            v.copy_(vv.to(torch.int32))
            s_out.copy_(s.to(torch.int8))
            pix = s.reshape(npix, C).sum(1, dtype=torch.int32)
            sp = int(pix.sum())
        pix = pix.view(pix_shape)
        return s_out, pix, sp, sat, wr

    # -- run ----------------------------------------------------------------------------------
    @torch.no_grad()
    def run(self, x, timesteps: int, schedule: str = "aligned", keep_spikes=True,
            record_vmem=None, progress=None) -> SimResult:
        """Simulate frames ``x`` ``[B, *input_shape]``. ``keep_spikes``: True (all
        populations), False/None (Output populations only) or a list of names;
        ``record_vmem``: True or a list of populations whose pre-reset ``v`` to return."""
        net, dev = self.net, self.device
        lag, latency, depth, steps = lags(net, schedule, timesteps)
        q = encode_input(x, net.encoding_bits)
        B = q.shape[0]
        names = list(net.pops)
        out_lifs = set(net.outputs.values())
        keep = set(names) if keep_spikes is True else set(keep_spikes or []) | out_lifs
        rec = set(names) if record_vmem is True else set(record_vmem or [])
        # the graded frame, channels-last float64, and the constant groups it feeds
        qt = torch.as_tensor(q, dtype=torch.float64)
        if qt.dim() == 4:
            qt = qt.permute(0, 2, 3, 1)
        qt = qt.contiguous().to(dev)
        in_pix = (qt != 0).sum(-1, dtype=torch.int32) if qt.dim() == 4 else \
            (qt != 0).sum(-1, dtype=torch.int32)
        in_pix_sum = in_pix.sum(0).cpu()
        const, const_events = {}, {}
        for gname, g in net.groups.items():
            if g.graded:
                k = self.kernels[gname]
                const[gname] = k(qt, "f64" if k.bound >= F32_EXACT else "f32")
                const_events[gname] = k.events(in_pix_sum)
        del qt
        maxlag = {n: 0 for n in names}
        for gname, g in net.groups.items():
            if not g.graded:
                maxlag[g.src] = max(maxlag[g.src], lag[gname])
        hist = {n: deque(maxlen=max(1, maxlag[n])) for n in names}   # (spikes|None, pix)
        state = {}
        counts = {"pops": {n: {"spikes": 0, "saturations": 0, "wraps": 0, "neuron_steps": 0}
                           for n in names},
                  "groups": {g: {"events": 0, "steps_active": 0} for g in net.groups}}
        # spike history, uint8 [steps, B, *shape], filled step by step (no stacking copy)
        trains = {n: np.zeros((steps, B) + tuple(net.pops[n].shape), np.uint8) for n in keep}
        vmems = {n: [] for n in rec}
        for t in range(steps):
            cur = {}
            for n in names:
                p = net.pops[n]
                shp = (B,) + self._nhwc_shape(p.shape)
                pix_shape = shp[:-1]
                if n not in state:
                    state[n] = {"v": torch.zeros(shp, dtype=torch.int32, device=dev),
                                "u": None, "s": None}
                st = state[n]
                if schedule == "pipelined" and t < p.start_offset:     # held at rest
                    cur[n] = (None, None)                 # its spike history stays 0
                    if n in rec:
                        vmems[n].append(np.zeros((B,) + tuple(p.shape), np.int32))
                    continue
                As, exps = [], []
                for gname in p.groups:
                    g = net.groups[gname]
                    tau = t - lag[gname]
                    if tau < 0:
                        continue
                    if g.graded:
                        As.append(const[gname])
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
                        As.append(kern(s_src, raw=self.lib is not None))
                        del s_src
                    exps.append(g.exp)
                    c = counts["groups"][gname]
                    c["events"] += ev
                    c["steps_active"] += int(ev > 0)
                vm = torch.empty(shp, dtype=torch.int32) if n in rec else None
                s, pix, sp, sat, wr = self._lif(n, As, exps, st, pix_shape, vm)
                del As
                st["s"] = s if sp else None
                c = counts["pops"][n]
                c["spikes"] += sp
                c["saturations"] += sat
                c["wraps"] += wr
                c["neuron_steps"] += s.numel()
                if pix.dim() > 1:
                    pix_sum = (pix[0] if B == 1 else pix.sum(0)).cpu()
                else:
                    pix_sum = pix.sum().reshape(1)
                cur[n] = (s if sp else None, pix_sum)
                if n in keep:
                    trains[n][t] = self._to_ir(s)
                if vm is not None:
                    vmems[n].append(self._to_ir(vm))
            for n in names:
                if maxlag[n] > 0:
                    hist[n].appendleft(cur[n])
            del cur
            if progress is not None:
                progress()
        res = SimResult(schedule=schedule, steps=steps, timesteps=timesteps, latency=latency,
                        depth=depth, engine="fast", output_lif=dict(net.outputs),
                        methods={n: k.method for n, k in self.kernels.items()})
        res.spikes = trains
        res.vmem = {n: np.stack(vmems[n]) for n in rec}
        res.outputs = {o: res.spikes[l] for o, l in net.outputs.items()}
        res.counts = counts
        return res
