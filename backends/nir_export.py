"""``--target nir``: write the float network as a standard NIR file (``OUTDIR/model.nir``).

The exported graph is the float graph with BatchNorm folded (GroupNorm: the calibrated fold
of the compile passes) and none of the chip's lowering: pooling feeding a conv, pool ->
flatten -> linear and recurrence stay as written. Add nodes become summed edges, channel
concatenations feeding a conv are split per part (a pool or an upsampling of a concatenation
is the concatenation of the pooled parts: it moves before it, as does a relay). The file loads with ``nir.read`` (type
checking on).

Mapping (see ``docs/interop.md`` for the full table and the metadata keys):

* ``LIF`` with beta < 1 -> ``nir.LIF`` in snnTorch's convention (``snntorch/export_nir.py``):
  ``dt = 1e-4``, ``tau = dt / (1 - beta)``, ``r = tau / dt``, ``v_leak = 0``, ``v_reset = 0``;
  ``beta == 1`` everywhere -> ``nir.IF`` with ``r = 1``. Parameters are written per neuron
  (the population's full shape), as NIR's type checking requires.
* ``LIF`` with a synaptic current (``alpha``) -> ``nir.CubaLIF`` (``tau_syn = dt/(1-alpha)``,
  ``w_in = tau_syn/dt``); a ``recurrent`` synapse -> a node ``<lif>.recurrent`` with the loop
  edges ``lif -> <lif>.recurrent -> lif``; ``reset_delay=False`` -> metadata.
* A LIF's folded ``bias`` becomes the bias of its first bias-free Conv2d/Linear input (NIR
  Affine for a Linear), which is exact; if it has none, ``v_leak = bias / (1 - beta)``.
* ``Conv2d`` -> ``nir.Conv2d``; ``Linear`` -> ``nir.Linear`` / ``nir.Affine``; ``Flatten`` ->
  ``nir.Flatten(start_dim=0)`` (NIR shapes have no batch axis); pools -> ``nir.SumPool2d`` /
  ``nir.AvgPool2d``; a synapse's output factor that is not a power of two -> ``nir.Scale``
  (folded into the weights it would round otherwise).
* ``ConvTranspose2d``: NIR has no transposed convolution. With stride 1 (and no output
  padding) it is exactly a ``nir.Conv2d`` with the kernel flipped and transposed; with a
  stride > 1 it is that ``nir.Conv2d`` over the input zero-stuffed by the stride, which NIR
  cannot say: the node carries ``nircompile.stride`` / ``nircompile.output_padding`` metadata
  (read back exactly by nircompile; other readers see a stride-1 conv), the graph metadata
  ``nircompile.strided_transpose`` lists those nodes and the file skips NIR's type check.
* Non-square ``kh x kw`` kernels (every Conv1d) are written as the square kernel with a
  zero border and grown padding (nir 1.0's ``Conv2d`` types only square kernels right);
  nearest ``Upsample`` as the ones-kernel strided transposed conv it is (metadata route).
* Membrane outputs: a non-spiking integrator (``reset="none"`` read only as ``mem``,
  ``LeakyReadout``, ``Readout``) is ``nir.LI`` / ``nir.I`` (``nir.CubaLI`` with a synaptic
  current), whose output is the membrane; the
  membrane of a spiking LIF has no NIR form: ``nircompile.op = MembraneOutput`` on the Output
  (graph metadata ``nircompile.membrane_outputs``).
* What NIR cannot say goes into node metadata under ``nircompile.*`` keys: the reset
  mechanism (NIR's LIF resets to ``v_reset``; snnTorch's subtract reset is not expressible),
  the exact float32 ``beta`` (``tau`` round-trips it only approximately), the original op of a
  lowered node, bias placement, synaptic delays.
"""

from __future__ import annotations

import copy

import numpy as np

from nircompile.errors import UserError
from nircompile.ir.nir_forms import (grouped_to_dense, parse_shape, shape_str,  # noqa: F401
                                     transpose_to_conv_weight)
from nircompile.ir import (LIF, Add, AvgPool2d, Concat, Conv2d, ConvTranspose2d, Delay, Flatten,
                           Graph, IndexMap, Interpolate, Input, Linear, MembraneOutput, Output,
                           Readout, Relay, Scale, SumPool2d, Upsample)

from nircompile.target_contract import Needs, Target  # noqa: E402

DT = 1e-4  # snnTorch's export_to_nir convention
PRODUCER = "nircompile"


def _need_nir():
    try:
        import nir
    except ImportError as exc:  # pragma: no cover - nir is a hard dependency
        from nircompile.errors import MissingDependency
        raise MissingDependency("the nir target needs the 'nir' package: "
                                "pip install 'nir>=1.0.8,<1.1'") from exc
    return nir


# graph preparation ---------------------------------------------------------------------------
def _inline_nested_concats(g: Graph) -> None:
    """A concatenation read by another concatenation is replaced there by its own parts (the
    channel order is the same), so every concatenation that remains reads no concatenation;
    one that nothing reads any more is removed."""
    for name in list(g.topo_order()):
        if not isinstance(g.node(name), Concat):
            continue
        ins = []
        for i in g.inputs(name):
            ins += g.inputs(i) if isinstance(g.node(i), Concat) else [i]
        if ins != g.inputs(name):
            old = [i for i in g.inputs(name) if isinstance(g.node(i), Concat)]
            g.set_inputs(name, ins)
            for i in old:
                if not g.consumers(i) and i not in g.output_names():
                    g.remove(i)


def _lower_add_concat(graph: Graph) -> Graph:
    """Remove Add (NIR sums incoming edges) and Concat feeding Conv2d/ConvTranspose2d (split
    the consumer's weight by input channel: one synapse per concatenated part) or a Linear of
    concatenated flat features (by column block).

    Works on a copy; anything else with a Concat is refused (the folded graph from the passes
    has no Concat left)."""
    g = graph.copy()
    from nircompile.passes.lower import concat_after_channel_maps, concat_of_currents_as_sums
    concat_after_channel_maps(g)   # pool(cat(a, b)) == cat(pool(a), pool(b))
    concat_of_currents_as_sums(g)  # lif(cat(a(x), b(y))) == lif(a'(x) + b'(y))
    _inline_nested_concats(g)
    shapes = g.infer_shapes()
    for name in list(g.topo_order()):
        if name not in g:        # a consumer split (and removed) by an earlier concatenation
            continue
        node = g.node(name)
        if not isinstance(node, Concat):
            continue
        parts = g.inputs(name)
        sizes = [shapes[p][0] for p in parts]
        for dst in g.consumers(name):
            dn = g.node(dst)
            if isinstance(dn, Conv2d) and dn.groups == 1:
                axis = 1
            elif isinstance(dn, ConvTranspose2d) and dn.groups == 1:
                axis = 0
            elif isinstance(dn, Linear) and len(shapes[name]) == 1:
                axis = 1        # a Linear of concatenated flat features: its column blocks
            elif isinstance(dn, IndexMap):
                raise UserError(f"NIR export: {dst} concatenates along a spatial axis (a flat "
                                "concatenation gathered into the concatenated shape), which "
                                "NIR cannot say (it has no index map); concatenate along the "
                                "channels for NIR, or compile for loihi2-sim, loihi2 or onnx, "
                                "which lower it")
            else:
                raise UserError(f"NIR export: concatenation {name} feeds {dst} ({dn.op}); only "
                                "a Conv2d/ConvTranspose2d with groups=1 or a Linear of flat "
                                "features can be split per input "
                                "(run the compile passes first, or restructure the model)")
            lif_consumers = g.consumers(dst)
            off = 0
            new_names = []
            for k, (p, c) in enumerate(zip(parts, sizes)):
                sl = [slice(None)] * dn.weight.ndim
                sl[axis] = slice(off, off + c)
                off += c
                piece = copy.copy(dn)   # a shallow copy keeps every field (the class vars stay)
                piece.weight = np.ascontiguousarray(dn.weight[tuple(sl)])
                piece.bias = dn.bias if k == 0 else None
                nn = g.unique_name(f"{dst}.part{k}")
                g.add(nn, piece, [p])
                new_names.append(nn)
            if not all(isinstance(g.node(c), LIF) for c in lif_consumers):
                # only a population sums its inputs in the IR: the others (a concatenation,
                # an output, a pool) read the parts' sum (NIR: several edges, summed)
                total = g.unique_name(f"{dst}.sum")
                g.add(total, Add(), new_names)
                shapes[total] = shapes[dst]
                new_names = [total]
            for c in lif_consumers:
                ins = []
                for i in g.inputs(c):
                    ins += new_names if i == dst else [i]
                g.set_inputs(c, ins)
            g.remove(dst)
        if not g.consumers(name):
            g.remove(name)
    for name in list(g.topo_order()):
        node = g.node(name)
        if isinstance(node, Add):
            srcs = g.inputs(name)
            if len(set(srcs)) != len(srcs):
                raise UserError(f"NIR export: {name} adds {srcs} to itself; NIR cannot hold "
                                "two identical edges")
            for c in g.consumers(name):
                ins = []
                for i in g.inputs(c):
                    ins += srcs if i == name else [i]
                g.set_inputs(c, ins)
            g.remove(name)
    return g


def _full(a, shape) -> np.ndarray:
    return np.ascontiguousarray(np.broadcast_to(np.asarray(a, np.float32), shape)).astype(
        np.float32)


def _tau_for(beta: np.ndarray) -> np.ndarray:
    """float32 ``tau`` with ``1 - dt / tau == beta`` in float32 where a nearby value allows
    (snnTorch's importer computes exactly that), else the plain ``dt / (1 - beta)``."""
    b = beta.astype(np.float32)
    tau = (DT / (1.0 - b.astype(np.float64))).astype(np.float32)
    best = tau.copy()
    ok = (np.float32(1) - np.float32(DT) / tau) == b
    for k in range(1, 9):
        for sign in (1, -1):
            cand = tau
            for _ in range(k):
                cand = np.nextafter(cand, np.float32(np.inf * sign)).astype(np.float32)
            hit = ~ok & ((np.float32(1) - np.float32(DT) / cand) == b)
            best[hit] = cand[hit]
            ok |= hit
    return best


def _tau_or_inf(decay: np.ndarray) -> np.ndarray:
    """:func:`_tau_for`, and ``inf`` where the decay is 1 (no leak)."""
    one = decay.astype(np.float32) == 1
    tau = _tau_for(np.where(one, np.float32(0.5), decay))
    return np.where(one, np.float32(np.inf), tau).astype(np.float32)


def _drive_as_v_leak(name, node: LIF, drive: np.ndarray, betaf: np.ndarray, problems):
    """NIR's ``v_leak`` ``b / (1 - beta)`` of ``v``'s constant drive ``b`` per step; None
    (a problem) where the drive meets ``beta = 1``: ``tau = inf`` has no leak term."""
    if np.any((betaf == 1) & (np.asarray(drive) != 0)):
        problems.append(f"{name} ({node.op}): a constant drive of v with beta = 1 has no NIR "
                        "form (tau = inf leaves no v_leak term)")
        return None
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(betaf == 1, 0.0, np.asarray(drive, np.float64)
                     / (1 - betaf.astype(np.float64)))
    return v.astype(np.float32)


def _conv_from_transpose(node: ConvTranspose2d, name: str) -> tuple[np.ndarray, tuple]:
    """The kernel and padding of the stride-1 ``Conv2d`` over the input zero-stuffed by the
    transposed conv's stride (exactly the transposed conv; with stride 1 no stuffing)."""
    kh, kw = node.weight.shape[2:]
    pad = (node.dilation[0] * (kh - 1) - node.padding[0],
           node.dilation[1] * (kw - 1) - node.padding[1])
    if min(pad) < 0:
        raise UserError(f"NIR export: {name} (ConvTranspose2d) has padding {node.padding} larger "
                        "than its dilated kernel; no NIR Conv2d equals it")
    return transpose_to_conv_weight(node.weight, node.groups), pad


# the export ----------------------------------------------------------------------------------
def graph_to_nir(graph: Graph, timesteps: int | None = None):
    """The NIR graph (``nir.NIRGraph``) of a float IR graph with only exportable nodes."""
    nir = _need_nir()
    g = _lower_add_concat(graph)
    shapes = g.infer_shapes()
    bad = [f"{n} ({g.node(n).op})" for n in g.topo_order()
           if not isinstance(g.node(n), (Input, Output, LIF, Conv2d, ConvTranspose2d, Linear,
                                         Flatten, SumPool2d, AvgPool2d, Delay, Upsample,
                                         Scale))]
    maps = [n for n in g.topo_order() if isinstance(g.node(n), (IndexMap, Interpolate))]
    if maps:
        raise UserError(f"NIR export: {maps[0]} ({g.node(maps[0]).op}) has no NIR node; it is "
                        "written composed with the linear maps between two neuron layers into "
                        "one dense Linear, which needs a chain whose reader is a neuron layer "
                        "reading nothing else; give the chain its own neuron layer")
    rows = [n for n in g.topo_order() if isinstance(g.node(n), Linear)
            and len(shapes[g.inputs(n)[0]]) > 1]
    if rows:
        raise UserError(f"NIR export: {rows[0]} (Linear) is applied to each row of its "
                        f"per-sample {shapes[g.inputs(rows[0])[0]]} input; NIR's Affine / "
                        "Linear read one vector: flatten before it, or use another target")
    if bad:
        raise UserError("NIR export: cannot export " + ", ".join(bad) + "; these must be "
                        "folded first (the nir target exports the folded graph of the compile "
                        "passes)")
    if len(g.input_names()) != 1:
        raise UserError(f"NIR export: the graph has {len(g.input_names())} inputs; NIR export "
                        "supports one")

    # where each LIF's bias goes: the first bias-free Conv2d/Linear input used by it alone
    bias_host: dict[str, str] = {}
    for n in g.lif_names():
        lif = g.node(n)
        if lif.bias is None or not np.any(np.asarray(lif.bias)) or lif.syn_init is not None:
            continue   # (a start current keeps its bias on the population: v_leak)
        b = np.broadcast_to(np.asarray(lif.bias, np.float32), shapes[n])
        per_channel = b.ndim == 1 or np.array_equal(b, np.broadcast_to(b[:, :1, :1], b.shape))
        for src in g.inputs(n):
            sn = g.node(src)
            if (isinstance(sn, (Conv2d, Linear, ConvTranspose2d)) and sn.bias is None
                    and g.consumers(src) == [n] and per_channel):
                bias_host[src] = n
                break

    nodes, edges, problems = {}, [], []
    extension: list[str] = []   # strided transposed convs (metadata extension)
    membrane_ext: list[str] = []   # membrane outputs of spiking LIFs (metadata extension)
    passthrough: dict[str, list] = {}   # readout read as its input -> its synapses
    untyped: list[str] = []   # convs whose kernel nir 1.0's Conv2d types wrong
    for name in g.topo_order():
        node = g.node(name)
        ins = g.inputs(name)
        meta: dict = {}
        shape = shapes[name]
        if isinstance(node, Input):
            nodes[name] = nir.Input(input_type=np.array(shape))
        elif isinstance(node, MembraneOutput):
            # an LI/I population's output is its membrane (standard NIR); a spiking LIF's
            # membrane has no NIR output: nircompile's metadata extension (listed in the graph)
            nodes[name] = nir.Output(output_type=np.array(shape))
            meta["nircompile.op"] = "MembraneOutput"
            if not _membrane_only(g, ins[0]):
                membrane_ext.append(name)
        elif isinstance(node, Output):
            ins = passthrough.get(ins[0], ins)
            if node.shape is not None and tuple(shape) != tuple(shapes[ins[0]]):
                # the population's values returned reshaped (Output.shape): NIR says a
                # flattening, no other reshape
                if len(shape) != 1:
                    problems.append(f"{name} (Output): returns its population's values "
                                    f"reshaped to {tuple(shape)}, which NIR cannot say (only "
                                    "a flattening); return them flat or in their own shape")
                    continue
                flat = f"{name}.flatten"
                nodes[flat] = nir.Flatten(input_type=np.array(shapes[ins[0]]),
                                          start_dim=0, end_dim=-1)
                edges.extend((src, flat) for src in ins)
                ins = [flat]
            nodes[name] = nir.Output(output_type=np.array(shape))
        elif isinstance(node, (Conv2d, ConvTranspose2d, Upsample)):
            if isinstance(node, Upsample):   # nearest upsampling: a ones-kernel strided
                meta.update({"nircompile.op": "Upsample",    # transposed depthwise conv
                             "nircompile.scale": np.array(node.scale, np.int64)})
                node = upsample_as_transpose(node, shape[0])
            if isinstance(node, ConvTranspose2d):
                try:
                    w, pad = _conv_from_transpose(node, name)
                except UserError as exc:
                    problems.append(str(exc).removeprefix("NIR export: "))
                    continue
                meta.setdefault("nircompile.op", "ConvTranspose2d")
                meta["nircompile.padding"] = np.array(node.padding, np.int64)
                if node.stride != (1, 1) or node.output_padding != (0, 0):
                    # nircompile's extension: NIR has no zero-stuffing, so only a reader of
                    # these keys computes this node right (the file says so in its metadata)
                    meta.update({"nircompile.stride": np.array(node.stride, np.int64),
                                 "nircompile.output_padding":
                                     np.array(node.output_padding, np.int64)})
                    extension.append(name)
                stride, dil = (1, 1), node.dilation
            else:
                w, pad, stride, dil = node.weight, node.padding, node.stride, node.dilation
            bias = node.bias
            if name in bias_host:
                lif = g.node(bias_host[name])
                b = np.broadcast_to(np.asarray(lif.bias, np.float32), shapes[bias_host[name]])
                bias = np.ascontiguousarray(b[:, 0, 0])
                meta["nircompile.lif_bias_shape"] = shape_str(np.shape(lif.bias))
            if bias is None:
                bias = np.zeros(w.shape[0], np.float32)
            groups = int(node.groups)
            if groups > 1:
                # nir 1.0.8 types a grouped Conv2d's input as C_in/groups channels, which
                # fails its own type check; the block-diagonal dense kernel is the same map
                w = grouped_to_dense(np.asarray(w, np.float32), groups)
                meta["nircompile.groups"] = groups
                groups = 1
            w, pad = square_kernel(np.asarray(w, np.float32), pad, dil, meta)
            nodes[name] = nir.Conv2d(
                input_shape=tuple(int(s) for s in shapes[ins[0]][1:]),
                weight=w, stride=np.array(stride, np.int64),
                padding=np.array(pad, np.int64), dilation=np.array(dil, np.int64),
                groups=groups, bias=np.asarray(bias, np.float32))
            if w.shape[2] != w.shape[3] and name not in extension:
                # kh, kw of different parity: no square form; the true output type is
                # written and the file, like the strided transposes, skips nir's type check
                nodes[name].output_type = {"output": np.array(shape)}
                untyped.append(name)
            if node.bias is None and name not in bias_host:
                meta["nircompile.bias"] = "none"
        elif isinstance(node, Linear):
            bias = node.bias
            if name in bias_host:
                lif = g.node(bias_host[name])
                bias = np.broadcast_to(np.asarray(lif.bias, np.float32), shape).copy()
                meta["nircompile.lif_bias_shape"] = shape_str(np.shape(lif.bias))
            if bias is None:
                nodes[name] = nir.Linear(weight=np.asarray(node.weight, np.float32))
            else:
                nodes[name] = nir.Affine(weight=np.asarray(node.weight, np.float32),
                                         bias=np.asarray(bias, np.float32))
            if node.float_op != "linear":   # the order the source summed in (float, exact)
                meta["nircompile.float_op"] = node.float_op
        elif isinstance(node, Scale):   # a synapse's output times c (kept: exact order)
            nodes[name] = nir.Scale(scale=_full(node.value, shape))
        elif isinstance(node, Delay):   # NIR's delay is in time units: steps * dt
            nodes[name] = nir.Delay(delay=np.full(shape, node.steps * DT, np.float32))
        elif isinstance(node, Flatten):
            nodes[name] = nir.Flatten(input_type=np.array(shapes[ins[0]]), start_dim=0,
                                      end_dim=-1)
        elif isinstance(node, (SumPool2d, AvgPool2d)):
            cls = nir.AvgPool2d if isinstance(node, AvgPool2d) else nir.SumPool2d
            nodes[name] = cls(kernel_size=np.array(node.kernel_size, np.int64),
                              stride=np.array(node.stride, np.int64),
                              padding=np.array(node.padding, np.int64))
        elif isinstance(node, Relay):  # max pool of spikes = sum pool -> Heaviside(x - 0.5)
            nodes[name] = nir.Threshold(threshold=_full(node.threshold, shape))
            meta["nircompile.op"] = "Relay"
        elif isinstance(node, LIF) and _membrane_only(g, name):
            integ = integrator_node(name, node, shape, name in bias_host.values(), meta,
                                    problems)
            if integ is None:
                continue
            nodes[name] = integ
        elif isinstance(node, Readout):
            # an Output of a readout returns its per-step input I[t] + bias: in NIR, the
            # Output reads the readout's synapses (their edges are summed)
            cons = g.consumers(name)
            hosted = name in bias_host.values() or node.bias is None or not np.any(
                np.asarray(node.bias))
            if not hosted or not all(type(g.node(c)) is Output for c in cons):
                problems.append(f"{name} ({node.op}): a non-spiking readout read both as a "
                                "membrane and as its input, or with a bias no bias-free "
                                "Conv2d/Linear input carries, has no NIR form")
                continue
            passthrough[name] = ins
            continue
        elif isinstance(node, LIF):
            beta = np.clip(np.asarray(node.beta, np.float32), 0, 1)
            thr = _full(node.threshold, shape)
            betaf = _full(beta, shape)
            meta["nircompile.reset"] = node.reset
            meta["nircompile.beta"] = np.atleast_1d(beta).astype(np.float32)
            meta["nircompile.beta_shape"] = shape_str(beta.shape)
            if node.reset == "subtract":
                meta["nircompile.note"] = ("snnTorch reset by subtraction (v -= threshold at "
                                           "the next step); NIR's LIF resets to v_reset")
            bias = None
            if node.bias is not None and np.any(np.asarray(node.bias)):
                if name not in bias_host.values():
                    bias = _full(node.bias, shape)
                    meta["nircompile.bias"] = np.atleast_1d(node.bias).astype(np.float32)
                    meta["nircompile.bias_shape"] = shape_str(np.shape(node.bias))
            rest = start_state(name, node, shape, bias, problems)
            if rest is None:
                continue
            m0, bias = rest
            if m0 is not None:      # NIR's v = u + v_reset starts at 0: u = m0 = -v_reset
                thr = (thr.astype(np.float64) - m0).astype(np.float32)
            if node.syn_init is not None:
                meta["nircompile.bias"] = np.atleast_1d(node.syn_init).astype(np.float32)
                meta["nircompile.bias_shape"] = shape_str(np.shape(node.syn_init))
            if node.alpha is not None:
                meta["nircompile.alpha"] = np.atleast_1d(
                    np.clip(node.alpha, 0, 1)).astype(np.float32)
                meta["nircompile.alpha_shape"] = shape_str(np.shape(node.alpha))
                cuba = self_cuba(name, node, shape, betaf, None if node.syn_init is not None
                                 else bias, thr, problems)
                if cuba is None:
                    continue
                if node.syn_init is not None:   # v's drive b: v_leak - v_reset = b/(1-beta)
                    cuba.v_leak = _drive_as_v_leak(name, node, bias, betaf, problems)
                    if cuba.v_leak is None:
                        continue
                _shift_rest(cuba, m0, shape)
                nodes[name] = cuba
            elif np.all(betaf == 1):
                if bias is not None:
                    problems.append(f"{name} (LIF): beta = 1 with a bias and no bias-free "
                                    "Conv2d/Linear input to carry it; NIR IF has no leak term")
                    continue
                # NIR: dv/dt = R I, so v += I at step DT is R = 1/DT
                nodes[name] = nir.IF(r=np.full(shape, 1.0 / DT, np.float32), v_threshold=thr,
                                     v_reset=np.zeros(shape, np.float32))
                _shift_rest(nodes[name], m0, shape)
            elif np.any(betaf == 1):
                problems.append(f"{name} (LIF): beta is 1 for some neurons and < 1 for others; "
                                "NIR needs one neuron type per node")
                continue
            else:
                tau = _tau_for(betaf)
                r = (tau.astype(np.float64) / DT).astype(np.float32)
                v_leak = (np.zeros(shape, np.float32) if bias is None
                          else (bias.astype(np.float64) / (1 - betaf.astype(np.float64))
                                ).astype(np.float32))
                nodes[name] = nir.LIF(tau=tau, r=r, v_leak=v_leak, v_threshold=thr,
                                      v_reset=np.zeros(shape, np.float32))
                _shift_rest(nodes[name], m0, shape)
        else:  # pragma: no cover - filtered above
            problems.append(f"{name} ({node.op}): not exportable")
            continue
        delay = int(getattr(node, "delay", 0) or 0)
        if delay:
            meta["nircompile.delay_steps"] = delay
        if isinstance(node, LIF) and not node.reset_delay:
            meta["nircompile.reset_delay"] = 0
        nodes[name].metadata = meta
        for src in ins:
            edges.append((src, name))
        if isinstance(node, LIF) and node.recurrent is not None:
            rn = f"{name}.recurrent"            # the loop neuron -> synapse -> neuron
            nodes[rn] = _recurrent_node(node.recurrent, shape)
            nodes[rn].metadata = {**(nodes[rn].metadata or {}), "nircompile.recurrent_of": name}
            if getattr(node.recurrent, "groups", 1) > 1:
                nodes[rn].metadata["nircompile.groups"] = int(node.recurrent.groups)
            edges += [(name, rn), (rn, name)]
            if isinstance(nodes[rn], nir.Conv2d) and nodes[rn].weight.shape[2] != \
                    nodes[rn].weight.shape[3]:
                untyped.append(rn)
    if problems:
        raise UserError("NIR export: " + "; ".join(problems))
    gmeta = {"nircompile.producer": PRODUCER, "dt": DT, "nircompile.if_r": "1/dt",
             "nircompile.lif_convention": "snntorch"}
    if timesteps is not None:
        gmeta["timesteps"] = int(timesteps)
    if extension:   # NIR's type check sees a stride-1 conv there: skipped for those files
        gmeta["nircompile.strided_transpose"] = ",".join(extension)
    if membrane_ext:
        gmeta["nircompile.membrane_outputs"] = ",".join(membrane_ext)
    if untyped:
        gmeta["nircompile.untyped_kernels"] = ",".join(untyped)
    try:
        return nir.NIRGraph(nodes=nodes, edges=edges, metadata=gmeta,
                            type_check=not (extension or untyped))
    except Exception as exc:  # a type error here is a bug in the mapping above
        raise RuntimeError(f"NIR export produced an inconsistent graph: {exc}") from exc


def start_state(name, node: LIF, shape, bias, problems):
    """``(m0, bias)`` of a population's start state in NIR's terms: ``m0`` the start
    membrane (``LIF.mem_init`` full, float64; None at 0), written as ``v_reset = -m0``
    (NIR starts at ``v = 0``: the IR's ``m`` is ``v - v_reset``, its threshold and leak
    target shifted by ``v_reset``); ``bias`` the per-step drive of ``v`` (a start current
    ``syn_init = b`` with the current's bias ``b (1 - alpha)`` is the constant drive
    ``b``, NIR's ``v_leak``). None after a problem: a start state other than these, or with
    a reset other than NIR's (to zero)."""
    if node.starts_at_rest:
        return None, bias
    if node.reset != "zero":
        problems.append(f"{name} (LIF): a start state other than 0 with reset "
                        f"{node.reset!r} has no NIR form (NIR's neurons reset to v_reset)")
        return None
    m0 = None if node.mem_init is None else _full(node.mem_init, shape).astype(np.float64)
    if node.syn_init is None:
        return m0, bias
    c0 = _full(node.syn_init, shape).astype(np.float64)
    a = _full(np.clip(node.alpha, 0, 1), shape).astype(np.float64)
    b = np.zeros(shape) if bias is None else bias.astype(np.float64)
    if not np.allclose(b, c0 * (1 - a), rtol=1e-5, atol=1e-7 * max(1.0, np.abs(c0).max())):
        problems.append(f"{name} (LIF): a start current other than bias / (1 - alpha) has no "
                        "NIR form (NIR's current starts at 0)")
        return None
    return m0, c0.astype(np.float32)


def _shift_rest(neuron, m0, shape) -> None:
    """Write the start membrane ``m0`` (None: 0) as NIR's ``v_reset = -m0`` (``v_leak``
    shifted with it, the threshold already shifted by the caller)."""
    if m0 is None:
        return
    neuron.v_reset = (-m0).astype(np.float32)
    if hasattr(neuron, "v_leak"):
        neuron.v_leak = (np.asarray(neuron.v_leak, np.float64) - m0).astype(np.float32)


def _cuba_fields(name, node: LIF, shape, betaf, bias, kind: str, problems) -> dict | None:
    """The fields NIR's ``CubaLIF`` and ``CubaLI`` share, for a population with a synaptic
    current, in snnTorch's convention (``snntorch/export_nir.py``): ``tau_syn = dt / (1 -
    alpha)``, ``tau_mem = dt / (1 - beta)``, ``r = tau_mem / dt``, ``w_in = tau_syn / dt``
    (input gain 1), ``v_leak = 0``; a decay of 1 (no leak) is ``tau = inf`` with ``r`` or
    ``w_in = inf`` (lava-dl's ``lava_to_nir`` writing, which the importer reads as the
    limit: decay 1, gain 1); None after a problem (NIR ``kind``)."""
    alphaf = _full(np.clip(node.alpha, 0, 1), shape)
    if bias is not None:
        problems.append(f"{name} ({node.op}): a synaptic current with a bias and no bias-free "
                        f"Conv2d/Linear input to carry it ({kind}'s v_leak acts on v)")
        return None
    tau_syn, tau_mem = _tau_or_inf(alphaf), _tau_or_inf(betaf)
    return {"tau_syn": tau_syn, "tau_mem": tau_mem,
            "r": (tau_mem.astype(np.float64) / DT).astype(np.float32),
            "v_leak": np.zeros(shape, np.float32),
            "w_in": (tau_syn.astype(np.float64) / DT).astype(np.float32)}


def self_cuba(name, node: LIF, shape, betaf, bias, thr, problems):
    """``nir.CubaLIF`` of a LIF with a synaptic current (:func:`_cuba_fields`), resetting to
    0 at ``thr``; None after a problem."""
    fields = _cuba_fields(name, node, shape, betaf, bias, "CubaLIF", problems)
    return None if fields is None else _need_nir().CubaLIF(
        **fields, v_threshold=thr, v_reset=np.zeros(shape, np.float32))


def _cuba_integrator(name, node: LIF, shape, betaf, bias, meta: dict, problems):
    """``nir.CubaLI`` of a non-spiking integrator with a synaptic current
    (``c[t] = alpha c[t-1] + I[t]``, ``m[t] = beta m[t-1] + c[t]``; :func:`_cuba_fields`);
    the exact float32 alpha goes into ``meta``. None after a problem."""
    alpha = np.clip(np.asarray(node.alpha, np.float32), 0, 1)
    meta.update({"nircompile.alpha": np.atleast_1d(alpha).astype(np.float32),
                 "nircompile.alpha_shape": shape_str(alpha.shape)})
    fields = _cuba_fields(name, node, shape, betaf, bias, "CubaLI", problems)
    return None if fields is None else _need_nir().CubaLI(**fields)


def _membrane_only(g: Graph, name: str) -> bool:
    """Whether population ``name`` is a non-spiking integrator in NIR's sense: read only by
    membrane outputs, never reset (``reset="none"``, or a Readout / LeakyReadout, which never
    spike) and no recurrence. Its NIR form is ``LI`` (``I`` if beta = 1; ``CubaLI`` with a
    synaptic current), whose output is the membrane."""
    node = g.node(name)
    if not isinstance(node, LIF) or node.recurrent is not None:
        return False
    cons = g.consumers(name)
    if not cons or not all(isinstance(g.node(c), MembraneOutput) for c in cons):
        return False
    return isinstance(node, Readout) or node.reset == "none"


def integrator_node(name, node: LIF, shape, bias_hosted: bool, meta: dict, problems):
    """``nir.LI`` (beta < 1) or ``nir.I`` (beta = 1) of a non-spiking integrator
    ``m[t] = beta m[t-1] + I[t] + bias`` (:func:`_membrane_only`), in the LIF's convention:
    ``tau = dt / (1 - beta)``, ``r = tau / dt``, ``v_leak = bias / (1 - beta)`` (Euler:
    ``v += (dt/tau)(v_leak - v + r I)`` is exactly that update with gain 1); ``I``:
    ``r = 1 / dt`` (``v += r dt I``). None after a problem. The exact float32 beta, the
    threshold (never reached) and the IR node type go into ``meta``."""
    nir = _need_nir()
    drive = None
    if not node.starts_at_rest:
        drive = _current_drive(node, shape)
        if drive is None:
            problems.append(f"{name} ({node.op}): an integrator starting at a state other "
                            "than 0 has no NIR form (NIR's LI / I start at v = 0)")
            return None
    beta = np.clip(np.asarray(node.beta, np.float32), 0, 1)
    betaf = _full(beta, shape)
    meta.update({"nircompile.op": type(node).__name__, "nircompile.reset": node.reset,
                 "nircompile.beta": np.atleast_1d(beta).astype(np.float32),
                 "nircompile.beta_shape": shape_str(beta.shape)})
    thr = np.asarray(node.threshold, np.float32)
    if np.all(np.isfinite(thr)):   # (a readout's is infinite: the importer's default)
        meta.update({"nircompile.threshold": np.atleast_1d(thr),
                     "nircompile.threshold_shape": shape_str(thr.shape)})
    bias = None
    if node.bias is not None and np.any(np.asarray(node.bias)) and not bias_hosted:
        bias = _full(node.bias, shape)
        meta["nircompile.bias"] = np.atleast_1d(node.bias).astype(np.float32)
        meta["nircompile.bias_shape"] = shape_str(np.shape(node.bias))
    if drive is not None:   # v's constant drive b through the current: CubaLI's v_leak
        meta["nircompile.bias"] = np.atleast_1d(node.syn_init).astype(np.float32)
        meta["nircompile.bias_shape"] = shape_str(np.shape(node.syn_init))
        cuba = _cuba_integrator(name, node, shape, betaf, None, meta, problems)
        if cuba is not None:
            cuba.v_leak = _drive_as_v_leak(name, node, drive, betaf, problems)
        return None if cuba is None or cuba.v_leak is None else cuba
    if node.alpha is not None:
        return _cuba_integrator(name, node, shape, betaf, bias, meta, problems)
    if np.all(betaf == 1):
        if bias is not None:
            problems.append(f"{name} ({node.op}): an integrator (beta = 1) with a bias and no "
                            "bias-free Conv2d/Linear input to carry it; NIR I has no leak term")
            return None
        return nir.I(r=np.full(shape, 1.0 / DT, np.float32))
    if np.any(betaf == 1):
        problems.append(f"{name} ({node.op}): beta is 1 for some neurons and < 1 for others; "
                        "NIR needs one neuron type per node")
        return None
    tau = _tau_for(betaf)
    v_leak = (np.zeros(shape, np.float32) if bias is None
              else (bias.astype(np.float64) / (1 - betaf.astype(np.float64))).astype(np.float32))
    return nir.LI(tau=tau, r=(tau.astype(np.float64) / DT).astype(np.float32), v_leak=v_leak)


def _current_drive(node: LIF, shape) -> np.ndarray | None:
    """The constant per-step drive ``b`` of ``v`` (float64, full) of a population with a
    synaptic current whose only start state is the start current ``syn_init = b`` with the
    current's bias ``b (1 - alpha)`` (what the importer makes of NIR's ``CubaLI`` /
    ``CubaLIF`` ``v_leak``: the bias part of ``c`` stays ``b`` at every step); None for any
    other start state."""
    if node.alpha is None or node.syn_init is None or (
            node.mem_init is not None and np.any(np.asarray(node.mem_init))):
        return None
    c0 = _full(node.syn_init, shape).astype(np.float64)
    a = _full(np.clip(node.alpha, 0, 1), shape).astype(np.float64)
    b = np.zeros(shape) if node.bias is None else _full(node.bias, shape).astype(np.float64)
    if not np.allclose(b, c0 * (1 - a), rtol=1e-5, atol=1e-7 * max(1.0, np.abs(c0).max())):
        return None
    return c0


def upsample_as_transpose(node: Upsample, channels: int) -> ConvTranspose2d:
    """Nearest upsampling by ``(sh, sw)`` as the transposed convolution it is: stride
    ``(sh, sw)``, a depthwise ``sh x sw`` kernel of ones (each output pixel is one input pixel
    times 1: exact in float)."""
    sh, sw = node.scale
    return ConvTranspose2d(weight=np.ones((channels, 1, sh, sw), np.float32), bias=None,
                           stride=(sh, sw), padding=(0, 0), output_padding=(0, 0),
                           dilation=(1, 1), groups=channels)


def square_kernel(w: np.ndarray, pad, dil, meta: dict):
    """nir 1.0.8's ``Conv2d`` computes its output size with ``weight.shape[2]`` on both axes,
    so a ``kh x kw`` kernel with ``kh != kw`` (every Conv1d, a ``1 x k`` Conv2d in the IR)
    gets the wrong type. The same map with a square kernel: the kernel embedded in the
    middle of a ``K x K`` zero kernel (``K = max(kh, kw)``) and the padding of the short axis
    grown by ``d (K - k) / 2``; the original size goes into ``nircompile.kernel`` (the
    importer crops it back). Needs ``K - k`` even on the short axis (kernels of one parity;
    otherwise the kernel is kept and the caller writes the output type itself)."""
    kh, kw = w.shape[2:]
    if kh == kw:
        return w, tuple(pad)
    k = max(kh, kw)
    if (k - kh) % 2 or (k - kw) % 2:
        return w, tuple(pad)
    oh, ow = (k - kh) // 2, (k - kw) // 2
    sq = np.zeros(w.shape[:2] + (k, k), np.float32)
    sq[:, :, oh:oh + kh, ow:ow + kw] = w
    meta["nircompile.kernel"] = np.array([kh, kw], np.int64)
    meta["nircompile.kernel_padding"] = np.array(pad, np.int64)
    return sq, (pad[0] + dil[0] * oh, pad[1] + dil[1] * ow)


def _recurrent_node(rec, shape):
    """NIR node of a LIF's recurrent synapse (``nir.Affine``/``Linear``/``Conv2d``)."""
    nir = _need_nir()
    if isinstance(rec, Linear):
        if rec.bias is None:
            return nir.Linear(weight=np.asarray(rec.weight, np.float32))
        return nir.Affine(weight=np.asarray(rec.weight, np.float32),
                          bias=np.asarray(rec.bias, np.float32))
    w, groups = np.asarray(rec.weight, np.float32), int(rec.groups)
    if groups > 1:
        w, groups = grouped_to_dense(w, groups), 1
    bias = rec.bias if rec.bias is not None else np.zeros(w.shape[0], np.float32)
    meta: dict = {}
    w, pad = square_kernel(w, rec.padding, rec.dilation, meta)
    node = nir.Conv2d(input_shape=tuple(int(s) for s in shape[1:]), weight=w,
                      stride=np.array(rec.stride, np.int64),
                      padding=np.array(pad, np.int64),
                      dilation=np.array(rec.dilation, np.int64), groups=groups,
                      bias=np.asarray(bias, np.float32))
    if w.shape[2] != w.shape[3]:   # kernel sizes of different parity (square_kernel)
        node.output_type = {"output": np.array(shape)}
    node.metadata = meta
    return node


def write_nir(graph: Graph, path, timesteps: int | None = None):
    nir = _need_nir()
    ng = graph_to_nir(graph, timesteps)
    nir.write(str(path), ng)
    return ng


def _needs_passes(graph: Graph) -> bool:
    """GroupNorm needs the calibrated fold of the compile passes; nothing else does."""
    from nircompile.ir import GroupNorm
    return bool(graph.of_type(GroupNorm))


def _folded_graph(ctx, compiled) -> Graph:
    """The float graph with BatchNorm folded (exact) and nothing lowered: NIR can say what the
    chip's lowering rules exist for (pooling feeding a conv, affine readouts, recurrence).
    With GroupNorm: the folded graph of the compile passes (``compiled``)."""
    if compiled is not None:
        return compiled.folded_graph if compiled.folded_graph is not None else compiled.graph
    return nir_float_graph(ctx.graph)


def nir_float_graph(graph: Graph) -> Graph:
    """``graph`` with BatchNorm folded and the structural forms NIR lacks rewritten exactly
    (``passes/structure.py``): LPPool2d(1) and divisible AdaptiveAvgPool2d as sum/average
    pools, constants into biases, MaxPool2d of spikes as a sum pool into a Threshold, other
    adaptive pools folded into the Flatten -> Linear that reads them; concatenated currents
    read by a population as the sum of widened synapses (``passes.lower.
    concat_of_currents_as_sums``: the same function, float32 sums possibly in another order,
    which the ``nir`` target's warnings name); index maps and bilinear resamplings composed
    into dense groups (``compose_linear.exact_linear_forms``, then with
    concatenations and sums split into the populations' edges where that is needed)."""
    from nircompile.ir import BatchNorm2d
    from nircompile.passes.fold import FoldBatchNorm
    from nircompile.passes.lower import FoldPoolIntoLinear
    from nircompile.passes.structure import Canonicalize, LowerMaxPool
    g = graph.copy()
    g, _ = Canonicalize()(g)
    if g.of_type(BatchNorm2d):
        g, _ = FoldBatchNorm()(g)
    g, _ = LowerMaxPool()(g)
    g, _ = FoldPoolIntoLinear(only_adaptive=True)(g)
    from nircompile.passes.compose_linear import exact_linear_forms
    from nircompile.passes.lower import concat_after_channel_maps, concat_of_currents_as_sums
    concat_after_channel_maps(g)
    concat_of_currents_as_sums(g)   # the sum of widened synapses the file holds
    g = exact_linear_forms(g)
    if g.of_type(IndexMap) or g.of_type(Interpolate):
        # a chain read beside other inputs of a population (a concatenation or a sum of
        # currents): with those split into the population's edges, the population and its
        # other inputs become dense groups too (``compose-dense``)
        from nircompile.ir import GraphError
        from nircompile.passes.compose_dense import ComposeDense
        try:
            g2 = _lower_add_concat(g)
            g2, _ = ComposeDense(upsampling=False)(g2)
            g = g2
        except (UserError, GraphError):
            pass      # graph_to_nir names the map it cannot hold
    return g


def run(ctx, compiled=None) -> int:
    g = _folded_graph(ctx, compiled)
    path = ctx.out.file("model.nir")
    ng = write_nir(g, path, ctx.timesteps)
    subtract = [n for n in g.lif_names() if (g.node(n).reset != "zero"
                or not g.node(n).reset_delay) and not _membrane_only(g, n)]  # LI/I: exact
    if subtract:
        kinds = sorted({g.node(n).reset if g.node(n).reset_delay else "immediate"
                        for n in subtract})
        ctx.warn(f"NIR export: {len(subtract)} population(s) use subtract reset or none "
                 f"({', '.join(kinds)}), which NIR's LIF cannot say; it is kept in node "
                 "metadata 'nircompile.reset' (NIR readers other than nircompile will reset "
                 "to zero)")
    if (order := _float_order_note(ctx.graph)):
        ctx.warn(order)
    for key, what, loss in _METADATA_WARNINGS:
        listed = str(ng.metadata.get(key, ""))
        if listed:
            names = listed.split(",")
            ctx.warn(f"NIR export: {len(names)} {what} ({', '.join(names[:3])}"
                     f"{' ...' if len(names) > 3 else ''}) {loss}")
    ctx.report["nir"] = {
        "file": "model.nir",
        "nodes": len(ng.nodes), "edges": len(ng.edges),
        "node_types": dict(sorted(_count(type(n).__name__ for n in ng.nodes.values()).items())),
        "dt": DT, "convention": "snnTorch export_to_nir (tau = dt/(1-beta), r = tau/dt)",
    }
    if ctx.console is not None:
        ctx.console.print(f"NIR: {len(ng.nodes)} nodes, {len(ng.edges)} edges -> model.nir")
    return 0


def _float_order_note(graph: Graph) -> str | None:
    """One warning naming the forms the file holds as the same function summed in another
    float32 order than the float target (None where there is none): a bilinear resampling
    composed into a dense Linear, concatenated currents read by a population as the sum of
    synapses widened with zero channels."""
    interp = [n for n in graph.topo_order() if isinstance(graph.node(n), Interpolate)]
    cats = [n for n in graph.topo_order() if isinstance(graph.node(n), Concat) and any(
        isinstance(graph.node(c), (LIF, Add)) for c in graph.consumers(n))]
    if not interp and not cats:
        return None
    what = ([f"bilinear resampling {', '.join(interp[:3])} (a dense Linear with the layers "
             "next to it)"] if interp else []) + (
        [f"concatenated currents {', '.join(cats[:3])} (a sum of synapses widened with zero "
         "channels)"] if cats else [])
    return ("NIR export: " + "; ".join(what) + ": the same function as the float target, "
            "its float32 sums in another order (membranes may differ in the last bit)")


def _count(items) -> dict:
    out: dict = {}
    for i in items:
        out[i] = out.get(i, 0) + 1
    return out



#: graph-metadata lists of what a standard NIR reader gets wrong: (key, what is listed, what
#: is lost), each reported as one warning of the ``nir`` target
_METADATA_WARNINGS = (
    ("nircompile.strided_transpose", "strided transposed convolution(s)",
     "have no NIR primitive; each is written as the NIR Conv2d over its zero-stuffed input with "
     "metadata 'nircompile.stride' (nircompile reads it back exactly; other NIR readers see a "
     "stride-1 conv of the wrong output size)"),
    ("nircompile.untyped_kernels", "convolution(s)",
     "have kernels with one even and one odd size, which nir 1.0's Conv2d types wrong (it sizes "
     "both axes by the first); the file is written without NIR's type check (nircompile reads "
     "it exactly; nir.read needs type_check=False)"),
    ("nircompile.membrane_outputs", "output(s)",
     "return the membrane of a spiking population, which NIR cannot say (a NIR neuron's output "
     "is its spikes): they carry metadata 'nircompile.op = MembraneOutput' (nircompile reads "
     "them back exactly; other NIR readers return the spikes there)"),
)

TARGET = Target("nir", "model.nir: the folded float network as a standard NIR graph",
                Needs.FOLDED, run, needs_passes=_needs_passes, outputs=("model.nir",))
