"""Random small float IR graphs for property-based tests.

A graph is a chain of stages on a ``(C, H, W)`` input. Each stage is a synapse (3x3 or 1x1
conv, stride 1 or 2, 2x2 stride-2 transposed conv, or 2x2 average pooling), an optional
BatchNorm or GroupNorm, and a LIF (random reset mode, scalar or per-channel beta and
threshold). Stages may concatenate the current spikes with an earlier population of the same
spatial size (a U-Net skip) or add a second synapse from such a population (a residual
sum). An optional flatten + linear + LIF head ends the chain.
"""

from __future__ import annotations

import numpy as np

from nircompile.ir import (LIF, Add, AvgPool2d, BatchNorm2d, Concat, Conv2d, ConvTranspose2d,
                           Flatten, Graph, GroupNorm, Input, Linear, Output)


def _lif(rng, c, per_channel: bool, reset: str) -> LIF:
    if per_channel:
        thr = rng.uniform(0.3, 0.8, (c, 1, 1)).astype(np.float32)
    else:
        thr = np.asarray(rng.uniform(0.3, 0.8), np.float32)
    beta = np.asarray(rng.uniform(0.5, 0.95), np.float32)
    return LIF(beta=beta, threshold=thr, reset=reset)


def random_float_graph(seed: int, n_stages: int = 3, hw: int = 8, cin: int = 2,
                       per_channel: bool | None = None, head: bool | None = None) -> Graph:
    rng = np.random.default_rng(seed)
    g = Graph()
    g.add("input", Input(shape=(cin, hw, hw)))
    cur, c, size = "input", cin, hw
    pops: list[tuple[str, int, int]] = []  # (name, channels, size) of LIF populations
    for k in range(n_stages):
        src_is_input = cur == "input"
        kind = rng.choice(["conv", "conv", "down", "up", "pool"])
        if kind == "down" and size < 4:
            kind = "conv"
        if kind == "up" and size > 8:
            kind = "conv"
        if src_is_input and kind in ("pool", "up"):
            kind = "conv"  # the graded input feeds a conv, like the detector's stem
        # a skip: concatenate with an earlier population of the same size
        same = [p for p in pops[:-1] if p[2] == size]
        if not src_is_input and same and kind in ("conv", "down") and rng.random() < 0.5:
            other = same[int(rng.integers(len(same)))]
            cat = g.add(f"s{k}.cat", Concat(), [cur, other[0]])
            cur, c = cat, c + other[1]
        co = int(rng.integers(2, 5))
        name = f"s{k}.syn"
        if kind == "conv":
            kk = int(rng.choice([1, 3]))
            w = rng.normal(0, 1.2 / np.sqrt(c * kk * kk), (co, c, kk, kk)).astype(np.float32)
            node = Conv2d(weight=w, bias=rng.normal(0, 0.1, co).astype(np.float32),
                          padding=kk // 2)
        elif kind == "down":
            w = rng.normal(0, 1.2 / np.sqrt(c * 9), (co, c, 3, 3)).astype(np.float32)
            node = Conv2d(weight=w, bias=None, stride=2, padding=1)
            size = (size + 1) // 2
        elif kind == "up":
            w = rng.normal(0, 1.2 / np.sqrt(c), (c, co, 2, 2)).astype(np.float32)
            node = ConvTranspose2d(weight=w, bias=rng.normal(0, 0.1, co).astype(np.float32),
                                   stride=2)
            size *= 2
        else:
            node, co = AvgPool2d(kernel_size=2, stride=2), c
            size //= 2
        g.add(name, node, [cur])
        cur = name
        if kind != "pool" and rng.random() < 0.3 and pops:
            same = [p for p in pops if p[2] == size]
            if same:
                other = same[int(rng.integers(len(same)))]
                w2 = rng.normal(0, 0.5 / np.sqrt(other[1]), (co, other[1], 1, 1)).astype(np.float32)
                g.add(f"s{k}.res", Conv2d(weight=w2), [other[0]])
                cur = g.add(f"s{k}.add", Add(), [name, f"s{k}.res"])
        if kind != "pool":
            norm = rng.choice(["none", "bn", "gn"])
            if norm == "bn":
                g.add(f"s{k}.bn", BatchNorm2d(
                    mean=rng.normal(0, 0.2, co).astype(np.float32),
                    var=rng.uniform(0.5, 2, co).astype(np.float32),
                    weight=rng.uniform(0.5, 1.5, co).astype(np.float32),
                    bias=rng.normal(0, 0.2, co).astype(np.float32)), [cur])
                cur = f"s{k}.bn"
            elif norm == "gn":
                groups = 2 if co % 2 == 0 else 1
                g.add(f"s{k}.gn", GroupNorm(num_groups=groups,
                                            weight=rng.uniform(0.5, 1.5, co).astype(np.float32),
                                            bias=rng.normal(0, 0.2, co).astype(np.float32)), [cur])
                cur = f"s{k}.gn"
        pc = bool(rng.random() < 0.5) if per_channel is None else per_channel
        lif = g.add(f"s{k}.lif", _lif(rng, co, pc, str(rng.choice(["subtract", "zero"]))), [cur])
        cur, c = lif, co
        pops.append((lif, co, size))
    if head if head is not None else rng.random() < 0.3:
        n_in = c * size * size
        g.add("head.flat", Flatten(), [cur])
        w = rng.normal(0, 1.5 / np.sqrt(n_in), (3, n_in)).astype(np.float32)
        g.add("head.fc", Linear(weight=w, bias=np.zeros(3, np.float32)), ["head.flat"])
        cur = g.add("head.lif", _lif(rng, 3, False, "subtract"), ["head.fc"])
        # a per-neuron threshold for a linear population must be shaped (N,)
    g.add("output", Output(), [cur])
    g.check()
    return g


def random_frames(graph: Graph, batch: int = 2, seed: int = 0) -> np.ndarray:
    (inp,) = [graph.node(n) for n in graph.input_names()]
    return np.random.default_rng(seed).random((batch, *inp.shape), dtype=np.float32)
