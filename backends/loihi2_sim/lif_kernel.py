"""The fused neuron update over a run of timesteps, compiled with numba (no system compiler).

One call updates one population for ``Tc`` consecutive timesteps. Per neuron and step,
identical to :func:`nircompile.intsem.lif_step` term by term, with the network's bit widths
``wid = (state_bits S, state_shift K, decay_bits D)`` (:func:`widths`; loihi2: 24, 6, 12):
``a = sum_g shift(A_g, e_g)``, ``u = wrapS(decay(u, fu) + (a << K))`` (no ``u`` state when
``du = 2**D - 1``: ``fu = 0``), ``v' = decay(v, fv) + u + b - theta * s_prev`` (subtract
reset), ``v = clamp(v', +-(2**(S-1) - 1))``, ``s = v > theta``, pre-reset readout, zero reset;
and the counts (spikes per pixel and step, saturations, wraps). ``decay(x, f)`` is
``sign(x) * ((|x| f) >> D)``.

:func:`lif_steps` is the general kernel, in int64: no overflow while ``S + D < 62`` and the
shifted synaptic sum stays below ``2**(62 - K)`` (:func:`fits_int64`). :func:`plain32` is the
common variant (no ``u`` state, no readout) in int32 lanes, for populations whose bounds pass
:func:`fits_int32` (the widths are compile-time constants there, so every shift is an
immediate and LLVM keeps 32-bit lanes); the others run :func:`lif_steps`.

Inputs are 2-D ``[Ts, M]`` arrays (float32 with integer values, int32 or int64), ``Ts`` either
the number of steps or 1 (the same input every step: the graded frame). A synapse group's
output is read in its own layout: ``kh x kw`` phase layout ``[B, Hin, Win, kh, kw, C]`` (a
transposed convolution whose stride equals its kernel: output pixel ``(oh, ow)`` is tap
``(oh % kh, ow % kw)`` of input pixel ``(oh // kh, ow // kw)``), dense ``[B, H, W, C]`` when
``kh = kw = 1``. :func:`lif_steps` reads the first group directly, :func:`plain32` up to
three; the others are first summed (shifted) into one ``acc`` with :func:`accumulate`.

Compilation uses numba's default target, the CPU it runs on; numba keys its on-disk cache by
the CPU name and features (``magic_tuple`` in numba's ``core/caching.py``), so a cache written
on another CPU is a miss and is recompiled, never loaded.
"""

from __future__ import annotations

import functools

import numpy as np

from nircompile.jit import kernel, njit, numba   # numba None: the torch-ops neuron update


def widths(bits) -> np.ndarray:
    """The kernels' ``wid`` argument for a :class:`nircompile.intsem.BitWidths`."""
    return np.array([bits.state_bits, bits.state_shift, bits.decay_bits], np.int64)


def fits_int64(bits) -> bool:
    """Whether the kernels' int64 arithmetic is exact for these widths (|v| * f and the
    shifted synaptic sum stay below 2**62)."""
    return bits.state_bits + bits.decay_bits < 62 and bits.state_shift < 24


def _kernel(f):
    """:func:`nircompile.jit.kernel`: serial and releasing the GIL, so that the simulator
    runs one call per thread of its own pool on disjoint pixel ranges (no barrier between a
    numba and a oneDNN thread team, see :mod:`.threads`), cached in the per-user cache."""
    return kernel(f)


if numba is not None:
    @njit(inline="always")
    def _decay(x, f, db):
        sg = x >> 63
        ax = (x ^ sg) - sg
        r = (ax * f) >> db
        return (r ^ sg) - sg

    @njit(inline="always")
    def _limits(wid):
        """``(state_shift, decay_bits, 2**(S-1), 2**S - 1, V_MAX)`` from the kernels'
        ``wid = (S, state_shift, decay_bits)``."""
        half = np.int64(1) << (wid[0] - 1)
        return wid[1], wid[2], half, (np.int64(1) << wid[0]) - 1, half - 1

    @njit(inline="always")
    def _offset(p, hw, wout, hin, win, kh, kw, C):
        b = p // hw
        r = p - b * hw
        oh = r // wout
        ow = r - oh * wout
        return ((((b * hin + oh // kh) * win + ow // kw) * kh + oh % kh) * kw + ow % kw) * C

    @_kernel
    def accumulate(acc, src, kh, kw, exp, hout, wout, C, init, p0, p1):
        """``acc[t, p*C + c] (+)= shift(src[t or 0, offset(p) + c], exp)`` over all steps and
        the pixels ``p0 <= p < p1`` (``init``: overwrite instead of add)."""
        T = acc.shape[0]
        hw = hout * wout
        hin, win = hout // kh, wout // kw
        for p in range(p0, p1):
            po = _offset(p, hw, wout, hin, win, kh, kw, C)
            base = p * C
            for t in range(T):
                ts = t if src.shape[0] > 1 else 0
                for c in range(C):
                    x = np.int64(src[ts, po + c])
                    x = x << exp if exp >= 0 else x >> (-exp)
                    if init:
                        acc[t, base + c] = x
                    else:
                        acc[t, base + c] += x

    @_kernel
    def lif_steps(prim, kh, kw, exp, acc, has_acc, hout, wout, C, v, u, fu, s0, subtract,
                  zero_reset, theta, bias, fv, s_out, vmem, rec_vmem, pix, stats, p0, p1, wid):
        """Update ``v`` (int32 ``[npix*C]``, in place) and ``u`` (int32, in place, used when
        ``fu != 0``) of the pixels ``p0 <= p < p1`` for ``s_out.shape[0]`` steps; ``s0`` (int8
        ``[npix*C]``) holds the spikes of the step before the first. Writes ``s_out`` (int8
        ``[Tc, npix*C]``), ``vmem`` (pre-reset ``v``, int32 ``[Tc, npix*C]``, when
        ``rec_vmem``), ``pix`` (spikes per pixel and step, int32 ``[Tc, npix]``) and adds
        spikes, saturations, wraps to ``stats``."""
        T = s_out.shape[0]
        hw = hout * wout
        hin, win = hout // kh, wout // kw
        ss, db, half, mask, vmax = _limits(wid)
        n_sp = 0
        n_sat = 0
        n_wrap = 0
        for p in range(p0, p1):
            po = _offset(p, hw, wout, hin, win, kh, kw, C)
            base = p * C
            lsp = 0
            lsat = 0
            lwrap = 0
            for t in range(T):
                ts = t if prim.shape[0] > 1 else 0
                cnt = 0
                for c in range(C):
                    i = base + c
                    a = np.int64(prim[ts, po + c])
                    a = a << exp if exp >= 0 else a >> (-exp)
                    if has_acc:
                        a += acc[t, i]
                    pu = a << ss
                    if fu != 0:
                        pu += _decay(np.int64(u[i]), fu, db)
                    uu = ((pu + half) & mask) - half
                    lwrap += uu != pu
                    if fu != 0:
                        u[i] = uu
                    pv = _decay(np.int64(v[i]), fv, db) + uu + bias[c]
                    if subtract:
                        sp = s0[i] if t == 0 else s_out[t - 1, i]
                        pv -= theta[c] * np.int64(sp)
                    vv = min(max(pv, -vmax), vmax)
                    lsat += vv != pv
                    s = vv > theta[c]
                    if rec_vmem:
                        vmem[t, i] = vv
                    v[i] = 0 if (s and zero_reset) else vv
                    s_out[t, i] = s
                    cnt += s
                pix[t, p] = cnt
                lsp += cnt
            n_sp += lsp
            n_sat += lsat
            n_wrap += lwrap
        stats[0] += n_sp
        stats[1] += n_sat
        stats[2] += n_wrap


    @njit(inline="always")
    def _count_pixels(so, pix, t, q0, npk, C):
        """Spikes per pixel of step ``t`` of a chunk (``so``: its ``npk * C`` spikes) into
        ``pix[t, q0:q0 + npk]``; returns their sum."""
        tot = 0
        for j in range(npk):
            cnt = 0
            for c in range(C):
                cnt += so[j * C + c]
            pix[t, q0 + j] = cnt
            tot += cnt
        return tot

    @njit(inline="always")
    def _gather32(a, x, t, kh, kw, scale, p0, npk, C, hout, wout, init):
        """``a[j*C + c] (+)= shift(x[t or 0, offset(p0 + j) + c], exp)`` into int32 ``a`` for
        the ``npk`` pixels of a chunk (one flat loop in the dense layout), the shift
        ``x >> k`` (``x << k``) as ``floor(x * scale)`` with ``scale = 2**exp``: exact for integer-valued ``x`` (float32
        products and floors by a power of two do not round; integer inputs are multiplied in
        float64)."""
        ts = t if x.shape[0] > 1 else 0
        m = npk * C
        if kh == 1 and kw == 1:
            src = x[ts, p0 * C:p0 * C + m]
            if init:
                for i in range(m):
                    a[i] = np.int32(np.floor(src[i] * scale))
            else:
                for i in range(m):
                    a[i] = np.int32(a[i] + np.int32(np.floor(src[i] * scale)))
        else:
            # the phase-layout position of pixel p0, then stepped pixel by pixel (no division
            # per pixel): output (b, oh, ow) is tap (th, tw) of input pixel (b, ih, iw)
            hw = hout * wout
            hin, win = hout // kh, wout // kw
            b = p0 // hw
            oh = (p0 - b * hw) // wout
            ow = p0 - b * hw - oh * wout
            ih, th = oh // kh, oh % kh
            iw, tw = ow // kw, ow % kw
            for j in range(npk):
                po = ((((b * hin + ih) * win + iw) * kh + th) * kw + tw) * C
                src = x[ts, po:po + C]
                o = j * C
                if init:
                    for c in range(C):
                        a[o + c] = np.int32(np.floor(src[c] * scale))
                else:
                    for c in range(C):
                        a[o + c] = np.int32(a[o + c] + np.int32(np.floor(src[c] * scale)))
                tw += 1
                if tw == kw:
                    tw = 0
                    iw += 1
                ow += 1
                if ow == wout:
                    ow, iw, tw = 0, 0, 0
                    th += 1
                    if th == kh:
                        th = 0
                        ih += 1
                    oh += 1
                    if oh == hout:
                        oh, ih, th = 0, 0, 0
                        b += 1


def fits_int32(bits, a_bound: int, theta_max: int, bias_max: int, fv: int) -> bool:
    """Whether :func:`plain32` is exact for a population: the synaptic sum ``|a| <=
    a_bound`` keeps ``a << state_shift`` below 2**31; ``|decay(v) + u + bias - theta|`` stays
    below ``2**S + bias_max + theta_max < 2**31``; the split decay (below) needs
    ``2 * decay_bits <= 31`` and ``0 <= fv <= 2**decay_bits``."""
    S, K, D = bits.state_bits, bits.state_shift, bits.decay_bits
    lim = 2 ** 31
    return (S <= 30 and 2 * D <= 31 and 0 <= fv <= 2 ** D and (a_bound << K) < lim
            and 2 ** S + theta_max + bias_max < lim)


@functools.lru_cache(maxsize=None)
def plain32(state_bits: int, state_shift: int, decay_bits: int):
    """:func:`lif_steps` without ``u`` state (``du = 4095``) and without readout, in int32
    lanes for the widths ``(S, K, D)`` (compile-time constants, so every shift is an
    immediate), for populations that pass :func:`fits_int32`: same integer results, in
    branch-free loops over chunks of whole pixels (a chunk's ``v`` stays in cache over all
    steps), 8 lanes per AVX2 register and no 64-bit multiply.

    Reads up to three group outputs ``x0, x1, x2`` in place (``ng`` of them; ``geo[g] =
    (kh, kw, exp)``, ``scales[g] = 2**exp`` float32; more groups arrive summed in int32
    ``acc`` when ``has_acc``); ``theta_l``/``bias_l``: the int32 channel parameters tiled
    to the chunk length (:func:`tile`); pixels ``p0 <= p < p1`` (``fresh``: their ``v``
    starts at 0, whatever ``v`` holds); the spikes ``s_out[t, i]`` are ``s_flat[t * s_stride + i]`` for ``T`` steps
    (:func:`flat_rows`: a band's rows of a bigger spike train are strided; as one contiguous
    1-D array every call has the same array types, so one compiled variant serves both).
    The decay ``(|v| f) >> D`` is computed as ``(|v| >> D) f + (((|v| & (2**D - 1)) f) >> D)``
    (exact: ``|v| = h 2**D + l`` and ``h f 2**D`` is a multiple of ``2**D``), each product
    below 2**31. ``a << K`` is exact by the bound; ``((pu + half) & mask) - half`` is computed
    modulo 2**32, which keeps it modulo ``2**S``."""
    if numba is None:
        raise RuntimeError("numba is not installed")
    S, K, D = state_bits, state_shift, decay_bits
    half = 1 << (S - 1)
    mask = (1 << S) - 1
    vmax = half - 1
    dmask = (1 << D) - 1
    i32, i8 = np.int32, np.int8

    def kernel(x0, x1, x2, geo, scales, ng, acc, has_acc, hout, wout, C, v, s0, subtract,
               zero_reset, theta_l, bias_l, fv, s_flat, s_stride, T, pix, stats, p0, p1,
               fresh):
        L = theta_l.shape[0]
        P = L // C
        nchunks = (p1 - p0 + P - 1) // P
        f = i32(fv)
        subm = i8(-1) if subtract else i8(0)
        keep = i32(0) if zero_reset else i32(-1)
        n_sp = 0
        n_sat = 0
        n_wrap = 0
        a = np.zeros(L, np.int32)
        for k in range(nchunks):
            q0 = p0 + k * P
            npk = min(P, p1 - q0)
            base = q0 * C
            m = npk * C
            lsp = 0
            lsat = i32(0)
            lwrap = i32(0)
            if fresh:              # v starts at rest: zeroed here, in cache
                v[base:base + m] = 0
            for t in range(T):
                if ng > 0:
                    _gather32(a, x0, t, geo[0, 0], geo[0, 1], scales[0], q0, npk, C, hout,
                              wout, True)
                if ng > 1:
                    _gather32(a, x1, t, geo[1, 0], geo[1, 1], scales[1], q0, npk, C, hout,
                              wout, False)
                if ng > 2:
                    _gather32(a, x2, t, geo[2, 0], geo[2, 1], scales[2], q0, npk, C, hout,
                              wout, False)
                if has_acc:
                    ac = acc[t, base:base + m]
                    for i in range(m):
                        a[i] = i32(a[i] + ac[i])
                so0 = t * s_stride + base
                sp = s0[base:base + m] if t == 0 else s_flat[so0 - s_stride:so0 - s_stride + m]
                so = s_flat[so0:so0 + m]
                vc = v[base:base + m]
                for i in range(m):
                    pu = i32(a[i] << K)
                    uu = i32(i32(i32(pu + half) & mask) - half)
                    lwrap = i32(lwrap + i32(uu != pu))
                    x = vc[i]
                    sg = i32(x >> 31)
                    ax = i32(i32(x ^ sg) - sg)
                    r = i32(i32(i32(ax >> D) * f) + i32(i32(i32(ax & dmask) * f) >> D))
                    d = i32(i32(r ^ sg) - sg)
                    th = theta_l[i]
                    rs = th if i8(sp[i] & subm) != 0 else i32(0)
                    pv = i32(i32(i32(d + uu) + bias_l[i]) - rs)
                    vv = min(max(pv, i32(-vmax)), i32(vmax))
                    lsat = i32(lsat + i32(vv != pv))
                    s = i32(vv > th)
                    vc[i] = i32(vv & i32(keep | i32(s - 1)))
                    so[i] = i8(s)
                lsp += _count_pixels(so, pix, t, q0, npk, C)
            n_sp += lsp
            n_sat += lsat
            n_wrap += lwrap
        stats[0] += n_sp
        stats[1] += n_sat
        stats[2] += n_wrap

    # numba keys the on-disk cache of a closure by its frozen variables (S, K, D)
    return _kernel(kernel)


CHUNK = 2048   # neurons per chunk of :func:`plain32` (whole pixels, at least one)


def flat_rows(a: np.ndarray) -> tuple[np.ndarray, int]:
    """A 2-D array with contiguous rows as ``(flat, stride)``: a 1-D contiguous view ``flat``
    from its first element to its last, with ``a[t, i] == flat[t * stride + i]``. (The
    elements between rows belong to others and are not touched by the kernel.)"""
    if a.ndim != 2 or (a.shape[1] > 1 and a.strides[1] != a.itemsize) \
            or a.strides[0] % a.itemsize:
        raise ValueError("flat_rows needs a 2-D array with contiguous rows")
    stride = a.strides[0] // a.itemsize if a.shape[0] > 1 else a.shape[1]
    span = (a.shape[0] - 1) * stride + a.shape[1]
    return np.lib.stride_tricks.as_strided(a, shape=(span,), strides=(a.itemsize,)), stride


def tile(param: np.ndarray, C: int) -> np.ndarray:
    """A ``(C,)`` channel parameter tiled to the chunk length of :func:`plain32`."""
    P = max(1, -(-CHUNK // C))
    return np.ascontiguousarray(np.tile(np.asarray(param, np.int64), P))


def available() -> bool:
    """Whether the numba kernel can be used (numba imports)."""
    return numba is not None



