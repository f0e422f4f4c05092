"""Neuron update: the integer CUBA LIF update of one population over a chunk of steps,
with the numba kernels of :mod:`.lif_kernel` (the int32 kernel where :func:`.lif_kernel.fits_int32`
proves it exact, else the int64 one) or the int64 torch ops (neuron variants the numba
kernels do not implement, CUDA, no numba). Same integer operations either way: the exponent
shift, the wrap of ``u``, decays (``sign(x) * ((|x| f) >> decay_bits)``) and the clamp with the
network's bit widths (``Network.bits``)."""

from __future__ import annotations

import numpy as np
import torch

from nircompile.intsem import shift

from . import lif_kernel
from .buffers import _mat
from .synapse import PhaseOutput

NEURON_KERNELS = ("auto", "numba", "torch")
PLAIN_DIRECT = 3                    # group outputs the plain neuron kernel reads in place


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


def _dense_step(y, kh, kw, t, shp) -> torch.Tensor:
    """Step ``t`` (or the only step) of a 2-D input as a dense int64 ``shp`` tensor."""
    row = y[t if y.shape[0] > 1 else 0]
    if kh == kw == 1:
        return row.reshape(shp).to(torch.int64)
    B, H, W, C = shp
    return (row.view(B, H // kh, W // kw, kh, kw, C).permute(0, 1, 3, 2, 4, 5)
            .reshape(shp).to(torch.int64))


class NeuronUpdate:
    """:class:`.fast.FastSimulator`'s neuron update (:meth:`_update`)."""

    def _neuron_params(self) -> None:
        """Per population: thresholds, biases, decay factors, reset kind, and which neuron
        kernel its arithmetic allows (``plain``: numba; ``int32``: the int32 kernel)."""
        net, bits = self.net, self.bits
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
