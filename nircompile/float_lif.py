"""The float executor's fused neuron update: one numba pass per population and timestep.

:meth:`nircompile.executor.FloatExecutor._op_LIF` written as torch operations reads and writes
the whole population about 14 times per step; :func:`lif_update` computes the same float32
operations in the same order per neuron, in one pass that reads the inputs and the previous
membrane and writes the membrane and the spikes (and optionally a uint8 copy of the spikes).
Per neuron:

* ``I = ((a0 + a1) + bias)`` (the terms present, left to right, as ``_current``)
* with a synaptic current (``alpha``, clamped by torch): ``c = (alpha * c_prev + I) + R``
  (``R`` the recurrent input, computed by torch, when the population has one), then ``I = c``
* ``r = 1 if m_prev > thr else 0``
* ``m = beta * ((1 - r) * m_prev) + I`` (zero reset) or ``m = beta * m_prev + I`` (others)
* without ``alpha``: ``m = m + R`` (when the population has a recurrent input)
* ``m = m - r * thr`` (subtract), ``m = m - r * m`` (refractory), nothing (zero, none)
* ``s = 1 if m > thr else 0``; ``m = m - (s - r) * thr`` when ``reset_delay`` is False

with ``beta`` already clamped to ``[0, 1]`` by torch. Every operation is one IEEE-754 float32
operation rounded to nearest (numba's default: no fastmath, so LLVM neither contracts a
multiply and an add into an FMA nor reassociates), so membranes and spikes equal the torch
operations' bit for bit, infinities and subnormals included, as long as the thread has no
flush-to-zero mode (torch's default; :func:`flushes_denormals` tells). A NaN membrane is NaN
in both, but its sign and payload may differ where an operation meets two NaNs (IEEE 754
leaves open which one it returns; torch's vectorized and scalar loops already differ, and
LLVM may commute operands); its spike (``NaN > thr`` is False) is the same.

The kernel is serial (measured: no faster with a second thread) and releases the GIL.
Compiled code is cached in the per-user cache (:mod:`nircompile.cachedir`).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from nircompile.jit import kernel

try:
    import numba
    from numba import types
    from numba.extending import overload
except ImportError:          # the executor then runs the torch operations
    numba = None

RESET_CODES = {"subtract": 0, "zero": 1, "none": 2, "refractory": 3}
_ONE = np.float32(1.0)
_ZERO = np.float32(0.0)


def available() -> bool:
    """Whether numba is installed (else the executor keeps its torch operations)."""
    return numba is not None


def flushes_denormals() -> bool:
    """Whether torch flushes subnormal float32 results to zero on this thread
    (``torch.set_flush_denormal(True)``): probed with one tiny torch multiplication, since
    torch has no getter. The fused kernel is used only when this is False."""
    tiny = torch.tensor([1e-38], dtype=torch.float32)
    return bool((tiny * 0.5)[0] == 0)


def _counts(t: torch.Tensor) -> tuple[int, int, int] | None:
    """References to ``t``: Python objects, C++ owners of its tensor, owners of its
    storage (views, numpy arrays, DLPack capsules); None where torch lacks the counters."""
    try:
        return (sys.getrefcount(t), t._use_count(),
                torch._C._storage_Use_Count(t.untyped_storage()._cdata))
    except (AttributeError, TypeError, RuntimeError):
        return None


def _via(t):
    return _counts(t)


def _calibrate():
    t = torch.empty(1)   # held by one local variable, as the caller of :func:`exclusive`
    return _via(t)


_ALONE = _calibrate()


def exclusive(t: torch.Tensor) -> bool:
    """Whether ``t`` (held by one local variable of the caller) is referenced by nothing
    else: no other Python reference, no view, no numpy array or DLPack capsule sharing its
    memory. Then the executor may overwrite it (buffers of a step before last); False
    whenever in doubt."""
    c = _counts(t)
    return (_ALONE is not None and c is not None and c[0] <= _ALONE[0]
            and c[1] == _ALONE[1] and c[2] == _ALONE[2])


def _at(x, i):
    """``x[i]`` for an array row, ``x`` for a scalar (compile-time choice in the kernel)."""
    return x[i] if isinstance(x, np.ndarray) else x


def _part(x, i0, i1):
    """``x[i0:i1]`` for an array row, ``x`` for a scalar (compile-time choice)."""
    return x[i0:i1] if isinstance(x, np.ndarray) else x


_kernel = kernel   # nircompile.jit: the one cached-njit decorator


if numba is not None:
    @overload(_at, inline="always")
    def _at_impl(x, i):
        if isinstance(x, types.Array):
            return lambda x, i: x[i]
        return lambda x, i: x

    @overload(_part, inline="always")
    def _part_impl(x, i0, i1):
        if isinstance(x, types.Array):
            return lambda x, i0, i1: x[i0:i1]
        return lambda x, i0, i1: x

    @_kernel
    def _lif_range(a0, a1, bias, prev, rec, beta, thr, alpha, c_prev, c_out, reset, delayed,
                   m_out, s_out, s8_out, nch, inner, e0, e1):
        """Neurons ``e0 <= e < e1`` of the flat float32 arrays of a ``[rows, inner]`` layout
        (row = b * nch + c): ``a0`` input, ``a1`` second input or None, ``prev`` previous
        membrane, ``rec`` recurrent input or None; ``beta``/``thr``/``bias``/``alpha`` (the
        last two may be None) per channel ``[nch]`` or per neuron ``[nch, inner]``; with
        ``alpha``, ``c_prev`` the previous synaptic current and ``c_out`` the new one;
        writes ``m_out``, ``s_out`` (float32 0/1) and ``s8_out`` (uint8, or None).
        ``reset``: :data:`RESET_CODES`; ``delayed``: ``reset_delay``. Each row's part is a
        slice indexed from 0 (LLVM vectorizes that loop; indices offset inside the loop it
        did not)."""
        start = e0
        while start < e1:
            row = start // inner
            base = row * inner
            i0 = start - base
            i1 = min(inner, e1 - base)
            stop = base + i1
            c = row % nch
            bc = _part(beta[c], i0, i1)
            tc = _part(thr[c], i0, i1)
            if bias is not None:
                kc = _part(bias[c], i0, i1)
            if alpha is not None:
                ac = _part(alpha[c], i0, i1)
                cp = c_prev[start:stop]
                co = c_out[start:stop]
            x0 = a0[start:stop]
            p0 = prev[start:stop]
            mo = m_out[start:stop]
            so = s_out[start:stop]
            if a1 is not None:
                x1 = a1[start:stop]
            if rec is not None:
                rr = rec[start:stop]
            if s8_out is not None:
                s8 = s8_out[start:stop]
            for j in range(stop - start):
                x = x0[j]
                if a1 is not None:
                    x = x + x1[j]
                if bias is not None:
                    x = x + _at(kc, j)
                if alpha is not None:        # Synaptic: x becomes the current c
                    x = _at(ac, j) * cp[j] + x
                    if rec is not None:
                        x = x + rr[j]
                    co[j] = x
                b = _at(bc, j)
                t = _at(tc, j)
                p = p0[j]
                r = _ONE if p > t else _ZERO
                if reset == 1:
                    m = b * ((_ONE - r) * p) + x
                else:
                    m = b * p + x
                if alpha is None and rec is not None:
                    m = m + rr[j]
                if reset == 0:
                    m = m - r * t
                elif reset == 3:
                    m = m - r * m
                s = _ONE if m > t else _ZERO
                if not delayed:
                    m = m - (s - r) * t
                mo[j] = m
                so[j] = s
                if s8_out is not None:
                    s8[j] = np.uint8(s)
            start = stop


def lif_update(a0, a1, bias, prev, rec, beta, thr, reset: str, reset_delay: bool,
               m_out, s_out, s8_out=None, inner: int = 1, alpha=None, c_prev=None,
               c_out=None) -> None:
    """Fused update of one population (see the module docstring), into ``m_out``, ``s_out``
    (and ``s8_out``; with ``alpha``, the synaptic current from ``c_prev`` into ``c_out``).
    Arrays are flat C-contiguous numpy float32 (``s8_out`` uint8) of a ``[rows, inner]``
    layout, rows = batch x ``nch`` channels (``nch = len(beta)``);
    ``beta``/``thr``/``bias``/``alpha`` ``[nch]`` or ``[nch, inner]`` (:func:`param_layout`).
    One thread: the pass is memory-bound, and splitting it over two threads made it slower
    on the 2-core machine it was measured on (the full-width detector's LIF update: 0.061
    against 0.042-0.049 s per step)."""
    _lif_range(a0, a1, bias, prev, rec, beta, thr, alpha, c_prev, c_out, RESET_CODES[reset],
               reset_delay, m_out, s_out, s8_out, beta.shape[0], inner, 0, a0.shape[0])


def param_layout(shape: tuple[int, ...], params: dict,
                 channels_last: bool = False) -> tuple[int, int, dict] | None:
    """``(nch, inner, arrays)``: the kernel layout of a population of ``shape``
    (``[B, C, ...]``) and its parameters (float32 CPU tensors or None, broadcastable to
    ``shape``); ``arrays`` holds each as numpy ``[nch]`` (one value per channel, or ``[1]``
    one for all) or ``[nch, inner]`` (per neuron; values copied, never computed). None
    when a parameter varies along the batch axis or broadcasting would change ``shape``
    (the torch operations then run).

    ``channels_last``: the arrays are in ``[B, H, W, C]`` memory order (4-D ``shape``):
    rows are pixels, ``inner = C``, and a per-channel parameter is one ``[1, C]`` row
    (``nch = 1``); with a per-neuron parameter the layout is refused (None)."""
    shape = tuple(int(d) for d in shape)
    if len(shape) < 2:
        return None
    if channels_last:
        return _nhwc_layout(shape, params)
    C = shape[1]
    inner = int(np.prod(shape[2:], dtype=np.int64))
    kinds = {}
    for k, v in params.items():
        if v is None:
            continue
        q = _full_rank(v, shape)
        if q is None:
            return None
        kinds[k] = ("scalar" if q.numel() == 1 else
                    "channel" if all(d == 1 for d in q.shape[2:]) else "neuron")
    per_channel = inner > 1 and "channel" in kinds.values()
    nch, width = (C, inner) if per_channel else (1, C * inner)
    arrays = {}
    for k, v in params.items():
        if v is None:
            arrays[k] = None
            continue
        q = v.reshape((1,) * (len(shape) - v.ndim) + tuple(v.shape))[0]
        if kinds[k] == "scalar":
            a = q.reshape(1).expand(nch)
        elif kinds[k] == "channel" and per_channel:
            a = q.reshape(C)
        else:
            a = q.expand(shape[1:]).reshape(nch, width)
        arrays[k] = np.ascontiguousarray(a.numpy())
    return nch, width, arrays


def _nhwc_layout(shape, params) -> tuple[int, int, dict] | None:
    """:func:`param_layout` of a channels-last population (``[B, H, W, C]`` memory).

    A per-channel parameter varies along the innermost axis, so a row of the kernel's
    layout holds ``K`` whole pixels (``inner = K * C``, the ``[C]`` values repeated ``K``
    times: copied, never computed), ``K`` the largest divisor of the pixel count with rows
    of at most :data:`_NHWC_ROW` values; rows of one pixel each cost the kernel a loop set-up
    per pixel (measured 2-3x the NCHW update's time on the full-width detector)."""
    if len(shape) != 4:
        return None
    B, C, H, W = shape
    views = {}
    for k, v in params.items():
        if v is None:
            continue
        q = _full_rank(v, shape)
        if q is None or q.shape[2] != 1 or q.shape[3] != 1:
            return None          # per pixel: the torch operations
        views[k] = q
    pixels = B * H * W
    if all(q.numel() == 1 for q in views.values()):
        reps = pixels            # one row: nothing varies along it
    else:
        reps = max((d for d in range(1, max(1, _NHWC_ROW // C) + 1) if pixels % d == 0),
                   default=1)
    arrays = {}
    for k, v in params.items():
        if v is None:
            arrays[k] = None
        elif views[k].numel() == 1:
            arrays[k] = np.ascontiguousarray(views[k].reshape(1).numpy())
        else:
            arrays[k] = np.ascontiguousarray(np.tile(views[k].reshape(C).numpy(), reps)[None])
    return 1, reps * C, arrays


#: the longest row (values) of a channels-last layout with per-channel parameters
_NHWC_ROW = 8192


def _full_rank(v: torch.Tensor, shape) -> torch.Tensor | None:
    """Parameter ``v`` viewed with ``len(shape)`` axes, when the kernel can read it: a
    float32 CPU tensor that broadcasts to ``shape`` without changing it and is constant
    along the batch axis; else None."""
    if v.dtype != torch.float32 or v.device.type != "cpu" or v.ndim > len(shape):
        return None
    try:     # numpy's: torch's imports sympy on first use (half a second)
        if np.broadcast_shapes(tuple(v.shape), tuple(shape)) != tuple(shape):
            return None
    except ValueError:
        return None
    q = v.reshape((1,) * (len(shape) - v.ndim) + tuple(v.shape))
    return q if q.shape[0] == 1 else None

