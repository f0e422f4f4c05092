"""Slow, obviously correct integer reference simulator (numpy int64, NCHW).

Every synapse group is evaluated tap by tap with ``np.einsum`` on int64 (exact: no value
comes near 2**63), the neuron update follows ``docs/semantics.md`` line by line. Synaptic
events are counted the obvious way: running the synapse with all-ones weights on the
non-zero mask of its input counts, for every output, the synapses driven by a non-zero input.
Use it on tiny graphs only; :mod:`.fast` must equal it bit for bit.
"""

from __future__ import annotations

import numpy as np

from nircompile.ir import AvgPool2d, Conv2d, ConvTranspose2d, Linear, SumPool2d

from nircompile.intsem import encode_input, lif_step, shift, theta as shifted_vth
from nircompile.lowered import Group, Network

from .result import SimResult
from .schedule import lags


def conv2d(x, w, stride, padding, dilation, groups, out_hw):
    b, ci, h, wd = x.shape
    co = w.shape[0]
    kh, kw = w.shape[2:]
    ho, wo = out_hw
    xp = np.pad(x, ((0, 0), (0, 0), (padding[0], padding[0]), (padding[1], padding[1])))
    out = np.zeros((b, co, ho, wo), dtype=np.int64)
    cig, cog = ci // groups, co // groups
    for gi in range(groups):
        for m in range(kh):
            for n in range(kw):
                r0, c0 = dilation[0] * m, dilation[1] * n
                patch = xp[:, gi * cig:(gi + 1) * cig,
                           r0:r0 + stride[0] * (ho - 1) + 1:stride[0],
                           c0:c0 + stride[1] * (wo - 1) + 1:stride[1]]
                out[:, gi * cog:(gi + 1) * cog] += np.einsum(
                    "bchw,oc->bohw", patch, w[gi * cog:(gi + 1) * cog, :, m, n])
    return out


def conv_transpose2d(x, w, stride, padding, output_padding, dilation, groups, out_hw):
    b, ci, h, wd = x.shape
    cog = w.shape[1]
    co = cog * groups
    kh, kw = w.shape[2:]
    full = ((h - 1) * stride[0] + dilation[0] * (kh - 1) + 1 + output_padding[0],
            (wd - 1) * stride[1] + dilation[1] * (kw - 1) + 1 + output_padding[1])
    big = np.zeros((b, co) + full, dtype=np.int64)
    cig = ci // groups
    for gi in range(groups):
        for m in range(kh):
            for n in range(kw):
                contrib = np.einsum("bchw,cd->bdhw", x[:, gi * cig:(gi + 1) * cig],
                                    w[gi * cig:(gi + 1) * cig, :, m, n])
                r0, c0 = dilation[0] * m, dilation[1] * n
                big[:, gi * cog:(gi + 1) * cog,
                    r0:r0 + stride[0] * (h - 1) + 1:stride[0],
                    c0:c0 + stride[1] * (wd - 1) + 1:stride[1]] += contrib
    ho, wo = out_hw
    return big[:, :, padding[0]:padding[0] + ho, padding[1]:padding[1] + wo]


def sum_pool(x, k, stride, padding, out_hw):
    ones = np.ones((x.shape[1], 1) + tuple(k), dtype=np.int64)
    return conv2d(x, ones, stride, padding, (1, 1), x.shape[1], out_hw)


def synapse(g: Group, x: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Integer output ``sum_i w_i x_i`` (before the exponent) of group ``g`` on ``x``
    ``[B, *src_shape]`` int64; ``weights`` overrides the mantissas (same shape)."""
    node = g.node
    w = (g.mant() if weights is None else weights).astype(np.int64)
    if g.flatten:
        x = x.reshape(x.shape[0], -1)
    if isinstance(node, Linear):
        return x @ w.T
    if isinstance(node, Conv2d):
        return conv2d(x, w, node.stride, node.padding, node.dilation, node.groups,
                      g.out_shape[1:])
    if isinstance(node, ConvTranspose2d):
        return conv_transpose2d(x, w, node.stride, node.padding, node.output_padding,
                                node.dilation, node.groups, g.out_shape[1:])
    if isinstance(node, (SumPool2d, AvgPool2d)):
        return int(w.reshape(-1)[0]) * sum_pool(x, node.kernel_size, node.stride,
                                                node.padding, g.out_shape[1:])
    raise TypeError(node)


def events(g: Group, x: np.ndarray) -> int:
    """Synapses driven by the non-zero entries of ``x`` (all-ones weights on the mask)."""
    ones = np.ones_like(g.mant(), dtype=np.int64).reshape(np.shape(g.mant()))
    return int(synapse(g, (x != 0).astype(np.int64), ones).sum())


def simulate_reference(net: Network, x: np.ndarray, timesteps: int,
                       schedule: str = "aligned", record_vmem=None) -> SimResult:
    """Run ``net`` on frames ``x`` ``[B, *input_shape]`` (float, encoded with the Input's
    ``encoding_bits``) for ``timesteps`` frame steps with the network's bit widths
    (``net.bits``: decay resolution, ``u`` wrap and ``v`` saturation at ``state_bits``, state
    shift); see :class:`SimResult`."""
    widths = net.bits
    lag, latency, depth, steps = lags(net, schedule, timesteps)
    q = encode_input(x, net.encoding_bits, scale=net.input_scale, signed=net.input_signed)
    B = q.shape[0]
    names = list(net.pops)
    valued = net.value_outputs()
    rec = set(names if record_vmem is True else (record_vmem or [])) | set(valued.values())
    hist = {n: [] for n in names}                       # spikes per step, int64
    vmem = {n: [] for n in rec}
    state = {}
    counts = {"pops": {n: {"spikes": 0, "saturations": 0, "wraps": 0, "neuron_steps": 0}
                       for n in names},
              "groups": {g: {"events": 0, "steps_active": 0} for g in net.groups}}
    for t in range(steps):
        for n in names:
            p = net.pops[n]
            shape = (B,) + tuple(p.shape)
            if n not in state:                     # the start state (0 or LIFQuant.v_init)
                state[n] = p.start_state(B, widths)
            u, v, s_prev = state[n]
            if schedule == "pipelined" and t < p.start_offset:   # held at its start state
                hist[n].append(np.zeros(shape, np.int64))
                if n in rec:
                    vmem[n].append(np.zeros(shape, np.int64))
                continue
            a = np.zeros(shape, np.int64)
            for gname in p.groups:
                g = net.groups[gname]
                tau = t - lag[gname]
                if tau < 0:
                    continue
                src = q if g.src == net.input else hist[g.src][tau]
                ev = events(g, src)
                counts["groups"][gname]["events"] += ev
                counts["groups"][gname]["steps_active"] += int(ev > 0)
                a += shift(synapse(g, src), g.exp)
            qz = p.q
            theta = shifted_vth(p.neuron_param(qz.vth_mant), widths.state_shift)
            bias = p.neuron_param(qz.bias_mant) << int(qz.bias_exp)
            st = lif_step(u, v, s_prev, a, du=p.neuron_param(qz.du),
                          dv=p.neuron_param(qz.dv), theta=theta, bias=bias,
                          reset=p.node.reset, bias_to_u=bool(getattr(qz, "bias_to_u", False)),
                          reset_delay=bool(getattr(p.node, "reset_delay", True)),
                          widths=widths)
            u, v, s, pre_u, pre_v = st.u, st.v, st.s, st.pre_u, st.pre_v
            if n in rec:
                vmem[n].append(st.v_fire.copy())
            c = counts["pops"][n]
            c["spikes"] += int(s.sum())
            c["saturations"] += int((np.abs(pre_v) > widths.v_max).sum())
            c["wraps"] += int((pre_u != u).sum())
            c["neuron_steps"] += int(s.size)
            state[n] = (u, v, s)
            hist[n].append(s)
    res = SimResult(schedule=schedule, steps=steps, timesteps=timesteps, latency=latency,
                    depth=depth, engine="reference", output_lif=dict(net.outputs))
    res.spikes = {n: np.stack(hist[n]).astype(np.uint8) for n in names}
    vdt = np.int32 if widths.state_bits <= 32 else np.int64
    res.vmem = {n: np.stack(vmem[n]).astype(vdt) for n in rec}
    res.outputs = {o: net.as_output(o, res.vmem[l] if o in valued else res.spikes[l])
                   for o, l in net.outputs.items()}
    res.counts = counts
    return res
