"""``--target onnx``: one timestep of the quantized integer network as ``OUTDIR/model.onnx``.

The model computes exactly the integer semantics of ``docs/semantics.md`` (the ``aligned``
schedule of ``loihi2-sim``), with integer ONNX operators only, and is checked by
``onnx.checker``. Its interface (``B`` is a free batch dimension):

* input ``input_q`` (uint8 ``[B, *input_shape]``): the graded input spikes
  ``clip(rint(x / s * (2**b - 1)), 0, 2**b - 1)`` with ``b = Input.encoding_bits`` (<= 8)
  and ``s = Input.scale`` (1 for frames in [0, 1]); ``nircompile.intsem.encode_input(x, b,
  numpy.uint8, s)`` computes it. A signed Input (frames with negative values) takes int32
  ``clip(..., -(2**b - 1), 2**b - 1)`` (``encode_input(x, b, numpy.int32, s, True)``);
  its synapses sum the positive and the negative part apart (uint8 each) and subtract;
* per population ``P`` (LIF name), state inputs ``P:u``, ``P:v`` (int32, the current and
  voltage of ``state_bits`` bits, 24 for the loihi2 profile) and ``P:s`` (uint8, the spikes
  of the previous step), and the same three as outputs ``P:u_next``, ``P:v_next``,
  ``P:s_next``; start from zeros and feed the outputs back. A population with a start state
  (``LIFQuant.v_init`` / ``u_init``: a NIR neuron with ``v_reset != 0``) starts from the
  arrays ``P:u``, ``P:v``, ``P:s`` of ``OUTDIR/start_state.npz`` instead (:func:`start_state`,
  ``[1, *shape]``, broadcast over ``B``; ``P:s`` there is the first step's reset flag
  ``v_init > theta``); a population absent from it starts from zeros;
* per graph Output ``O``, an output ``O`` (uint8 spikes of the population it reads; for a
  non-spiking readout population or a membrane output, the int32 pre-reset ``v``, see
  ``loihi2_sim.output_values``).

Operators: ``ConvInteger`` (uint8 spikes x the int8 mantissas held as uint8 ``w + 128`` with
weight zero point 128: onnxruntime's uint8 x int8 kernel saturates in int16 on CPUs without
AVX-512 VNNI, its uint8 x uint8 kernel is exact on every CPU; also the pools, as depthwise
convolutions with the constant tap, and the transposed convolutions, as a convolution of the
zero-stuffed input with the flipped kernel), ``MatMulInteger``, int64 ``Mul``/``Add``/``Sub``,
``Div`` (exact or on non-negative values), ``Mod`` (floor modulo for the arithmetic right shift
and the 24-bit wrap), ``Abs``/``Sign`` (decay rounds toward zero), ``Max``/``Min`` (saturation),
``Greater``/``Where``/``Cast``, ``Pad``/``Reshape``/``Slice``/``Flatten``.

Bit widths: those the network was quantized for (``Network.bits``, from ``--profile``): the
decay resolution, the wrap and saturation at ``state_bits`` and the state shift are constants
of the model. ``ConvInteger``/``MatMulInteger`` take int8 mantissas and int32 state holds the
state, so ``weight_bits <= 8`` and ``state_bits <= 32`` (else a clear error).
"""

from __future__ import annotations

import numpy as np

from nircompile.errors import UserError
from nircompile.geometry import transpose_to_conv_weight
from nircompile.intsem import (LOIHI2, BitWidths, current_factor, input_levels,
                               theta as shifted_vth, voltage_factor)
from nircompile.target_contract import Needs, Target

OPSET = 17



def _frame(net) -> str:
    """The frame as the encoding reads it: ``x`` or ``x / scale`` (the Input's scale)."""
    s = net.input_scale
    return "x" if s == 1 else f"x / {s:g}"

def _onnx():
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError as exc:  # pragma: no cover - onnx is a hard dependency
        from nircompile.errors import MissingDependency
        raise MissingDependency("the onnx target needs onnx: pip install 'onnx>=1.16'") from exc
    return onnx, TensorProto, helper, numpy_helper


class _Builder:
    def __init__(self, widths: BitWidths = LOIHI2):
        self.onnx, self.TP, self.h, self.nh = _onnx()
        self.widths = widths
        self.nodes, self.inits, self.inputs, self.outputs = [], [], [], []
        self._k = 0
        self._consts: dict = {}

    def name(self, base: str) -> str:
        self._k += 1
        return f"{base}#{self._k}"

    def const(self, value, dtype, base="c") -> str:
        a = np.asarray(value, dtype=dtype)
        key = (a.dtype.str, a.shape, a.tobytes())
        if key in self._consts:
            return self._consts[key]
        n = self.name(base)
        self.inits.append(self.nh.from_array(a, n))
        self._consts[key] = n
        return n

    def op(self, op_type: str, ins: list[str], base: str = None, **attrs) -> str:
        out = self.name(base or op_type)
        self.nodes.append(self.h.make_node(op_type, ins, [out], name=out, **attrs))
        return out

    def op_to(self, op_type: str, ins: list[str], out: str, **attrs) -> str:
        self.nodes.append(self.h.make_node(op_type, ins, [out], name=out, **attrs))
        return out

    def i64(self, x):
        return self.op("Cast", [x], to=self.TP.INT64)

    def shift_node(self, x: str, e: int) -> str:
        """``x << e`` (e >= 0) or floor ``x >> -e`` on int64."""
        if e == 0:
            return x
        if e > 0:
            return self.op("Mul", [x, self.const(2 ** e, np.int64)])
        k = self.const(2 ** (-e), np.int64)
        m = self.op("Mod", [x, k], fmod=0)            # in [0, 2**-e): floor remainder
        return self.op("Div", [self.op("Sub", [x, m]), k])  # exact division

    def decay_node(self, x: str, f) -> str:
        """:func:`nircompile.intsem.decay` on int64: ``sign(x) * ((|x| * f) >> decay_bits)``
        (``f``: int, or per channel)."""
        ab = self.op("Mul", [self.op("Abs", [x]), self.const(f, np.int64)])
        q = self.op("Div", [ab, self.const(self.widths.decay_one, np.int64)])  # >= 0: floor
        return self.op("Mul", [q, self.op("Sign", [x])])


def _pads(top_left, bottom_right):
    return [int(top_left[0]), int(top_left[1]), int(bottom_right[0]), int(bottom_right[1])]


def _synapse(b: _Builder, grp, x: str, signed: bool = False) -> str:
    """int64 ``shift(sum_i w_i x_i, e)`` of synapse group ``grp`` on uint8 tensor ``x``;
    ``signed``: ``x`` is the int32 signed graded input, summed as its positive part's sum
    less its negative part's (each uint8), before the shift (exact)."""
    if signed:
        pos = b.op("Cast", [b.op("Max", [x, b.const(0, np.int32, "zero32")])],
                   to=b.TP.UINT8)
        neg = b.op("Cast", [b.op("Max", [b.op("Neg", [x]), b.const(0, np.int32, "zero32")])],
                   to=b.TP.UINT8)
        acc = b.op("Sub", [b.i64(_sum(b, grp, pos)), b.i64(_sum(b, grp, neg))])
        return b.shift_node(acc, int(grp.node.weight_exp))
    return b.shift_node(b.i64(_sum(b, grp, x)), int(grp.node.weight_exp))


def _weights(b: _Builder, w: np.ndarray, base: str) -> list[str]:
    """The weight and weight zero-point inputs of ``ConvInteger``/``MatMulInteger`` for int8
    mantissas ``w``: uint8 ``w + 128`` with zero point 128, so that onnxruntime runs its
    uint8 x uint8 kernel. Its uint8 x int8 kernel on CPUs without AVX-512 VNNI (AVX2's
    ``vpmaddubsw``) adds pairs of products in int16 with saturation: a multi-bit input frame
    (255 * 127 * 2 > 32767) came out wrong there. The uint8 x uint8 kernel widens to int16
    before multiplying: exact on every CPU."""
    wu = (np.asarray(w, np.int16) + 128).astype(np.uint8)
    return [b.const(wu, np.uint8, base), "", b.const(128, np.uint8, "w_zero_point")]


def _sum(b: _Builder, grp, x: str) -> str:
    """int32 ``sum_i w_i x_i`` of synapse group ``grp`` on uint8 tensor ``x``."""
    from nircompile.ir import AvgPool2d, Conv2d, ConvTranspose2d, Linear, SumPool2d
    node = grp.node
    w = np.asarray(node.weight_mant).astype(np.int8)
    if isinstance(node, Linear):
        if grp.flatten:
            x = b.op("Flatten", [x], axis=1)
        acc = b.op("MatMulInteger", [x, *_weights(b, np.ascontiguousarray(w.T),
                                                    f"{grp.name}.wT")], base=grp.name)
    elif isinstance(node, Conv2d):
        acc = b.op("ConvInteger", [x, *_weights(b, w, f"{grp.name}.w")], base=grp.name,
                   strides=list(node.stride), dilations=list(node.dilation),
                   pads=_pads(node.padding, node.padding), group=int(node.groups))
    elif isinstance(node, (SumPool2d, AvgPool2d)):
        c = grp.in_shape[0]
        tap = int(w.reshape(-1)[0])
        wk = np.full((c, 1) + tuple(node.kernel_size), tap, np.int8)
        acc = b.op("ConvInteger", [x, *_weights(b, wk, f"{grp.name}.w")], base=grp.name,
                   strides=list(node.stride), pads=_pads(node.padding, node.padding), group=c)
    elif isinstance(node, ConvTranspose2d):
        acc = _conv_transpose(b, grp, node, w, x)
    else:  # pragma: no cover - build_network only makes these groups
        raise UserError(f"ONNX export: {grp.name} ({node.op}) has no integer form")
    return acc


def _conv_transpose(b: _Builder, grp, node, w: np.ndarray, x: str) -> str:
    """Exact integer transposed convolution: zero-stuff the input by the stride, pad by
    ``d*(k-1) - p`` (+ output_padding at the end), correlate with the flipped, transposed
    kernel (``ConvInteger`` with the same dilation)."""
    c, h, wd = grp.in_shape
    s, d, p, op = node.stride, node.dilation, node.padding, node.output_padding
    kh, kw = w.shape[2:]
    if s != (1, 1):
        # [B,C,H,W] -> [B,C,H,1,W,1] -> pad to [B,C,H,s0,W,s1] -> [B,C,H*s0,W*s1] -> crop
        r = b.op("Reshape", [x, b.const([0, c, h, 1, wd, 1], np.int64)])
        r = b.op("Pad", [r, b.const([0, 0, 0, 0, 0, 0, 0, 0, 0, s[0] - 1, 0, s[1] - 1],
                                    np.int64)])
        r = b.op("Reshape", [r, b.const([0, c, h * s[0], wd * s[1]], np.int64)])
        x = b.op("Slice", [r, b.const([0, 0], np.int64),
                           b.const([(h - 1) * s[0] + 1, (wd - 1) * s[1] + 1], np.int64),
                           b.const([2, 3], np.int64)])
    lo = [d[0] * (kh - 1) - p[0], d[1] * (kw - 1) - p[1]]
    hi = [lo[0] + op[0], lo[1] + op[1]]
    if min(lo + hi) < 0:  # negative padding = crop first
        hs, ws = (h - 1) * s[0] + 1, (wd - 1) * s[1] + 1
        starts = [max(0, -lo[0]), max(0, -lo[1])]
        ends = [hs - max(0, -hi[0]), ws - max(0, -hi[1])]
        x = b.op("Slice", [x, b.const(starts, np.int64), b.const(ends, np.int64),
                           b.const([2, 3], np.int64)])
        lo, hi = [max(0, v) for v in lo], [max(0, v) for v in hi]
    wc = transpose_to_conv_weight(w, int(node.groups)).astype(np.int8)
    return b.op("ConvInteger", [x, *_weights(b, wc, f"{grp.name}.w")], base=grp.name,
                dilations=list(d), pads=_pads(lo, hi), group=int(node.groups))


def build_model(graph, name: str = "nircompile_step"):
    """The ``onnx.ModelProto`` of one aligned timestep of a lowered, quantized graph."""
    from nircompile.lowered import NotLowered, build_network
    try:
        net = build_network(graph)
    except NotLowered as exc:
        raise UserError(f"ONNX export needs a lowered, quantized graph: {exc}") from exc
    for pname, pop in net.pops.items():
        rec = any(net.groups[g].recurrent for g in pop.groups)
        if rec and pop.has_start_state and pop.start_state(1, net.bits)[2].any():
            # P:s is both the reset flag and the recurrent group's input here
            raise UserError(f"{pname}: its start state is above the threshold (a reset at the "
                            "first step) and it has a recurrent synapse group: the ONNX state "
                            "P:s cannot hold both; use --target loihi2-sim")
    if not 1 <= net.encoding_bits <= 8:
        raise UserError(f"ONNX export: --input-bits {net.encoding_bits} does not fit the uint8 "
                        "input of ConvInteger/MatMulInteger; use --input-bits 8 or fewer")
    bw = net.bits
    if bw.weight_bits > 8 or bw.state_bits > 32:
        raise UserError(f"ONNX export: the profile's weight_bits {bw.weight_bits} / state_bits "
                        f"{bw.state_bits} do not fit the int8 weights of ConvInteger/"
                        "MatMulInteger and the int32 state; use a profile with weight_bits <= 8 "
                        "and state_bits <= 32")
    b = _Builder(bw)
    TP, h = b.TP, b.h
    bdim = "B"
    in_type = TP.INT32 if net.input_signed else TP.UINT8
    b.inputs.append(h.make_tensor_value_info("input_q", in_type,
                                             [bdim, *map(int, net.input_shape)]))
    spikes = {net.input: "input_q"}
    v_pre: dict[str, str] = {}  # pre-reset v per population (membrane outputs)
    for pname, pop in net.pops.items():
        shape = [bdim, *map(int, pop.shape)]
        for k, t in (("u", TP.INT32), ("v", TP.INT32), ("s", TP.UINT8)):
            b.inputs.append(h.make_tensor_value_info(f"{pname}:{k}", t, shape))
            b.outputs.append(h.make_tensor_value_info(f"{pname}:{k}_next", t, shape))
        a = None
        for gname in pop.groups:
            grp = net.groups[gname]
            src = f"{pname}:s" if grp.recurrent else spikes[grp.src]  # previous step's spikes
            contrib = _synapse(b, grp, src, signed=net.input_signed and not grp.recurrent
                               and grp.src == net.input)
            a = contrib if a is None else b.op("Add", [a, contrib])
        q = pop.q
        theta = shifted_vth(pop.neuron_param(q.vth_mant), bw.state_shift)
        bias = pop.neuron_param(q.bias_mant) << int(q.bias_exp)
        u_prev = b.i64(f"{pname}:u")
        v_prev = b.i64(f"{pname}:v")
        to_u = bool(getattr(q, "bias_to_u", False))
        delayed = bool(getattr(pop.node, "reset_delay", True))
        theta_c = b.const(theta, np.int64)
        # intsem.lif_step: u = wrap(decay(u, current_factor(du)) + (a << state_shift) [+ bias])
        fu = current_factor(pop.neuron_param(q.du), bw.decay_bits)
        fv = voltage_factor(pop.neuron_param(q.dv), bw.decay_bits)
        fu = int(fu.reshape(-1)[0]) if np.all(fu == fu.reshape(-1)[0]) else fu
        fv = int(fv.reshape(-1)[0]) if np.all(fv == fv.reshape(-1)[0]) else fv
        pre_u = b.op("Add", [b.decay_node(u_prev, fu),
                             b.op("Mul", [a, b.const(2 ** bw.state_shift, np.int64)])])
        if to_u:
            pre_u = b.op("Add", [pre_u, b.const(bias, np.int64)])
        half = b.const(bw.state_modulus // 2, np.int64)
        u = b.op("Sub", [b.op("Mod", [b.op("Add", [pre_u, half]),
                                      b.const(bw.state_modulus, np.int64)], fmod=0), half])
        # v = saturate(decay(v, voltage_factor(dv)) + u [+ bias] [- theta * r])
        pre_v = b.op("Add", [b.decay_node(v_prev, fv), u])
        if not to_u:
            pre_v = b.op("Add", [pre_v, b.const(bias, np.int64)])
        # r: the previous spike (delayed reset) or v_prev > theta (immediate reset)
        r = b.i64(f"{pname}:s") if delayed else b.i64(b.op("Greater", [v_prev, theta_c]))
        if pop.node.reset == "subtract":
            pre_v = b.op("Sub", [pre_v, b.op("Mul", [r, theta_c])])
        lo, hi = b.const(-bw.v_max, np.int64), b.const(bw.v_max, np.int64)
        v = b.op("Min", [b.op("Max", [pre_v, lo]), hi])
        if pop.node.reset == "refractory":   # the step after a spike keeps v = 0
            v = b.op("Where", [b.op("Greater", [b.i64(f"{pname}:s"), b.const(0, np.int64)]),
                               b.const(0, np.int64), v])
        v_pre[pname] = v
        fired = b.op("Greater", [v, theta_c])
        if pop.node.reset == "zero":
            v = b.op("Where", [fired, b.const(0, np.int64), v])
        if not delayed:
            d = b.op("Sub", [b.i64(fired), r])
            v = b.op("Min", [b.op("Max", [b.op("Sub", [v, b.op("Mul", [d, theta_c])]), lo]), hi])
        s = b.op_to("Cast", [fired], f"{pname}:s_next", to=TP.UINT8)
        b.op_to("Cast", [u], f"{pname}:u_next", to=TP.INT32)
        b.op_to("Cast", [v], f"{pname}:v_next", to=TP.INT32)
        spikes[pname] = s
    valued = net.value_outputs()
    for oname, lif in net.outputs.items():
        shp = net.output_shape(oname)
        val = (b.op("Cast", [v_pre[lif]], to=TP.INT32) if oname in valued  # the pre-reset v
               else spikes[lif])
        if shp is None:
            b.op_to("Identity", [val], oname)
        else:   # the model's C-order reshape of the population's values
            b.op_to("Reshape", [val, b.const(np.asarray((0,) + shp, np.int64), np.int64)],
                    oname)
        b.outputs.append(h.make_tensor_value_info(oname, TP.INT32 if oname in valued
                                                  else TP.UINT8,
                                                  [bdim, *map(int, shp or net.pops[lif].shape)]))
    g = h.make_graph(b.nodes, name, b.inputs, b.outputs, initializer=b.inits)
    model = h.make_model(g, opset_imports=[h.make_opsetid("", OPSET)],
                         producer_name="nircompile")
    model.ir_version = min(model.ir_version, 9)
    model.doc_string = ("One aligned timestep of the integer network (docs/semantics.md). "
                        "State P:u/P:v int32, P:s uint8; start at zero (or at start_state.npz "
                        "where written), feed *_next back.")
    b.onnx.checker.check_model(model, full_check=True)
    return model


def start_state(net) -> dict[str, np.ndarray]:
    """The start state of the populations that have one (``Population.start_state``), as
    the model's state inputs for one frame: ``P:u``, ``P:v`` int32 and ``P:s`` uint8
    ``[1, *shape]`` (broadcast them over ``B``); empty when every neuron starts at 0."""
    out = {}
    for pname, pop in net.pops.items():
        if pop.has_start_state:
            u0, v0, s0 = pop.start_state(1, net.bits)
            out.update({f"{pname}:u": u0.astype(np.int32), f"{pname}:v": v0.astype(np.int32),
                        f"{pname}:s": s0.astype(np.uint8)})
    return out


def run(ctx, compiled) -> int:
    g = compiled.graph
    model = build_model(g)
    path = ctx.out.file("model.onnx")
    path.write_bytes(model.SerializeToString())
    from nircompile.lowered import build_network
    net = build_network(g)
    start = start_state(net)
    if start:
        ctx.out.write_npz("start_state.npz", start)
    ctx.report["onnx"] = {
        "file": "model.onnx", "opset": OPSET, "schedule": "aligned",
        **({"start_state": {"file": "start_state.npz",
                            "populations": sorted({k.split(":")[0] for k in start})}}
           if start else {}),
        "input": {"name": "input_q", "dtype": "int32" if net.input_signed else "uint8",
                  "shape": ["B", *net.input_shape],
                  "encoding": f"clip(rint({_frame(net)} * {input_levels(net.encoding_bits)}), "
                              f"{-input_levels(net.encoding_bits) if net.input_signed else 0}, "
                              f"{input_levels(net.encoding_bits)})"},
        "state": {p: {"u": "int32", "v": "int32", "s": "uint8", "shape": ["B", *pop.shape]}
                  for p, pop in net.pops.items()},
        "outputs": list(net.outputs),
        "nodes": len(model.graph.node),
    }
    delayed = [n for n, grp in net.groups.items() if grp.delay]
    if delayed:
        ctx.warn(f"ONNX export implements the aligned schedule; the synaptic delays of "
                 f"{len(delayed)} group(s) (pipelined schedule) are not in model.onnx")
    if ctx.console is not None:
        ctx.console.print(f"ONNX: {len(model.graph.node)} operators, "
                          f"{len(net.pops)} populations -> model.onnx")
    return 0


TARGET = Target("onnx", "model.onnx: one aligned integer timestep of the quantized network",
                Needs.QUANTIZED, run, outputs=("model.onnx",))
