"""Event-driven synapse kernel (numba): a group's exact integer output from the spikes
that are there, not from the dense input.

For a binary (0/1 spike) input, ``A[p, o] = sum over the taps (i, j) of p's receptive field,
over the input channels c spiking at that tap, of w[i, j, c, o]``: an output pixel's vector
over the output channels is the sum of the int8 weight rows of its active inputs, widened
to int32. :func:`conv_events` does exactly that in two passes over one call's input
``x`` (int8 ``[N, H, W, C]``, channels-last, every value 0 or 1):

1. compaction: per input pixel, the list of its spiking channels (``off``, ``lst``);
2. gather: one output row at a time and one block of ``LANES`` output channels at a time
   over the whole row, per output pixel the weight rows ``w[i, j, c, :]`` of every listed
   channel ``c`` of every tap ``(i, j)`` inside the input (zero padding: a tap outside adds
   nothing) are added: into int16 partial sums of at most ``CHUNK`` = 255 rows (``|sum| <=
   255 * 128 < 2**15``: exact), each added into an int32 accumulator that starts at 0 and is
   the output.

Speed (measured on an AMD EPYC Zen 5, one core, 8 steps x 11 rows x 80 columns, 3x3, 736
inputs, 256 outputs): 45 G weight additions per second at a spike density of 0.15 (25 G
before the gather went block by block, when each pixel read the whole 1.6 MB weight); oneDNN's
int8 convolution of the same band does about 300 G multiply-adds per second, so the event
kernel is faster below a density of about 0.15 there, and less far for narrow layers (few
input channels per tap: 18 G additions per second at 64 inputs, where the per-tap work
dominates); the method choice times it per group (:mod:`.methods`).

Exactness: integer additions only; every partial sum of one output is a sum of a subset of
its mantissas, of magnitude at most the group's bound ``B_g = max_out sum |w|`` (spikes:
``max|s| = 1``), so int32 accumulation is exact for ``B_g < 2**31`` (checked by the caller,
the same bound as ``intmm``). The order of additions changes nothing in integer arithmetic.
Only 0/1 inputs are allowed (a non-zero value counts as one spike: the caller uses this
kernel only for groups whose source is a spiking population).

Only ``groups = 1`` convolutions (grouped ones are not eligible). A dense (``Linear``)
group is the 1x1 case on a ``1 x 1`` map, a transposed convolution whose stride equals its
kernel the 1x1 case with ``kh * kw * C_out`` outputs (its phase layout).

Serial and releasing the GIL (``nogil``): the layer-at-a-time run calls it from its own
band tasks, one per thread (:mod:`.wavefront`), like the neuron kernel; no parallel
region, no fastmath, no process-wide flag.
"""

from __future__ import annotations

import numpy as np

from .lif_kernel import _kernel, numba


def available() -> bool:
    """Whether the event kernel can be used (numba imports)."""
    return numba is not None


LANES = 64   # output channels per accumulator block (int32: four 512-bit registers)
CHUNK = 255  # rows summed in int16 before they are added into int32 (255 * 128 < 2**15)


if numba is not None:
    from llvmlite import ir as _ir
    from numba import types as _types
    from numba.core import cgutils as _cgutils
    from numba.extending import intrinsic as _intrinsic

    _I32 = np.int32(0)
    _I16 = np.int16(0)

    @_intrinsic
    def _stack(typingctx, n, like):
        """A C-contiguous array of literal length ``n`` of ``like``'s integer type on the
        stack (``alloca``). LLVM keeps a stack array that does not escape in registers
        across a loop; a heap array (``np.empty``) may alias the weights, so every add
        would load and store it (measured here: 45 against 6-12 G int32 adds per second
        for 64 lanes)."""
        if not isinstance(n, _types.IntegerLiteral) or not isinstance(like, _types.Integer):
            return None
        size = n.literal_value
        arrty = _types.Array(like, 1, "C")

        def codegen(context, builder, sig, args):
            ary = context.make_array(arrty)(context, builder)
            elt = context.get_value_type(like)
            base = _cgutils.alloca_once(builder, elt, size=size)
            intp = context.get_value_type(_types.intp)
            isz = _ir.Constant(intp, context.get_abi_sizeof(elt))
            context.populate_array(ary, data=base, shape=[_ir.Constant(intp, size)],
                                   strides=[isz], itemsize=isz, meminfo=None)
            return ary._getvalue()
        return arrty(n, like), codegen

    @_kernel
    def count(x):
        """Non-zero values of ``x`` (int8 ``[N, H, W, C]``, 0/1 spikes: their sum)."""
        xf = x.reshape(-1)
        n = 0
        for i in range(xf.size):
            n += xf[i] != 0
        return n

    @_kernel
    def compact(x, n):
        """Per input pixel ``p`` of ``x`` (int8 ``[N, H, W, C]``, ``n`` non-zero values, see
        :func:`count`) the channels that are non-zero: ``lst[off[p]:off[p + 1]]`` (uint32),
        pixels in C order. Returns ``(off, lst)``."""
        N, H, W, C = x.shape
        P = N * H * W
        xf = x.reshape(P, C)
        off = np.empty(P + 1, np.int64)
        lst = np.empty(n + C, np.uint32)     # branch-free writes may run C past the end
        k = 0
        for p in range(P):
            off[p] = k
            for c in range(C):
                lst[k] = c
                k += xf[p, c] != 0
        off[P] = k
        return off, lst

    @_kernel
    def gather(off, lst, N, H, W, w, kh, kw, cog, out, sh, sw, ph, pw, dh, dw):
        """The gather pass of :func:`conv_events`: ``out`` (int32 ``[N, Ho, Wo, cog]``) from
        the compacted input (:func:`compact` of an ``[N, H, W, C]`` map) and the weight
        ``w`` (int8 ``[nb, kh * kw * C, LANES]``: block ``b`` holds output channels
        ``[b * LANES, (b + 1) * LANES)``, zero-padded; row ``(i * kw + j) * C + c``), stride,
        padding, dilation.

        One output row at a time, one block of ``LANES`` output channels at a time over the
        whole row: per pixel, the weight rows of every tap's listed channels are read
        straight from the compacted input and added, the int32 accumulator in registers.
        Block by block, the rows read are one block's slab (``kh * kw * C * LANES`` bytes,
        contiguous), which stays in the core's L2 cache over the output row. (Listing each
        pixel's rows first and then summing them per block cost as much as one block's sum
        again, measured on an AMD EPYC Zen 5; and pixel by pixel over all blocks the whole
        weight is read per pixel.)"""
        nb, R, _ = w.shape
        C = R // (kh * kw)
        _, Ho, Wo, _ = out.shape
        out2 = out.reshape(N * Ho * Wo, cog)
        acc = _stack(LANES, _I32)
        a16 = _stack(LANES, _I16)
        for n in range(N):
            for oh in range(Ho):
                po0 = (n * Ho + oh) * Wo
                for b in range(nb):
                    wb = w[b]
                    q0 = b * LANES
                    nq = min(LANES, cog - q0)
                    for ow in range(Wo):
                        for q in range(LANES):
                            acc[q] = 0
                            a16[q] = 0
                        # int16 partial sums of at most CHUNK rows (|sum| <= 255 * 128 <
                        # 2**15: exact), added into the int32 accumulator when full
                        cnt = 0
                        for i in range(kh):
                            ih = oh * sh - ph + i * dh
                            if ih < 0 or ih >= H:
                                continue
                            for j in range(kw):
                                iw = ow * sw - pw + j * dw
                                if iw < 0 or iw >= W:
                                    continue
                                p = (n * H + ih) * W + iw
                                # unsigned indices: no negative-index fix-up per row
                                base = np.uint64((i * kw + j) * C)
                                t = off[p]
                                te = off[p + 1]
                                while t < te:
                                    take = min(te - t, CHUNK - cnt)
                                    for c in lst[t:t + take]:
                                        wr = wb[base + c]
                                        for q in range(LANES):
                                            a16[q] += wr[q]
                                    cnt += take
                                    t += take
                                    if cnt == CHUNK:
                                        for q in range(LANES):
                                            acc[q] += a16[q]
                                            a16[q] = 0
                                        cnt = 0
                        for q in range(LANES):
                            acc[q] += a16[q]
                        o = out2[po0 + ow]
                        for q in range(nq):
                            o[q0 + q] = acc[q]


def event_weight(wt: np.ndarray) -> np.ndarray:
    """A weight ``[kh, kw, C, Co]`` (tap, input channel, output channel) as
    :func:`gather`'s int8 ``[nb, kh * kw * C, LANES]``, the output channels zero-padded
    to ``nb * LANES``, each block of ``LANES`` output channels contiguous."""
    kh, kw, c, co = wt.shape
    nb = -(-co // LANES)
    w = np.zeros((kh, kw, c, nb * LANES), np.int8)
    w[..., :co] = wt
    return np.ascontiguousarray(w.reshape(kh * kw * c, nb, LANES).transpose(1, 0, 2))


def conv_weight(wm: np.ndarray) -> np.ndarray:
    """A ``Conv2d`` mantissa ``[Co, C, kh, kw]`` (groups 1) as :func:`gather`'s weight."""
    return event_weight(np.asarray(wm).transpose(2, 3, 1, 0))


def conv_events(x: np.ndarray, w: np.ndarray, kernel, co: int, stride, padding, dilation,
                out_hw: tuple[int, int], n: int | None = None) -> np.ndarray:
    """The convolution of binary ``x`` (int8 ``[N, H, W, C]``) with weight ``w``
    (:func:`event_weight`, ``kernel = (kh, kw)``, ``co`` output channels) as int32
    ``[N, Ho, Wo, co]``, exact (see the module). ``n``: :func:`count` of ``x`` when the
    caller has it."""
    N, H, W, _ = x.shape
    n = count(x) if n is None else n
    off, lst = compact(x, n)
    out = np.empty((N, out_hw[0], out_hw[1], co), np.int32)
    gather(off, lst, N, H, W, w, int(kernel[0]), int(kernel[1]), co, out, int(stride[0]),
           int(stride[1]), int(padding[0]), int(padding[1]), int(dilation[0]),
           int(dilation[1]))
    return out
