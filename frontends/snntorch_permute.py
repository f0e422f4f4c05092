"""A time loop that reads its steps from a permuted input.

Data loaders give event streams as ``[B, T, C, H, W]`` or ``[T, B, ...]``, and a forward
often moves the time axis first before its loop::

    x = x.permute(1, 0, 2, 3, 4)         # or x.transpose(0, 1), x.movedim(1, 0)
    for step in range(x.size(0)):
        cur = self.conv(x[step])

Step ``s`` of the permuted tensor on its axis ``a`` is step ``s`` of the input on the axis
``a`` came from, with the other axes in the permuted order. Where that order is the input's
own (only the time axis moved), the read is the same values as ``x[:, s]`` (or ``x[s]``,
``x[:, :, s]``, ...) of the input itself, bit for bit: :func:`read_steps_unpermuted`
rewrites it so, and the loop is the loop over the input's own time axis. Where the permutation
also reorders the step's frame, the loop is refused in one line. A new axis added before
the loop (``x = x.unsqueeze(2)`` of ``[B, T, H, W]`` frames, then ``x[:, step]``) is the
same rule: the step is ``x[:, step].unsqueeze(1)``, the step's read then its new axis; and
so is a merge of frame axes (``x = x.flatten(2)`` of ``[B, T, C, H, W]``: the step is
``x[:, step].flatten(1)``).
"""

from __future__ import annotations

import operator

import torch
import torch.fx as fx

#: tensor methods and functions that only reorder their first argument's axes (views)
REORDER_METHODS = frozenset({"permute", "transpose", "swapaxes", "swapdims", "movedim",
                             "moveaxis", "t"})
REORDER_FUNCTIONS = {torch.permute: "permute", torch.transpose: "transpose",
                     torch.swapaxes: "swapaxes", torch.swapdims: "swapdims",
                     torch.movedim: "movedim", torch.moveaxis: "moveaxis", torch.t: "t"}


def _ints(v) -> tuple[int, ...] | None:
    v = tuple(v) if isinstance(v, (list, tuple)) else (v,)
    if all(isinstance(a, int) and not isinstance(a, bool) for a in v):
        return v
    return None


def reorder_name(node: fx.Node) -> str | None:
    """``"permute"``, ``"transpose"``, ... where ``node`` reorders its first argument's axes."""
    if node.op == "call_method" and node.target in REORDER_METHODS:
        return node.target
    if node.op == "call_function" and node.target in REORDER_FUNCTIONS:
        return REORDER_FUNCTIONS[node.target]
    return None


def explicit_rank(node: fx.Node) -> int | None:
    """The rank a ``permute`` names (the length of its dims), else None."""
    if reorder_name(node) != "permute":
        return None
    dims = _permute_dims(node)
    return len(dims) if dims is not None else None


def _permute_dims(node):
    args = list(node.args[1:])
    if "dims" in node.kwargs:
        args = [node.kwargs["dims"]]
    if len(args) == 1 and isinstance(args[0], (list, tuple)):
        args = list(args[0])
    return _ints(args)


def axis_order(node: fx.Node, rank: int) -> tuple[int, ...] | None:
    """For ``node`` reordering the axes of a ``rank``-d first argument: for each of its
    result's axes, the argument's axis it is; None where ``node`` does not reorder axes or
    its arguments are not constant axes of that rank."""
    name = reorder_name(node)
    if name is None:
        return None

    def norm(d):
        return d + rank if -rank <= d < 0 else d if 0 <= d < rank else None
    args, kw = list(node.args[1:]), node.kwargs
    if name == "permute":
        dims = _permute_dims(node)
        if dims is None or len(dims) != rank:
            return None
        dims = tuple(norm(d) for d in dims)
        return dims if sorted(d for d in dims if d is not None) == list(range(rank)) \
            and None not in dims else None
    if name == "t":
        return (1, 0) if rank == 2 else tuple(range(rank)) if rank < 2 else None
    if name in ("transpose", "swapaxes", "swapdims"):
        keys = {"transpose": ("dim0", "dim1"), "swapaxes": ("axis0", "axis1"),
                "swapdims": ("dim0", "dim1")}[name]
        pair = args + [kw[k] for k in keys[len(args):] if k in kw]
        if len(pair) != 2 or _ints(pair) is None:
            return None
        a, b = (norm(d) for d in pair)
        if a is None or b is None:
            return None
        order = list(range(rank))
        order[a], order[b] = b, a
        return tuple(order)
    # movedim / moveaxis (source, destination): ints or sequences of them
    pair = args + [kw[k] for k in ("source", "destination")[len(args):] if k in kw]
    if len(pair) != 2:
        return None
    src, dst = _ints(pair[0]), _ints(pair[1])
    if src is None or dst is None or len(src) != len(dst):
        return None
    src, dst = [norm(d) for d in src], [norm(d) for d in dst]
    if None in src or None in dst or len(set(src)) < len(src) or len(set(dst)) < len(dst):
        return None
    order: list[int | None] = [None] * rank
    for s, d in zip(src, dst):
        order[d] = s
    rest = iter(d for d in range(rank) if d not in src)
    return tuple(o if o is not None else next(rest) for o in order)


def _time_axis(idx):
    from .snntorch_loop import _time_axis as time_axis
    return time_axis(idx)


def unsqueeze_dim(node: fx.Node, rank: int) -> int | None:
    """Where ``node`` is ``x.unsqueeze(d)`` of a ``rank``-d ``x``: the new axis's position
    (``d`` taken from the end where negative), else None."""
    if not ((node.op == "call_method" and node.target == "unsqueeze")
            or (node.op == "call_function" and node.target is torch.unsqueeze)):
        return None
    d = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim")
    if not isinstance(d, int) or isinstance(d, bool) or not -rank - 1 <= d <= rank:
        return None
    return d + rank + 1 if d < 0 else d


def flatten_dims(node: fx.Node, rank: int) -> tuple[int, int] | None:
    """Where ``node`` is ``x.flatten(start, end)`` of a ``rank``-d ``x``: ``(start, end)``
    (from the end where negative), else None."""
    if not ((node.op == "call_method" and node.target == "flatten")
            or (node.op == "call_function" and node.target is torch.flatten)):
        return None
    args = list(node.args[1:]) + [node.kwargs[k] for k in ("start_dim", "end_dim")[
        len(node.args) - 1:] if k in node.kwargs]
    start, end = (args + [0, -1][len(args):])[:2]
    if _ints((start, end)) is None or not (-rank <= start < rank and -rank <= end < rank):
        return None
    start, end = start % rank, end % rank
    return (start, end) if start <= end else None


def _moves(u: fx.Node) -> bool:
    """Whether ``u`` moves its argument's axes, adds one or merges some (``permute``,
    ``unsqueeze``, ``flatten``)."""
    return reorder_name(u) is not None or (
        (u.op == "call_method" and u.target in ("unsqueeze", "flatten"))
        or (u.op == "call_function" and u.target in (torch.unsqueeze, torch.flatten)))


def _chain(top: fx.Node, placeholders, rank: int):
    """``(chain, order)`` where ``top`` is the model's input through pass-through methods,
    reorderings of its axes, new axes (``unsqueeze``) and merged ones (``flatten``), at
    least one of the latter (``chain``: those nodes, ``top`` first; ``order``: for each axis
    of ``top``, the input's axes it holds: one, none for a new one, several merged); None
    otherwise."""
    from .snntorch_loop import PASS_THROUGH
    chain, u = [], top
    while isinstance(u, fx.Node) and u not in placeholders:
        if not (u.op == "call_method" and u.target in PASS_THROUGH) and not _moves(u):
            return None
        chain.append(u)
        u = u.args[0] if u.args else None
    if u not in placeholders or not any(_moves(c) for c in chain):
        return None
    # the input's rank: where a permute names it (after new axes only), from its dims
    r, added = rank, 0
    for c in reversed(chain):
        if explicit_rank(c) is not None:
            r = explicit_rank(c) - added
            break
        if c.target in ("flatten", torch.flatten):
            break
        added += reorder_name(c) is None and _moves(c)
    order: tuple = tuple((d,) for d in range(r))
    for c in reversed(chain):
        if reorder_name(c) is not None:
            p = axis_order(c, len(order))
            if p is None:
                return None
            order = tuple(order[i] for i in p)
        elif (f := flatten_dims(c, len(order))) is not None:
            order = order[:f[0]] + (sum(order[f[0]:f[1] + 1], ()),) + order[f[1] + 1:]
        elif _moves(c):
            d = unsqueeze_dim(c, len(order))
            if d is None:
                return None
            order = order[:d] + ((),) + order[d:]
    return chain, order


def read_steps_unpermuted(graph: fx.Graph, rank: int) -> str | None:
    """Rewrite a loop's step reads of a permuted input (module docstring) into reads of the
    input on the axis that the step's axis came from, where the permutation keeps the step
    frame's axes in order; ``rank``: the input's rank where no ``permute`` names it. Only
    reads at steps 0 and 1 at least, of one axis, are a loop's. Returns the refusal of a loop
    whose permutation reorders the step's frame too (the graph left as it is), else None."""
    placeholders = [v for v in graph.nodes if v.op == "placeholder"]
    reads: dict[fx.Node, list[fx.Node]] = {}
    for v in graph.nodes:
        if (v.op == "call_function" and v.target is operator.getitem
                and isinstance(v.args[0], fx.Node) and _time_axis(v.args[1]) is not None):
            reads.setdefault(v.args[0], []).append(v)
    refusal = None
    for top, gets in reads.items():
        found = _chain(top, placeholders, rank)
        if found is None:
            continue
        chain, order = found
        r = len(order)
        axes = {}
        for g in gets:
            a, st = _time_axis(g.args[1])
            axes.setdefault(r - 1 if a == -1 else a, set()).add(st)
        if len(axes) != 1 or not {0, 1} <= next(iter(axes.values())):
            continue   # not a loop's steps
        (a,) = axes
        if a >= r or len(order[a]) != 1:
            continue
        (o,), rest = order[a], order[:a] + order[a + 1:]
        kept = sum(rest, ())
        if list(kept) != sorted(kept):
            shown = tuple(v[0] if len(v) == 1 else v or "new" for v in order)
            refusal = refusal or (
                f"the forward loops over time reading {top.name} by the step, which "
                f"reorders the input's axes to {shown}: each step's frame then has the "
                f"input's axes {tuple(kept)}, not in their order; only the time axis may move "
                f"(x.permute(1, 0, 2, 3, 4) of a [B, T, C, H, W] input): read the step in the "
                "input's own axis order and reorder the frame inside the loop")
            continue
        # the step's own new and merged axes, left to right on the step's frame
        ops, p = [], 0
        for grp in rest:
            if not grp:
                ops.append(("unsqueeze", (p,)))
            elif len(grp) > 1:
                ops.append(("flatten", (p, p + len(grp) - 1)))
            p += 1
        low = max(k for k, c in enumerate(chain) if _moves(c))
        cur = chain[low].args[0]
        with graph.inserting_before(top):
            for c in reversed(chain[:low]):
                if not _moves(c):   # a pass-through above the reordering: kept
                    cur = graph.call_method(c.target, (cur,) + tuple(c.args[1:]),
                                            dict(c.kwargs))
        for g in list(gets):
            step = _time_axis(g.args[1])[1]
            idx = step if o == 0 else (slice(None),) * o + (step,)
            if not ops:
                g.args = (cur, idx)
                continue
            with graph.inserting_before(g):
                v = graph.call_function(operator.getitem, (cur, idx))
                for name, args in ops:
                    v = graph.call_method(name, (v,) + args)
            g.replace_all_uses_with(v)
            graph.erase_node(g)
        for c in chain:
            if not c.users:
                graph.erase_node(c)
    return refusal
