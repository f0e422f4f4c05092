"""Random lowered, quantized graphs built directly from integers (test-only code: the
simulator and ONNX property tests).

:func:`random_graph` draws a small network that uses every feature the simulator supports:
graded input into a conv, 3x3/5x5/1x1 and strided/dilated/grouped convolutions,
transposed convolutions (non-overlapping and overlapping with padding/output padding), sum
and average pooling, populations with several synapse groups from sources of different depth
(skip connections), Flatten + Linear into a 1-D population, per-channel and scalar
parameters, both resets, ``du < 4095``, negative and positive exponents, and (``hot=True``)
populations driven hard enough to saturate ``v`` and wrap ``u``.
"""

from __future__ import annotations

import numpy as np

from nircompile.ir import (LIF, AvgPool2d, Conv2d, ConvTranspose2d, Flatten, Graph, Input,
                           Linear, LIFQuant, Output, SumPool2d)


def _quant(rng, c, typical_a, hot=False):
    per_ch = rng.random() < 0.5
    n = c if per_ch else 1
    du = int(rng.choice([4095, 4095, int(rng.integers(0, 4095))]))
    dv = int(rng.integers(0, 1200)) if rng.random() < 0.8 else int(rng.integers(0, 4096))
    vth = np.clip(typical_a * rng.uniform(0.3, 2.5, n), 1, 2 ** 17 - 1).astype(np.int64)
    if hot:
        vth = np.full(n, 2 ** 17 - 1, np.int64)
    bias = rng.integers(-400, 400, n).astype(np.int64)
    return LIFQuant(du=du, dv=dv, vth_mant=vth, bias_mant=bias,
                    bias_exp=int(rng.integers(0, 4)), scale=np.ones(n, np.float32))


def _mant(rng, shape):
    return rng.integers(-90, 128, size=shape).astype(np.int8)


def random_graph(seed: int = 0, hw: int = 8, cin: int = 3, bits: int | None = None,
                 hot: bool | None = None) -> Graph:
    rng = np.random.default_rng(seed)
    hot = bool(rng.random() < 0.3) if hot is None else hot
    bits = int(rng.choice([4, 8])) if bits is None else bits
    g = Graph(meta={"blocks": {}})
    g.add("input", Input(shape=(cin, hw, hw), encoding_bits=bits))
    srcs = {"input": (cin, hw, hw)}

    def lif(name, groups, c, typical):
        g.add(name, LIF(beta=np.float32(0.9), threshold=np.float32(1.0),
                        reset=str(rng.choice(["subtract", "zero"])),
                        quant=_quant(rng, c, typical, hot and rng.random() < 0.5)), groups)

    def conv(name, src, co, kk, s=1, p=None, d=1, groups=1, e=None):
        ci = srcs[src][0]
        p = (kk // 2) * d if p is None else p
        node = Conv2d(weight=np.zeros((co, ci // groups, kk, kk), np.float32), stride=s,
                      padding=p, dilation=d, groups=groups,
                      weight_mant=_mant(rng, (co, ci // groups, kk, kk)),
                      weight_exp=int(rng.integers(-2, 2)) if e is None else e)
        g.add(name, node, [src])
        return node

    # stem: graded input
    c0 = int(rng.integers(3, 6))
    conv("stem.conv", "input", c0, 3, e=-(bits - 2))
    lif("stem.lif", ["stem.conv"], c0, 60 * 2 ** 2)
    srcs["stem.lif"] = (c0, hw, hw)
    # a 5x5 conv and a dilated 3x3 from the stem
    c1 = int(rng.integers(2, 6)) * 2
    conv("b1.conv", "stem.lif", c1, 5)
    lif("b1.lif", ["b1.conv"], c1, 400)
    srcs["b1.lif"] = (c1, hw, hw)
    # population with two groups: from b1 (grouped conv) and a skip from the stem (dilated)
    c2 = c1
    conv("b2.conv", "b1.lif", c2, 3, groups=2)
    conv("b2.skip", "stem.lif", c2, 3, d=2)
    lif("b2.lif", ["b2.conv", "b2.skip"], c2, 300)
    srcs["b2.lif"] = (c2, hw, hw)
    # downsample: strided conv + sum pool into one population; avg pool elsewhere
    c3 = c2
    conv("d.conv", "b2.lif", c3, 3, s=2)
    g.add("d.pool", SumPool2d(kernel_size=2, stride=2, weight_mant=np.array(
        int(rng.integers(20, 127)), np.int8), weight_exp=int(rng.integers(0, 3))), ["b2.lif"])
    lif("d.lif", ["d.conv", "d.pool"], c3, 300)
    srcs["d.lif"] = (c3, hw // 2, hw // 2)
    g.add("d.avg", AvgPool2d(kernel_size=3, stride=1, padding=1, weight_mant=np.array(
        int(rng.integers(10, 127)), np.int8), weight_exp=0), ["d.lif"])
    lif("avg.lif", ["d.avg"], c3, 200)
    # up: ConvTranspose k2 s2 (non-overlapping) + overlapping k3 s2 p1 op1, plus a skip
    c4 = int(rng.integers(2, 5))
    for nm, kk, s, p, op in (("u.up", 2, 2, 0, 0), ("u.up3", 3, 2, 1, 1)):
        ci = c3
        g.add(nm, ConvTranspose2d(weight=np.zeros((ci, c4, kk, kk), np.float32), stride=s,
                                  padding=p, output_padding=op,
                                  weight_mant=_mant(rng, (ci, c4, kk, kk)),
                                  weight_exp=int(rng.integers(-1, 2))),
              ["d.lif" if nm == "u.up" else "avg.lif"])
    conv("u.skip", "b1.lif", c4, 1)
    lif("u.lif", ["u.up", "u.up3", "u.skip"], c4, 300)
    srcs["u.lif"] = (c4, hw, hw)
    # head: 1x1 conv output and a flatten + linear 1-D population
    conv("h.conv", "u.lif", 2, 1)
    lif("h.lif", ["h.conv"], 2, 100)
    g.add("flat", Flatten(), ["d.lif"])
    nin = c3 * (hw // 2) ** 2
    g.add("fc", Linear(weight=np.zeros((7, nin), np.float32), weight_mant=_mant(rng, (7, nin)),
                       weight_exp=int(rng.integers(-2, 1))), ["flat"])
    lif("fc.lif", ["fc"], 7, 400)
    g.add("output.0", Output(), ["h.lif"])
    g.add("output.1", Output(), ["fc.lif"])
    g.check()
    calibrate(g, random_frame(g, 1, seed), rng, hot)
    return g


def calibrate(g: Graph, x: np.ndarray, rng, hot: bool, steps: int = 3) -> None:
    """Set thresholds in topological order so every population fires at a moderate rate
    (a quantile of its synaptic input); ``hot`` populations get large exponents and the
    largest threshold so that ``v`` saturates and ``u`` wraps."""
    from nircompile.lowered import build_network
    from nircompile.backends.loihi2_sim.reference import simulate_reference, synapse
    from nircompile.intsem import encode_input, shift
    net = build_network(g)
    q = encode_input(x, net.encoding_bits, scale=net.input_scale)
    for n, p in net.pops.items():
        make_hot = hot and rng.random() < 0.4
        if make_hot:
            for gn in p.groups:
                g.node(gn).weight_exp = int(g.node(gn).weight_exp) + 7
        res = simulate_reference(net, x, steps)
        a = 0
        for gn in p.groups:
            grp = net.groups[gn]
            src = np.repeat(q[None], steps, 0) if grp.graded else res.spikes[grp.src]
            a = a + np.stack([shift(synapse(grp, src[t].astype(np.int64)), grp.exp)
                              for t in range(steps)])
        qz = p.q
        pos = np.asarray(a, np.float64).reshape(-1)
        level = float(np.quantile(pos, rng.uniform(0.55, 0.9))) if pos.size else 1.0
        n_th = np.asarray(qz.vth_mant).size
        qz.vth_mant = np.clip(np.round(level * rng.uniform(0.7, 1.4, n_th)), 1,
                              2 ** 17 - 1).astype(np.int64)
        if make_hot:
            qz.vth_mant = np.full(n_th, 2 ** 17 - 1, np.int64)
        qz.bias_mant = np.clip(np.round(qz.bias_mant * min(1.0, level / 4000.0)),
                               -4096, 4095).astype(np.int64)


def random_frame(graph: Graph, batch: int = 2, seed: int = 0) -> np.ndarray:
    (inp,) = graph.input_names()
    shape = graph.node(inp).shape
    return np.random.default_rng(seed).random((batch, *shape), dtype=np.float32)
