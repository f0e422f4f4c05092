"""Lowering to populations and synapse groups.

After these passes (and the norm folds) a graph holds only ``Input``, ``Output``, ``LIF``,
synapse nodes (``Conv2d``, ``ConvTranspose2d``, ``Linear``, ``SumPool2d``, ``AvgPool2d``) and
``Flatten`` (only between a LIF/Input and a Linear):

* every synapse node has exactly one input (Input, LIF or Flatten), ``bias=None``, and only
  LIF consumers: it is one *synapse group*;
* every LIF's inputs are one or more synapse groups; their sum is the population input;
* the per-channel biases live in ``LIF.bias`` (shape ``(C, 1, 1)`` or ``(N,)``);
* Outputs read LIFs.

Naming: a synapse ``D`` split per source ``S`` becomes ``D[S]`` (``ub4_4.conv.conv[ub4_4.up.lif]``);
if the same source occurs twice the second copy is ``D[S].1`` (``Graph.unique_name``). Nested
concatenations are flattened first, so ``cat(up, cat(c2, pool))`` gives three groups.
"""

from __future__ import annotations

import copy

import numpy as np

from nircompile.errors import UserError
from nircompile.ir import (LIF, SYNAPSE_TYPES, AdaptiveAvgPool2d, Add, Concat, Conv2d,
                           ConvTranspose2d, Delay, Flatten, Graph, IndexMap, Input, Interpolate,
                           Linear, Output, SumPool2d, Upsample)

from .compose_dense import ComposeDense, chain_through

SPIKE_SOURCES = (LIF, Input)
#: why a ``Delay`` node (NIR ``Delay``) has no lowered form
DELAY_REFUSAL = ("a delay of whole steps runs on the float target (and the NIR export) only; "
                 "the integer targets' aligned schedule has no synaptic delay (their delays "
                 "are the pipelined schedule's balancing)")


def _replace_with_many(graph: Graph, dst: str, old: str, new: list[str]) -> None:
    ins = []
    for i in graph.inputs(dst):
        ins.extend(new if i == old else [i])
    graph.set_inputs(dst, ins)


def _column_groups(graph, lin: str, srcs, inputs, bounds, hw: int) -> list[str]:
    """Replace Linear ``lin`` of a concatenation by one synapse group per source ``srcs[k]``:
    its column block ``[bounds[k] * hw, bounds[k + 1] * hw)`` reading ``inputs[k]`` (the
    bias on the first group only); returns the groups' names."""
    ln = graph.node(lin)
    groups = []
    for k, (s, inp) in enumerate(zip(srcs, inputs)):
        lo, hi = int(bounds[k]) * hw, int(bounds[k + 1]) * hw
        name = graph.unique_name(f"{lin}[{s}]")
        graph.add(name, _group_copy(ln, weight=np.ascontiguousarray(ln.weight[:, lo:hi]),
                                    bias=ln.bias if k == 0 else None), [inp])
        groups.append(name)
    _move_consumers_to_groups(graph, lin, groups)
    graph.remove(lin)
    return groups


#: linear maps of one tensor with no bias: ``f(a + b) = f(a) + f(b)``, so a split synapse's
#: reader of this kind is one copy per group (a nearest upsampling of a conv over a
#: concatenation: the upsampling of each group, composed with it later)
_DISTRIBUTIVE = (Upsample, Interpolate, SumPool2d, AdaptiveAvgPool2d, IndexMap)


def _move_consumers_to_groups(graph: Graph, syn: str, groups: list[str]) -> None:
    for dst in list(dict.fromkeys(graph.consumers(syn))):
        node = graph.node(dst)
        if isinstance(node, _DISTRIBUTIVE) and graph.inputs(dst) == [syn]:
            copies = []
            for g in groups:
                copies.append(graph.unique_name(f"{dst}[{g}]"))
                graph.add(copies[-1], _group_copy(node), [g])
            _move_consumers_to_groups(graph, dst, copies)
            graph.remove(dst)
            continue
        if not isinstance(node, (LIF, Add)):
            raise UserError(f"{syn} ({graph.node(syn).op}) feeds {dst} ({node.op}); after a "
                            "split only a LIF (or an Add feeding one) may read a synapse; put "
                            "a LIF after the synapse")
        _replace_with_many(graph, dst, syn, groups)


def _group_copy(syn, **changes):
    g = copy.deepcopy(syn)
    for k, v in changes.items():
        setattr(g, k, v)
    return g


def _per_channel_map(node) -> bool:
    """Whether ``node`` maps each channel on its own, the same way for every channel: a
    pool (sum or average), a nearest upsampling, a bilinear resampling, a relay
    (memoryless ``s = I > 0.5``) with one threshold."""
    from nircompile.ir import Interpolate, Relay, SumPool2d, Upsample
    if isinstance(node, Relay):
        return np.asarray(node.threshold).size == 1 and node.recurrent is None
    return isinstance(node, (SumPool2d, Upsample, Interpolate))


def concat_after_channel_maps(graph: Graph) -> bool:
    """A per-channel map of a channel concatenation is the concatenation of the map of each
    part (``pool(cat(a, b)) == cat(pool(a), pool(b))``, exact): the map moves before the
    concatenation (one copy per part), until no concatenation feeds such a map; the
    concatenation then reaches the synapse that splits it per input. Returns whether the
    graph changed."""
    import copy
    changed, any_change = True, False
    while changed:
        changed = False
        for name in list(graph.topo_order()):
            node = graph.node(name)
            ins = graph.inputs(name)
            if len(ins) != 1 or not isinstance(graph.node(ins[0]), Concat) or \
                    not _per_channel_map(node):
                continue
            src = ins[0]
            parts = [graph.add(graph.unique_name(f"{name}.part{k}"), copy.deepcopy(node), [p])
                     for k, p in enumerate(graph.inputs(src))]
            cat = graph.add(graph.unique_name(f"{src}.{name}"), Concat(), parts)
            graph.redirect(name, cat)
            graph.remove(name)
            if not graph.consumers(src) and src not in graph.output_names():
                graph.remove(src)
            changed = any_change = True
            break
    return any_change


def _into_channels(node, lo: int, total: int, in_shape, where: str):
    """A copy of the synapse ``node`` whose output has ``total`` channels, its own at
    ``[lo, lo + C)`` and zeros (weights and bias) elsewhere: the same function in its
    channels (its float32 sums may take another order), exact zeros in the others. A grouped
    convolution or a pool becomes an ungrouped one (the other groups' weights are zeros);
    None where ``node`` has no such form."""
    from nircompile.ir import SumPool2d
    from .compose_linear import _dense_groups, _pool_as_conv
    if isinstance(node, SumPool2d):
        node = _pool_as_conv(node, np.full(in_shape[0], node.tap()))
    node = copy.deepcopy(node)
    if isinstance(node, Conv2d):
        w = _dense_groups(node.weight, node.groups)
        full = np.zeros((total,) + w.shape[1:], np.float32)
        full[lo:lo + w.shape[0]] = w
        node.groups, c = 1, w.shape[0]
    elif isinstance(node, ConvTranspose2d):
        ci, og = node.weight.shape[:2]
        w = np.zeros((ci, og * node.groups) + node.weight.shape[2:], np.float32)
        for k in range(ci):
            g = k // (ci // node.groups)
            w[k, g * og:(g + 1) * og] = node.weight[k]
        full = np.zeros((ci, total) + w.shape[2:], np.float32)
        full[:, lo:lo + w.shape[1]] = w
        node.groups, c = 1, w.shape[1]
    elif isinstance(node, Linear):
        full = np.zeros((total, node.weight.shape[1]), np.float32)
        full[lo:lo + node.weight.shape[0]] = node.weight
        c = node.weight.shape[0]
    else:
        return None
    node.weight = full
    if node.bias is not None:
        b = np.zeros(total, np.float32)
        b[lo:lo + c] = node.bias
        node.bias = b
    return node


def _current_into_channels(graph: Graph, part: str, lo: int, total: int, shapes,
                           where: str) -> str | None:
    """The tensor ``part`` of a concatenation (a synapse's output, a sum of them, the
    nearest upsampling of one, or spikes through an identity group) as a tensor of ``total``
    channels holding it at ``[lo, lo + C)`` and zeros elsewhere; None where it is no such
    current."""
    node = graph.node(part)
    if isinstance(node, SPIKE_SOURCES):
        shp = shapes[part]
        c = shp[0]
        ident = (Conv2d(weight=np.eye(c, dtype=np.float32).reshape(c, c, 1, 1))
                 if len(shp) == 3 else Linear(weight=np.eye(c, dtype=np.float32)))
        ext = _into_channels(ident, lo, total, shp, where)
        return graph.add(graph.unique_name(f"{where}.identity[{part}]"), ext, [part])
    if isinstance(node, Concat):      # a nested concatenation: its parts at their offsets
        offsets = np.cumsum([lo] + [shapes[i][0] for i in graph.inputs(part)])
        terms = [_current_into_channels(graph, i, int(o), total, shapes, where)
                 for i, o in zip(graph.inputs(part), offsets)]
        if any(t is None for t in terms):
            for t in terms:
                if t is not None:
                    _remove_tree(graph, t)
            return None
        return graph.add(graph.unique_name(f"{part}[{where}]"), Add(), terms)
    if isinstance(node, (Add, Upsample)):
        terms = [_current_into_channels(graph, i, lo, total, shapes, where)
                 for i in graph.inputs(part)]
        if any(t is None for t in terms):
            for t in terms:
                if t is not None:
                    _remove_tree(graph, t)
            return None
        return graph.add(graph.unique_name(f"{part}[{where}]"), copy.deepcopy(node), terms)
    if not node.is_synapse or len(graph.inputs(part)) != 1:
        return None
    (src,) = graph.inputs(part)
    ext = _into_channels(node, lo, total, shapes[src], where)
    if ext is None:
        return None
    return graph.add(graph.unique_name(f"{part}[{where}]"), ext, [src])


def concat_of_currents_as_sums(graph: Graph) -> bool:
    """A channel concatenation of currents read by a neuron population (or by a sum that
    feeds one) is the sum of its parts, each a synapse group into its own channel range of
    the concatenated tensor (zero weights and bias in the others: ``cat(a(x), b(y)) ==
    a'(x) + b'(y)``, exact; in float32 the added zeros are exact, but a widened synapse may
    sum in another order, e.g. a wider matmul: membranes may differ in the last bit); the
    reader then reads that sum. Parts: synapse outputs, sums of them, nearest upsamplings of them
    (composed later), nested concatenations of such parts and spikes (an identity group).
    Returns whether the graph changed."""
    changed = False
    for name in list(graph.topo_order()):
        if name not in graph or not isinstance(graph.node(name), Concat):
            continue
        # a sum reading a concatenation of spikes alone is a sum of spike tensors (its
        # synapse after it is split per source by lower-add)
        currents = not all(isinstance(graph.node(p), SPIKE_SOURCES) for p in graph.inputs(name))
        readers = [d for d in graph.consumers(name) if isinstance(graph.node(d), LIF) or (
            currents and isinstance(graph.node(d), Add))]
        if not readers:
            continue
        shapes = graph.infer_shapes()
        total, lo, terms = shapes[name][0], 0, []
        for part in graph.inputs(name):
            t = _current_into_channels(graph, part, lo, total, shapes, name)
            if t is None:
                for done in terms:
                    _remove_tree(graph, done)
                terms = None
                break
            terms.append(t)
            lo += shapes[part][0]
        if terms is None:
            continue
        total_name = graph.add(graph.unique_name(f"{name}.sum"), Add(), terms)
        for d in readers:
            graph.set_inputs(d, [total_name if i == name else i for i in graph.inputs(d)])
        if not graph.consumers(name) and name not in graph.output_names():
            parts = graph.inputs(name)
            graph.remove(name)
            for p in parts:
                if not graph.consumers(p) and p not in graph.output_names() and \
                        not isinstance(graph.node(p), SPIKE_SOURCES):
                    _remove_tree(graph, p)
        changed = True
    return changed


def _remove_tree(graph: Graph, name: str) -> None:
    """Remove ``name`` and every node only it read (not neurons or inputs)."""
    ins = graph.inputs(name)
    graph.remove(name)
    for i in ins:
        if i in graph and not graph.consumers(i) and i not in graph.output_names() and \
                not isinstance(graph.node(i), SPIKE_SOURCES):
            _remove_tree(graph, i)


class LowerConcat:
    """Replace channel concatenations by synapse groups (module docstring); a pool, an
    upsampling or a relay of a concatenation first moves before it
    (:func:`concat_after_channel_maps`), and a concatenation of currents read by a
    population becomes the sum of its parts, each in its own channel range
    (:func:`concat_of_currents_as_sums`)."""

    name = "lower-concat"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        if not graph.of_type(Concat):
            return graph, False
        concat_after_channel_maps(graph)
        concat_of_currents_as_sums(graph)
        cats = graph.of_type(Concat)
        shapes = graph.infer_shapes()
        # flatten nested concatenations
        for c in cats:
            while any(isinstance(graph.node(i), Concat) for i in graph.inputs(c)):
                ins = []
                for i in graph.inputs(c):
                    ins.extend(graph.inputs(i) if isinstance(graph.node(i), Concat) else [i])
                graph.set_inputs(c, ins)
        split = {}
        for c in cats:
            if c not in graph:
                continue
            srcs = graph.inputs(c)
            sizes = [shapes[s][0] for s in srcs]
            bounds = np.cumsum([0] + sizes)
            for d in graph.consumers(c):
                node = graph.node(d)
                if isinstance(node, Concat):
                    continue  # already flattened into d
                if isinstance(node, (Conv2d, ConvTranspose2d)):
                    if node.groups != 1:
                        raise UserError(f"{d}: a grouped convolution (groups={node.groups}) "
                                        f"reads the concatenation {c}; not supported")
                    if graph.inputs(d) != [c]:
                        raise UserError(f"{d}: unexpected inputs {graph.inputs(d)}")
                    groups = []
                    for k, s in enumerate(srcs):
                        lo, hi = int(bounds[k]), int(bounds[k + 1])
                        w = node.weight[:, lo:hi] if isinstance(node, Conv2d) else node.weight[lo:hi]
                        name = graph.unique_name(f"{d}[{s}]")
                        graph.add(name, _group_copy(node, weight=np.ascontiguousarray(w),
                                                    bias=node.bias if k == 0 else None), [s])
                        groups.append(name)
                    _move_consumers_to_groups(graph, d, groups)
                    graph.remove(d)
                    split[d] = groups
                elif isinstance(node, IndexMap) and len(shapes[c]) == 1:
                    # a concatenation along a spatial axis (flat concatenation, then the
                    # gather into the concatenated shape): the chain of linear maps after it
                    # is one dense Linear of the flat concatenation (exact), split below
                    _, chain = chain_through(graph, d, sources=(Concat,))
                    before = set(graph.consumers(c))
                    ComposeDense()._replace(graph, c, chain, shapes, [])
                    (lin,) = [n for n in graph.consumers(c) if n not in before]
                    split[lin] = _column_groups(graph, lin, srcs, srcs, bounds, 1)
                elif isinstance(node, Linear) and len(shapes[c]) == 1:
                    # a Linear of concatenated flat tensors: its column blocks, one per source
                    split[d] = _column_groups(graph, d, srcs, srcs, bounds, 1)
                elif isinstance(node, Flatten):
                    hw = int(np.prod(shapes[c][1:]))
                    for lin in graph.consumers(d):
                        ln = graph.node(lin)
                        if not isinstance(ln, Linear):
                            raise UserError(f"{d} (Flatten of concatenation {c}) feeds {lin} "
                                            f"({ln.op}); only a Linear may read it")
                        flats = []
                        for s in srcs:
                            flats.append(graph.unique_name(f"{d}[{s}]"))
                            graph.add(flats[-1], Flatten(), [s])
                        split[lin] = _column_groups(graph, lin, srcs, flats, bounds, hw)
                    graph.remove(d)
                elif isinstance(node, Output):
                    raise UserError(f"{d} returns the concatenation {c} of "
                                    f"{', '.join(srcs)}; the chip returns each population as "
                                    "it is: return them as separate outputs (return "
                                    f"{', '.join(srcs)}) and concatenate them after the run")
                else:
                    raise UserError(f"{d} ({node.op}) reads the concatenation {c}; only "
                                    "Conv2d, ConvTranspose2d, Linear and Flatten->Linear can be "
                                    "split into synapse groups; put one of them after the concat")
            graph.remove(c)
        self.report = {"concats": cats, "split": split}
        return graph, True


class LowerAdd:
    """Remove ``Add`` nodes.

    * an Add of synapse outputs read by LIFs: the LIFs read the synapses directly (several
      inputs of a LIF are summed: its synapse groups);
    * an Add of spike tensors (LIF/Input outputs) read by synapses: each synapse is duplicated
      per source, ``conv(a + b) = conv(a) + conv(b)`` (names ``D[a]``, ``D[b]``).
    Nested Adds are flattened. Run to a fixed point.
    """

    name = "lower-add"

    def __init__(self):
        self.report = {"lowered": []}

    def __call__(self, graph: Graph):
        adds = graph.of_type(Add)
        if not adds:
            return graph, False
        for a in adds:
            if a not in graph:
                continue
            ins = []
            for i in graph.inputs(a):
                ins.extend(graph.inputs(i) if isinstance(graph.node(i), Add) else [i])
            graph.set_inputs(a, ins)
        for a in adds:
            if a not in graph:
                continue
            ins = graph.inputs(a)
            if any(isinstance(graph.node(i), Add) for i in ins):
                continue  # next iteration
            ups = [i for i in ins if isinstance(graph.node(i), Upsample)]
            if ups:
                # the upsampled output of a conv is a synapse output: its transposed conv
                from .compose_linear import ComposeUpsample
                shapes = graph.infer_shapes()
                for u in ups:
                    (src,) = graph.inputs(u)
                    ComposeUpsample._after_conv(graph, u, src, shapes)
            kinds = {type(graph.node(i)) for i in ins}
            cons = graph.consumers(a)
            spikes = [i for i in ins if isinstance(graph.node(i), SPIKE_SOURCES)]
            if spikes and len(spikes) < len(ins) and all(
                    _current(graph.node(i)) or i in spikes for i in ins):
                # current + spikes (spiking ResNet): the spikes enter through identity groups
                shapes = graph.infer_shapes()
                new = []
                for i in ins:
                    new.append(_identity_group(graph, a, i, shapes[i]) if i in spikes else i)
                graph.set_inputs(a, new)
                ins = new
            if all(_current(graph.node(i)) for i in ins):
                for d in cons:
                    nd = graph.node(d)
                    if isinstance(nd, Add):
                        continue
                    if not isinstance(nd, LIF):
                        scaled = [i for i in ins if i.endswith(".diagonal")]
                        if scaled and nd.is_synapse:   # fold-scale's factor on a spike term
                            raise UserError(
                                f"{a}: a difference or scaled sum of spike tensors (a - b, "
                                f"a + c * b) feeds {d} ({nd.op}); the "
                                "chip's synapses read unscaled spikes, so the factor needs a "
                                "layer of its own: apply the layer to each term (fc(a) - 2 * "
                                "fc(b)), or put the factor into a layer before the neuron")
                        raise UserError(f"{a}: a sum of synapse outputs feeds {d} ({nd.op}); "
                                        "only a LIF may read it")
                    _replace_with_many(graph, d, a, ins)
            elif all(isinstance(graph.node(i), SPIKE_SOURCES) for i in ins):
                for d in cons:
                    nd = graph.node(d)
                    if isinstance(nd, Add):
                        continue
                    if isinstance(nd, Flatten):
                        _split_flatten(graph, a, d, ins)
                        continue
                    if not nd.is_synapse or graph.inputs(d) != [a]:
                        raise UserError(f"{a}: a sum of spike tensors feeds {d} ({nd.op}); "
                                        "only a synapse (conv, linear, pooling) may read it")
                    groups = []
                    for k, s in enumerate(ins):
                        name = graph.unique_name(f"{d}[{s}]")
                        kw = {"bias": nd.bias if k == 0 else None} if hasattr(nd, "bias") else {}
                        graph.add(name, _group_copy(nd, **kw), [s])
                        groups.append(name)
                    _move_consumers_to_groups(graph, d, groups)
                    graph.remove(d)
            else:
                delayed = [i for i in ins if isinstance(graph.node(i), Delay)]
                if delayed:
                    raise UserError(f"{delayed[0]} (Delay): {DELAY_REFUSAL}")
                ups = [i for i in ins if isinstance(graph.node(i), Upsample)]
                if ups:
                    (src,) = graph.inputs(ups[0])
                    raise UserError(
                        f"{a}: adds the nearest upsampling {ups[0]} of {src} "
                        f"({graph.node(src).op}), which has no synapse form (the upsampling "
                        "of a Conv2d of stride 1, dilation 1 and padding below its kernel "
                        "size has: a transposed conv); upsample spikes, or such a conv")
                raise UserError(f"{a}: adds {sorted(k.__name__ for k in kinds)} outputs; an Add "
                                "must sum only synapse outputs or only spike tensors")
            if not graph.consumers(a):
                graph.remove(a)
                self.report["lowered"].append(a)
        return graph, True


def _current(node) -> bool:
    """Whether ``node``'s output is a synapse current for a sum read by a population: a
    synapse, or an index map or bilinear resampling (of one), which ``compose-dense``
    composes with the maps before it into a dense group of that population."""
    from nircompile.ir import Interpolate
    return node.is_synapse or isinstance(node, (IndexMap, Interpolate))


def _identity_group(graph: Graph, add: str, src: str, shape) -> str:
    """A synapse group from ``src`` whose output equals its input (weight 1): a depthwise
    1x1 convolution for ``(C, H, W)``, an identity matrix for ``(N,)``."""
    name = graph.unique_name(f"{add}.identity[{src}]")
    if len(shape) == 3:
        c = shape[0]
        node = Conv2d(weight=np.ones((c, 1, 1, 1), np.float32), groups=c)
    elif len(shape) == 1:
        node = Linear(weight=np.eye(shape[0], dtype=np.float32))
    else:
        raise UserError(f"{add}: a residual add of spikes of shape {shape} is not supported")
    graph.add(name, node, [src])
    return name


def _split_flatten(graph: Graph, add: str, flat: str, srcs: list[str]) -> None:
    """``Linear(Flatten(a + b))`` -> ``Linear(Flatten(a)) + Linear(Flatten(b))``."""
    for lin in graph.consumers(flat):
        ln = graph.node(lin)
        if not isinstance(ln, Linear):
            raise UserError(f"{add}: a sum of spike tensors is flattened into {lin} ({ln.op}); "
                            "only a Linear may read it")
        groups = []
        for k, s in enumerate(srcs):
            fl = graph.unique_name(f"{flat}[{s}]")
            graph.add(fl, Flatten(), [s])
            name = graph.unique_name(f"{lin}[{s}]")
            graph.add(name, _group_copy(ln, bias=ln.bias if k == 0 else None), [fl])
            groups.append(name)
        _move_consumers_to_groups(graph, lin, groups)
        graph.remove(lin)
    graph.remove(flat)


class IdentityGroups:
    """A LIF that reads a spike source directly (the network's input driving an encoding
    neuron layer, ``lif2(lif1(x))``) reads it through an identity synapse group instead
    (:func:`_identity_group`: weight 1, no bias), exact: the group's output is its input. A
    flat source of ``N`` values becomes an ``N x N`` identity matrix, refused past the dense
    groups' weight limit."""

    name = "identity-groups"

    def __init__(self):
        self.report = {"inserted": []}

    def __call__(self, graph: Graph):
        from .compose_dense import MAX_ENTRIES
        shapes = graph.infer_shapes()
        done = []
        for n in graph.of_type(LIF):
            for src in graph.inputs(n):
                if not isinstance(graph.node(src), SPIKE_SOURCES):
                    continue
                if len(shapes[src]) == 1 and shapes[src][0] ** 2 > MAX_ENTRIES:
                    raise UserError(f"{n} (LIF) reads {src} directly: an identity group of a "
                                    f"flat tensor of {shapes[src][0]} values would be "
                                    f"{shapes[src][0] ** 2} weights (limit {MAX_ENTRIES}); put "
                                    "a layer (Linear, conv) between them")
                graph.replace_input(n, src, _identity_group(graph, n, src, shapes[src]))
                done.append(n)
        self.report = {"inserted": done}
        return graph, bool(done)


def _selected_channels(index: np.ndarray, in_shape) -> list[int] | None:
    """The input channel of each output channel where the :class:`IndexMap` ``index`` of a
    ``(C, H, W)`` input takes whole channels (a channel slice, ``chunk`` / ``split`` along
    the channels, a channel permutation), distinct ones; None otherwise."""
    if len(in_shape) != 3 or index.ndim != 3 or tuple(index.shape[1:]) != tuple(in_shape[1:]):
        return None
    hw = int(in_shape[1]) * int(in_shape[2])
    plane = np.arange(hw, dtype=np.int64).reshape(in_shape[1:])
    chans = [int(index[k, 0, 0]) // hw for k in range(index.shape[0])]
    if len(set(chans)) != len(chans) or not all(
            np.array_equal(index[k], c * hw + plane) for k, c in enumerate(chans)):
        return None
    return chans


class SelectChannelsIntoConv:
    """A convolution (``groups=1``) reading whole channels of a tensor (an :class:`IndexMap`
    from ``x.chunk(2, 1)``, ``x[:, a:b]``, ``torch.split`` along the channels: YOLO's C2f
    and CSP blocks) reads the tensor itself, its kernel zero on the channels not selected:
    the same synapse group, exact (each added term is ``0 * x``), with no dense group."""

    name = "select-channels"

    def __init__(self):
        self.report = {"folded": []}

    def __call__(self, graph: Graph):
        shapes = graph.infer_shapes()
        done = []
        for m in graph.of_type(IndexMap):
            (src,) = graph.inputs(m)
            chans = _selected_channels(np.asarray(graph.node(m).index), shapes[src])
            if chans is None:
                continue
            for conv in list(dict.fromkeys(graph.consumers(m))):
                node = graph.node(conv)
                if type(node) is not Conv2d or node.groups != 1 or graph.inputs(conv) != [m]:
                    continue
                w = np.asarray(node.weight)
                full = np.zeros((w.shape[0], shapes[src][0]) + w.shape[2:], w.dtype)
                full[:, chans] = w
                graph.g.nodes[conv]["node"] = _group_copy(node, weight=full)
                graph.set_inputs(conv, [src])
                done.append(conv)
            if not graph.consumers(m):
                graph.remove(m)
        self.report = {"folded": done}
        return graph, bool(done)


class OutputsOfPopulations:
    """An Output that returns a C-order reshape of a population's values (``return
    spk.flatten(1)``, ``spk.view(B, -1)``, ``spk.reshape(B, C, -1)``: a chain of Flattens and
    index maps that keep the order) reads the population itself and returns its values
    reshaped (:attr:`Output.shape`): the same values in the same order, so every target
    returns what the float target does. The chain's nodes that nothing else reads go.
    (Another rearrangement, a permute of spikes, stays refused by ``check-lowered``.)"""

    name = "outputs-of-populations"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        shapes = graph.infer_shapes()
        done = []
        for o in graph.of_type(Output):
            chain, cur = [], graph.inputs(o)[0]
            while isinstance(graph.node(cur), (Flatten, IndexMap)):
                node = graph.node(cur)
                if isinstance(node, IndexMap) and not np.array_equal(
                        np.asarray(node.index).reshape(-1), np.arange(node.index.size)):
                    break
                chain.append(cur)
                cur = graph.inputs(cur)[0]
            if not chain or not isinstance(graph.node(cur), LIF):
                continue
            out = graph.node(o)
            out.shape = tuple(int(v) for v in shapes[o])
            graph.replace_input(o, chain[0], cur)
            for n in chain:
                if not graph.consumers(n):
                    graph.remove(n)
            done.append(o)
        self.report = {"outputs": done}
        return graph, bool(done)


class NeuronBeforeFlatten:
    """``syn -> Flatten -> LIF -> Linear`` becomes ``syn -> LIF -> Flatten -> Linear``: a
    neuron layer reading a flattened current (``lif(F.avg_pool2d(conv(x), 2).view(-1, n))``,
    snnTorch's NIR tutorial) is the same neurons with their ``(C, H, W)`` shape, C order.
    The LIF updates every neuron on its own, so flattening before or after it computes the
    same values bit for bit; its per-neuron ``(N,)`` parameters and start states take the
    synapse's shape (scalars stay). Done where the Flatten feeds only that LIF, the LIF
    reads only the Flatten and has no recurrent group, and every reader of its spikes is a
    ``Linear`` (the lowered form's place of a Flatten) or an Output, which then returns the
    population's values flat (:attr:`Output.shape`, C order: the same values as before;
    ``lif(conv(x).mean(-1))`` returned)."""

    name = "neuron-before-flatten"
    _PARAMS = ("beta", "threshold", "bias", "alpha", "mem_init", "syn_init")

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        shapes = graph.infer_shapes()
        moved = []
        for f in graph.of_type(Flatten):
            (src,) = graph.inputs(f)
            cons = graph.consumers(f)
            if not graph.node(src).is_synapse or len(cons) != 1:
                continue
            lif_name, shp = cons[0], tuple(shapes[src])
            lif = graph.node(lif_name)
            if not isinstance(lif, LIF) or graph.inputs(lif_name) != [f] or \
                    lif.recurrent is not None or len(shp) < 2:
                continue
            readers = graph.consumers(lif_name)
            if not readers or not all(isinstance(graph.node(r), (Linear, Output))
                                      for r in readers):
                continue
            n = int(np.prod(shp))
            params = {k: getattr(lif, k) for k in self._PARAMS if getattr(lif, k) is not None}
            if any(np.size(v) not in (1, n) for v in params.values()):
                continue
            for k, v in params.items():
                if np.size(v) == n:
                    setattr(lif, k, np.asarray(v).reshape(shp))
            graph.replace_input(lif_name, f, src)
            graph.set_inputs(f, [lif_name])
            for r in readers:
                if isinstance(graph.node(r), Output):   # the flat values, as returned
                    out = graph.node(r)
                    out.shape = tuple(out.shape) if out.shape is not None else (n,)
                else:
                    graph.replace_input(r, lif_name, f)
            if not graph.consumers(f):
                graph.remove(f)
            moved.append(lif_name)
        self.report = {"moved": moved}
        return graph, bool(moved)


class SplitSharedSynapses:
    """A synapse read by several LIFs (one conv's current driving two neuron layers, or a
    sum of synapses after :class:`LowerAdd` gave each reader the summands) becomes one
    synapse group per LIF: a copy of the synapse (its weights and bias) reading the same
    input, exact: each LIF receives the same current as before."""

    name = "split-shared-synapses"

    def __init__(self):
        self.report = {"split": []}

    def __call__(self, graph: Graph):
        done = []
        for syn in graph.topo_order():
            node = graph.node(syn)
            cons = list(dict.fromkeys(graph.consumers(syn)))
            if not node.is_synapse or len(cons) < 2 or not all(
                    isinstance(graph.node(c), LIF) for c in cons):
                continue
            for lif in cons[1:]:
                name = graph.unique_name(f"{syn}[{lif}]")
                graph.add(name, _group_copy(node), list(graph.inputs(syn)))
                graph.replace_input(lif, syn, name)
            done.append(syn)
        self.report = {"split": done}
        return graph, bool(done)


class AbsorbBias:
    """Move every synapse bias into the LIF(s) it feeds: ``LIF.bias`` (``(C,1,1)``/``(N,)``)."""

    name = "absorb-bias"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        shapes = graph.infer_shapes()
        moved = []
        for n in graph.of_type(*SYNAPSE_TYPES):
            node = graph.node(n)
            b = getattr(node, "bias", None)
            if b is None:
                continue
            for d in graph.consumers(n):
                lif = graph.node(d)
                if not isinstance(lif, LIF):
                    raise UserError(f"{n} ({node.op}) with a bias feeds {d} ({lif.op}); the "
                                    "bias can only be absorbed by a LIF: let a neuron layer "
                                    f"read {n} itself (flatten its spikes, not the current, "
                                    "and only for a Linear), or use the float or nir target")
                shp = shapes[d]
                bb = np.asarray(b, np.float32).reshape((-1,) + (1,) * (len(shp) - 1))
                bb = bb * np.ones((1,) + (1,) * (len(shp) - 1), np.float32)
                lif.bias = bb if lif.bias is None else (lif.bias + bb).astype(np.float32)
            node.bias = None
            moved.append(n)
        self.report = {"moved": moved}
        return graph, bool(moved)


def input_read_by(graph: Graph, n: str) -> tuple[str, list[str]] | None:
    """``(input, shape nodes)`` when Output ``n`` returns the graph's Input itself, directly
    or through Flattens only (a model returning its input beside its spikes); else None."""
    via, cur = [], n
    while len(graph.inputs(cur)) == 1:
        cur = graph.inputs(cur)[0]
        node = graph.node(cur)
        if isinstance(node, Input):
            return cur, via
        if not isinstance(node, Flatten):
            return None
        via.append(cur)
    return None


def check_lowered(graph: Graph) -> list[str]:
    """Every way ``graph`` breaks the lowered form (module docstring); empty: lowered."""
    problems = []
    passed = {}     # Output -> (Input, Flattens) of an Output that returns the input
    for n, node in graph.items():
        if isinstance(node, Output) and (hit := input_read_by(graph, n)) is not None:
            passed[n] = hit
    for n, node in graph.items():
        ins = [graph.node(i) for i in graph.inputs(n)]
        cons = [graph.node(c) for c in graph.consumers(n) if c not in passed]
        if isinstance(node, (Input,)):
            continue
        if n in passed:
            inp, via = passed[n]
            problems.append(
                f"{n} ({node.op}): returns the Input {inp!r} unchanged"
                + (f" (through {', '.join(via)})" if via else "")
                + ": no population computes it, so the chip has nothing to send for it; "
                "drop this output (the host has its input), or use --target float or nir")
        elif isinstance(node, Output):
            if not all(isinstance(i, LIF) for i in ins):
                problems.append(f"{n} (Output): reads {[i.op for i in ins]}, not a LIF")
        elif isinstance(node, LIF):
            bad = [graph.inputs(n)[k] for k, i in enumerate(ins) if not i.is_synapse]
            if bad:
                problems.append(f"{n} (LIF): inputs {bad} are not synapse groups")
        elif node.is_synapse:
            if len(ins) != 1 or not isinstance(ins[0], (LIF, Input, Flatten)):
                problems.append(f"{n} ({node.op}): must read one LIF, Input or Flatten")
            if getattr(node, "bias", None) is not None:
                problems.append(f"{n} ({node.op}): bias not absorbed into its LIF")
            if not all(isinstance(c, LIF) for c in cons):
                problems.append(f"{n} ({node.op}): feeds {[c.op for c in cons]}, not only LIFs")
            if isinstance(node, Linear) and ins and not isinstance(ins[0], Flatten) and \
                    len(graph.infer_shapes()[graph.inputs(n)[0]]) != 1:
                problems.append(f"{n} (Linear): input is not flat")
        elif isinstance(node, Flatten):
            if any(n in v[1] for v in passed.values()) and not cons:
                continue            # only a returned input reads it: said at its Output
            if not all(isinstance(i, (LIF, Input)) for i in ins) or \
                    not all(isinstance(c, Linear) for c in cons):
                problems.append(f"{n} (Flatten): allowed only between a LIF/Input and a Linear")
        elif isinstance(node, Delay):
            problems.append(f"{n} (Delay): {DELAY_REFUSAL}")
        else:
            problems.append(f"{n} ({node.op}): not allowed in the lowered graph")
    return problems


class FoldPoolIntoLinear:
    """``Linear(Flatten(Pool(x)))`` -> ``Linear'(Flatten(x))`` (exact: both are linear).

    A pooling layer read only by ``Flatten -> Linear`` is two synapse stages with no neuron
    between them, which one synapse group cannot hold; composing them gives one dense group.
    ``W'[o, c, h, w] = sum_{(i, j) whose window holds (h, w)} tap * W[o, c, i, j]``, i.e.
    the transpose of the pooling applied to ``W`` (computed in float64 as a vector-Jacobian
    product of the pooling)."""

    name = "fold-pool-into-linear"

    def __init__(self, only_adaptive: bool = False):
        self.only_adaptive = only_adaptive  # NIR export: fold only what NIR cannot say

    def __call__(self, graph: Graph):
        import torch
        import torch.nn.functional as F
        changed = False
        shapes = graph.infer_shapes()
        pool_types = [t for t in SYNAPSE_TYPES if t.__name__.endswith("Pool2d")]
        for pool in graph.of_type(*([] if self.only_adaptive else pool_types),
                                  AdaptiveAvgPool2d):
            cons = graph.consumers(pool)
            if len(cons) != 1 or not isinstance(graph.node(cons[0]), Flatten):
                continue
            flat = cons[0]
            lins = graph.consumers(flat)
            if not lins or not all(isinstance(graph.node(n), Linear) for n in lins):
                continue
            node = graph.node(pool)
            (src,) = graph.inputs(pool)
            c, h, w = shapes[src]
            _, ho, wo = shapes[pool]
            x0 = torch.zeros((1, c, h, w), dtype=torch.float64, requires_grad=True)
            if isinstance(node, AdaptiveAvgPool2d):
                y = F.adaptive_avg_pool2d(x0, node.output_size)
            else:
                y = F.avg_pool2d(x0, node.kernel_size, node.stride, node.padding,
                                 divisor_override=1) * node.tap()
            for lin in lins:
                wl = torch.as_tensor(graph.node(lin).weight, dtype=torch.float64)
                v = wl.reshape(wl.shape[0], c, ho, wo)
                rows = [torch.autograd.grad(y, x0, v[o:o + 1], retain_graph=True)[0]
                        for o in range(v.shape[0])]
                graph.node(lin).weight = torch.cat(rows).reshape(wl.shape[0], -1).numpy() \
                    .astype(np.float32)
            graph.set_inputs(flat, [src])
            graph.remove(pool)
            changed = True
        return graph, changed


class CheckLowered:
    """Raise :class:`UserError` when the graph is not in lowered form (no change): the
    model has a structure the target cannot hold, which is the user's to change."""

    name = "check-lowered"
    ensures = ("lowered",)

    def __call__(self, graph: Graph):
        problems = check_lowered(graph)
        if problems:
            raise UserError("the model cannot be lowered to populations and synapse groups: "
                            + "; ".join(problems[:5])
                            + ("" if len(problems) <= 5 else f" (+{len(problems) - 5} more)")
                            + " (README 'Supported models' lists the structures every target "
                            "holds exactly)")
        return graph, False


def group_source(graph: Graph, syn: str) -> str:
    """The spike source of a synapse group (through a Flatten)."""
    (src,) = graph.inputs(syn)
    if isinstance(graph.node(src), Flatten):
        (src,) = graph.inputs(src)
    return src
