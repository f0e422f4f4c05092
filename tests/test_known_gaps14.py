"""Generalisation gaps the previous rounds left open, each closed by the rule it belongs to
and executed before and after (float target == snnTorch bit for bit, spikes and membranes;
the loihi2-sim lowering follows the folded float graph):

* a matrix product with a constant weight (``x @ self.W``, ``torch.matmul``, ``torch.mm``,
  ``x.matmul(W.t())``, a buffer, ``torch.addmm``, ``torch.einsum``): the Linear of the
  contracted last axis, which keeps the memory order PyTorch summed in (``Linear.float_op``:
  ``x @ W`` of a row-major ``(in, out)`` matrix rounds otherwise than ``F.linear`` of its
  transpose); what is no constant weight is refused in one line
  (``frontends/snntorch_matmul.py``). Before: ``function matmul is not supported``;
* branch sums: ``torch.stack([a, b]).sum(0)`` / ``.mean(0)`` (any stacked axis, up to four
  tensors: PyTorch's reduction is then the sum in order), ``sum([a, b])``, ``a.add(b)``,
  ``torch.add(a, b, alpha=k)`` / ``torch.sub`` with ``k`` a power of two; refused in one line
  where PyTorch rounds otherwise (alpha 0.3, a mean of 3, five stacked tensors). Before:
  ``function stack is not supported``, ``torch.add with alpha != 1``;
* an Output returning a reshape of a population's spikes (``spk.flatten(1)``, ``spk.view(B,
  -1)``, in a time loop stacked): the lowering's ``outputs-of-populations`` makes it the
  population's spikes reshaped (``Output.shape``). Before: the integer targets refused
  ``flatten (Flatten): allowed only between a LIF/Input and a Linear``;
* a BatchNorm1d after ``nn.Linear`` of a ``[B, C, F]`` tensor (normalizing the C rows, also
  after a transpose): folded into the rows of the block-diagonal Linear. Before: refused
  naming the lowering's internal ``fc.rows (IndexMap)``;
* probed further: ``F.linear(x, W.t())`` and a tied transposed ``nn.Linear`` weight (were a
  last bit off snnTorch: now the product's order), ``F.conv2d`` / ``F.conv1d`` with the
  weight by keyword (crashed), traced conv weights and ``nn.Bilinear`` (refused in one line),
  a returned neuron on a global mean of a conv current, ``torch.flatten(spk, 1, 2)``
  returned (deploy), a scaled difference of spikes read by a layer (the refusal names the
  form and the fix); every new form on every target (loihi2-sim, onnx, nir, loihi2, lava).
"""

from __future__ import annotations

import numpy as np
import pytest
import snntorch as snn
import torch
import torch.nn.functional as F
from helpers.snn import (deploys_like_snntorch, loop_traced, refused_at_trace,
                         same_as_snntorch)
from test_lava_target import lava_python  # noqa: F401  (fixture)
from torch import nn

from nircompile.executor import run_float
from nircompile.ir import Linear
from nircompile.passes.pipelines import compile_graph

T = 4
N_IN, N_OUT = 40, 12


def _lk(**kw):
    return snn.Leaky(beta=0.9, threshold=0.5, init_hidden=True, **kw)


# --- matrix products with a constant weight ----------------------------------------------------

class Product(nn.Module):
    """``x -> product -> Leaky(output=True)`` (spikes and membrane returned: the membrane
    shows a last-bit difference of the float sum). ``W``: ``(in, out)``, ``Wt``: ``(out,
    in)`` parameters, ``Wb`` an ``(in, out)`` buffer; ``rows``: a ``(3, in)`` sample."""

    def __init__(self, form: str):
        super().__init__()
        self.form = form
        g = torch.Generator().manual_seed(1)
        self.W = nn.Parameter(torch.randn(N_IN, N_OUT, generator=g) * 0.3)
        self.Wt = nn.Parameter(torch.randn(N_OUT, N_IN, generator=g) * 0.3)
        self.b = nn.Parameter(torch.randn(N_OUT, generator=g) * 0.1)
        self.register_buffer("Wb", torch.randn(N_IN, N_OUT, generator=g) * 0.3)
        self.v = nn.Parameter(torch.randn(N_IN, generator=g) * 0.3)
        self.lif = _lk(output=True)

    def forward(self, x):
        f, W, Wt = self.form, self.W, self.Wt
        cur = {
            "x@W": lambda: x @ W,
            "matmul": lambda: torch.matmul(x, W),
            "mm": lambda: torch.mm(x, W),
            "x.matmul(Wt.t())": lambda: x.matmul(Wt.t()),
            "x@Wt.T": lambda: x @ Wt.T,
            "x.mm(W)": lambda: x.mm(W),
            "buffer": lambda: x @ self.Wb,
            "x@W+b": lambda: x @ W + self.b,
            "F.linear": lambda: F.linear(x, Wt, self.b),
            "F.linear(W.t())": lambda: F.linear(x, W.t(), self.b),
            "addmm": lambda: torch.addmm(self.b, x, W),
            "addmm-t": lambda: torch.addmm(self.b, x, Wt.t()),
            "einsum-io": lambda: torch.einsum("bi,io->bo", x, W),
            "einsum-oi": lambda: torch.einsum("bi,oi->bo", x, Wt),
            "einsum-W-first": lambda: torch.einsum("io,bi->bo", W, x),
            "einsum-list": lambda: torch.einsum("...i,io->...o", [x, W]),
            "rows@W": lambda: x @ W,
            "rows-einsum": lambda: torch.einsum("bci,io->bco", x, W),
            "rows@v": lambda: x @ self.v,
        }[f]()
        return self.lif(cur)


PRODUCTS = ["x@W", "matmul", "mm", "x.matmul(Wt.t())", "x@Wt.T", "x.mm(W)", "buffer", "x@W+b",
            "F.linear", "F.linear(W.t())", "addmm", "addmm-t", "einsum-io", "einsum-oi", "einsum-W-first",
            "einsum-list", "rows@W", "rows-einsum", "rows@v"]
ORDER = {"x@W": "matmul", "matmul": "matmul", "mm": "matmul", "x.mm(W)": "matmul",
         "buffer": "matmul", "x@W+b": "matmul", "addmm": "matmul", "rows@W": "matmul",
         "F.linear(W.t())": "matmul",
         "x.matmul(Wt.t())": "linear", "x@Wt.T": "linear", "F.linear": "linear",
         "addmm-t": "linear", "rows@v": "linear"}


def _shape(form):
    return (3, N_IN) if form.startswith("rows") else (N_IN,)


@pytest.mark.parametrize("form", PRODUCTS)
def test_a_product_with_a_constant_weight_is_a_linear(form):
    """Before: ``function matmul is not supported`` (``mm``, ``addmm``, ``einsum``, the
    ``.matmul()`` method likewise). Now the Linear of the contracted axis: the float target
    is snnTorch bit for bit on spikes and membranes (the membrane is where the float sum's
    order shows), the weight is the constant oriented ``(out, in)``, and the loihi2-sim
    lowering follows the folded float graph."""
    torch.manual_seed(0)
    _, x, g = deploys_like_snntorch(Product(form).eval(), _shape(form), T, min_agreement=0.9)
    (lin,) = [n for n in g.names() if isinstance(g.node(n), Linear)]
    node = g.node(lin)
    assert node.float_op == ORDER.get(form, node.float_op)
    if form.startswith("einsum") or form == "rows-einsum":
        assert node.float_op.startswith("einsum ")
    m = Product(form)
    want = {"F.linear": m.Wt, "x.matmul(Wt.t())": m.Wt, "x@Wt.T": m.Wt, "addmm-t": m.Wt,
            "einsum-oi": m.Wt, "buffer": m.Wb.T, "rows@v": m.v[None]}.get(form, m.W.T)
    np.testing.assert_array_equal(node.weight, want.detach().numpy())


class TiedDecoder(nn.Module):
    """An autoencoder's tied decoder: ``dec.weight`` the transpose of ``enc.weight`` (a
    view, not contiguous), as ``F.linear(x, enc.weight.t())`` computes it."""

    def __init__(self):
        super().__init__()
        self.enc = nn.Linear(N_OUT, N_IN)
        self.dec = nn.Linear(N_IN, N_OUT)
        self.dec.weight = nn.Parameter(self.enc.weight.detach().t())
        self.lif = _lk(output=True)

    def forward(self, x):
        return self.lif(self.dec(x))


def test_a_tied_transposed_weight_sums_as_pytorch_does():
    """Before (accepted, a last bit off): ``F.linear(x, self.W.t())`` and an ``nn.Linear``
    whose weight is a transposed view (a tied decoder) ran as ``F.linear`` of a contiguous
    copy, another float32 order than PyTorch's ``x @ W``: the membranes differed from
    snnTorch in the last bit (the spikes where one sat at its threshold). Now the Linear
    keeps that order (``float_op="matmul"``): bit for bit."""
    torch.manual_seed(0)
    model = TiedDecoder().eval()
    assert not model.dec.weight.is_contiguous()
    _, x, g = deploys_like_snntorch(model, (N_IN,), T, min_agreement=0.9, scale=False)
    assert g.node("dec").float_op == "matmul"


def test_the_memory_order_of_the_weight_is_what_the_float_target_repeats():
    """The rule's reason: on these shapes ``x @ W`` of a row-major ``(in, out)`` matrix and
    ``F.linear`` of its row-major transpose differ in the last bit of some membranes, so a
    Linear holding only the map (``float_op="linear"``) would not be snnTorch bit for bit;
    the traced one (``"matmul"``) is."""
    from public_zoo.runner import snntorch_outputs
    torch.manual_seed(0)
    model, x, g = same_as_snntorch(Product("x@W").eval(), (N_IN,), T)
    ref = snntorch_outputs(model, x, T)
    (lin,) = [n for n in g.names() if isinstance(g.node(n), Linear)]
    h = g.copy()
    h.node(lin).float_op = "linear"
    got = list(run_float(h, x, T).outputs.values())
    assert not all(np.array_equal(a.reshape(b.shape), b) for a, b in zip(got, ref))


class NotAWeight(nn.Module):
    """Products that are no Linear of a constant weight."""

    def __init__(self, form: str):
        super().__init__()
        self.form = form
        self.W = nn.Parameter(torch.randn(N_IN, N_OUT) * 0.3)
        self.b = nn.Parameter(torch.randn(N_OUT) * 0.1)
        self.lif = _lk()

    def forward(self, x):
        f = self.form
        if f == "W@x":
            cur = (self.W.T @ x.T).T
        elif f == "x@x":
            cur = (x @ x.transpose(0, 1))[:, :N_OUT]
        elif f == "batched":
            cur = (x @ self.W[None])[0]
        elif f == "addmm-beta":
            cur = torch.addmm(self.b, x, self.W, beta=0.5)
        elif f == "einsum-other-axis":
            cur = torch.einsum("bi,io->ob", x, self.W).sum(0)
        elif f == "F.linear-traced":
            cur = F.linear(x, x[:1, :].expand(N_OUT, N_IN))
        elif f == "flat@v":
            cur = (x @ self.W[:, 0]).unsqueeze(1)
        return self.lif(cur)


@pytest.mark.parametrize("form, match", [
    ("W@x", "with the constant on the left (W @ x)"),
    ("x@x", "is not linear"),
    ("batched", "a weight of shape (1, 40, 12) (a batched product"),
    ("addmm-beta", "torch.addmm with beta=0.5, alpha=1"),
    ("einsum-other-axis", "torch.einsum('bi,io->ob', ...) (supported:"),
    ("F.linear-traced", "F.linear with a traced weight"),
    ("flat@v", "with a 1-d weight gives one number per sample"),
])
def test_a_product_that_is_no_constant_weight_is_refused_in_one_line(form, match):
    """Every other product is refused at the trace in one line naming the form and the fix
    (before: ``function matmul is not supported``, for ``x @ x.T`` the product rule)."""
    refused_at_trace(NotAWeight(form), (N_IN,), match)


# --- sums of branches --------------------------------------------------------------------------

class Branches(nn.Module):
    """Two (or four, or ``n``) Linear branches of one input summed into one Leaky (membrane
    returned too) by the form ``form``."""

    def __init__(self, form: str, n: int = 2):
        super().__init__()
        self.form = form
        self.fcs = nn.ModuleList(nn.Linear(N_IN, N_OUT) for _ in range(n))
        self.lif = _lk(output=True)

    def forward(self, x):
        br = [fc(x) for fc in self.fcs]
        a, b = br[0], br[1]
        cur = {
            "stack-sum": lambda: torch.stack(br).sum(0),
            "stack-mean": lambda: torch.stack(br).mean(0),
            "stack1-sum": lambda: torch.stack(br, 1).sum(1),
            "stack-1-mean": lambda: torch.stack(br, dim=-1).mean(dim=-1),
            "torch.sum(stack)": lambda: torch.sum(torch.stack(br), dim=0),
            "pysum": lambda: sum(br),
            "a.add(b)": lambda: a.add(b),
            "alpha-0.5": lambda: torch.add(a, b, alpha=0.5),
            "alpha-2": lambda: a.add(b, alpha=2),
            "alpha--1": lambda: torch.add(a, b, alpha=-1),
            "sub-alpha-4": lambda: torch.sub(a, b, alpha=4),
            "alpha-0.3": lambda: torch.add(a, b, alpha=0.3),
            "stack-returned": lambda: torch.stack(br),
        }[self.form]()
        return self.lif(cur)


SUMS = [("stack-sum", 2), ("stack-sum", 4), ("stack-mean", 2), ("stack-mean", 4),
        ("stack1-sum", 3), ("stack-1-mean", 2), ("torch.sum(stack)", 3), ("pysum", 3),
        ("a.add(b)", 2), ("alpha-0.5", 2), ("alpha-2", 2), ("alpha--1", 2),
        ("sub-alpha-4", 2)]


@pytest.mark.parametrize("form, n", SUMS, ids=[f"{f}-{n}" for f, n in SUMS])
def test_a_sum_of_branches_is_an_add(form, n):
    """Before: ``function stack is not supported``, ``torch.add with alpha != 1``. Now an
    :class:`Add` of the branches in order (a mean of 2 or 4: then a factor 1/n; an alpha a
    power of two: a factor on its branch): the float target is snnTorch bit for bit on
    spikes and membranes, the loihi2-sim lowering follows the folded float graph."""
    torch.manual_seed(0)
    deploys_like_snntorch(Branches(form, n).eval(), (N_IN,), T, min_agreement=0.9)


def test_a_stacked_reduction_of_up_to_four_is_the_sum_in_order():
    """The rule's ground: PyTorch's sum over a stacked axis of 2-4 tensors equals ``((a + b)
    + c) + d`` and the mean that sum divided by n, bit for bit, for every axis of these
    shapes; of 5 it does not (so it is refused)."""
    rng = torch.Generator().manual_seed(3)
    for shape in [(2, 12), (2, 3, 7, 11), (2, 1, 1, 33), (2, 64, 3, 3)]:
        for n in (2, 3, 4):
            xs = [torch.randn(shape, generator=rng) for _ in range(n)]
            seq = xs[0]
            for v in xs[1:]:
                seq = seq + v
            for d in range(-len(shape) - 1, len(shape) + 1):
                assert torch.equal(torch.stack(xs, d).sum(d), seq)
                assert torch.equal(torch.stack(xs, d).mean(d), seq / n)
    xs = [torch.randn(3, 7, 11, generator=rng) for _ in range(5)]
    assert not torch.equal(torch.stack(xs).sum(0), xs[0] + xs[1] + xs[2] + xs[3] + xs[4])


@pytest.mark.parametrize("form, n, match", [
    ("alpha-0.3", 2, "alpha=0.3: PyTorch rounds a + alpha * b once"),
    ("stack-mean", 3, "the mean of 3 stacked tensors divides by 3"),
    ("stack-sum", 5, "the sum of 5 stacked tensors"),
    ("stack-returned", 2, "used other than summed or averaged over its new axis"),
], ids=["alpha-0.3", "mean-of-3", "sum-of-5", "stack-returned"])
def test_a_sum_that_rounds_otherwise_is_refused_in_one_line(form, n, match):
    refused_at_trace(Branches(form, n), (N_IN,), match)


# --- an Output returning a reshape of a population's spikes ------------------------------------

class FlatSpikes(nn.Module):
    """``conv -> Leaky``, the spikes returned flattened (``flatten``: ``spk.flatten(1)``;
    ``view``: ``spk.view(spk.size(0), -1)``; ``both``: the spikes and their flattening;
    ``rows``: ``spk.reshape(B, 3, -1)``; ``end_dim``: ``torch.flatten(spk, 1, 2)``; ``head``: the flat spikes returned and read by a
    Linear -> Leaky)."""

    def __init__(self, form: str):
        super().__init__()
        self.form = form
        self.c = nn.Conv2d(2, 3, 3, padding=1)
        self.l = _lk()
        if form == "head":
            self.fc = nn.Linear(75, 4)
            self.l2 = _lk()

    def forward(self, x):
        spk = self.l(self.c(x))
        if self.form == "flatten":
            return spk.flatten(1)
        if self.form == "view":
            return spk.view(spk.size(0), -1)
        if self.form == "rows":
            return spk.reshape(spk.shape[0], 3, -1)
        if self.form == "end_dim":
            return torch.flatten(spk, 1, 2)
        f = spk.flatten(1)
        if self.form == "head":
            return self.l2(self.fc(f)), f
        return spk, f


class FlatSpikesLoop(nn.Module):
    """The tutorials' loop: ``spk_rec.append(spk.flatten(1))``, ``torch.stack(spk_rec)``."""

    def __init__(self):
        super().__init__()
        self.c = nn.Conv2d(2, 3, 3, padding=1)
        self.l = snn.Leaky(beta=0.9, threshold=0.5)

    def forward(self, x):
        mem = self.l.init_leaky()
        rec = []
        for _ in range(T):
            spk, mem = self.l(self.c(x), mem)
            rec.append(spk.flatten(1))
        return torch.stack(rec)


FLAT = ["flatten", "view", "both", "rows", "end_dim", "head", "loop"]


def _flat_case(form):
    torch.manual_seed(0)
    if form == "loop":
        return loop_traced(FlatSpikesLoop().eval(), (2, 5, 5), T)
    _, x, g = deploys_like_snntorch(FlatSpikes(form).eval(), (2, 5, 5), T, min_agreement=0.9)
    return x, g


@pytest.mark.parametrize("form", FLAT)
def test_returned_flat_spikes_are_the_population_reshaped(form, tmp_path, capsys):
    """Before: loihi2-sim, loihi2, onnx and lava refused ``flatten (Flatten): allowed only
    between a LIF/Input and a Linear; output.0 (Output): reads ['Flatten'], not a LIF``. Now
    the Output reads the population and returns its spikes reshaped: the simulator's
    outputs (both engines) are the folded float graph's outputs in their shape, bit for bit
    here, the ONNX export returns the simulator's, the bundle names the shape, and the
    command line runs every target."""
    from helpers.snn import save_checkpoint
    from test_target_agreement import assert_onnx_is_sim

    from nircompile.backends.loihi2_sim import build_network, simulate
    from nircompile.cli import main
    x, g = _flat_case(form)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    net = build_network(comp.graph)
    want = run_float(comp.folded_graph, x, T).outputs
    for engine in ("fast", "reference"):
        got = simulate(net, x, T, engine=engine).outputs
        assert set(got) == set(want)
        for o in want:
            assert got[o].shape == want[o].shape, (o, got[o].shape, want[o].shape)
            assert np.array_equal(got[o], want[o]), o
    assert any(net.output_shape(o) for o in net.outputs)
    assert_onnx_is_sim(comp.graph, x)
    if form == "loop":
        return
    ck = save_checkpoint(FlatSpikes(form).eval(), tmp_path / "m.pt", (2, 5, 5), T,
                         arch="test_known_gaps14:FlatSpikes", kwargs={"form": form})
    np.save(tmp_path / "x.npy", x[:1])
    for target in ("float", "loihi2-sim", "onnx", "loihi2"):
        code = main([str(ck), "--target", target, "-o", str(tmp_path / target), "--input",
                     str(tmp_path / "x.npy"), "--timesteps", str(T)])
        err = capsys.readouterr().err
        assert code == 0 and "error" not in err, (target, err)
    import json
    outs = json.loads((tmp_path / "loihi2-sim" / "network.json").read_text())["outputs"]
    assert any(o.get("shape") for o in outs)


class PermutedSpikes(nn.Module):
    """The neighbour: a permute of the spikes returned (not a reshape)."""

    def __init__(self):
        super().__init__()
        self.c = nn.Conv2d(2, 3, 3, padding=1)
        self.l = _lk()

    def forward(self, x):
        return self.l(self.c(x)).permute(0, 2, 3, 1)


def test_returned_permuted_spikes_stay_refused_in_one_line():
    from helpers.snn import refused_at_compile
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(PermutedSpikes().eval(), (2, 5, 5), T)
    refused_at_compile(g, x, T, "an index map or linear map of a population's output",
                       "reorder the result after the run")


# --- BatchNorm1d after a Linear of the last axis ----------------------------------------------

class RowsNorm(nn.Module):
    """``nn.Linear(6, F)`` of a ``[B, 3, 6]`` tensor, then ``nn.BatchNorm1d`` of its 3 rows
    (``form="rows"``; ``F = 3`` as in ``test_known_gaps12.RowsNeighbours``, where folding it
    into the Linear's outputs would be silently wrong, or ``F = 5``), or of the ``F = 5``
    features after a transpose (``form="transpose"``), then a Leaky (membrane returned)."""

    def __init__(self, form: str, f_out: int = 3):
        super().__init__()
        self.form = form
        self.fc = nn.Linear(6, f_out)
        self.bn = nn.BatchNorm1d(3 if form == "rows" else f_out)
        with torch.no_grad():
            self.bn.running_mean.uniform_(-0.3, 0.3)
            self.bn.running_var.uniform_(0.5, 2.0)
            self.bn.weight.uniform_(-2.0, 2.0)
            self.bn.bias.uniform_(-0.2, 0.2)
        self.lif = _lk(output=True)

    def forward(self, x):
        cur = self.fc(x)
        if self.form == "transpose":
            cur = cur.transpose(1, 2)
        return self.lif(self.bn(cur))


TRANSPOSED_NORM = pytest.param("transpose", 5, marks=pytest.mark.xfail(
    strict=True, reason="open: PyTorch's batch_norm of a non-contiguous (transposed) tensor "
    "rounds otherwise than of the contiguous one the float target's index map gives (a "
    "last-bit membrane difference; every value within float rounding)"))


@pytest.mark.parametrize("form, f_out", [("rows", 3), ("rows", 5), TRANSPOSED_NORM])
def test_a_norm_after_a_linear_of_the_last_axis_folds_into_its_rows(form, f_out):
    """Before: ``bn (BatchNorm2d) follows fc.rows (IndexMap); only a norm right after a
    Conv2d, ...`` (the lowering's internal node named). Now the norm's per-channel factor
    scales the block-diagonal Linear's rows that land in each channel (a reshape or a
    permutation reads each row once): the float target is snnTorch bit for bit, the
    loihi2-sim lowering follows the folded float graph, and the folded graph's membranes
    are the traced graph's within float rounding."""
    torch.manual_seed(0)
    _, x, g = deploys_like_snntorch(RowsNorm(form, f_out).eval(), (3, 6), T, min_agreement=0.9)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    a = run_float(g, x, T).outputs
    b = run_float(comp.folded_graph, x, T).outputs
    for o in a:
        if "1" in o.split(".")[-1]:   # the membrane
            np.testing.assert_allclose(b[o].reshape(a[o].shape), a[o], rtol=1e-5, atol=1e-5)


def test_a_norm_after_a_transposed_row_linear_is_lowered():
    """The transposed form's lowering (its float target is a last bit off snnTorch, above):
    the norm folds into the Linear's rows through the transpose's permutation, and the
    loihi2-sim lowering follows the folded float graph."""
    from helpers.snn import assert_sim_follows
    from public_zoo.common import scale_weights

    from nircompile.frontends.snntorch_fx import trace
    torch.manual_seed(0)
    model = scale_weights(RowsNorm("transpose", 5).eval(), 3.0, 0)
    g = trace(model, (3, 6))
    x = np.random.default_rng(0).random((2, 3, 6)).astype(np.float32)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    want = run_float(comp.folded_graph, x, T)
    assert_sim_follows(comp.graph, x, T, want.spikes, 0.9)
    a = run_float(g, x, T).outputs
    for o in a:
        np.testing.assert_allclose(want.outputs[o].reshape(a[o].shape), a[o], rtol=1e-5,
                                   atol=1e-5)


def test_a_norm_after_a_rearrangement_that_mixes_channels_names_the_layer():
    """A norm after a Linear whose outputs are gathered other than once each (here: a
    slice of them) is refused naming the user's Linear and the fix."""
    from nircompile.errors import UserError
    from nircompile.ir import BatchNorm2d, Graph, IndexMap, Input, LIF, Output
    g = Graph()
    g.add("input", Input(shape=(6,)), [])
    g.add("fc", Linear(weight=np.ones((8, 6), np.float32)), ["input"])
    g.add("fc.pick", IndexMap(index=np.array([0, 0, 1, 2], np.int64).reshape(2, 1, 2)),
          ["fc"])
    g.add("bn", BatchNorm2d(weight=np.ones(2, np.float32), bias=np.zeros(2, np.float32),
                            mean=np.zeros(2, np.float32), var=np.ones(2, np.float32)),
          ["fc.pick"])
    g.add("lif", LIF(beta=np.float32(0.9), threshold=np.float32(1.0)), ["bn"])
    g.add("output", Output(), ["lif"])
    x = np.ones((1, 6), np.float32)
    with pytest.raises(UserError) as e:
        compile_graph(g, calib=None, x_default=x, timesteps=2)
    msg = str(e.value)
    assert "\n" not in msg and "follows Linear fc through fc.pick" in msg, msg


# --- further forms of the same families ---------------------------------------------------------

class Functional(nn.Module):
    """Functional layers with parameter weights: ``F.conv2d`` / ``F.conv1d`` with the weight
    by keyword, and a neuron on a time-less axis's mean of a conv current, returned
    (``lif(conv(x).mean(-1))``)."""

    def __init__(self, form: str):
        super().__init__()
        self.form = form
        self.w2 = nn.Parameter(torch.randn(4, 2, 3, 3) * 0.5)
        self.w1 = nn.Parameter(torch.randn(4, 2, 3) * 0.5)
        self.b = nn.Parameter(torch.randn(4) * 0.1)
        self.c1 = nn.Conv1d(2, 4, 3, padding=1)
        self.c2 = nn.Conv2d(2, 4, 3, padding=1)
        self.lif = _lk(output=True)

    def forward(self, x):
        f = self.form
        if f == "F.conv2d-kw":
            cur = F.conv2d(x, weight=self.w2, bias=self.b, padding=1)
        elif f == "F.conv1d-kw":
            cur = F.conv1d(x, weight=self.w1, bias=self.b, padding=1)
        elif f == "mean-L":
            cur = self.c1(x).mean(-1)
        elif f == "mean-HW":
            cur = self.c2(x).mean((2, 3))
        elif f == "F.conv2d-traced":
            cur = F.conv2d(x, x.sum(0, keepdim=True)[:, :, :3, :3].expand(4, 2, 3, 3))
        return self.lif(cur)


FUNCTIONAL_SHAPES = {"F.conv2d-kw": (2, 5, 5), "F.conv1d-kw": (2, 8), "mean-L": (2, 8),
                     "mean-HW": (2, 5, 5)}


@pytest.mark.parametrize("form", list(FUNCTIONAL_SHAPES))
def test_functional_forms_deploy(form):
    """Before: ``F.conv2d(x, weight=w)`` crashed with ``IndexError: tuple index out of
    range`` (a traceback), ``F.conv1d(x, weight=w)`` likewise read its weight by position; a
    neuron on a global mean of a conv current whose spikes are returned was refused by the
    integer targets (``mean (Conv2d) with a bias feeds mean.flatten (Flatten)``: the
    ``neuron-before-flatten`` rule took only Linear readers; an Output reader now returns the
    population's spikes flat). Now the float target is snnTorch bit for bit and loihi2-sim
    follows the folded float graph."""
    torch.manual_seed(0)
    deploys_like_snntorch(Functional(form).eval(), FUNCTIONAL_SHAPES[form], T,
                          min_agreement=0.9)


class BilinearLayer(nn.Module):
    def __init__(self):
        super().__init__()
        self.bil = nn.Bilinear(6, 6, 4)
        self.lif = _lk()

    def forward(self, x):
        return self.lif(self.bil(x, x))


def test_traced_conv_weights_and_bilinear_are_refused_in_one_line():
    refused_at_trace(Functional("F.conv2d-traced"), (2, 5, 5), "F.conv2d with a traced weight")
    refused_at_trace(BilinearLayer(), (6,), "nn.Bilinear computes x1^T W x2", "torch.cat")


# --- every target ------------------------------------------------------------------------------

AGREE = ["x@W", "addmm", "einsum-oi", "rows@W", "stack-mean", "alpha-2", "flatten", "both",
         "end_dim", "loop", "norm-rows", "mean-L", "F.conv1d-kw", "tied"]


def _agree_case(name):
    torch.manual_seed(0)
    if name in PRODUCTS:
        return same_as_snntorch(Product(name).eval(), _shape(name), T)[1:]
    if name in ("stack-mean", "alpha-2"):
        return same_as_snntorch(Branches(name, 2).eval(), (N_IN,), T)[1:]
    if name in FLAT:
        return _flat_case(name)
    if name == "tied":
        return same_as_snntorch(TiedDecoder().eval(), (N_IN,), T, scale=False)[1:]
    if name == "norm-rows":
        return same_as_snntorch(RowsNorm("rows", 5).eval(), (3, 6), T)[1:]
    return same_as_snntorch(Functional(name).eval(), FUNCTIONAL_SHAPES[name], T)[1:]


#: NIR's Affine reads one vector: a Linear of the last axis is exported as the block-diagonal
#: Linear of the flat sample, whose float32 sums are not the rows' (nor are a folded norm's);
#: there the file reads back as the exported float graph bit for bit, and its spikes follow
#: the float target's
NIR_NOT_EXACT = ("rows@W", "norm-rows")


def _nir_reads_back(g, x, tmp_path):
    from nircompile.backends.nir_export import nir_float_graph, write_nir
    from nircompile.frontends.nir_import import load
    ng = nir_float_graph(g)
    write_nir(ng, tmp_path / "m.nir", T)
    back = load(tmp_path / "m.nir").graph
    want, got, fl = run_float(ng, x, T), run_float(back, x, T), run_float(g, x, T)
    for a, b, c in zip(want.outputs.values(), got.outputs.values(), fl.outputs.values()):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
        np.testing.assert_allclose(np.asarray(a).reshape(np.shape(c)), c, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("name", AGREE)
def test_the_new_forms_agree_on_every_target(name, lava_python, tmp_path):
    """Each new form on every target (as ``tests/test_target_agreement3.py``): loihi2-sim
    follows the folded float graph, onnxruntime == loihi2-sim bit for bit, the NIR file read
    back runs as the float target bit for bit (a product's memory order rides in
    ``nircompile.float_op`` metadata: membranes too), the loihi2 mapping accounts for every
    neuron, and the Lava program == loihi2-sim pipelined."""
    import copy

    from helpers.snn import assert_sim_follows
    from test_lava_target import lava_vs_sim
    from test_target_agreement import (assert_mapping_accounts, assert_nir_round_trip,
                                       assert_onnx_is_sim)
    x, g = _agree_case(name)
    comp = compile_graph(g, calib=None, x_default=x, timesteps=T)
    assert_sim_follows(comp.graph, x, T, run_float(comp.folded_graph, x, T).spikes, 0.9)
    assert_onnx_is_sim(comp.graph, x)
    if name in NIR_NOT_EXACT:
        _nir_reads_back(g, x, tmp_path)
    else:
        assert_nir_round_trip(g, x, tmp_path)
    assert_mapping_accounts(comp.graph)
    lava_vs_sim(lava_python, copy.deepcopy(comp.graph), x, tmp_path, T)


class ScaledSpikeSum(nn.Module):
    """Two Leaky layers' spikes combined ``a - b`` / ``a.sub(b, alpha=2)`` (``fix``: the
    layer applied to each term, ``a @ W - 2 * (b @ W)``) and read by one product layer."""

    def __init__(self, form: str):
        super().__init__()
        self.form = form
        self.fa, self.fb = nn.Linear(N_IN, N_OUT), nn.Linear(N_IN, N_OUT)
        self.la, self.lb = _lk(), _lk()
        self.W = nn.Parameter(torch.randn(N_OUT, 6) * 0.5)
        self.lif = _lk(output=True)

    def forward(self, x):
        a, b = self.la(self.fa(x)), self.lb(self.fb(x))
        if self.form == "sub":
            return self.lif((a - b) @ self.W)
        if self.form == "sub-alpha":
            return self.lif(a.sub(b, alpha=2) @ self.W)
        return self.lif(a @ self.W - 2 * (b @ self.W))


@pytest.mark.parametrize("form", ["sub", "sub-alpha"])
def test_a_scaled_sum_of_spikes_read_by_a_layer_names_the_fix(form):
    """The neighbour of the branch sums: a difference (or a power-of-two alpha) of spike
    tensors read by a layer runs on the float target bit for bit, and the integer lowering
    refuses it in one line naming the form and the fix (before: ``sub: a sum of synapse
    outputs feeds matmul (Linear); only a LIF may read it``, an internal reading); the fix
    itself deploys."""
    from helpers.snn import refused_at_compile
    torch.manual_seed(0)
    _, x, g = same_as_snntorch(ScaledSpikeSum(form).eval(), (N_IN,), T)
    refused_at_compile(g, x, T, "a difference or scaled sum of spike tensors",
                       "apply the layer to each term")
    torch.manual_seed(0)
    deploys_like_snntorch(ScaledSpikeSum("fix").eval(), (N_IN,), T, min_agreement=0.9)
