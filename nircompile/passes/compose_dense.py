"""The explicit-matrix fallback: a chain of linear maps with no structured form as one
dense synapse group.

Between two neuron populations any composition of linear maps is one affine map
``y = W x + b``, so it is exact on the chip as one :class:`~nircompile.ir.Linear` synapse
group (a form every target runs). ``compose-dense`` (after the structured compositions of
:mod:`.compose_linear` and :mod:`.structure`, which keep a conv, pool or dense form where
the composite has one) takes every chain that is left:

* a chain holding an :class:`~nircompile.ir.IndexMap` (a reshape, unflatten, permute,
  transpose or index map between layers), an :class:`~nircompile.ir.Interpolate` (a
  bilinear resampling) or an :class:`~nircompile.ir.AdaptiveAvgPool2d` whose windows do
  not tile its input (``canonicalize`` made every tiling one an ``AvgPool2d``; one read by
  ``Flatten -> Linear`` was folded into the Linear) or an :class:`~nircompile.ir.Upsample`
  that ``compose-upsample`` could not compose (a neuron reads the upsampled spikes, or the
  upsampled current of a conv with no transposed-conv form), or
* a synapse reading another linear node that no structured pass could compose (an
  overlapping pool into a padded conv, two convolutions whose outer padding makes them
  inexact as one conv, ``Linear -> Unflatten -> Conv``).

A chain runs from a spike source (an ``Input`` or a neuron population) through nodes with
one input and one consumer to the node whose readers are not linear (populations,
outputs). ``W`` and ``b`` are computed in float64 by pushing the zero input and the identity
basis through the chain with the float executor's own operations (``b = f(0)``,
``W[:, i] = f(e_i) - b``), then rounded to float32, the precision of every weight; the
result is checked against the chain on a random input before it replaces it. The matrix
size ``n_in * n_out * 8`` bytes is estimated before anything is built and a chain past
``max_entries`` (default 2^26 = 64M entries, 512 MiB in float64) is refused naming the
chain and the size. An index map that is a plain C-order flatten becomes a ``Flatten``
and one that is the identity is removed.

The target population of a dense group is flat ``(N,)`` (C order, the same neurons in the
same order): its per-channel parameters are broadcast to per-neuron arrays, and each reader
that needs its old shape reads it through an identity-order ``IndexMap`` (which is in turn
composed by this pass); an ``Output`` reads it flat. Its other synapse groups (a skip's conv
beside a bilinear upsampling's chain, both read by one population) become dense groups too,
each composed the same way and size-checked; a population with a convolutional recurrent
synapse is refused. An ``Output`` that reads a reshape of a population reads the population
(the same values in C order); one that reads any other index or linear map of it is
refused.
"""

from __future__ import annotations

import numpy as np
import torch

from nircompile.errors import UserError
from nircompile.ir import (LIF, AddConstant, AdaptiveAvgPool2d, BatchNorm2d, Conv2d,
                           ConvTranspose2d, Flatten, Graph, IndexMap, Input, Interpolate,
                           Linear, Output, Scale, SumPool2d, Upsample)

#: nodes that are affine maps of one input (the chain's members)
LINEAR_NODES = (Conv2d, ConvTranspose2d, Linear, SumPool2d, Flatten, IndexMap, Scale,
                Upsample, BatchNorm2d, AdaptiveAvgPool2d, AddConstant, Interpolate)
MAX_ENTRIES = 1 << 26
_CHUNK = 1 << 24  # float64 values held per basis chunk at any point of the chain


def _linear(graph: Graph, n: str) -> bool:
    return isinstance(graph.node(n), LINEAR_NODES) and len(graph.inputs(n)) == 1


def chain_through(graph: Graph, n: str, sources=(LIF, Input)) -> tuple[str, list[str]]:
    """``(source, chain)``: the maximal chain of linear nodes through ``n`` (module
    docstring); UserError where the linear maps around ``n`` branch or do not start at a
    node of type ``sources`` (a spike source)."""
    chain = [n]
    while True:
        (src,) = graph.inputs(chain[0])
        if not _linear(graph, src):
            break
        if len(graph.consumers(src)) != 1:
            raise UserError(f"{chain[0]}: the linear maps before it branch at {src} (read by "
                            f"{', '.join(graph.consumers(src))}); the dense fallback composes "
                            "one chain between two neuron layers; put a neuron after " + src)
        chain.insert(0, src)
    while True:
        cons = graph.consumers(chain[-1])
        lin = [c for c in cons if _linear(graph, c)]
        if not lin:
            break
        if len(cons) != 1:
            raise UserError(f"{chain[-1]} ({graph.node(chain[-1]).op}) feeds {', '.join(cons)}; "
                            "the dense fallback composes one chain between two neuron layers; "
                            f"put a neuron after {chain[-1]}")
        chain.append(lin[0])
    if not isinstance(graph.node(src), sources):
        raise UserError(f"{chain[0]} reads {src} ({graph.node(src).op}), not a neuron "
                        "population or the input; the dense fallback composes the linear maps "
                        "between two neuron layers")
    return src, chain


def _run(graph: Graph, src: str, chain: list[str], x: torch.Tensor) -> torch.Tensor:
    """The chain on ``x`` (float64, ``[B, *src_shape]``) with the executor's operations."""
    from nircompile.executor import FloatExecutor
    sub = Graph()
    sub.add("x", Input(shape=tuple(x.shape[1:])))
    prev = "x"
    for n in chain:
        prev = sub.add(n, graph.node(n), [prev])
    sub.add("y", Output(), [prev])
    ex = FloatExecutor(sub)
    ex.params = {n: {k: v.double() for k, v in p.items()} for n, p in ex.params.items()}
    return ex.step(x, keep={prev})[prev]


def dense_of(graph: Graph, src: str, chain: list[str], shapes,
             max_entries: int = MAX_ENTRIES) -> Linear:
    """The chain as one Linear ``(n_out, n_in)`` (module docstring), size checked first."""
    s_in, s_out = shapes[src], shapes[chain[-1]]
    n_in, n_out = int(np.prod(s_in)), int(np.prod(s_out))
    if n_in * n_out > max_entries:
        raise UserError(
            f"{' -> '.join([src] + chain)}: composing this chain of linear maps into one "
            f"explicit matrix needs {n_out} x {n_in} = {n_in * n_out:,} weights "
            f"({n_in * n_out * 8 / 2**20:,.0f} MiB in float64), over the bound of "
            f"{max_entries:,}; put a neuron layer inside the chain or use a structured form "
            "(conv, pool, flatten into a Linear)")
    widest = max(int(np.prod(shapes[n])) for n in [src] + chain)
    step = max(1, min(n_in, _CHUNK // max(widest, 1)))
    with torch.no_grad():
        b = _run(graph, src, chain, torch.zeros((1,) + tuple(s_in), dtype=torch.float64))
        b = b.reshape(-1)
        w = np.empty((n_out, n_in), np.float64)
        for lo in range(0, n_in, step):
            hi = min(n_in, lo + step)
            e = torch.zeros((hi - lo, n_in), dtype=torch.float64)
            e[torch.arange(hi - lo), torch.arange(lo, hi)] = 1.0
            y = _run(graph, src, chain, e.reshape((hi - lo,) + tuple(s_in)))
            w[:, lo:hi] = (y.reshape(hi - lo, -1) - b).numpy().T
    bias = b.numpy()
    lin = Linear(weight=w.astype(np.float32),
                 bias=bias.astype(np.float32) if np.any(bias) else None)
    _check(graph, src, chain, lin, s_in)
    return lin


def _check(graph, src, chain, lin: Linear, s_in) -> None:
    x = torch.as_tensor(np.random.default_rng(0).standard_normal((2,) + tuple(s_in)))
    with torch.no_grad():
        ref = _run(graph, src, chain, x).reshape(2, -1)
        got = x.reshape(2, -1) @ torch.as_tensor(lin.weight.astype(np.float64)).T
        if lin.bias is not None:
            got = got + torch.as_tensor(lin.bias.astype(np.float64))
    # the composite's weights are float32 roundings of float64 sums of float32 weights
    scale = float(ref.abs().max()) if ref.numel() else 0.0
    if not torch.allclose(ref, got, rtol=0.0, atol=max(1e-5 * scale, 1e-9)):
        raise UserError(f"{' -> '.join([src] + chain)}: the composed matrix does not "
                        "reproduce the chain (a non-linear step inside it)")


def _flatten_population(graph: Graph, n: str, old: tuple) -> None:
    """Population ``n`` of shape ``old`` made flat (module docstring)."""
    node = graph.node(n)
    size = int(np.prod(old))
    for f in ("beta", "threshold", "bias", "alpha", "mem_init", "syn_init"):
        a = getattr(node, f, None)
        if a is not None and np.ndim(a) > 0:
            setattr(node, f, np.ascontiguousarray(
                np.broadcast_to(np.asarray(a), old).reshape(size)))
    view = np.arange(size, dtype=np.int64).reshape(old)
    for c in list(graph.consumers(n)):
        if isinstance(graph.node(c), (Output, Flatten)):
            continue
        v = graph.unique_name(f"{n}.view")
        graph.add(v, IndexMap(index=view.copy()), [n])
        graph.replace_input(c, n, v)


class ComposeDense:
    """Chains with no structured form as one dense synapse group (module docstring)."""

    name = "compose-dense"

    def __init__(self, max_entries: int = MAX_ENTRIES, upsampling: bool = True):
        self.max_entries = int(max_entries)
        #: also compose the nearest upsamplings ``compose-upsample`` left (the chip's
        #: pipeline; an exporter with an upsampling node of its own keeps them)
        self.upsampling = upsampling
        self.report = {}

    def __call__(self, graph: Graph):
        done, flattened = [], []
        while True:
            n = self._next(graph)
            if n is None:
                break
            shapes = graph.infer_shapes()
            node = graph.node(n)
            if isinstance(node, IndexMap):
                (i,) = graph.inputs(n)
                if node.is_flatten(shapes[i]):       # the same values: a Flatten
                    graph.g.nodes[n]["node"] = Flatten()
                    continue
                if node.index.shape == tuple(shapes[i]) and np.array_equal(
                        node.index.reshape(-1), np.arange(node.index.size)):
                    graph.redirect(n, i)             # the identity
                    graph.remove(n)
                    continue
            src, chain = chain_through(graph, n)
            self._replace(graph, src, chain, shapes, flattened)
            done.append({"chain": [src] + chain, "shape": [int(np.prod(shapes[chain[-1]])),
                                                           int(np.prod(shapes[src]))]})
        self.report = {"composed": done, "flattened_populations": flattened}
        return graph, bool(done)

    def _next(self, graph: Graph) -> str | None:
        """The next node to compose: an IndexMap, a bilinear resampling, an adaptive
        average pool that does not tile its input or a nearest upsampling that
        ``compose-upsample`` left (a neuron reads it), or a synapse reading a linear node."""
        for n in graph.topo_order():
            node = graph.node(n)
            if isinstance(node, (IndexMap, Interpolate, AdaptiveAvgPool2d)) or (
                    self.upsampling and isinstance(node, Upsample)):
                return n
            if isinstance(node, LINEAR_NODES) and node.is_synapse and len(graph.inputs(n)) == 1:
                (src,) = graph.inputs(n)
                if isinstance(graph.node(src), Flatten):
                    (src,) = graph.inputs(src)
                if _linear(graph, src):
                    return n
        return None

    def _replace(self, graph: Graph, src: str, chain: list[str], shapes, flattened) -> None:
        last = chain[-1]
        readers = graph.consumers(last)
        outs = [r for r in readers if isinstance(graph.node(r), Output)]
        if outs:
            ims = [graph.node(n) for n in chain]
            if all(isinstance(m, IndexMap) for m in ims) and len(ims) == 1 and np.array_equal(
                    ims[0].index.reshape(-1), np.arange(ims[0].index.size)):
                graph.redirect(last, src)    # a reshape of a returned population: same values
                graph.remove(last)
                return
            raise UserError(
                f"{outs[0]} returns {' -> '.join([src] + chain)}, an index map or linear map "
                "of a population's output; the chip returns populations as they are: return "
                f"{src} and reorder the result after the run")
        for r in readers:
            rn = graph.node(r)
            if len(shapes[last]) > 1 and not isinstance(rn, (LIF, Output, Flatten)):
                raise UserError(
                    f"{' -> '.join([src] + chain)} would be composed into one dense synapse "
                    f"group, whose flat output {r} ({rn.op}) cannot read in place of the "
                    f"{tuple(shapes[last])} tensor; give the chain its own neuron layer")
            if isinstance(rn, LIF) and len(shapes[last]) > 1 and isinstance(rn.recurrent,
                                                                            Conv2d):
                raise UserError(
                    f"{' -> '.join([src] + chain)} is composed into one dense synapse group, "
                    f"so the population {r} becomes flat, but {r} also reads a recurrent "
                    "conv; give the chain its own neuron layer")
        # a population this group makes flat reads its other groups as dense groups too
        others = []
        if len(shapes[last]) > 1:
            for r in readers:
                if not isinstance(graph.node(r), LIF):
                    continue
                for o in graph.inputs(r):
                    if o == last or any(o == c[-1] for _, c in others):
                        continue
                    why = None
                    if not _linear(graph, o):
                        why = f"{o} ({graph.node(o).op}) is no synapse"
                    else:
                        try:
                            others.append(chain_through(graph, o))
                        except UserError as e:
                            why = str(e)
                    if why is None and not set(graph.consumers(o)) <= set(readers):
                        why = f"{o} is also read by " + ", ".join(
                            c for c in graph.consumers(o) if c not in readers)
                    if why is not None:
                        raise UserError(
                            f"{' -> '.join([src] + chain)} is composed into one dense synapse "
                            f"group, so the population {r} becomes flat, and its other input "
                            f"{o} cannot become a dense group ({why}); give the chain its own "
                            "neuron layer")
        dense = [(src, chain, dense_of(graph, src, chain, shapes, self.max_entries))]
        dense += [(s, c, dense_of(graph, s, c, shapes, self.max_entries)) for s, c in others]
        for s, c, lin in dense:
            ins = [s]
            if len(shapes[s]) > 1:
                fl = graph.unique_name(f"{c[0]}.flat")
                graph.add(fl, Flatten(), [s])
                ins = [fl]
            name = graph.unique_name(f"{c[-1]}.dense")
            graph.add(name, lin, ins)
            for r in graph.consumers(c[-1]):
                graph.replace_input(r, c[-1], name)
            for n in reversed(c):
                graph.remove(n)
        if len(shapes[last]) > 1:
            for r in readers:
                if isinstance(graph.node(r), LIF):
                    _flatten_population(graph, r, shapes[last])
                    flattened.append(r)
