"""Float reference executor: runs an IR graph for T timesteps in float32.

Semantics are exactly snnTorch's (``Leaky``, ``Synaptic``, ``RLeaky``, ``RSynaptic``),
operation for operation in float32, so an untransformed graph reproduces snnTorch's spikes
bit for bit (the update equations are in :class:`nircompile.ir.LIF`), e.g. for ``Leaky``:

* subtract: ``m = (clamp(beta, 0, 1) * m_prev + I) - r * threshold``
* zero:     ``m = clamp(beta, 0, 1) * ((1 - r) * m_prev) + I``

with ``r = (m_prev > threshold)`` and ``I`` the sum of the node's inputs in input order (plus
the folded per-channel ``bias``, when a pass set one). Spikes are ``m > threshold``.
It dispatches on node type like ``torch.fx.Interpreter``; one ``_op_<Type>`` per node type.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from .ir import LIF, Graph, Linear, Output, Readout


def _float_lif():
    """:mod:`nircompile.float_lif`, imported on first use (it imports numba: not a cost of
    every command that imports the executor)."""
    from . import float_lif
    return float_lif


def _t(a, device) -> torch.Tensor | None:
    return None if a is None else torch.as_tensor(np.asarray(a, dtype=np.float32), device=device)


@dataclass
class FloatRun:
    """Result of :func:`run_float`: arrays ``[T, B, ...]`` keyed by node name."""

    spikes: dict[str, np.ndarray] = field(default_factory=dict)   # uint8, per LIF
    mems: dict[str, np.ndarray] = field(default_factory=dict)     # float32, per recorded LIF
    outputs: dict[str, np.ndarray] = field(default_factory=dict)  # float32, per Output


class FloatExecutor:
    """Stateful executor; :meth:`reset` then :meth:`step` once per timestep.

    ``fused``: update the neurons of LIF populations (all four snnTorch kinds) with the
    fused numba kernel (:mod:`nircompile.float_lif`: the same float32 operations in the same
    order, bit for bit the torch operations' result; a NaN membrane is NaN in both, its
    sign and payload may differ) where it applies: CPU float32 contiguous tensors,
    parameters constant along the batch axis, no flush-to-zero mode, numba installed;
    everything else runs the torch operations. ``fused=False`` always runs the torch operations.
    ``spikes_uint8``: also keep the spikes of the last step as uint8 in :attr:`spikes_u8`,
    per spiking population (the LIF update's nodes: not readouts), written by the kernel in
    the same pass (converted on the torch path).

    ``channels_last``: keep 4-D activations in channels-last memory order (NHWC; the
    convolution weights too), so oneDNN convolves them without reordering to and from its
    blocked layout (about a quarter faster per step on the full-width detector on a 2-core
    AMD EPYC). The values are the same model's in float32, but a convolution sums its terms
    in another order than the NCHW kernels: a membrane within float32 rounding of its
    threshold may spike in one order and not the other, so this is not bit for bit
    snnTorch's default (NCHW) forward. For graphs no snnTorch model has, such as the
    calibrated fold of a GroupNorm model.

    The fused update writes a population's membrane (and synaptic current) into its buffer
    of the step before last and its spikes into those of the last step when nothing outside
    the executor references them any more (no Python reference, view, numpy array or DLPack
    capsule: :func:`nircompile.float_lif.exclusive`), else into new tensors: values a
    caller keeps never change. In NCHW memory with one sample, the spikes of a population
    that a Concat reads (non-recurrent; the first Concat that reads it) are written straight
    into their channels of that Concat's output, which then copies only its other inputs
    (:meth:`_op_Concat`): the same values as ``torch.cat``, without the copy. That output is
    recycled the same way.
    """

    def __init__(self, graph: Graph, device: str = "cpu", fused: bool = True,
                 spikes_uint8: bool = False, channels_last: bool = False):
        self.graph, self.device = graph, torch.device(device)
        self.channels_last = bool(channels_last)
        self.fused = (bool(fused) and self.device.type == "cpu"
                      and _float_lif().available())
        self.spikes_uint8 = bool(spikes_uint8)
        self.spikes_u8: dict[str, torch.Tensor] = {}
        self._layouts: dict = {}     # (node, shape) -> fused kernel layout, or None
        self._spare: dict[str, torch.Tensor] = {}  # per LIF: the membrane before last
        self._spare_c: dict[str, torch.Tensor] = {}  # and the synaptic current before last
        self._fuse_now = False
        self.order = graph.topo_order()
        self.ins = {n: graph.inputs(n) for n in self.order}
        self.nodes = {n: graph.node(n) for n in self.order}
        #: LIF -> (Concat, first channel) whose output its spikes are written into
        self._into = {} if self.channels_last else _concat_slots(graph, self.order)
        self._cat_prev: dict[str, torch.Tensor] = {}   # per Concat: its output of last step
        self._cat_now: dict[str, torch.Tensor] = {}    # per Concat: this step's output
        self.params: dict[str, dict[str, torch.Tensor]] = {}
        for name, node in self.nodes.items():
            self.params[name] = {k: _t(v, self.device) for k, v in node.arrays().items()}
            w = self.params[name].get("weight")
            if self.channels_last and w is not None and w.ndim == 4:
                self.params[name]["weight"] = w.contiguous(memory_format=torch.channels_last)
        self.rec_params = {n: {k: _t(v, self.device) for k, v in node.recurrent.arrays().items()}
                           for n, node in self.nodes.items()
                           if isinstance(node, LIF) and node.recurrent is not None}
        self.mem: dict[str, torch.Tensor] = {}
        self.syn: dict[str, torch.Tensor] = {}   # synaptic current of Synaptic populations
        self.spk: dict[str, torch.Tensor] = {}   # last spikes of recurrent populations
        self.u_in: dict[str, torch.Tensor] = {}  # the current u of Synaptic/recurrent LIFs
        self.delay_buf: dict[str, list] = {}     # Delay nodes: their last ``steps`` inputs
        self.readout_value: dict[str, torch.Tensor] = {}

    def reset(self) -> None:
        self.mem, self.syn, self.spk, self.u_in, self.delay_buf = {}, {}, {}, {}, {}
        self.readout_value, self.spikes_u8, self._spare, self._spare_c = {}, {}, {}, {}
        self._cat_prev, self._cat_now = {}, {}

    @torch.no_grad()
    def step(self, x: torch.Tensor, keep: set[str] | None = None) -> dict[str, torch.Tensor]:
        """Advance one timestep on frame ``x``; returns values of the nodes in ``keep``
        (default: every LIF and Output)."""
        vals: dict[str, torch.Tensor] = {}
        self._fuse_now = self.fused and not _float_lif().flushes_denormals()
        self._cat_prev.update(self._cat_now)
        self._cat_now = {}
        consumers_left = {n: 0 for n in self.order}
        for n in self.order:
            for i in self.ins[n]:
                consumers_left[i] += 1
        out = {}
        for n in self.order:
            node = self.nodes[n]
            args = [vals[i] for i in self.ins[n]]
            v = getattr(self, f"_op_{node.op}")(n, node, args, x)
            vals[n] = v
            if (keep is None and isinstance(node, (LIF, Output))) or (keep and n in keep):
                out[n] = v
            for i in self.ins[n]:  # free intermediates as soon as they are consumed
                consumers_left[i] -= 1
                if consumers_left[i] == 0 and i not in out:
                    vals.pop(i, None)
        return out

    # one method per node type ------------------------------------------------------------
    def _op_Input(self, n, node, args, x):
        if node.scale != 1:          # a power of two (``scale-input``): exact
            x = x / float(node.scale)
        if self.channels_last and x.ndim == 4:
            return x.contiguous(memory_format=torch.channels_last)
        return x

    def _op_Output(self, n, node, args, x):
        (src,) = self.ins[n]
        v = self.readout_value[src] if isinstance(self.nodes[src], Readout) else args[0]
        # (a readout's value is its input, not its spikes)
        if node.shape is not None:   # the model's reshape of its source's values
            v = v.reshape((v.shape[0],) + tuple(int(d) for d in node.shape))
        return v

    def _op_Conv2d(self, n, node, args, x):
        p = self.params[n]
        return F.conv2d(args[0], p["weight"], p.get("bias"), node.stride, node.padding,
                        node.dilation, node.groups)

    def _op_ConvTranspose2d(self, n, node, args, x):
        p = self.params[n]
        return F.conv_transpose2d(args[0], p["weight"], p.get("bias"), node.stride,
                                  node.padding, node.output_padding, node.groups, node.dilation)

    def _op_Linear(self, n, node, args, x):
        p = self.params[n]
        op = node.float_op
        if op == "linear":
            return F.linear(args[0], p["weight"], p.get("bias"))
        if "operand" not in p:   # the source's matrix, row-major as it held it
            p["operand"] = einsum_operand(op, p["weight"]).contiguous()
        if op == "matmul":   # x @ M; addmm(b, x, M) with a bias: F.linear of M's transpose
            return F.linear(args[0], p["operand"].t(), p.get("bias"))
        eq = op.split(" ", 1)[1]
        xin = args[0]
        xs = einsum_parts(eq)[0]
        signal = "." not in xs and xin.dim() == len(xs) + 1 and xin.shape[2] == 1
        if signal:   # a (C, 1, L) signal is torch's (B, C, L): the same memory
            xin = xin.squeeze(2)
        y = torch.einsum(eq, *einsum_order(eq, xin, p["operand"]))
        y = y.unsqueeze(2) if signal else y
        return y if p.get("bias") is None else y + p["bias"]

    def _op_Flatten(self, n, node, args, x):
        return args[0].flatten(1)

    def _op_AvgPool2d(self, n, node, args, x):
        return F.avg_pool2d(args[0], node.kernel_size, node.stride, node.padding)

    def _op_SumPool2d(self, n, node, args, x):
        return F.avg_pool2d(args[0], node.kernel_size, node.stride, node.padding,
                            divisor_override=1)

    def _op_MembraneOutput(self, n, node, args, x):
        return self.mem[self.ins[n][0]]

    def _op_LPPool2d(self, n, node, args, x):
        return F.lp_pool2d(args[0], float(node.norm_type), node.kernel_size, node.stride)

    def _op_AdaptiveAvgPool2d(self, n, node, args, x):
        return F.adaptive_avg_pool2d(args[0], node.output_size)

    def _op_MaxPool2d(self, n, node, args, x):
        return F.max_pool2d(args[0], node.kernel_size, node.stride, node.padding)

    def _op_AddConstant(self, n, node, args, x):
        return args[0] + self.params[n]["value"]

    def _op_Relay(self, n, node, args, x):
        return self._op_LIF(n, node, args, x)

    @staticmethod
    def _current(p, args):
        """Sum of the synaptic inputs (in order) plus the neuron's bias, if any."""
        cur = args[0]
        for a in args[1:]:
            cur = cur + a
        if p.get("bias") is not None:
            cur = cur + p["bias"]
        return cur

    def _op_Readout(self, n, node, args, x):
        p = self.params[n]
        cur = self._current(p, args)
        prev = self.mem.get(n)
        self.mem[n] = cur if prev is None else prev + cur
        self.readout_value[n] = cur
        return torch.zeros_like(cur)

    def _op_LeakyReadout(self, n, node, args, x):
        p = self.params[n]
        cur = self._current(p, args)
        self.readout_value[n] = cur
        if node.alpha is not None:     # a current memory (snnTorch Synaptic, NIR CubaLI): the
            c = self.syn.get(n)        # operations of the LIF's alpha path, in their order
            c = p["alpha"].clamp(0, 1) * (_start(p.get("syn_init"), cur) if c is None
                                          else c) + cur
            self.syn[n] = self.u_in[n] = c
            cur = c
        prev = self.mem.get(n)
        if prev is None and p.get("mem_init") is not None:
            prev = _start(p["mem_init"], cur)   # a start state (a reset-free LIF's)
        self.mem[n] = cur if prev is None else p["beta"].clamp(0, 1) * prev + cur
        return torch.zeros_like(cur)

    def _op_Scale(self, n, node, args, x):
        return args[0] * self.params[n]["value"]

    def _op_IndexMap(self, n, node, args, x):
        idx = torch.as_tensor(node.index.reshape(-1), device=args[0].device)
        v = args[0].flatten(1).index_select(1, idx)
        return v.reshape((v.shape[0],) + tuple(node.index.shape))

    def _op_Interpolate(self, n, node, args, x):
        return node.apply(args[0])

    def _op_Upsample(self, n, node, args, x):
        return F.interpolate(args[0], scale_factor=node.scale, mode="nearest")

    def _op_BatchNorm2d(self, n, node, args, x):
        p = self.params[n]
        return F.batch_norm(args[0], p["mean"], p["var"], p["weight"], p["bias"], False, 0.0,
                            node.eps)

    def _op_GroupNorm(self, n, node, args, x):
        p = self.params[n]
        return F.group_norm(args[0], node.num_groups, p["weight"], p["bias"], node.eps)

    def _op_Concat(self, n, node, args, x):
        buf = self._cat_now.pop(n, None)
        if buf is None:
            return torch.cat(args, dim=1)
        c0 = 0
        for a in args:          # inputs not written in place: copied into their channels
            part = buf[:, c0:c0 + a.shape[1]]
            if not (a.data_ptr() == part.data_ptr() and a.shape == part.shape
                    and a.stride() == part.stride()):
                part.copy_(a)
            c0 += a.shape[1]
        self._cat_prev[n] = buf
        return buf

    def _cat_slice(self, n: str, like: torch.Tensor) -> torch.Tensor | None:
        """LIF ``n``'s spikes buffer in this step's output of the Concat that reads it, or
        None (it has none, or its channels there would not be C-contiguous like ``like``)."""
        slot = self._into.get(n)
        if slot is None or like.dim() < 2 or not like.is_contiguous():
            return None
        cat, c0, total = slot
        buf = self._cat_now.get(cat)
        if buf is None:
            shape = (like.shape[0], total) + tuple(like.shape[2:])
            old = self._cat_prev.pop(cat, None)
            buf = (old if old is not None and tuple(old.shape) == shape
                   and old.dtype == like.dtype and old.is_contiguous()
                   and _float_lif().exclusive(old) else
                   torch.empty(shape, dtype=like.dtype, device=like.device))
            del old
            self._cat_now[cat] = buf
        part = buf[:, c0:c0 + like.shape[1]]
        return part if part.is_contiguous() and part.shape == like.shape else None

    def _op_Add(self, n, node, args, x):
        v = args[0]
        for a in args[1:]:
            v = v + a
        return v

    def _op_Delay(self, n, node, args, x):
        buf = self.delay_buf.setdefault(n, [])
        buf.append(args[0])
        if len(buf) > node.steps:
            return buf.pop(0)
        return torch.zeros_like(args[0])

    def _op_LIF(self, n, node, args, x):
        s = self._lif_fused(n, node, args) if self._fuse_now else None
        if s is None:
            s = self._lif_torch(n, node, args)
            if self.spikes_uint8:
                self.spikes_u8[n] = s.to(torch.uint8)
        return s

    def _lif_torch(self, n, node, args):
        p = self.params[n]
        cur = self._current(p, args)
        beta, thr = p["beta"].clamp(0, 1), p["threshold"]
        prev = self.mem.get(n)
        if prev is None:
            prev = _start(p.get("mem_init"), cur)
        reset = (prev > thr).to(cur.dtype)
        rec = self._recurrent(n, node, cur)
        if node.alpha is not None:           # Synaptic / RSynaptic: current state c
            alpha = p["alpha"].clamp(0, 1)
            c = self.syn.get(n)
            c = alpha * (_start(p.get("syn_init"), cur) if c is None else c) + cur
            if rec is not None:
                c = c + rec
            self.syn[n] = self.u_in[n] = c
            if node.reset == "subtract":
                m = beta * prev + c - reset * thr
            elif node.reset == "zero":       # NIR CubaLIF / Lava: v resets, c does not
                m = beta * ((1 - reset) * prev) + c
            elif node.reset == "none":       # snnTorch reset_mechanism="none"
                m = beta * prev + c
            else:                            # snnTorch's Synaptic zero reset: m - r * m
                m = beta * prev + c
                m = m - reset * m
        else:
            if node.reset == "zero":
                m = beta * ((1 - reset) * prev) + cur
            else:
                m = beta * prev + cur
            if rec is not None:
                m = m + rec
                self.u_in[n] = cur + rec
            if node.reset == "subtract":
                m = m - reset * thr
            elif node.reset == "refractory":  # snnTorch's RLeaky zero reset: base - r * base
                m = m - reset * m
        s = (m > thr).to(cur.dtype)
        if not node.reset_delay:             # snnTorch's immediate reset, no double reset
            m = m - (s - reset) * thr
        self.mem[n] = m
        self.spk[n] = s
        return s

    def _lif_fused(self, n, node, args):
        """The update of :meth:`_lif_torch` by the fused kernel, or
        None where the kernel does not apply (the caller then runs the torch operations)."""
        shape = args[0].shape
        order = _order(args[0], shape)
        prev = self.mem.get(n)
        if order is None or not all(_order(a, shape) == order for a in args) or (
                prev is not None and _order(prev, shape) != order):
            return None
        syn = node.alpha is not None
        c_prev = self.syn.get(n) if syn else None
        if c_prev is not None and _order(c_prev, shape) != order:
            return None
        key = (n, tuple(shape), order)
        if key not in self._layouts:
            p = self.params[n]
            self._layouts[key] = _float_lif().param_layout(
                shape, {"beta": p["beta"].clamp(0, 1), "thr": p["threshold"],
                        "bias": p.get("bias"),
                        "alpha": p["alpha"].clamp(0, 1) if syn else None},
                channels_last=order == "nhwc")
        lay = self._layouts[key]
        if lay is None:
            return None
        nch, inner, arr = lay
        rec, bias = None, arr["bias"]
        if node.recurrent is not None:    # R[t] by torch, as the torch path
            rec = self._recurrent(n, node, args[0])
            if _order(rec, shape) != order:
                return None
        if rec is not None and not syn:   # u = I + R by torch: the current summed there
            cur = self._current(self.params[n], args)
            self.u_in[n] = cur + rec
            a0, a1, bias = cur, None, None
        elif len(args) > 2:               # the first sums by torch, in input order
            a0 = args[0]
            for a in args[1:]:
                a0 = a0 + a
            a1 = None
        else:
            a0, a1 = args[0], (args[1] if len(args) == 2 else None)
        if prev is None:
            prev = _start(self.params[n].get("mem_init"), a0)
        # outputs into this population's own buffers of earlier steps when nothing else
        # holds them (fresh memory costs a page fault per 4 KiB, several times the update)
        m = _recycled(self._spare, n, a0)
        s = self._cat_slice(n, a0) if n in self._into else None
        in_cat = s is not None
        if not in_cat:
            s = _recycled(self.spk, n, a0)
        s8 = (_recycled(self.spikes_u8, n, a0, torch.uint8) if self.spikes_uint8
              else None)
        c = None
        if syn:
            c_prev = _start(self.params[n].get("syn_init"), a0) if c_prev is None else c_prev
            c = _recycled(self._spare_c, n, a0)
        flat = _flat_nhwc if order == "nhwc" else _flat
        _float_lif().lif_update(flat(a0), flat(a1), bias, flat(prev), flat(rec), arr["beta"],
                             arr["thr"], node.reset, bool(node.reset_delay), flat(m), flat(s),
                             flat(s8), inner=inner, alpha=arr["alpha"], c_prev=flat(c_prev),
                             c_out=flat(c))
        self._spare[n] = prev
        self.mem[n] = m
        if in_cat:       # the Concat's output is recycled as a whole
            self.spk.pop(n, None)
        else:
            self.spk[n] = s
        if syn:
            self._spare_c[n] = c_prev
            self.syn[n] = self.u_in[n] = c
        if s8 is not None:
            self.spikes_u8[n] = s8
        return s

    def _recurrent(self, n, node, cur):
        """``recurrent(s[t-1])`` (float32, as snnTorch's ``self.recurrent(self.spk)``)."""
        rec = node.recurrent
        if rec is None:
            return None
        s = self.spk.get(n)
        if s is None:
            s = torch.zeros_like(cur)
        w = self.rec_params[n]
        if isinstance(rec, Linear):
            return F.linear(s, w["weight"], w.get("bias"))
        return F.conv2d(s, w["weight"], w.get("bias"), rec.stride, rec.padding, rec.dilation,
                        rec.groups)


def _concat_slots(graph: Graph, order: list[str]) -> dict[str, tuple[str, int, int]]:
    """``{LIF: (Concat, its first channel there, the Concat's channels)}``: the spiking,
    non-recurrent populations whose spikes a Concat reads (once; the first such Concat in
    ``order``), which :class:`FloatExecutor` writes into that Concat's output."""
    from nircompile.ir import Concat
    out: dict[str, tuple[str, int, int]] = {}
    if not any(isinstance(graph.node(c), Concat) for c in order):
        return out
    shapes = graph.infer_shapes()
    for c in order:
        if not isinstance(graph.node(c), Concat):
            continue
        ins = graph.inputs(c)
        total = sum(int(shapes[i][0]) for i in ins)
        c0 = 0
        for i in ins:
            node = graph.node(i)
            if (type(node) is LIF and node.recurrent is None and ins.count(i) == 1
                    and i not in out):
                out[i] = (c, c0, total)
            c0 += int(shapes[i][0])
    return out


def einsum_parts(eq: str) -> tuple[str, str, str, int]:
    """``(x's subscripts, the weight's, the output's, the weight's operand index)`` of an
    einsum equation of one tensor and a 2-d weight (:class:`~.ir.Linear` ``float_op``): the
    weight is the operand of two letters without the output's first (batch) one."""
    lhs, out = eq.replace(" ", "").split("->")
    a, b = lhs.split(",")
    k = 1 if (len(b) == 2 and "." not in b and out[:1] not in b) else 0
    return (a, b, out, 1) if k == 1 else (b, a, out, 0)


def einsum_operand(op: str, weight: torch.Tensor) -> torch.Tensor:
    """The source's matrix of a Linear's ``float_op`` from its ``(N_out, N_in)`` weight:
    ``weight.T`` for ``matmul`` and an einsum whose weight subscripts put the contracted
    (input) axis first, else ``weight``."""
    if op == "matmul":
        return weight.t()
    _, w, out, _ = einsum_parts(op.split(" ", 1)[1])
    return weight.t() if w[0] not in out else weight


def einsum_order(eq: str, x, operand) -> tuple:
    return (x, operand) if einsum_parts(eq)[3] == 1 else (operand, x)


def _start(init: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    """A LIF state at the first step: zeros shaped (and laid out in memory) like ``like``,
    filled with ``init`` (``LIF.mem_init`` / ``syn_init``, broadcast) when it is set."""
    z = torch.zeros_like(like)
    if init is not None:
        z.copy_(init.to(z.dtype).expand_as(z))
    return z


def _recycled(store: dict, n: str, like: torch.Tensor, dtype=torch.float32) -> torch.Tensor:
    """``store[n]`` (removed from ``store``) to be overwritten, when it matches ``like``'s
    shape, memory order and ``dtype`` and nothing else references it
    (:func:`float_lif.exclusive`); else a new tensor in ``like``'s memory order."""
    t = store.pop(n, None)
    if (t is not None and t.dtype == dtype and t.shape == like.shape
            and t.stride() == like.stride() and _float_lif().exclusive(t)):
        return t
    return torch.empty_like(like, dtype=dtype)


def _order(t: torch.Tensor, shape) -> str | None:
    """How the fused kernel reads ``t``, a float32 CPU tensor of ``shape`` that autograd
    does not track: ``"nchw"`` (C-contiguous), ``"nhwc"`` (a 4-D channels-last tensor that
    is not also C-contiguous), or None (another layout: the torch operations run)."""
    if not (t.dtype == torch.float32 and t.device.type == "cpu" and not t.requires_grad
            and tuple(t.shape) == tuple(shape) and t.numel() > 0 and t.ndim >= 2):
        return None
    if t.is_contiguous():
        return "nchw"
    if t.ndim == 4 and t.is_contiguous(memory_format=torch.channels_last):
        return "nhwc"
    return None


def _flat(t):
    """The memory of C-contiguous ``t`` as a flat numpy array (a view), or None."""
    return None if t is None else t.reshape(-1).numpy()


def _flat_nhwc(t):
    """The memory of channels-last ``t`` ``[B, C, H, W]`` as a flat numpy array in its
    ``[B, H, W, C]`` order (a view), or None."""
    return None if t is None else t.permute(0, 2, 3, 1).reshape(-1).numpy()


def as_batch(x: np.ndarray | torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
    """Frame(s) as a float32 ``[B, *shape]`` tensor (accepts ``shape`` or ``[B, *shape]``,
    or frames of the same per-sample size in the model's own layout: a 1-d signal model's
    ``[B, C, L]`` frames are the graph's ``[B, C, 1, L]``, see :func:`frames_view`)."""
    t = torch.as_tensor(np.asarray(x, dtype=np.float32))
    return torch.as_tensor(frames_view(t.numpy(), shape))


def frames_view(x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``x`` as ``[B, *shape]``: a single frame gets a batch axis; frames ``[B, *s]`` whose
    per-sample size equals ``prod(shape)`` and differ from ``shape`` only by axes of size 1
    (a 1-d signal ``(C, L)`` traced as ``(C, 1, L)``) are viewed as ``[B, *shape]`` (C order,
    values unchanged). Anything else is returned unchanged (the caller's shape check
    names it)."""
    shape = tuple(int(s) for s in shape)
    if tuple(x.shape) == shape:
        return x[None]
    if tuple(x.shape[1:]) == shape:
        return x
    squeeze = tuple(s for s in shape if s != 1)
    for lead in (0, 1):  # a single frame, or a batch of frames
        per = tuple(x.shape[lead:])
        if tuple(s for s in per if s != 1) == squeeze and int(np.prod(per)) == int(
                np.prod(shape)):
            return x.reshape(((1,) if lead == 0 else (x.shape[0],)) + shape)
    return x


#: how a traced time loop reads its step's frame, by ``graph.meta["time_loop"]["time_index"]``:
#: the axis of the sequence the step indexes
_STEP_AXIS = {"x[step]": 0, "x[:, step]": 1}


def step_inputs(graph: Graph, xt: torch.Tensor, timesteps: int):
    """The input tensor of each step ``t``, a function of ``t``: ``xt`` itself, or, where
    the model's traced loop reads its input by the step (``x[step]``, ``x[:, step]``),
    that step's view of ``xt`` repeated along the time axis, the same memory layout
    (offset and strides) the model's own forward reads from the repeated frame. torch's
    kernels pick their paths by layout (a GEMM by the alignment of the view, batch_norm by
    contiguity), and their float32 results differ in the last bit between paths."""
    loop = graph.meta.get("time_loop") or {}
    axis = _STEP_AXIS.get(loop.get("time_index")) if isinstance(loop, dict) else None
    if axis is None or timesteps < 2:
        return lambda t: xt
    reps = [1] * (xt.dim() + 1)
    # as long as the loop the model runs (its strides: a batch-first sequence's batch
    # stride is its length), at least the steps asked for
    reps[axis] = max(timesteps, int(loop.get("steps") or 0))
    seq = xt.unsqueeze(axis).repeat(*reps)
    return lambda t: seq.select(axis, t)


def run_float(graph: Graph, x, timesteps: int, record_mem: list[str] | None = None,
              device: str = "cpu", progress=None) -> FloatRun:
    """Run ``graph`` for ``timesteps`` steps on the frame ``x`` (same frame every step).

    Returns every LIF's spikes and every Output's values as ``[T, B, ...]`` arrays, and the
    membranes of the LIFs named in ``record_mem``. ``progress``: optional callable per step.
    """
    (inp,) = [graph.node(n) for n in graph.input_names()]
    ex = FloatExecutor(graph, device, spikes_uint8=True)
    xt = as_batch(x, inp.shape).to(ex.device)
    lifs = graph.lif_names()
    outs = graph.output_names()
    record_mem = list(record_mem or [])
    run = FloatRun()
    # spikes are 0/1: stored as uint8 step by step (a float32 history of the full-width
    # detector would take 2.9 GB per run)
    spikes: dict[str, np.ndarray] = {}
    outputs = {n: [] for n in outs}
    mems = {n: [] for n in record_mem}
    frame = step_inputs(graph, xt, timesteps)
    for t in range(timesteps):
        vals = ex.step(frame(t))
        for n in lifs:
            u8 = ex.spikes_u8.get(n)   # readouts (no spikes) have none: their zeros
            u8 = (vals[n].to(torch.uint8) if u8 is None else u8).cpu().numpy()
            if n not in spikes:
                spikes[n] = np.empty((timesteps,) + u8.shape, np.uint8)
            spikes[n][t] = u8
            del u8
        for n in outs:
            outputs[n].append(vals[n].cpu())
        for n in record_mem:
            mems[n].append(ex.mem[n].cpu())
        del vals   # this step's buffers may then be reused by the step after next
        if progress is not None:
            progress()
    run.spikes = spikes
    run.outputs = {n: torch.stack(outputs[n]).numpy() for n in outs}
    run.mems = {n: torch.stack(mems[n]).numpy() for n in record_mem}
    return run
