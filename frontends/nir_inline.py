"""Inlining of nested NIR graphs and the graph-level forms the importer recognises
(``frontends/nir_import.py``): :func:`flatten` (nested graphs of any depth, names by path,
linear work), :func:`take_recurrent` (a neuron's own recurrent synapse, snnTorch's and
spyx's forms), :func:`drop_unused` (nodes no Output depends on), :func:`threshold_readers`
(``LI -> Threshold``), :func:`per_sample_shape` (an Input type's batch or time axes),
:func:`conv1d_as_2d` and :func:`rockpool_dt` (rockpool's exported neuron form), and the
forms nircompile's exporter writes for what nir 1.0 cannot type or say: :func:`crop_kernel`
(a non-square kernel written square), :func:`as_upsample` (nearest upsampling written as a
transposed conv)."""

from __future__ import annotations

import numpy as np

from nircompile.errors import UserError
from nircompile.ir import Upsample

NEURON_TYPES = ("LIF", "IF", "CubaLIF")
RECURRENT_TYPES = ("Affine", "Linear", "Conv2d", "Conv1d", "Scale")


class UnsupportedNIR(UserError):
    """The NIR graph uses nodes or parameters the IR cannot hold exactly (all listed)."""


MAX_NESTING = 32       #: levels of nested NIR graphs accepted
MAX_NODES = 100_000     #: NIR nodes accepted (after inlining)


def flatten(ng, problems: list[str], duplicates: list | None = None):
    """``(nodes, edges)`` of ``ng`` with nested NIR graphs inlined, at any depth up to
    :data:`MAX_NESTING`. A node's name is its path (``sub.node``, ``a.b.node``); a path that
    spells the same name as another node's (an outer ``sub.lif`` beside a subgraph ``sub``
    holding ``lif``) gets a ``~k`` suffix, so no two nodes merge.

    An edge into a subgraph enters its Input node(s), an edge out of it leaves its Output
    node(s); the inner Input/Output nodes are then removed (edges go straight through).

    An edge listed twice in one graph is one edge (snnTorch's and spyx's importers drop the
    repeat); ``duplicates``, when given, receives each repeated edge ``"a -> b"`` once."""
    import nir
    nodes: dict[tuple, object] = {}
    edges: list[tuple] = []
    ports: dict[tuple, tuple] = {}    # subgraph path -> (its Input paths, its Output paths)
    stack = [(ng, ())]
    count = 0
    while stack:
        g, path = stack.pop()
        if len(path) > MAX_NESTING:
            raise UnsupportedNIR(f"NIR graph nests subgraphs {len(path)} levels deep at "
                                 f"{'.'.join(path)!r}; nircompile accepts up to {MAX_NESTING}")
        count += len(g.nodes)
        if count > MAX_NODES:
            raise UnsupportedNIR(f"NIR graph declares more than {MAX_NODES:,} nodes (at least "
                                 f"{count:,}); nircompile imports graphs up to {MAX_NODES:,}")
        for k, n in g.nodes.items():
            p = path + (str(k),)
            if isinstance(n, nir.NIRGraph):
                ports[p] = ([p + (str(i),) for i, m in n.nodes.items() if isinstance(m, nir.Input)],
                            [p + (str(o),) for o, m in n.nodes.items()
                             if isinstance(m, nir.Output)])
                stack.append((n, p))
            else:
                nodes[p] = n
        seen: set = set()
        for a, b in g.edges:
            e = (path + (str(a),), path + (str(b),))
            if e in seen and duplicates is not None:
                duplicates.append(f"{'.'.join(e[0])} -> {'.'.join(e[1])}")
            seen.add(e)
            edges.append(e)
    # edges into / out of a subgraph go to its ports (a port may itself be a subgraph)
    def ends(x, side):
        out, todo = [], [x]
        while todo:
            y = todo.pop()
            if y in ports:
                todo += ports[y][side]
            else:
                out.append(y)
        return out

    flat = []
    for a, b in edges:
        missing = [x for x in (a, b) if x not in nodes and x not in ports]
        if missing:   # (NIR's edges name nodes of their own graph, never 'sub.node')
            problems.append(f"edge ({'.'.join(a)}, {'.'.join(b)}) names a node that does "
                            f"not exist in its graph: {'.'.join(missing[0])}")
            continue
        flat += [(x, y) for x in ends(a, 1) for y in ends(b, 0)]
    # splice out the inner Input/Output nodes of subgraphs (adjacency lists: linear work)
    inner = {p for p, n in nodes.items() if len(p) > 1 and isinstance(n, (nir.Input, nir.Output))}
    succ: dict[tuple, list] = {}
    pred: dict[tuple, list] = {}
    for a, b in dict.fromkeys(flat):
        succ.setdefault(a, []).append(b)
        pred.setdefault(b, []).append(a)

    def through(x):   # the real successors of x, skipping spliced ports
        out = []
        for y in succ.get(x, []):
            out += through(y) if y in inner else [y]
        return out

    result = []
    for a in nodes:
        if a in inner:
            continue
        result += [(a, b) for b in through(a)]
    names = {}
    taken: set[str] = set()
    for p in sorted((p for p in nodes if p not in inner), key=len):
        base = ".".join(p)
        name, k = base, 1
        while name in taken:
            k += 1
            name = f"{base}~{k}"
        taken.add(name)
        names[p] = name
    return ({names[p]: n for p, n in nodes.items() if p not in inner},
            list(dict.fromkeys((names[a], names[b]) for a, b in result)))


def take_recurrent(nodes: dict, edges: list) -> dict:
    """Remove every neuron's own recurrent synapse ``N -> W -> N`` (``W`` read only by ``N``,
    and read from ``N``) from ``nodes``/``edges``; returns ``{N: [(W name, W), ...]}`` (a
    neuron with several such loops receives their sum). A neuron's edge to itself,
    ``N -> N``, is the loop through an identity: ``W`` a ``Scale`` of ones.

    ``W`` read from ``N`` alone is the snnTorch form (``RLeaky``/``RSynaptic``: the subgraph's
    input enters ``N``). ``W`` read from ``N`` and from other nodes is spyx's form (its
    ``RLIF``/``RCuBaLIF`` subgraph's input enters ``W``): NIR sums the edges into ``W``, so
    ``N`` receives ``W(x + s[t-1]) = W x + W s[t-1]`` (an Affine's bias once). ``W`` then stays
    as ``N``'s feed-forward synapse of the other inputs, and its bias-free copy is the
    recurrent synapse."""
    found = {}
    selfs = [a for a, b in dict.fromkeys(edges) if a == b
             and type(nodes.get(a)).__name__ in NEURON_TYPES]
    if selfs:
        # a neuron's edge to itself: NIR sums its previous step's spikes into its input (an
        # edge that closes a loop delivers the previous step), the loop through an identity
        # synapse: a Scale of ones (one value, fits any population)
        import nir
        for n in selfs:
            found.setdefault(n, []).append((f"{n} -> {n}", nir.Scale(np.ones(1, np.float32))))
        edges[:] = [e for e in edges if not (e[0] == e[1] and e[0] in selfs)]
    pre: dict[str, list] = {}
    post: dict[str, list] = {}
    for a, b in edges:
        post.setdefault(a, []).append(b)
        pre.setdefault(b, []).append(a)
    drop, cut = set(), set()
    for w, node in list(nodes.items()):
        if type(node).__name__ not in RECURRENT_TYPES:
            continue
        p, q = pre.get(w, []), post.get(w, [])
        if len(q) != 1 or q[0] not in p or type(nodes[q[0]]).__name__ not in NEURON_TYPES:
            continue
        n = q[0]      # (several loops on one neuron: summed, NIR sums the edges into it)
        if p == q:
            found.setdefault(n, []).append((w, node))
            drop.add(w)
            del nodes[w]
        else:
            found.setdefault(n, []).append((w, _bias_free(node)))
            cut.add((n, w))
    if drop or cut:
        edges[:] = [e for e in edges if e[0] not in drop and e[1] not in drop and e not in cut]
    return found


def _bias_free(node):
    """``node`` (Affine/Linear/Conv2d/Conv1d/Scale) without its bias: an Affine is a
    Linear."""
    import copy

    import nir
    if isinstance(node, nir.Affine):
        return nir.Linear(weight=np.asarray(node.weight))
    if isinstance(node, (nir.Conv2d, nir.Conv1d)) and node.bias is not None:
        node = copy.copy(node)
        node.bias = np.zeros_like(np.asarray(node.bias))
    return node


def drop_unused(nodes: dict, edges: list) -> list[str]:
    """Remove (in place) the nodes no Output depends on (no path from them to an Output,
    e.g. a dangling node or a branch that ends in a neuron nothing reads): they change no
    output. Returns their names."""
    import nir
    pre: dict[str, list] = {}
    for a, b in edges:
        pre.setdefault(b, []).append(a)
    live = set()
    todo = [k for k, n in nodes.items() if isinstance(n, nir.Output)]
    while todo:
        k = todo.pop()
        if k in live:
            continue
        live.add(k)
        todo += pre.get(k, [])
    dead = [k for k, n in nodes.items() if k not in live and not isinstance(n, nir.Input)]
    if dead:
        gone = set(dead)
        for k in dead:
            del nodes[k]
        edges[:] = [e for e in edges if e[0] not in gone and e[1] not in gone]
    return dead


def threshold_readers(nodes: dict, edges: list) -> dict:
    """``{LI/I/CubaLI name: Threshold name}`` where the leaky integrator's only reader is one
    ``Threshold`` that reads nothing else: together ``s = v > threshold`` with ``v`` never
    reset, a spiking neuron without reset (spyx's ``PSU_LIF`` export; with ``CubaLI``, the
    same with a synaptic current)."""
    pre: dict[str, list] = {}
    post: dict[str, list] = {}
    for a, b in edges:
        post.setdefault(a, []).append(b)
        pre.setdefault(b, []).append(a)
    out = {}
    for k, n in nodes.items():
        if type(n).__name__ not in ("LI", "I", "CubaLI"):
            continue
        q = post.get(k, [])
        if len(q) == 1 and type(nodes[q[0]]).__name__ == "Threshold" and pre.get(q[0]) == [k]:
            out[k] = q[0]
    return out


def _shape_free(n) -> bool:
    """Whether NIR node ``n`` keeps its input's shape and says nothing about it: an
    elementwise node (neuron, readout, Threshold, Scale, Delay) whose parameters all have
    one value, or a Flatten of one axis (``start_dim == end_dim``: no change)."""
    name = type(n).__name__
    if name == "Flatten":
        return int(np.asarray(n.start_dim)) == int(np.asarray(n.end_dim))
    if name not in NEURON_TYPES + ("LI", "I", "CubaLI", "Threshold", "Scale", "Delay"):
        return False
    return all(np.size(v) == 1 for k, v in vars(n).items()
               if k not in ("input_type", "output_type", "metadata")
               and isinstance(v, np.ndarray))


def _telling(consumers: list, readers) -> list:
    """``consumers`` with each node that says nothing about its input's shape
    (:func:`_shape_free`) replaced by its own readers (``readers(node)``), transitively
    (each node once)."""
    out, seen, todo = [], set(), list(consumers)
    while todo:
        n = todo.pop(0)
        if id(n) in seen:
            continue
        seen.add(id(n))
        nxt = readers(n) if readers is not None and _shape_free(n) else None
        if nxt:
            todo += nxt
        else:
            out.append(n)
    return out


def per_sample_shape(shape: tuple, consumers: list, readers=None) -> tuple:
    """The per-sample shape of an Input whose type is ``shape``: ``shape`` less the leading
    axes (a batch or time axis, as nirtorch-based exporters write without ``ignore_dims``)
    that every consumer's parameters show it does not take (Affine/Linear ``(N,)`` with
    ``N = in_features``, Conv2d ``(C, H, W)`` with ``C = C_in`` (Conv1d ``(C, L)``), pools
    ``(C, H, W)``, a Flatten its input type, a neuron or Scale the shape of its
    parameters); ``shape`` itself when any consumer says nothing or takes it whole. An
    Output takes any shape, so it decides nothing beside other consumers. With
    ``readers`` (node -> the nodes reading it), a consumer that keeps the shape and says
    nothing about it (one value per parameter: a Delay, a scalar Scale or neuron; a
    Flatten of one axis) is read through to its readers."""
    import nir
    consumers = _telling(consumers, readers)
    if not all(isinstance(n, nir.Output) for n in consumers):
        consumers = [n for n in consumers if not isinstance(n, nir.Output)]
    ranks = set()
    for n in consumers:
        if isinstance(n, (nir.Affine, nir.Linear)):
            w = np.asarray(n.weight)
            r, ok = 1, w.ndim == 2 and len(shape) >= 1 and shape[-1] == w.shape[1]
        elif isinstance(n, nir.Conv2d):
            w = np.asarray(n.weight)
            r = 3
            ok = w.ndim == 4 and len(shape) >= 3 and \
                shape[-3] == w.shape[1] * int(np.asarray(n.groups))
        elif isinstance(n, nir.Conv1d):
            w = np.asarray(n.weight)
            r = 2
            ok = w.ndim == 3 and len(shape) >= 2 and \
                shape[-2] == w.shape[1] * int(np.asarray(n.groups))
        elif isinstance(n, (nir.SumPool2d, nir.AvgPool2d)):
            r, ok = 3, len(shape) >= 3
        elif isinstance(n, nir.Flatten) and _flatten_type(n) is not None:
            # its input type is its input's shape, up to leading batch/time axes of either
            # (the Input's (T, C, H, W) read by a Flatten typed (T, B, C, H, W)): the tail
            # both share, when the flatten leaves the type's axes before it alone
            it = _flatten_type(n)
            r = _common_tail(shape, it)
            ok = r == len(it) or (r >= 1 and _dim(n.start_dim, len(it)) >= len(it) - r)
            if not r and readers is not None:
                # a type that shares no axis with the input (sinabs writes (0, 0, 0, 0)):
                # nirtorch runs it as torch.nn.Flatten on the batched tensor, so its
                # readers decide: Affine/Linear of N inputs take the tail of N values
                r = _tail_of_size(shape, n, readers(n))
                ok = r is not None
        else:
            arrays = [v for k, v in vars(n).items()
                      if k not in ("input_type", "output_type", "metadata")
                      and isinstance(v, np.ndarray) and v.ndim]
            dims = [np.shape(v) for v in arrays]
            if not dims or type(n).__name__ not in NEURON_TYPES + ("LI", "I", "Threshold",
                                                                   "Scale", "Delay"):
                return tuple(shape)
            r = max(len(d) for d in dims)
            top = [d for d in dims if len(d) == r]
            lead = min(_copy_axes(a) for a in arrays if a.ndim == r)
            if lead and readers is not None and readers(n):
                # (1, C, H, W) parameters of a (1, C, H, W) type, or sinabs' (B, C, H, W) of
                # B copies for a (B, C, H, W) type: rank 4 or 3 (the leading axes a batch, as
                # fit() reads them); its readers decide when they can
                sub = len(per_sample_shape(shape, readers(n), readers))
                if r - lead <= sub < r:
                    top = [d[r - sub:] for d in top]
                    r = sub
            # its first axis is the input's, later ones may be 1 (a per-channel (C, 1, 1))
            ok = len(shape) >= r and all(
                d[0] == shape[len(shape) - r] and all(
                    a in (1, b) for a, b in zip(d[1:], shape[len(shape) - r + 1:]))
                for d in top)
        if not ok:
            return tuple(shape)
        ranks.add(r)
    if len(ranks) != 1 or not consumers:
        return tuple(shape)
    r = ranks.pop()
    return tuple(shape[len(shape) - r:]) if r < len(shape) else tuple(shape)


def _tail_of_size(shape: tuple, flat, readers: list) -> int | None:
    """The rank of the shortest tail of ``shape`` that a Flatten to its last axis (``flat``)
    turns into the input of every one of ``readers``, all Affine/Linear of one width; None
    when there is none."""
    import nir
    if not readers or not all(isinstance(c, (nir.Affine, nir.Linear))
                              and np.ndim(c.weight) == 2 for c in readers):
        return None
    widths = {int(np.shape(c.weight)[1]) for c in readers}
    if len(widths) != 1 or int(np.asarray(flat.end_dim)) != -1:
        return None
    (need,) = widths
    for k in range(1, len(shape) + 1):
        if int(np.prod(shape[len(shape) - k:])) == need:
            return k
    return None


def _copy_axes(a: np.ndarray) -> int:
    """The number of leading axes of ``a`` (all but its last) along which every slice is
    the same: axes of size 1, or a batch of copies (``nir_params.fit`` drops them)."""
    k = 0
    while k < a.ndim - 1 and (a.shape[k] == 1 or np.array_equal(
            a, np.broadcast_to(a[(slice(None),) * k + (slice(0, 1),)], a.shape))):
        k += 1
    return k


def _common_tail(a: tuple, b: tuple) -> int:
    """The number of trailing axes ``a`` and ``b`` share."""
    k = 0
    while k < min(len(a), len(b)) and a[len(a) - 1 - k] == b[len(b) - 1 - k]:
        k += 1
    return k


def _dim(d, rank: int) -> int:
    """A (numpy-style, possibly negative) dim of a type of ``rank`` axes as 0..rank-1."""
    return int(np.asarray(d)) % max(rank, 1)


def _flatten_type(node):
    """A NIR ``Flatten``'s input type as a tuple of ints, or None when it has none."""
    it = getattr(node, "input_type", None) or {}
    it = it.get("input") if isinstance(it, dict) else None
    if it is None or np.ndim(it) != 1 or not np.size(it):
        return None
    return tuple(int(v) for v in np.ravel(it))


def rockpool_dt(tau: np.ndarray, r: np.ndarray, file_dt: float | None = None) -> float | None:
    """The step ``d`` with ``r = tau exp(-d/tau) / d`` for every neuron (rockpool's export of
    ``LIFTorch``: ``nir.py``, ``_extract_rockpool_module``), or None when there is none.
    ``tau exp(-d/tau) / d`` falls with ``d``: bisection on the first neuron, checked on all.

    Not rockpool's form (None): ``r = 1`` for every neuron, NIR's unit resistance, the plain
    form the sinabs, norse and snnTorch exporters write (some ``d`` always solves
    ``tau exp(-d/tau) / d = 1``, which says nothing about the file); and an ``r`` whose ``d``
    is not the file's own ``dt`` (``file_dt``, from its metadata; rockpool writes none)."""
    t0, r0 = float(np.ravel(tau)[0]), float(np.ravel(r)[0])
    if not (t0 > 0 and r0 > 0 and np.isfinite(t0) and np.isfinite(r0)):
        return None
    if np.all(np.asarray(r) == 1):
        return None
    lo, hi = 1e-12, 50.0 * t0
    f = lambda d: t0 * np.exp(-d / t0) / d - r0  # noqa: E731
    if f(lo) < 0 or f(hi) > 0:
        return None
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    d = 0.5 * (lo + hi)
    ok = np.allclose(tau * np.exp(-d / tau) / d, r, rtol=1e-4)
    if file_dt is not None and not np.isclose(d, file_dt, rtol=1e-3):
        return None
    return d if ok and d < t0 else None


def spyx_dt(tau: np.ndarray, r: np.ndarray) -> float | None:
    """The step ``d`` with ``r = 1 - d/tau`` for every neuron, ``0 < r < 1`` (spyx's export of
    ``LIF``/``CuBaLIF``, ``src/spyx/nir.py`` ``to_nir``: ``r = beta``, ``tau = dt/(1 - beta)``),
    or None. rockpool's form (:func:`rockpool_dt`) has ``r < 1`` only where ``tau < d``."""
    tau, r = np.asarray(tau, np.float64), np.asarray(r, np.float64)
    if not (np.all(r > 0) and np.all(r < 1) and np.all(np.isfinite(tau)) and np.all(tau > 0)):
        return None
    d = tau * (1 - r)
    return float(np.ravel(d)[0]) if np.allclose(d, np.ravel(d)[0], rtol=1e-4) else None


def crop_kernel(w: np.ndarray, pad, dil, meta: dict):
    """The ``kh x kw`` kernel and padding nircompile's exporter embedded in a square one
    (``backends/nir_export.py`` ``square_kernel``); the file's own kernel and padding when the
    metadata does not describe it (e.g. the zero border was edited)."""
    k = np.atleast_1d(np.asarray(meta["nircompile.kernel"])).astype(np.int64).ravel()
    if k.size != 2 or w.ndim != 4 or pad is None or dil is None:
        return w, pad
    kh, kw = int(k[0]), int(k[1])
    K = w.shape[2]
    if w.shape[3] != K or (K - kh) % 2 or (K - kw) % 2 or min(kh, kw) < 1 or max(kh, kw) > K:
        return w, pad
    oh, ow = (K - kh) // 2, (K - kw) // 2
    inner = w[:, :, oh:oh + kh, ow:ow + kw]
    if np.count_nonzero(w) != np.count_nonzero(inner):
        return w, pad
    newpad = (pad[0] - dil[0] * oh, pad[1] - dil[1] * ow)
    if min(newpad) < 0:
        return w, pad
    return np.ascontiguousarray(inner), newpad


def as_upsample(w: np.ndarray, groups: int, meta: dict, bias):
    """The IR ``Upsample`` nircompile's exporter wrote as a transposed depthwise conv of ones
    (``nircompile.op = Upsample``), or None when the kernel is not exactly that."""
    sc = np.atleast_1d(np.asarray(meta.get("nircompile.scale", ()))).astype(np.int64).ravel()
    if sc.size != 2 or (bias is not None and np.any(bias)):
        return None
    st = np.atleast_1d(np.asarray(meta.get("nircompile.stride", ()))).astype(np.int64).ravel()
    tp = np.atleast_1d(np.asarray(meta.get("nircompile.padding", (0, 0)))).astype(np.int64)
    op = np.atleast_1d(np.asarray(meta.get("nircompile.output_padding", (0, 0)))).astype(
        np.int64)
    if st.tolist() != sc.tolist() or np.any(tp) or np.any(op):
        return None
    c = w.shape[0]
    want = np.zeros((c, c, int(sc[0]), int(sc[1])), np.float32)
    want[np.arange(c), np.arange(c)] = 1.0
    if groups == c and w.shape == (c, 1, int(sc[0]), int(sc[1])) and np.all(w == 1):
        return Upsample(scale=(int(sc[0]), int(sc[1])))
    if groups == 1 and w.shape == want.shape and np.array_equal(w, want):
        return Upsample(scale=(int(sc[0]), int(sc[1])))
    return None


def conv1d_as_2d(node):
    """NIR ``Conv1d`` (weight ``[C_out, C_in / groups, k]`` on a ``(C, L)`` signal) as the
    ``Conv2d`` of kernel ``1 x k`` on the IR's ``(C, 1, L)``: the same numbers (PyTorch
    computes conv1d through the 2-d kernel); None for a weight that is not 3-d; a
    ``ValueError`` for a stride, padding or dilation of more than one value."""
    import nir
    w = np.asarray(node.weight)
    if w.ndim != 3:
        return None

    def one(v, what):   # an int or PyTorch's one-element tuple (a pair was read as its first)
        a = np.atleast_1d(np.asarray(v)).ravel()
        if a.size != 1:
            raise ValueError(f"{what} {a.tolist()} of a Conv1d is not one integer (a 1-d "
                             "convolution has one per parameter)")
        return int(a[0])
    pad = node.padding
    if isinstance(pad, (str, bytes, np.str_)):
        pad = pad.decode() if isinstance(pad, bytes) else str(pad)
    else:
        pad = (0, one(pad, "padding"))
    return nir.Conv2d(input_shape=None, weight=w[:, :, None, :],
                      stride=(1, one(node.stride, "stride")),
                      padding=pad, dilation=(1, one(node.dilation, "dilation")),
                      groups=int(np.asarray(node.groups)), bias=node.bias)


def exporter_form_warnings(spyx: dict, rockpool: dict, dt: float) -> list[str]:
    """The warnings naming the neurons in spyx's (:func:`spyx_dt`) and rockpool's
    (:func:`rockpool_dt`) exported forms (``{node: d}``), imported at step ``dt``."""
    out: list[str] = []
    if spyx:
        n = list(spyx)
        out.append(
            f"NIR import: {len(n)} neuron node(s) ({', '.join(n[:3])}"
            f"{' ...' if len(n) > 3 else ''}) have r = 1 - d/tau with d = "
            f"{spyx[n[0]]:.3g}, the form spyx's exporter writes (r = beta, tau = "
            "dt/(1 - beta)): spyx computes v = beta v + I (input gain 1) and reads back "
            "only tau; imported by NIR's Euler equations at dt = "
            f"{dt:g} (input gain r dt/tau; at dt = d that is beta (1 - beta))")
    if rockpool:
        n = list(rockpool)
        d = rockpool[n[0]]
        out.append(
            f"NIR import: {len(n)} neuron node(s) ({', '.join(n[:3])}"
            f"{' ...' if len(n) > 3 else ''}) have r = tau exp(-d/tau) / d with d = {d:.3g}"
            ", the form rockpool's exporter writes (LIFTorch, dt = d): rockpool computes "
            "exact decays exp(-dt/tau), an input gain of 1 into the current and several "
            "spikes per step (max_spikes_per_dt), and the file says neither dt nor the "
            f"reset: imported by NIR's Euler equations at dt = {dt:g} (binary spikes, "
            "zero reset), which differs from what rockpool computed")
    return out


def flatten_reading(node, shape: tuple, consumers: list):
    """How a NIR ``Flatten`` (``start_dim``..``end_dim``, numpy-style negatives) acts on its
    per-sample input ``shape`` (the IR's; a 1-d ``(C, 1, L)`` is NIR's ``(C, L)`` when the
    node's own ``input_type`` has two axes): ``("whole" | "same", out_shape, note)``, or
    ``("partial", out_shape, None)`` for a flatten the IR cannot hold.

    The dims count the axes of the node's ``input_type``; one with leading batch or time
    axes (nirtorch-based exporters write ``torch.nn.Flatten(1, -1)`` with the batched type;
    a ``(T, B, ...)`` type has two) is read per sample: its axes beyond the input's rank
    lead. Without such a type, a per-sample reading whose result no consumer can
    take while every consumer (an Affine/Linear) takes the input's whole size is read as
    nirtorch's interpreter and snnTorch's and norse's importers run it, ``torch.nn.Flatten(
    start_dim, end_dim)`` on the batched tensor (``note`` says so)."""
    it = getattr(node, "input_type", None) or {}
    it = it.get("input") if isinstance(it, dict) else None
    it = None if it is None else tuple(int(v) for v in np.ravel(it))
    rank_it = None if it is None else len(it)
    nshape = tuple(shape)
    if len(shape) == 3 and shape[1] == 1 and it is not None and it[-2:] == (shape[0], shape[2]):
        nshape = (shape[0], shape[2])          # NIR's (C, L) signal (batched or not)
    n = len(nshape)

    def read(lead):
        sd = int(node.start_dim) % (n + lead) - lead
        ed = int(node.end_dim) % (n + lead) - lead
        sd, ed = max(sd, 0), max(ed, 0)
        if ed < sd:
            return None
        return nshape[:sd] + (int(np.prod(nshape[sd:ed + 1])),) + nshape[ed + 1:]

    lead = rank_it - n if rank_it is not None and rank_it > n else 0   # batch/time axes
    out = read(lead)
    note = None
    size = int(np.prod(nshape))
    if lead == 0 and out is not None and len(out) > 1 and consumers and all(
            type(c).__name__ in ("Affine", "Linear") and np.ndim(c.weight) == 2
            and np.shape(c.weight)[1] == size != out[-1] for c in consumers):
        alt = read(1)
        if alt is not None and len([d for d in alt if d != 1]) <= 1:
            out, note = alt, (f"flattens dims {int(node.start_dim)}..{int(node.end_dim)}, "
                              f"which per sample gives {list(read(0))} but its consumers take "
                              f"{size} values: read with the batch axis counted, as nirtorch's "
                              "interpreter and snnTorch's and norse's importers run it")
    if out is None:
        return "partial", nshape, None
    flat_readers = bool(consumers) and all(type(c).__name__ in ("Affine", "Linear")
                                           for c in consumers)
    if out == nshape and not flat_readers:   # changes nothing: NIR's shape stays
        return "same", out, note
    if len([d for d in out if d != 1]) <= 1 or out == (size,):
        return "whole", (size,), note
    if out == nshape:
        return "same", out, note
    return "partial", out, None
