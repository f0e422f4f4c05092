"""Matrix products with a constant weight, traced as the IR's :class:`Linear`.

``x @ W``, ``torch.matmul(x, W)``, ``torch.mm(x, W)``, ``x.matmul(W)``, ``x.mm(W)``,
``torch.addmm(b, x, W)`` and ``torch.einsum`` of ``x`` and ``W`` with ``W`` a model tensor
(a parameter, a buffer, or a constant expression of them such as ``W.t()``): one rule, a
contraction of ``x``'s last axis with one axis of a 2-d constant is the Linear of that axis
whose ``(N_out, N_in)`` weight is the constant oriented so (``W.T`` for ``x @ W``). The Linear
keeps how PyTorch summed it (``float_op``: the memory order of the matrix it read), so the
float target is the model's own forward bit for bit. A 1-d ``v`` (``x @ v``) is the Linear of
one output whose axis is then dropped. Everything else is refused in one line naming the
form: a product of two traced tensors (not linear), a constant on the left (``W @ x``
contracts ``x``'s second-to-last axis, or the batch axis), a weight of more than two axes,
``addmm``'s ``beta``/``alpha`` other than 1, einsum equations of another form.
"""

from __future__ import annotations

import operator

import numpy as np
import torch
import torch.fx as fx

from nircompile.executor import einsum_parts
from nircompile.ir import Linear

from .snntorch_modules import np_array
from .snntorch_ops import NONLINEAR

#: functions and methods of a matrix product ``(x, W)``
MATMUL_FUNCTIONS = (operator.matmul, torch.matmul, torch.mm)
MATMUL_METHODS = ("matmul", "mm", "__matmul__")
_FIX = ("write x @ W with a constant W of shape (in, out), or nn.Linear(in, out)")


class MatmulMixin:
    """The translator's matrix products; uses its ``env``, ``states``, ``_path``, ``_ir``,
    ``_shape``, ``_name``, ``_linear``, ``_reshape``, ``_add_constant`` and ``_fail``."""

    def _weight_of(self, a):
        """The model tensor an fx argument holds (a parameter, a buffer, a constant
        expression of them), or None for a traced value (a neuron's state included)."""
        if isinstance(a, torch.Tensor):
            return a
        if not isinstance(a, fx.Node):
            return None
        v = self.env.get(a)
        if not (isinstance(v, tuple) and len(v) == 2 and v[0] == "attr"
                and isinstance(v[1], torch.Tensor)):
            return None
        if a.op == "get_attr" and tuple(self._path(str(a.target)).rpartition(".")[::2]) \
                in self.states:
            return None
        return v[1]

    def _matmul(self, node: fx.Node, what: str, a, b, bias=None) -> None:
        """``a @ b`` (``what``: the call as the user wrote it) with a constant ``b``: a
        Linear of ``a``'s last axis; ``bias``: ``addmm``'s first argument."""
        wa, wb = self._weight_of(a), self._weight_of(b)
        if wa is None and wb is None:
            self._fail(f"{NONLINEAR}{node.name}: {what} of two traced tensors (a product, as "
                       "in attention q @ k^T) is not linear; only a constant weight is (a "
                       "parameter or buffer)")
        if wb is None:
            self._fail(f"{node.name}: {what} with the constant on the left (W @ x) contracts "
                       "x's second-to-last axis (or, of a (B, N) tensor, the batch axis); the "
                       f"chip's layers contract x's last axis: {_FIX}")
        if not isinstance(a, fx.Node) or self._ir(a) is None:
            raise self._skip_exc()
        src = self._ir(a)
        if wb.is_complex() or wb.dtype != torch.float32:
            self._fail(f"{node.name}: {what} with a {wb.dtype} weight (the targets compute "
                       "float32; store it as float32)")
        if wb.dim() not in (1, 2):
            self._fail(f"{node.name}: {what} with a weight of shape {tuple(wb.shape)} (a "
                       f"batched product; supported: a 2-d weight (in, out)): {_FIX}")
        shp = self._shape(src)
        k = int(wb.shape[0])
        if int(shp[-1]) != k:
            self._fail(f"{node.name}: {what} contracts x's last axis of {shp[-1]} with a "
                       f"weight of {k} rows")
        b_arr = None
        if bias is not None:
            bt = self._weight_of(bias)
            if bt is None or wb.dim() != 2 or bt.numel() not in (1, wb.shape[1]) or \
                    bt.dim() > 2 or (bt.dim() == 2 and bt.shape[0] != 1):
                self._fail(f"{node.name}: {what}'s bias is not a constant of one value per "
                           "output (or one for all)")
            b_arr = np_array(bt).reshape(-1)
            if b_arr.size == 1 and wb.shape[1] != 1:
                b_arr = np.full(int(wb.shape[1]), b_arr[0], np.float32)
        if wb.dim() == 1:
            if len(shp) == 1:
                self._fail(f"{node.name}: {what} of a (B, {k}) tensor with a 1-d weight gives "
                           "one number per sample, no axis left; write x @ v[:, None] (a "
                           "(B, 1) result)")
            lin = Linear(weight=np_array(wb).reshape(1, k))
            out = self._linear(src, lin, self._name(node.name), node.name)
            self.env[node] = self._reshape(out, tuple(shp[:-1]), f"{node.name}.squeeze")
            return
        # the order PyTorch sums in depends on the memory order of the matrix it reads
        op = "linear" if not wb.is_contiguous() and wb.t().is_contiguous() else "matmul"
        lin = Linear(weight=np.ascontiguousarray(np_array(wb).T), bias=b_arr, float_op=op)
        self.env[node] = self._linear(src, lin, self._name(node.name), node.name)

    def _stack(self, node: fx.Node) -> None:
        """``torch.stack(seq, dim)``: held as :class:`Stacked` until reduced."""
        seq = node.args[0] if node.args else node.kwargs.get("tensors")
        dim = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim", 0)
        if not isinstance(seq, (list, tuple)) or not isinstance(dim, int):
            self._fail(f"{node.name}: torch.stack of {seq!r} along dim={dim!r} (supported: "
                       "a list of tensors summed or averaged over the new axis)")
        names = [self._ir(a) if isinstance(a, fx.Node) else None for a in seq]
        if any(n is None for n in names):
            if self.problems:
                raise self._skip_exc()
            self._fail(f"{node.name}: torch.stack of values that are not tensors of the "
                       "model's layers")
        shapes = {tuple(self._shape(n)) for n in names}
        if len(shapes) != 1:
            self._fail(f"{node.name}: torch.stack of tensors of shapes {sorted(shapes)}")
        rank = len(next(iter(shapes))) + 2   # batch axis and the new one
        if not -rank <= dim < rank:
            self._fail(f"{node.name}: torch.stack along dim={dim} of rank-{rank - 1} tensors")
        self.env[node] = Stacked(names, dim % rank, node.name)

    def _reduce_stacked(self, node: fx.Node, kind: str) -> bool:
        """``torch.stack(seq, d).sum(d)`` / ``.mean(d)`` (True when ``node`` reads a stack):
        the branches summed in order, an :class:`Add` (PyTorch's reduction of up to
        :data:`MAX_STACK_SUM` tensors is that sum bit for bit); the mean then divided by their
        number where that is a factor (2, 4: ``x / n == x * (1 / n)``)."""
        from nircompile.ir import Add, Scale
        st = self.env.get(node.args[0]) if node.args and isinstance(node.args[0], fx.Node) \
            else None
        if not isinstance(st, Stacked):
            return False
        dim = node.args[1] if len(node.args) > 1 else node.kwargs.get("dim")
        keep = node.args[2] if len(node.args) > 2 else node.kwargs.get("keepdim", False)
        rank = len(self._shape(st.names[0])) + 2
        dims = dim if isinstance(dim, (tuple, list)) else (dim,)
        n = len(st.names)
        if len(dims) != 1 or not isinstance(dims[0], int) or dims[0] % rank != st.dim or keep \
                or node.kwargs.get("dtype") is not None:
            self._fail(f"{node.name}: .{kind}(dim={dim!r}{', keepdim=True' if keep else ''}) "
                       f"of {st.where} (torch.stack along dim={st.dim}); supported: the sum "
                       "or mean over the stacked axis, keepdim=False")
        if n > MAX_STACK_SUM:
            self._fail(f"{node.name}: the {kind} of {n} stacked tensors: PyTorch's reduction "
                       "keeps several partial sums there (rounded otherwise than any "
                       f"sequence of adds); write the branches' sum a + b + ... (up to "
                       f"{MAX_STACK_SUM} stacked tensors are exact)")
        if kind == "mean" and n not in (1, 2, 4):
            self._fail(f"{node.name}: the mean of {n} stacked tensors divides by {n} (rounded "
                       f"otherwise than a factor 1/{n}); sum them and scale the next layer's "
                       f"weights by 1/{n}, or use 2 or 4 branches")
        out = st.names[0] if n == 1 else self.graph.add(
            self._name(node.name if kind == "sum" else f"{node.name}.sum"), Add(), st.names)
        if kind == "mean" and n > 1:
            out = self.graph.add(self._name(node.name), Scale(
                value=np.asarray(1.0 / n, np.float32)), [out])
        self.env[node] = out
        return True

    def _alpha_term(self, node: fx.Node, b, alpha, sign: int, what: str):
        """``alpha * b`` of ``torch.add(a, b, alpha=...)`` (``sign`` -1: ``torch.sub``): the
        fx argument itself for ``alpha == 1``, else the IR name of ``b`` scaled (a power of
        two: ``alpha * b`` is exact, as PyTorch's fused ``a + alpha * b``); a constant's
        scaled value as an array."""
        from nircompile.ir import Scale
        if alpha == 1:
            return b
        if not power_of_two(alpha):
            self._fail(f"{node.name}: {what} with alpha={alpha!r}: PyTorch rounds a + alpha * b "
                       "once (a fused kernel), no layer does (supported: alpha a power of "
                       "two, or scale b first: a + b * alpha)")
        c = self._addend(b) if isinstance(b, fx.Node) else (
            np.asarray(float(b), np.float32) if isinstance(b, (int, float)) else None)
        if c is not None:
            return np.asarray(c * np.float32(alpha), np.float32)
        src = self._ir(b) if isinstance(b, fx.Node) else None
        if src is None:
            raise self._skip_exc()
        return self.graph.add(self._name(f"{node.name}.alpha"),
                              Scale(value=np.asarray(alpha * sign, np.float32)), [src])

    def _skip_exc(self):
        from .snntorch_fx import _Skip
        return _Skip()

    def _addmm(self, node: fx.Node) -> None:
        """``torch.addmm(b, x, W)`` (``beta = alpha = 1``): the Linear with a bias, as
        ``F.linear`` adds it (inside the product's kernel)."""
        beta, alpha = node.kwargs.get("beta", 1), node.kwargs.get("alpha", 1)
        if beta != 1 or alpha != 1:
            self._fail(f"{node.name}: torch.addmm with beta={beta}, alpha={alpha} scales "
                       "inside the product's kernel (rounded otherwise than any layer); "
                       "supported: beta = alpha = 1")
        args = list(node.args) + [node.kwargs.get(k) for k in ("mat1", "mat2")
                                  if k in node.kwargs]
        bias = args[0] if args else node.kwargs.get("input")
        if len(args) < 3:
            self._fail(f"{node.name}: torch.addmm(input, mat1, mat2) with its arguments "
                       "by position")
        self._matmul(node, "torch.addmm", args[1], args[2], bias=bias)

    def _einsum(self, node: fx.Node) -> None:
        """``torch.einsum(eq, x, W)`` (or ``W, x``; operands as a list too) that contracts
        ``x``'s last axis with one axis of a 2-d constant ``W`` and keeps ``x``'s other axes
        in order, the output's last axis ``W``'s other one: the Linear of that axis, the float
        target calling einsum as the model does."""
        eq = node.args[0] if node.args else node.kwargs.get("equation")
        ops_ = list(node.args[1:])
        if len(ops_) == 1 and isinstance(ops_[0], (list, tuple)):
            ops_ = list(ops_[0])
        bad = (f"{node.name}: torch.einsum({eq!r}, ...) (supported: one traced tensor and a "
               "constant 2-d weight, contracting the tensor's last axis, its other axes kept "
               "in order and the weight's other axis last, as '...i,io->...o' or "
               "'bi,oi->bo')")
        if not isinstance(eq, str) or len(ops_) != 2 or "->" not in eq or \
                eq.count(",") != 1:
            self._fail(bad)
        ws = [self._weight_of(v) for v in ops_]
        if all(w is None for w in ws):
            self._fail(f"{NONLINEAR}{node.name}: torch.einsum of two traced tensors (a "
                       "product) is not linear; only a constant weight is")
        if all(w is not None for w in ws):
            self._fail(bad)
        try:
            xs, wsub, out, wpos = einsum_parts(eq)
        except ValueError:
            self._fail(bad)
        if ws[wpos] is None:
            self._fail(bad)
        w, x = ws[wpos], ops_[1 - wpos]
        src = self._ir(x) if isinstance(x, fx.Node) else None
        if src is None:
            raise self._skip_exc()
        shp = self._shape(src)
        if w.dim() != 2 or len(wsub) != 2 or len(set(wsub)) != 2 or not xs:
            self._fail(bad)
        c = xs[-1]
        o = wsub[1] if wsub[0] == c else wsub[0] if wsub[1] == c else None
        ellipsis = xs.startswith("...")
        letters = xs[3:] if ellipsis else xs
        rank = self._rank(x) or len(shp) + 1   # torch's (a (C, 1, L) signal: 3)
        if o is None or c in out or o in xs or not out.endswith(o) or \
                out[:-1] != xs[:-1] or len(set(letters)) != len(letters) or "." in wsub or \
                (not ellipsis and len(xs) != rank) or (ellipsis and len(letters) > rank - 1):
            self._fail(bad)
        oriented = w.t() if wsub[0] == c else w   # (N_out, N_in)
        if int(oriented.shape[1]) != int(shp[-1]):
            self._fail(f"{node.name}: torch.einsum contracts x's last axis of {shp[-1]} with "
                       f"a weight axis of {int(oriented.shape[1])}")
        lin = Linear(weight=np.ascontiguousarray(np_array(oriented)),
                     float_op=f"einsum {eq.replace(' ', '')}")
        if not w.is_contiguous():
            self._fail(f"{node.name}: torch.einsum with a weight that is not contiguous in "
                       "memory (its float32 sums follow its layout); pass W, or "
                       "W.t().contiguous()")
        self.env[node] = self._linear(src, lin, self._name(node.name), node.name)


def linear_order(weight: torch.Tensor) -> str:
    """The :attr:`Linear.float_op` of ``F.linear(x, weight)`` / ``nn.Linear``: ``"matmul"``
    where the ``(out, in)`` weight is the transpose of a row-major ``(in, out)`` matrix (a
    tied ``W.t()``: PyTorch then sums ``x @ W``), else ``"linear"``."""
    if weight.dim() == 2 and not weight.is_contiguous() and weight.t().is_contiguous():
        return "matmul"
    return "linear"


def linear_weight_problem(node: fx.Node, weight_arg, bias_arg, weight_of,
                          fn: str = "F.linear") -> str | None:
    """The problem line of ``F.linear(x, w, b)`` (``fn``: or ``F.conv2d``, ...) whose ``w``
    or ``b`` is not a constant."""
    if weight_arg is None:
        return f"{node.name}: {fn} without a weight"
    if weight_of(weight_arg) is None:
        return (f"{NONLINEAR}{node.name}: {fn} with a traced weight (a product of two "
                "activations) is not linear; only a constant weight is (a parameter or "
                "buffer)")
    if bias_arg is not None and weight_of(bias_arg) is None:
        return (f"{node.name}: {fn} with a traced bias (a value that changes at every "
                "step); supported: a constant bias, or add the traced value after the layer")
    return None


class Stacked:
    """``torch.stack(names, dim)`` of IR tensors: a new axis that only a sum or mean over
    it (:meth:`MatmulMixin._reduce_stacked`) turns back into a per-sample tensor."""

    def __init__(self, names: list, dim: int, where: str):
        self.names, self.dim, self.where = names, dim, where


#: PyTorch's reduction over a stacked axis of up to this many tensors sums them in order
#: (``((a + b) + c) + d``, every shape and axis); of more it keeps several partial sums
MAX_STACK_SUM = 4

#: exact float32 factors of ``alpha`` (``torch.add(a, b, alpha=k)``): ``k b`` is exact
def power_of_two(v) -> bool:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or v == 0 or v != v:
        return False
    m, _ = np.frexp(abs(float(v)))
    return m == 0.5


__all__ = ["Stacked", "power_of_two", "linear_order", "MATMUL_FUNCTIONS", "MATMUL_METHODS", "MatmulMixin",
           "linear_weight_problem"]
