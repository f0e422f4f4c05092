"""Property-based fuzzing of the NIR frontend (``frontends/nir_*.py``).

A hypothesis strategy builds random, valid ``nir.NIRGraph``s from a grammar of what other
libraries' NIR exporters write (snnTorch, Norse, SpikingJelly, Sinabs, Rockpool, Spyx,
Lava-dl; the forms ``tests/test_nir_*.py`` name one by one): an ``Input`` with or without a
leading batch/time axis, ``Affine``/``Linear``/``Scale``, ``Conv1d``/``Conv2d`` with every
padding (numbers, pairs, ``'same'``, ``'valid'``), stride, dilation and groups form,
``SumPool2d``/``AvgPool2d``, ``Flatten`` with several start/end dims and input types,
``Delay``, ``LIF``/``CubaLIF``/``IF``/``Threshold`` spiking neurons with scalar,
per-channel, per-neuron and leading-axis parameters, ``v_reset``/``v_leak``, the readouts
``LI``/``CubaLI``/``I`` (and spyx's ``LI -> Threshold``), recurrent subgraphs (snnTorch's
``RLeaky`` layout: a ``NIRGraph`` node ``input -> lif <-> w_rec``, ``lif -> output``; a
signal's loop through a ``Conv1d``), edges fanning in and out, a repeated edge and nodes
nothing depends on. Also: a layer or its synapse chain nested in a ``NIRGraph`` of its own
(its Input typed with or without a batch axis; now and then nested twice), parameters of a
batch of copies (sinabs writes the state's shape, ``(B, ...)``) and an Input with a batch of
2, pools with rectangular windows and a padding per axis, a ``Flatten`` typed with time and
batch axes ``(T, B, ...)`` or all zeros (sinabs), an Output the next layer reads, an Output
fed by several nodes, and files rewritten as nir 0.2's writer wrote them (no Conv
``input_shape``, no zero ``v_reset``, no unit ``w_in``, no metadata: :func:`legacy`).

Each graph is written with ``nir.write`` and loaded from the file. It is either imported,
and then the float target equals NIR's own equations (``tests/nir_reference.py``, float64):
every neuron's spikes bit for bit, every Output within float32 rounding (compared only where
the oracle's spikes do not change when every threshold moves by 1e-4: a spike that float32
rounding can flip says nothing about the importer); and the loihi2-sim lowering follows the
folded float graph (``tests/helpers/snn.py`` ``assert_sim_follows``' rule) or is refused in
one line; or the file is refused in ONE line (a ``UserError``, exit 2 from the CLI, no
traceback). Never accepted-and-wrong, never a crash.

The fixed profile (derandomized, ``max_examples`` below) keeps the file fast; set
``NIR_FUZZ_EXAMPLES`` to hunt with more.
"""

from __future__ import annotations

import contextlib
import copy
import io
import os
import tempfile
from pathlib import Path

import nir
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from helpers.nir_nodes import nir_lif, normal_weights
from helpers.snn import assert_random_sim_follows
from nir_reference import simulate_nir

from nircompile.errors import UserError
from nircompile.executor import run_float
from nircompile.frontends.nir_import import load

DT = 1e-4
T = 14
EXAMPLES = int(os.environ.get("NIR_FUZZ_EXAMPLES", "250"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
                suppress_health_check=list(HealthCheck))
SPIKING = ("LIF", "CubaLIF", "IF", "Threshold")


# --- the grammar ----------------------------------------------------------------------------

class _Builder:
    """One random NIR graph: ``draw`` decides the structure, ``rng`` the numbers."""

    def __init__(self, draw, seed):
        self.draw = draw
        self.rng = np.random.default_rng(seed)
        self.nodes: dict = {}
        self.edges: list = []
        self.pops: list = []      # (name, NIR shape) of the spiking populations so far
        self.k = 0

    def pick(self, options):
        return self.draw(st.sampled_from(options))

    def flag(self, p=0.5):
        return self.draw(st.integers(0, 99)) < int(p * 100)

    def name(self, base):
        self.k += 1
        return f"{base}{self.k}"

    def add(self, base, node, srcs):
        n = self.name(base)
        self.nodes[n] = node
        self.edges += [(s, n) for s in srcs]
        return n

    def w(self, *shape, scale=1.0):
        return self.rng.normal(0, scale, shape).astype(np.float32)

    # parameters of a population of NIR shape ``shape``, in one of the forms exporters write
    def param(self, shape, lo, hi, form=None):
        form = form or self.pick(["scalar", "full", "channel", "lead", "batch"])
        if form == "scalar":   # (1,): nir.write cannot write a 0-d array
            return np.full(1, self.rng.uniform(lo, hi), np.float32)
        if form == "channel" and len(shape) > 1:
            sub = (shape[0],) + (1,) * (len(shape) - 1)
            return self.rng.uniform(lo, hi, sub).astype(np.float32)
        if form == "lead":
            return self.rng.uniform(lo, hi, (1,) + tuple(shape)).astype(np.float32)
        if form == "batch":    # sinabs: its state's shape, a batch of 2 copies
            one = self.rng.uniform(lo, hi, shape).astype(np.float32)
            return np.ascontiguousarray(np.broadcast_to(one, (2,) + tuple(shape)))
        return self.rng.uniform(lo, hi, shape).astype(np.float32)

    # synapses --------------------------------------------------------------------------------
    def dense(self, src, shape):
        n_in = shape[0]
        n_out = self.draw(st.integers(2, 7))
        w = self.w(n_out, n_in, scale=1.6 / np.sqrt(n_in))
        if self.flag():
            node = nir.Affine(w, self.w(n_out, scale=0.2) + 0.1)
        else:
            node = nir.Linear(w)
        srcs = [src]
        skip = [p for p, shp in self.pops if shp == tuple(shape) and p != src]
        if skip and self.flag(0.3):   # fan in: an earlier population's edge too (summed)
            srcs.append(skip[0])
        return self.add("fc", node, srcs), (n_out,)

    def conv2d(self, src, shape):
        c, h, wd = shape
        k = self.draw(st.integers(1, 3))
        kw = k if self.flag(0.7) else self.draw(st.integers(1, 3))
        groups = self.pick([g for g in range(1, c + 1) if c % g == 0])
        cout = groups * self.draw(st.integers(1, 2)) if groups > 1 else self.draw(
            st.integers(1, 3))
        stride = self.pick([1, 1, 2, (1, 2), (2, 1)])
        dil = self.pick([1, 1, 2, (1, 2)])
        pad = self.pick(["int", "pair", "same", "valid"])
        if pad == "same" and stride not in (1, (1, 1)):
            pad = "int"
        if pad == "int":
            pad = self.draw(st.integers(0, 2))
        elif pad == "pair":
            pad = (self.draw(st.integers(0, 2)), self.draw(st.integers(0, 2)))
        st2 = np.broadcast_to(np.asarray(stride), 2)
        d2 = np.broadcast_to(np.asarray(dil), 2)
        if isinstance(pad, str):
            p2 = (0, 0) if pad == "valid" else None
        else:
            p2 = np.broadcast_to(np.asarray(pad), 2)
        if p2 is None:
            out = (h, wd)
        else:
            out = tuple((n + 2 * int(p) - int(d) * (kk - 1) - 1) // int(s) + 1
                        for n, p, d, kk, s in zip((h, wd), p2, d2, (k, kw), st2))
        if min(out) < 1:
            return None
        fan = (c // groups) * k * kw
        node = nir.Conv2d(input_shape=(h, wd), weight=self.w(cout, c // groups, k, kw,
                                                              scale=1.8 / np.sqrt(fan)),
                          stride=stride, padding=pad, dilation=dil, groups=groups,
                          bias=self.w(cout, scale=0.1) + 0.1)
        return self.add("conv", node, [src]), (cout,) + out

    def conv1d(self, src, shape):
        c, L = shape
        k = self.draw(st.integers(1, 3))
        groups = self.pick([g for g in (1, c) if c % g == 0])
        cout = groups * self.draw(st.integers(1, 2)) if groups > 1 else self.draw(
            st.integers(1, 3))
        stride, dil = self.pick([1, 1, 2]), self.pick([1, 1, 2])
        pad = self.pick([0, 1, 2, "same", "valid"])
        if pad == "same" and stride != 1:
            pad = 1
        if pad == "same":
            out = L
        else:
            p = 0 if pad == "valid" else pad
            out = (L + 2 * p - dil * (k - 1) - 1) // stride + 1
        if out < 1:
            return None
        fan = (c // groups) * k
        node = nir.Conv1d(input_shape=L, weight=self.w(cout, c // groups, k,
                                                       scale=1.8 / np.sqrt(fan)),
                          stride=stride, padding=pad, dilation=dil, groups=groups,
                          bias=self.w(cout, scale=0.1) + 0.1)
        return self.add("conv", node, [src]), (cout, out)

    def pool(self, src, shape):
        c, h, wd = shape
        k = self.pick([1, 2, 3, (2, 1), (3, 1), (1, 3)])
        s = self.pick([1, 2, (1, 2), (2, 1)])
        p = self.pick([0, 0, 1, (1, 0), (0, 1)])
        k2, s2, p2 = (np.broadcast_to(np.asarray(v), 2) for v in (k, s, p))
        out = tuple((n + 2 * int(pp) - int(kk)) // int(ss) + 1
                    for n, pp, kk, ss in zip((h, wd), p2, k2, s2))
        if min(out) < 1:
            return None
        cls = nir.SumPool2d if self.flag() else nir.AvgPool2d
        node = cls(kernel_size=np.asarray(k2), stride=np.asarray(s2), padding=np.asarray(p2))
        return self.add("pool", node, [src]), (c,) + out

    def scale(self, src, shape):
        form = self.pick(["scalar", "full", "channel", "channel"])
        return self.add("scale", nir.Scale(self.param(shape, 0.5, 2.0, form)), [src]), shape

    def flatten(self, src, shape):
        """To ``(N,)`` mostly; now and then a flatten that changes nothing or a partial one
        (which the IR refuses)."""
        form = self.pick(["plain", "batched", "same", "partial", "timebatch", "sinabs"])
        it = np.array(shape)
        if form == "plain":
            node = nir.Flatten(input_type={"input": it}, start_dim=0, end_dim=-1)
            out = (int(np.prod(shape)),)
        elif form == "sinabs":   # sinabs' to_nir: torch.nn.Flatten(1, -1) typed all zeros
            node = nir.Flatten(input_type={"input": np.zeros(len(shape) + 1, np.int64)},
                               start_dim=1, end_dim=-1)
            out = (int(np.prod(shape)),)
        elif form == "timebatch":   # the type with a time and a batch axis, (T, B, ...)
            node = nir.Flatten(input_type={"input": np.array((T, 1) + tuple(shape))},
                               start_dim=2, end_dim=-1)
            out = (int(np.prod(shape)),)
        elif form == "batched":   # nirtorch: torch.nn.Flatten(1, -1) with the batched type
            node = nir.Flatten(input_type={"input": np.array((1,) + tuple(shape))},
                               start_dim=1, end_dim=-1)
            out = (int(np.prod(shape)),)
        elif form == "same":
            node = nir.Flatten(input_type={"input": it}, start_dim=0, end_dim=0)
            out = tuple(shape)
        else:
            node = nir.Flatten(input_type={"input": it}, start_dim=1, end_dim=-1)
            out = (shape[0], int(np.prod(shape[1:])))
        return self.add("flat", node, [src]), out

    def delay(self, src, shape):
        form = self.pick(["uniform", "zero", "full", "channel", "channel"] if len(shape) > 1
                         else ["uniform", "zero", "full", "full"])
        if form == "uniform":
            d = np.full(1, DT * self.draw(st.integers(1, 3)), np.float32)
        elif form == "zero":
            d = np.zeros(shape, np.float32)
        elif form == "channel" and len(shape) > 1:
            d = (DT * self.rng.integers(0, 3, (shape[0],) + (1,) * (len(shape) - 1))
                 ).astype(np.float32)
        else:
            d = (DT * self.rng.integers(0, 3, shape)).astype(np.float32)
        return self.add("delay", nir.Delay(d), [src]), shape

    def synapse(self, src, shape):
        """A synapse (or a short chain ending in one, or two in parallel) from ``src``."""
        while True:
            if len(shape) == 1:
                choice = self.pick(["dense", "dense", "scale", "delay", "pair", "direct"])
            elif len(shape) == 2:
                choice = self.pick(["conv1d", "conv1d", "flatten", "delay", "direct"])
            else:
                choice = self.pick(["conv2d", "conv2d", "pool", "scale", "flatten", "delay",
                                    "pair", "direct"])
            if choice == "direct":   # a neuron reading the Input or a neuron itself
                return [src], tuple(shape)
            if choice == "pair":   # fan out and in again: two synapses summed into the neuron
                a = self.dense(src, shape) if len(shape) == 1 else self.conv2d(src, shape)
                if a is None:
                    continue
                n2, shp = a
                if len(shape) == 1:
                    node = nir.Linear(self.w(shp[0], shape[0], scale=1.0 / np.sqrt(shape[0])))
                    b = self.add("fc", node, [src])
                else:
                    c = self.nodes[n2]
                    node = nir.Conv2d(input_shape=shape[1:], weight=self.w(
                        *np.shape(c.weight), scale=0.5), stride=c.stride, padding=c.padding,
                        dilation=c.dilation, groups=c.groups,
                        bias=np.zeros(np.shape(c.weight)[0], np.float32))
                    b = self.add("conv", node, [src])
                return [n2, b], shp
            res = getattr(self, choice)(src, shape)
            if res is None:
                continue
            name, shp = res
            if choice in ("flatten", "delay"):
                if len(shp) == 2 and len(shape) == 3:   # a partial flatten: refused anyway
                    return [name], shp
                return self.synapse(name, shp)
            return [name], shp

    # neurons ---------------------------------------------------------------------------------
    def neuron(self, shape, kind=None):
        """A spiking neuron; NIR wants all its parameters of one shape, so one form."""
        kind = kind or self.pick(["LIF", "LIF", "CubaLIF", "IF", "Threshold"])
        form = self.pick(["scalar", "full", "channel", "lead", "batch"])
        p = lambda lo, hi: self.param(shape, lo, hi, form)  # noqa: E731
        thr = p(0.2, 1.0)
        if kind == "Threshold":
            return nir.Threshold(thr)
        zero = np.zeros_like(thr)
        vr = p(-0.3, 0.3) if self.flag(0.25) else zero
        if kind == "IF":
            r = self.pick(["one", "inv_dt", "other"])
            r = {"one": zero + 1, "inv_dt": zero + np.float32(1 / DT),
                 "other": p(0.5 / DT, 2 / DT)}[r]
            return nir.IF(r=r, v_threshold=thr, v_reset=vr)
        tau = p(2e-4, 1e-3)
        r = (tau / DT).astype(np.float32) if self.flag(0.7) else p(2.0, 10.0)
        vl = p(-0.2, 0.4) if self.flag(0.25) else zero
        if kind == "LIF":
            return nir.LIF(tau=tau, r=r, v_leak=vl, v_threshold=thr, v_reset=vr)
        tau_syn = p(DT, 6e-4) if self.flag(0.8) else zero + np.float32(DT)
        w_in = np.float32(1.0) if self.flag() else p(1.0, 3.0)
        return nir.CubaLIF(tau_syn=tau_syn, tau_mem=tau, r=r, v_leak=vl, v_threshold=thr,
                           v_reset=vr, w_in=w_in)

    def readout(self, shape):
        kind = self.pick(["LI", "CubaLI", "I"])
        form = self.pick(["scalar", "full", "channel", "lead", "batch"])
        p = lambda lo, hi: self.param(shape, lo, hi, form)  # noqa: E731
        tau = p(2e-4, 1e-3)
        zero = np.zeros_like(tau)
        r = (tau / DT).astype(np.float32) if self.flag(0.6) else p(1.0, 5.0)
        vl = p(-0.2, 0.2) if self.flag(0.2) else zero
        if kind == "LI":
            return nir.LI(tau=tau, r=r, v_leak=vl)
        if kind == "I":
            return nir.I(r=p(0.5 / DT, 2 / DT) if self.flag() else zero + 1)
        return nir.CubaLI(tau_syn=p(DT, 6e-4), tau_mem=tau, r=r, v_leak=vl,
                          w_in=np.float32(1.0))

    def recurrent(self, srcs, shape):
        """snnTorch's RLeaky/RSynaptic layout: a subgraph ``input -> lif <-> w_rec``,
        ``lif -> output``, the edges into it summed at its input."""
        lif = self.neuron(shape, self.pick(["LIF", "CubaLIF", "IF"]))
        n = int(np.prod(shape))
        if len(shape) == 1:
            w = self.w(n, n, scale=0.6 / np.sqrt(n))
            w_rec = nir.Affine(w, self.w(n, scale=0.05)) if self.flag() else nir.Linear(w)
        elif len(shape) == 3 and self.flag(0.7):
            c = shape[0]
            pad = self.pick([1, "same"])
            w_rec = nir.Conv2d(input_shape=shape[1:], weight=self.w(c, c, 3, 3, scale=0.3),
                               stride=1, padding=pad, dilation=1, groups=1,
                               bias=self.w(c, scale=0.05))
        elif len(shape) == 2 and self.flag(0.6):   # a signal's loop through a Conv1d
            c = shape[0]
            w_rec = nir.Conv1d(input_shape=shape[1], weight=self.w(c, c, 3, scale=0.3),
                               stride=1, padding=self.pick([1, "same"]), dilation=1, groups=1,
                               bias=self.w(c, scale=0.05))
        else:
            sc = self.param(shape, -0.5, 0.5, "channel" if len(shape) > 1 else "full")
            w_rec = nir.Scale(sc)
        # snnTorch's layout (the input enters the neuron), or spyx's (it enters w_rec,
        # which then also reads the neuron: NIR sums the edges into it)
        first = "w_rec" if self.flag(0.3) else "lif"
        sub = nir.NIRGraph(nodes={"input": nir.Input(np.array(shape)), "lif": lif,
                                  "w_rec": w_rec, "output": nir.Output(np.array(shape))},
                           edges=[("input", first), ("lif", "w_rec"), ("w_rec", "lif"),
                                  ("lif", "output")], type_check=False)
        return self.add("rec", sub, srcs)

    def nest(self, src, in_shape, first, e0, last, out_shape):
        """nirtorch's export of a nested module (a block of a model, norse's
        ``SequentialState``): the nodes added since ``first`` (``self.edges[e0:]``, reading
        only ``src`` from outside) moved into a ``NIRGraph`` of their own with a typed Input
        (the edges from ``src`` enter it) and an Output reading ``last``; now and then that
        block nested once more. Returns the name that stands for ``last``."""
        names = list(self.nodes)[first:]
        inner = set(names)
        new = self.edges[e0:]
        if not names or any(a not in inner and a != src for a, _ in new) or any(
                b not in inner for _, b in new):
            return last
        lead = (1,) if self.flag(0.2) else ()
        nodes = {"input": nir.Input(np.array(lead + tuple(in_shape)))}
        nodes.update({k: self.nodes.pop(k) for k in names})
        nodes["output"] = nir.Output(np.array(out_shape))
        edges = [("input" if a == src else a, b) for a, b in new] + [(last, "output")]
        blk = self.name("blk")
        self.nodes[blk] = nir.NIRGraph(nodes=nodes, edges=edges, type_check=False)
        self.edges[e0:] = [(src, blk)]
        if self.flag(0.3):
            return self.nest(src, in_shape, len(self.nodes) - 1, len(self.edges) - 1, blk,
                             out_shape)
        return blk


@st.composite
def nir_graphs(draw):
    """``(graph, per-sample input shape)``: a random graph in exporters' forms."""
    b = _Builder(draw, draw(st.integers(0, 2**31 - 1)))
    kind = draw(st.sampled_from(["flat", "img", "img", "sig"]))
    if kind == "flat":
        shape = (draw(st.integers(3, 8)),)
    elif kind == "img":
        shape = (draw(st.integers(1, 4)), draw(st.integers(3, 6)), draw(st.integers(3, 6)))
    else:
        shape = (draw(st.integers(1, 3)), draw(st.integers(4, 8)))
    lead = draw(st.sampled_from([(), (), (1,), (T,), (2,)]))   # (2,): sinabs' batch of 2
    b.nodes["input"] = nir.Input(np.array(lead + shape))
    src, spiking = "input", []
    for _ in range(draw(st.integers(1, 3))):
        first, e0, in_shape = len(b.nodes), len(b.edges), shape
        srcs, shape = b.synapse(src, shape)
        if len(shape) == 2 and b.nodes[srcs[0]].__class__ is nir.Flatten:
            src = srcs[0]      # a partial flatten: an Output reads it (refused)
            break
        nest = b.pick(["none", "none", "none", "layer", "synapse"])
        if nest == "synapse" and len(srcs) == 1 and srcs[0] != src:
            srcs = [b.nest(src, in_shape, first, e0, srcs[0], shape)]
        if b.flag(0.2):
            new = b.recurrent(srcs, shape)
        else:
            new = b.add("lif", b.neuron(shape), srcs)
        src = b.nest(src, in_shape, first, e0, new, shape) if nest == "layer" else new
        spiking.append((src, tuple(shape)))
        b.pops.append((src, tuple(shape)))
        if b.flag(0.08):   # an Output the next layer reads too (an edge is an identity)
            src = b.add("tap", nir.Output(np.array(shape)), [src])
    end = draw(st.sampled_from(["spikes", "readout", "spyx", "readout_flat", "synapse",
                                "li_inside"]))
    outs = None
    if end == "spikes" or src == "input":
        out = src
    elif end == "synapse":    # an Output reading graded values
        srcs, shape = b.synapse(src, shape)
        if len(srcs) > 1 and b.flag():   # both edges into the Output (summed)
            out, outs = srcs[0], srcs
        else:
            out = srcs[0] if len(srcs) == 1 else b.add("scale", nir.Scale(
                np.ones(1, np.float32)), srcs)
    elif end == "li_inside":  # a readout read by a synapse (refused: membranes only to Outputs)
        srcs, shape = b.synapse(src, shape)
        li = b.add("li", b.readout(shape), srcs)
        srcs, shape = b.synapse(li, shape)
        out = b.add("lif", b.neuron(shape), srcs)
    else:
        srcs, shape = b.synapse(src, shape)
        out = b.add("li", b.readout(shape), srcs)
        if end == "spyx":
            out = b.add("thr", nir.Threshold(b.param(shape, 0.1, 0.6)), [out])
        elif end == "readout_flat" and len(shape) > 1:
            out = b.add("flat", nir.Flatten(input_type={"input": np.array(shape)},
                                            start_dim=0, end_dim=-1), [out])
    b.nodes["output"] = nir.Output(np.array([1]))
    b.edges += [(o, "output") for o in outs or [out]]
    same = [n for n, shp in spiking if shp == tuple(shape) and n != out]
    if same and end != "readout_flat" and b.flag(0.2):   # another population into it too
        b.edges.append((same[-1], "output"))
    if spiking and b.flag(0.25):      # a second Output on an earlier population
        n, _ = spiking[draw(st.integers(0, len(spiking) - 1))]
        b.nodes["output2"] = nir.Output(np.array([1]))
        b.edges.append((n, "output2"))
    if spiking and b.flag(0.2):       # a branch nothing depends on
        n, shp = spiking[0]
        if len(shp) == 1:
            b.add("dangling", nir.Linear(b.w(2, shp[0])), [n])
    if b.flag(0.1):                   # an edge listed twice
        b.edges.append(b.edges[-1])
    meta = {"dt": DT} if b.flag(0.9) else {}
    return nir.NIRGraph(nodes=b.nodes, edges=b.edges, metadata=meta, type_check=False), \
        shape_of(b.nodes["input"], lead), b.flag(0.15)


def shape_of(inp, lead):
    return tuple(int(v) for v in np.ravel(inp.input_type["input"]))[len(lead):]


# --- the checks -----------------------------------------------------------------------------

def _moved(ng, eps):
    """``ng`` with every threshold moved by ``eps`` (relative, at least ``eps`` absolute)."""
    ng = copy.deepcopy(ng)

    def visit(g):
        for n in g.nodes.values():
            if isinstance(n, nir.NIRGraph):
                visit(n)
            for a in ("v_threshold", "threshold"):
                if hasattr(n, a):
                    v = np.asarray(getattr(n, a), np.float64)
                    setattr(n, a, v + eps * np.maximum(1.0, np.abs(v)))
    visit(ng)
    return ng


def _robust(ng, x, want, dt):
    """The oracle's spikes and Outputs do not move when every threshold moves by 1e-4 up
    or down (so float32 rounding cannot flip a spike)."""
    for eps in (1e-4, -1e-4):
        spk, outs = simulate_nir(_moved(ng, eps), x, T, dt=dt, outputs=True)
        if set(spk) != set(want[0]) or any(not np.array_equal(spk[k], want[0][k]) for k in spk):
            return False
        if any(not np.allclose(outs[k], want[1][k], rtol=1e-3, atol=1e-3) for k in outs):
            return False
    return True


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert msg.strip() and "\n" not in msg.strip(), repr(msg)
    assert "Traceback" not in msg
    return msg


def _cli_refuses(path: Path, outdir: Path) -> str:
    from nircompile.cli import main
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main([str(path), "--target", "float", "-o", str(outdir)])
    lines = err.getvalue().strip().splitlines()
    assert code == 2, (code, err.getvalue())
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    return lines[0]


def _nir_shape(ng, ir_shape) -> tuple:
    """The per-sample shape in NIR's coordinates of the import's input ``ir_shape``: the
    longest tail of the file's Input type that is ``ir_shape`` (or, for the IR's ``(C, 1,
    L)``, NIR's ``(C, L)``): the type without its batch/time axes."""
    (inp,) = [n for n in ng.nodes.values() if isinstance(n, nir.Input)]
    decl = tuple(int(v) for v in np.ravel(inp.input_type["input"]))
    ir_shape = tuple(ir_shape)
    sig = (ir_shape[0], ir_shape[2]) if len(ir_shape) == 3 and ir_shape[1] == 1 else None
    for k in range(len(decl), 0, -1):
        if decl[-k:] in (ir_shape, sig):
            return decl[-k:]
    return ir_shape


def legacy(path: Path) -> None:
    """Rewrite the file ``nir.write`` made as nir 0.2's writer wrote the same graph
    (github:neuromorphs/NIR, tag v0.2, ``nir/write.py``): no ``input_shape`` on a Conv, no
    ``v_reset`` (then zero) and no ``w_in`` (then one) on a neuron, no metadata, the version
    ``0.2``."""
    import h5py

    def visit(g):
        if "type" in g and isinstance(g.get("type"), h5py.Dataset):
            t = g["type"][()]
            t = t.decode() if isinstance(t, bytes) else str(t)
            if t in ("Conv1d", "Conv2d") and "input_shape" in g:
                del g["input_shape"]
            if t in ("LIF", "IF", "CubaLIF") and "v_reset" in g and not np.any(g["v_reset"][()]):
                del g["v_reset"]
            if t in ("CubaLIF", "CubaLI") and "w_in" in g and np.all(g["w_in"][()] == 1):
                del g["w_in"]
            if "metadata" in g:
                del g["metadata"]
        for k in list(g.keys()):
            if isinstance(g.get(k), h5py.Group):
                visit(g[k])
    with h5py.File(path, "r+") as f:
        visit(f["node"])
        if "version" in f:
            del f["version"]
        f.create_dataset("version", data="0.2")


def check_file(ng, shape, tmp: Path, sim: bool = True, old: bool = False) -> str:
    """The whole property for one graph: ``"refused"``, ``"fragile"`` (imported, the oracle
    too close to a threshold to compare), ``"exact"`` or ``"exact+sim"``. With ``old`` the
    file is rewritten as nir 0.2 wrote it (:func:`legacy`): the same equations (what it
    drops holds its default), and no dt (the default, :data:`DT`)."""
    path = tmp / "m.nir"
    nir.write(str(path), ng)
    if old:
        legacy(path)
    try:
        loaded = load(path)
    except UserError as exc:
        _one_line(exc)
        _cli_refuses(path, tmp / "cli")
        return "refused"
    g = loaded.graph
    dt = loaded.source["dt"]["dt"]
    back = ng      # (what was written; nir.read type-checks nested graphs)
    x = np.random.default_rng(3).random((2,) + tuple(loaded.input_shape)).astype(np.float32)
    # NIR's per-sample shape: the grammar's, unless the import read another size
    nshape = tuple(shape) if np.prod(shape) == np.prod(loaded.input_shape) else \
        _nir_shape(ng, loaded.input_shape)
    xn = x.reshape((2,) + nshape)
    spikes, outs = simulate_nir(back, xn, T, dt=dt, outputs=True)
    if not _robust(back, xn, (spikes, outs), dt):
        return "fragile"
    r = run_float(g, x, T)
    for k, s in spikes.items():
        if k in r.spikes:
            np.testing.assert_array_equal(r.spikes[k].reshape(s.shape), s, err_msg=k)
    assert set(r.outputs) == set(outs), (set(r.outputs), set(outs))
    for k, ref in outs.items():
        got = r.outputs[k].reshape(ref.shape)
        np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4 * max(1, np.abs(ref).max()),
                                   err_msg=k)
    if not sim:
        return "exact"
    from nircompile.passes.pipelines import compile_graph
    try:
        comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    except UserError as exc:
        _one_line(exc)
        return "exact"
    want = run_float(comp.folded_graph, x, T).spikes
    assert_random_sim_follows(comp.graph, x, T, want)
    return "exact+sim"


@FUZZ
@given(case=nir_graphs())
def test_random_exporter_graphs_are_exact_or_refused_in_one_line(case):
    ng, shape, old = case
    with tempfile.TemporaryDirectory() as d:
        check_file(ng, shape, Path(d), old=old)


# --- regressions: what the fuzzer found -----------------------------------------------------
# Each was refused before (a valid file nircompile could not read); each is now exact against
# NIR's equations with the loihi2-sim lowering following the folded float graph.

def _graph(nodes, edges):
    return nir.NIRGraph(nodes=nodes, edges=edges, metadata={"dt": DT}, type_check=False)


def _chain(nodes):
    keys = list(nodes)
    return _graph(nodes, list(zip(keys[:-1], keys[1:])))


_w = normal_weights


def _lif(shape, thr=0.4, tau=5e-4):
    return nir_lif(shape, thr, tau, DT)


def _conv1d(rng, cin, cout, L, k=3, pad=1):
    return nir.Conv1d(input_shape=L, weight=_w(rng, cout, cin, k, scale=1.2), stride=1,
                      padding=pad, dilation=1, groups=1, bias=_w(rng, cout, scale=0.1) + 0.2)


def _exact(ng, shape, tmp, sim=True):
    """Exact (``check_file``), and the loihi2-sim lowering followed, unless ``sim`` is
    False (a Delay: the integer targets refuse it in one line)."""
    assert check_file(ng, shape, tmp) == ("exact+sim" if sim else "exact")


def test_recurrent_subgraph_with_one_value_parameters_is_read(tmp):
    """snnTorch's RLeaky layout (``input -> lif <-> w_rec``, ``lif -> output``) whose LIF
    holds one value per parameter, shape ``(1,)``, for a population of 5: nir's own type
    check of the nested graph rejected it (``nir.read(type_check=False)`` checks nested
    graphs all the same), so the file was refused as not a valid NIR graph."""
    rng = np.random.default_rng(0)
    n = 5
    sub = nir.NIRGraph(nodes={"input": nir.Input(np.array([n])), "lif": _lif((1,)),
                              "w_rec": nir.Linear(_w(rng, n, n, scale=0.3)),
                              "output": nir.Output(np.array([n]))},
                       edges=[("input", "lif"), ("lif", "w_rec"), ("w_rec", "lif"),
                              ("lif", "output")], type_check=False)
    ng = _chain({"input": nir.Input(np.array([4])),
                 "fc": nir.Affine(_w(rng, n, 4), _w(rng, n, scale=0.1) + 0.3), "rec": sub,
                 "output": nir.Output(np.array([n]))})
    _exact(ng, (4,), tmp)


def test_signal_parameters_with_a_leading_axis_of_one(tmp):
    """A 1-d signal ``(C, L)`` whose neuron parameters are ``(1, C, L)`` (an exporter's
    leading batch axis of 1, as ``(1, N)`` for a flat population): refused before as
    ``v_reset of shape (1, 3, 6) does not fit the population (3, 1, 6)``."""
    rng = np.random.default_rng(1)
    ng = _chain({"input": nir.Input(np.array([2, 6])), "c": _conv1d(rng, 2, 3, 6),
                 "lif": _lif((1, 3, 6)), "c2": _conv1d(rng, 3, 3, 6),
                 "th": nir.Threshold(np.full((1, 3, 6), 0.3, np.float32)),
                 "output": nir.Output(np.array([1]))})
    _exact(ng, (2, 6), tmp)


def test_flatten_that_changes_nothing_keeps_a_signal(tmp):
    """``Flatten(start_dim=1)`` of a ``(1, L)`` signal changes nothing (NIR's shape stays
    ``(1, L)``) and a Conv1d reads it: read as a flatten to ``(L,)`` before, so the Conv1d
    was refused (``expects a (C, H, W) input, got (8,)``)."""
    rng = np.random.default_rng(2)
    ng = _chain({"input": nir.Input(np.array([1, 8])),
                 "flat": nir.Flatten(input_type={"input": np.array([1, 8])}, start_dim=1,
                                     end_dim=-1),
                 "c": _conv1d(rng, 1, 2, 8), "lif": _lif((2, 8)),
                 "output": nir.Output(np.array([1]))})
    _exact(ng, (1, 8), tmp)


def test_input_time_axis_seen_through_a_flatten(tmp):
    """An Input typed ``(T, C, L)`` (a time axis, as nirtorch-based exporters write) read
    by a Flatten whose input type is the per-sample ``(C, L)``: the time axis was kept as
    channels and the Linear after it refused (``expects (18,) input, got (252,)``)."""
    rng = np.random.default_rng(3)
    ng = _chain({"input": nir.Input(np.array([14, 3, 6])),
                 "flat": nir.Flatten(input_type={"input": np.array([3, 6])}, start_dim=0,
                                     end_dim=-1),
                 "fc": nir.Linear(_w(rng, 4, 18, scale=0.6)), "lif": _lif((4,)),
                 "output": nir.Output(np.array([1]))})
    _exact(ng, (3, 6), tmp)


@pytest.mark.parametrize("first", ["delay", "scale", "lif"])
def test_input_batch_axis_seen_through_shape_free_nodes(first, tmp):
    """An Input typed ``(1, C, L)`` whose first reader says nothing about its shape (a
    Delay of one value, a Scale or neuron with ``(1,)`` parameters) before a Conv1d: the
    batch axis was kept (an image of 1 channel) and the Conv1d refused (``input has 1
    channels, weight expects 3``)."""
    rng = np.random.default_rng(4)
    one = {"delay": nir.Delay(np.full(1, DT, np.float32)),
           "scale": nir.Scale(np.full(1, 1.5, np.float32)), "lif": _lif((1,), thr=0.2)}
    ng = _chain({"input": nir.Input(np.array([1, 3, 5])), "first": one[first],
                 "c": _conv1d(rng, 3, 2, 5), "lif2": _lif((2, 5)),
                 "output": nir.Output(np.array([1]))})
    _exact(ng, (3, 5), tmp, sim=first != "delay")


def test_input_time_axis_seen_through_per_channel_parameters(tmp):
    """An Input typed ``(T, C, H, W)`` read by a Delay of per-channel ``(C, 1, 1)``
    delays: only parameters of exactly the input's trailing shape told the axis before, so
    the time axis stayed and the Delay was refused (``per-neuron delays on a (14, 2, 4, 4)
    signal``)."""
    rng = np.random.default_rng(5)
    d = (DT * np.array([0, 2], np.float32)).reshape(2, 1, 1)
    ng = _chain({"input": nir.Input(np.array([T, 2, 4, 4])), "delay": nir.Delay(d),
                 "c": nir.Conv2d(input_shape=(4, 4), weight=_w(rng, 3, 2, 3, 3, scale=0.8),
                                 stride=1, padding=1, dilation=1, groups=1,
                                 bias=_w(rng, 3, scale=0.1) + 0.2),
                 "lif": _lif((3, 4, 4)), "output": nir.Output(np.array([1]))})
    _exact(ng, (2, 4, 4), tmp, sim=False)


def test_input_batch_axis_with_batched_neuron_parameters(tmp):
    """An Input typed ``(1, C, H, W)`` read by a neuron whose parameters are ``(1, C, H,
    W)`` too (both with the batch axis), then a Conv2d: the parameters alone allow rank 4
    or 3, so the batch axis was kept and the Conv2d refused (``expects a (C, H, W) input,
    got (1, 2, 5, 5)``); the neuron's readers now decide (rank 3)."""
    rng = np.random.default_rng(8)
    ng = _chain({"input": nir.Input(np.array([1, 2, 5, 5])), "l": _lif((1, 2, 5, 5), 0.3),
                 "c": nir.Conv2d(input_shape=(5, 5), weight=_w(rng, 2, 2, 3, 3), stride=1,
                                 padding=1, dilation=1, groups=1,
                                 bias=np.full(2, 0.3, np.float32)),
                 "l2": _lif((2, 5, 5), 0.3), "output": nir.Output(np.array([1]))})
    _exact(ng, (2, 5, 5), tmp)


def test_parameters_that_differ_only_in_unit_axes(tmp):
    """A conv's ``(4, 1, 1)`` output flattened from dim 1 is NIR's ``(4, 1)``, which the
    IR holds as ``(4,)``; a neuron with ``(4, 1)`` parameters reads it: refused before
    (``v_reset of shape (4, 1) does not fit the population (4,)``); only axes of size 1
    differ, so the same values in C order."""
    rng = np.random.default_rng(9)
    lif = _lif((4, 1), 0.3)
    lif.v_threshold = np.array([[0.2], [0.3], [0.4], [0.25]], np.float32)
    ng = _chain({"input": nir.Input(np.array([2, 3, 3])),
                 "c": nir.Conv2d(input_shape=(3, 3), weight=_w(rng, 4, 2, 3, 3, scale=0.5),
                                 stride=1, padding=0, dilation=1, groups=1,
                                 bias=np.full(4, 0.3, np.float32)),
                 "f": nir.Flatten(input_type={"input": np.array([4, 1, 1])}, start_dim=1,
                                  end_dim=-1),
                 "l": lif, "output": nir.Output(np.array([1]))})
    _exact(ng, (2, 3, 3), tmp)


@pytest.mark.parametrize("end", ["output", "threshold"])
@pytest.mark.parametrize("v_leak", [0.3, -0.2])
def test_cuba_readout_with_v_leak(end, v_leak, tmp):
    """A ``CubaLI`` with ``v_leak != 0`` read by an Output (its membrane) or by one
    Threshold (spyx's ``PSU_LIF`` form): refused before (``v_leak != 0 with a synaptic
    current``); now v's drive ``b = (dt/tau_mem) v_leak`` goes through the current as the
    CubaLIF's does (bias ``b (1 - alpha)`` from ``c[-1] = b``), exact against NIR's
    equations."""
    rng = np.random.default_rng(7)
    sh = (5,)
    f = lambda v: np.full(sh, v, np.float32)  # noqa: E731
    nodes = {"input": nir.Input(np.array([4])),
             "fc": nir.Affine(_w(rng, 5, 4), _w(rng, 5, scale=0.1)), "l": _lif(sh, 0.3),
             "fc2": nir.Linear(_w(rng, 5, 5)),
             "li": nir.CubaLI(tau_syn=f(3e-4), tau_mem=f(5e-4), r=f(2.0), v_leak=f(v_leak),
                              w_in=np.float32(1.5))}
    if end == "threshold":
        nodes["thr"] = nir.Threshold(f(0.2))
    nodes["output"] = nir.Output(np.array([5]))
    assert check_file(_chain(nodes), (4,), tmp) in ("exact", "exact+sim")


@pytest.mark.parametrize("pool", [nir.SumPool2d, nir.AvgPool2d])
def test_fast_engine_pool_of_the_input(pool):
    """``Input -> SumPool2d/AvgPool2d -> LIF`` (found by the fuzzer): the fast engine equals
    the reference engine bit for bit (its graded-input path ran the pool as a convolution
    and raised ``AttributeError: 'SumPool2d' object has no attribute 'output_padding'``)."""
    from nircompile.backends.loihi2_sim import build_network, simulate
    from nircompile.frontends.nir_import import nir_to_graph
    from nircompile.passes.pipelines import compile_graph
    ng = _chain({"input": nir.Input(np.array([2, 5, 4])),
                 "pool": pool(kernel_size=np.array([2, 2]), stride=np.array([1, 1]),
                              padding=np.array([0, 0])),
                 "lif": _lif((2, 4, 3), thr=0.5), "output": nir.Output(np.array([1]))})
    x = np.random.default_rng(6).random((2, 2, 5, 4)).astype(np.float32)
    comp = compile_graph(nir_to_graph(ng), calib=None, x_default=x, timesteps=T)
    net = build_network(comp.graph)
    ref = simulate(net, x, T, engine="reference")
    fast = simulate(net, x, T)
    assert ref.spikes.keys() == fast.spikes.keys()
    for n in ref.spikes:
        assert np.array_equal(ref.spikes[n], fast.spikes[n]), n
    assert any(v.any() for v in fast.spikes.values())


@pytest.fixture
def tmp(tmp_path):
    return tmp_path
