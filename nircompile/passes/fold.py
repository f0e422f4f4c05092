"""Normalization folding: BatchNorm (exact) and GroupNorm (calibrated, approximate).

Both fold a per-output-channel affine ``y[c] = A[c] * z[c] + B[c]`` into the synapse ``z``
that precedes the norm: weights are scaled along the output-channel axis (``Conv2d``/
``Linear`` weight dim 0; ``ConvTranspose2d`` weight dim 1 per group) and the bias becomes
``A * b + B``. The norm node is removed and its consumers read the synapse.

* BatchNorm (eval statistics): ``A = w / sqrt(var + eps)``, ``B = b - mean * A``; exact up to
  float rounding.
* GroupNorm normalizes with the statistics of each input, so no fold is exact. The pass runs
  the float graph for ``T`` steps on calibration frames, records per-sample, per-timestep
  group statistics of each GN input, freezes them with an *estimator*, and folds
  ``A[c] = gamma[c] * k[g(c)]``, ``B[c] = beta[c] - A[c] * mu[g(c)]``. Estimators:

  - ``pooled``: ``mu`` and ``var`` over all timesteps, frames and pixels of the group
    (``var`` includes the between-timestep spread); ``k = 1/sqrt(var + eps)``.
  - ``per-timestep``: means over (t, frame) of the per-sample, per-timestep ``mu`` and
    ``var`` (GN's own normalization, averaged); ``k = 1/sqrt(mean var + eps)``.
  - ``affine-mean``: the mean over (t, frame) of GN's actual affine
    ``x -> (x - mu_t) / sd_t``: ``k = mean(1/sd_t)``, ``mu = mean(mu_t/sd_t) / k``.

  ``auto`` evaluates the candidate estimators (default ``pooled`` and ``per-timestep``;
  ``affine-mean`` when requested or listed in ``candidates``) on held-out frames (per-layer spike agreement, output
  firing-rate MAE, keypoint agreement) and picks the highest mean per-layer agreement (ties:
  the order above). GN statistics are measured on the graph *after* BatchNorm folding and
  before any GN is folded, i.e. all GNs are frozen from one calibration run of the original
  network (each GN sees the statistics it sees in the unfolded network).
"""

from __future__ import annotations

import time

import numpy as np

from nircompile.errors import UserError
from nircompile.ir import (LIF, Add, AvgPool2d, BatchNorm2d, Concat, Conv2d,
                           ConvTranspose2d, Flatten, Graph, GroupNorm, IndexMap, Input, Linear,
                           MaxPool2d, Scale, Upsample)

from .calibrate import run_with_stats
from .fidelity import fidelity_report, keypoint_layer

ESTIMATORS = ("pooled", "per-timestep", "affine-mean")
#: evaluated (and chosen from by ``auto``) unless ``candidates`` says otherwise; each costs one
#: float run of T steps on the calibration + held-out frames.
DEFAULT_CANDIDATES = ("pooled", "per-timestep")


def _out_channels_of(node, c: int):
    """Function scaling ``node``'s weight along output channels by ``A`` (length ``c``)."""
    if isinstance(node, (Conv2d, Linear)):
        def scale(w, A):
            return w * A.reshape((-1,) + (1,) * (w.ndim - 1))
        return scale
    if isinstance(node, ConvTranspose2d):
        G = node.groups

        def scale(w, A):
            cin, cog = w.shape[:2]
            a = A.reshape(G, cog)  # out channel g * cog + j
            ws = w.reshape((G, cin // G, cog) + w.shape[2:])
            ws = ws * a[:, None, :, None, None]
            return ws.reshape(w.shape)
        return scale
    return None


def fold_affine(graph: Graph, norm_name: str, A: np.ndarray, B: np.ndarray) -> str:
    """Fold ``y = A * z + B`` (per channel) of norm node ``norm_name`` into its input
    synapse and remove the norm node. Returns the name of the node the norm read.

    The input may also be an :class:`Add` of synapses (a residual sum): the affine
    distributes, ``A * (z1 + z2) + B = (A z1 + B) + A z2``, so every branch is scaled by
    ``A`` and ``B`` goes into the first branch's bias."""
    (src,) = graph.inputs(norm_name)
    norm = graph.node(norm_name)
    if graph.inputs(norm_name).count(src) != 1 or len(graph.consumers(src)) > 1:
        raise UserError(f"{src} feeds {norm_name} and other layers ({graph.consumers(src)}); "
                        "the norm cannot be folded into it; give the norm its own conv")
    A = np.asarray(A, np.float64)
    B = np.asarray(B, np.float64)
    _scale_into(graph, norm_name, norm, src, A, B)
    graph.redirect(norm_name, src)
    graph.remove(norm_name)
    return src


def _scale_into(graph: Graph, norm_name: str, norm, src: str, A, B) -> None:
    syn = graph.node(src)
    if isinstance(syn, Add):
        branches = graph.inputs(src)
        for k, b in enumerate(branches):
            if len(graph.consumers(b)) > 1 or branches.count(b) > 1:
                raise UserError(f"{b} feeds {src} and other layers; {norm_name} ({norm.op}) "
                                "cannot be folded through the sum; give each branch its own "
                                "conv")
            _scale_into(graph, norm_name, norm, b, A, B if k == 0 else None)
        return
    if type(syn) is MaxPool2d and np.any(A < 0):
        neg = np.flatnonzero(A < 0)
        raise UserError(f"{norm_name} ({norm.op}) follows {src} (MaxPool2d) with a negative "
                        f"scale (weight / sqrt(var + eps)) in channel(s) "
                        f"{', '.join(map(str, neg[:4]))}{' ...' if len(neg) > 4 else ''}: "
                        "there the norm of the maximum is the minimum of the norms, which no "
                        "folded weight gives; move the norm before the pool")
    if ((type(syn) is AvgPool2d and syn.padding == (0, 0)) or type(syn) is Upsample
            or type(syn) is MaxPool2d):
        # a per-channel affine commutes with an average of whole windows (no zero padding
        # inside: A avg(z) + B = avg(A z + B)), with nearest upsampling (a copy) and, where
        # A >= 0, with a max pool (A max(z) + B = max(A z + B): rounding is monotone, and
        # the pool's padding is -inf, which the affine keeps)
        (inner,) = graph.inputs(src)
        if len(graph.consumers(inner)) > 1:
            raise UserError(f"{inner} feeds {src} and other layers ({graph.consumers(inner)}); "
                            f"{norm_name} ({norm.op}) after {src} cannot be folded into it; "
                            "give the norm its own conv")
        _scale_into(graph, norm_name, norm, inner, A, B)
        return
    if type(syn) is IndexMap and _scale_through_gather(graph, norm_name, norm, src, A, B):
        return
    scale = _out_channels_of(syn, len(A))
    if isinstance(syn, Linear) and len(graph.infer_shapes()[src]) > 1:
        # a Linear of the last axis of a multi-axis sample: its weight's rows are the last
        # axis, not the norm's channels (canonicalize makes it a flat one first)
        raise UserError(f"{norm_name} ({norm.op}) follows {src} (Linear) of the last axis of "
                        f"a per-sample {graph.infer_shapes()[src]} tensor: the norm's channels "
                        "are its rows, not its outputs; apply the norm before the layer, or "
                        "remove it")
    if scale is None:
        if type(syn) is IndexMap and len(graph.inputs(src)) == 1:
            inner = graph.inputs(src)[0]
            while type(graph.node(inner)) is IndexMap and len(graph.inputs(inner)) == 1:
                inner = graph.inputs(inner)[0]   # the layer, not the lowering's own maps
            raise UserError(
                f"{norm_name} ({norm.op}) follows {graph.node(inner).op} {inner} through "
                f"{src}, a rearrangement of its outputs that mixes the norm's channels; a "
                "norm is folded only into the layer whose outputs it normalizes one channel "
                "each: apply the norm right after that layer, or remove it")
        raise UserError(f"{norm_name} ({norm.op}) follows {src} ({syn.op}); only a norm right "
                        "after a Conv2d, ConvTranspose2d, Linear or a sum of them (or after "
                        "an unpadded AvgPool2d, a MaxPool2d or a nearest upsampling of one) "
                        "can be folded; move the norm or remove it")
    syn.weight = scale(syn.weight.astype(np.float64), A).astype(np.float32)
    b = np.zeros(len(A)) if syn.bias is None else syn.bias.astype(np.float64)
    if B is None and syn.bias is None:
        return
    syn.bias = (A * b + (B if B is not None else 0.0)).astype(np.float32)


def _scale_through_gather(graph: Graph, norm_name: str, norm, src: str, A, B) -> bool:
    """A per-channel affine after an :class:`IndexMap` that only rearranges a flat Linear's
    outputs (each read once: a reshape or permutation, as the lowering's block-diagonal form
    of a Linear of the last axis reshapes its rows back, or a chain of them: a BatchNorm1d
    after ``nn.Linear`` of a ``[B, C, F]`` tensor, also transposed): each output value is
    one Linear row times the factor of the channel it lands in, so the rows are scaled and shifted so (exact up to float rounding,
    as every fold); True when folded."""
    shapes = graph.infer_shapes()
    idx, cur = np.asarray(graph.node(src).index).reshape(-1), src
    while True:   # a chain of gathers, each read by the next alone: one composed gather
        if len(graph.consumers(cur)) != 1 or len(graph.inputs(cur)) != 1:
            return False
        (inner,) = graph.inputs(cur)
        if type(graph.node(inner)) is not IndexMap:
            break
        idx, cur = np.asarray(graph.node(inner).index).reshape(-1)[idx], inner
    lin = graph.node(inner)
    if not isinstance(lin, Linear) or len(shapes[inner]) != 1 or \
            len(graph.consumers(inner)) != 1:
        return False
    n = int(shapes[inner][0])
    if idx.size != n or not np.array_equal(np.sort(idx), np.arange(n)):
        return False
    shp = shapes[src]
    if len(A) != shp[0]:
        return False
    per = int(np.prod(shp[1:]))
    row_a = np.empty(n)
    row_a[idx] = np.repeat(A, per)
    row_b = np.zeros(n)
    if B is not None:
        row_b[idx] = np.repeat(B, per)
    lin.weight = (lin.weight.astype(np.float64) * row_a[:, None]).astype(np.float32)
    b = np.zeros(n) if lin.bias is None else np.broadcast_to(
        lin.bias.astype(np.float64), (n,))
    if B is not None or lin.bias is not None:
        lin.bias = (row_a * b + row_b).astype(np.float32)
    return True


def fold_into_readers(graph: Graph, norm_name: str, A: np.ndarray, B: np.ndarray) -> None:
    """Fold ``y = A * s + B`` (per channel) of norm ``norm_name``, whose input is not a
    synapse (a neuron population's spikes or the input), into the synapses that read ``y``:

    * a ``Linear`` (also through a ``Flatten``, the channel factors repeated per pixel):
      ``W (A s + B) + b = (W diag A) s + (W B + b)``;
    * a ``Conv2d`` without zero padding: every tap reads an input value, so
      ``W * (A s + B) + b`` is the conv with ``W[o, i] A[i]`` and bias
      ``b[o] + sum_{i, kh, kw} W[o, i, kh, kw] B[i]`` (grouped convolutions by group).

    Also through a ``Concat`` beside other values (``fc(torch.cat([bn(x), spk], 1))``): the
    norm's channels of the concatenation are scaled and shifted, the others kept.

    Exact up to float rounding (weights and bias computed in float64). A zero-padded
    convolution reads zeros at the border where the norm gives ``B``, so no per-channel bias
    reproduces it: where only neurons read that conv (also through constant factors), the
    shift's contribution
    ``conv(pad(B))`` (one value per output position) becomes their per-neuron bias; a
    padded conv read by anything else (and any other reader) is refused by name unless
    ``B`` is zero."""
    (src,) = graph.inputs(norm_name)
    norm = graph.node(norm_name)
    shapes = graph.infer_shapes()
    readers = []

    def synapses_of(value: str, a, b, via: str) -> None:
        """The synapses reading ``value`` (the norm, or a concatenation of it) with the
        per-channel factors ``a, b`` of their input, through a Flatten too."""
        for r in graph.consumers(value):
            node = graph.node(r)
            if isinstance(node, Flatten) and len(graph.inputs(r)) == 1:
                hw = int(np.prod(shapes[value][1:]))
                for lin in graph.consumers(r):
                    if not isinstance(graph.node(lin), Linear) or graph.inputs(lin) != [r]:
                        raise UserError(_reader_problem(graph, norm_name, norm, src, lin))
                    readers.append((lin, np.repeat(a, hw), np.repeat(b, hw)))
            elif isinstance(node, (Linear, Conv2d)) and graph.inputs(r) == [value]:
                if isinstance(node, Conv2d) and np.any(b) and any(
                        int(p) for p in np.atleast_1d(node.padding)) and \
                        _neurons_reading(graph, r) is None:
                    raise UserError(
                        f"{norm_name} ({norm.op}) after {src} ({graph.node(src).op}) is read "
                        f"by {r}{via}, a convolution with zero padding {node.padding}: its "
                        "border taps read zeros where the norm gives its shift (bias - mean "
                        "* weight / sqrt(var + eps)), so no bias reproduces it; move the norm "
                        "before the neuron, or pad before the norm (nn.ZeroPad2d) and give "
                        f"{r} padding=0")
                readers.append((r, a, b))
            elif isinstance(node, Concat) and value == norm_name and r not in concats:
                concats.add(r)
                sizes = [shapes[i][0] for i in graph.inputs(r)]
                a_cat, b_cat = np.ones(sum(sizes)), np.zeros(sum(sizes))
                for i, off in zip(graph.inputs(r), np.cumsum([0] + sizes[:-1])):
                    if i == norm_name:
                        a_cat[off:off + len(a)], b_cat[off:off + len(b)] = a, b
                synapses_of(r, a_cat, b_cat, f" through {r} (Concat)")
            elif not (isinstance(node, Concat) and r in concats):
                raise UserError(_reader_problem(graph, norm_name, norm, src, r))

    concats: set[str] = set()
    synapses_of(norm_name, A, B, "")
    for r, a, b in readers:
        syn = graph.node(r)
        w = syn.weight.astype(np.float64)
        bias = np.zeros(w.shape[0]) if syn.bias is None else syn.bias.astype(np.float64)
        if isinstance(syn, Linear):
            syn.weight = (w * a[None, :]).astype(np.float32)
            shift = w @ b
        else:
            cout, cin_g = w.shape[:2]
            grp = np.arange(cout) // (cout // syn.groups)
            chans = grp[:, None] * cin_g + np.arange(cin_g)[None, :]     # (cout, cin_g)
            syn.weight = (w * a[chans][:, :, None, None]).astype(np.float32)
            shift = (w * b[chans][:, :, None, None]).sum(axis=(1, 2, 3))
            if np.any(b) and any(int(p) for p in np.atleast_1d(syn.padding)):
                # the border taps read the padding's zeros, not B: the shift differs by
                # position, so it goes to the neurons reading the conv, per neuron
                _shift_into_neurons(graph, r, syn, w, b, shapes[graph.inputs(r)[0]])
                shift = np.zeros_like(shift)
        if syn.bias is not None or np.any(shift):
            syn.bias = (bias + shift).astype(np.float32)
    graph.redirect(norm_name, src)
    graph.remove(norm_name)


def _shift_into_neurons(graph: Graph, conv_name: str, conv, w, b, in_shape) -> None:
    """The shift ``B`` of a norm read by the zero-padded ``conv`` (original weights ``w``,
    float64): its contribution ``conv(pad(B))`` to each output position, computed with the
    conv's own geometry in float64, added to the bias of every neuron reading the conv (a
    per-neuron bias: the same current, as a synapse bias is the neuron's)."""
    import torch
    import torch.nn.functional as F
    const = torch.as_tensor(np.broadcast_to(b.reshape(-1, 1, 1), tuple(in_shape)).copy())
    with torch.no_grad():
        field = F.conv2d(const[None], torch.as_tensor(w), None, tuple(conv.stride),
                         tuple(conv.padding), tuple(conv.dilation), conv.groups)[0].numpy()
    for lif_name, factor in _neurons_reading(graph, conv_name):
        lif = graph.node(lif_name)
        old = 0.0 if lif.bias is None else np.asarray(lif.bias, np.float64)
        lif.bias = (old + field * factor).astype(np.float32)


def _neurons_reading(graph: Graph, n: str, factor=1.0):
    """``[(neuron, factor)]``: the neurons that read ``n``'s output directly or through
    constant factors (``Scale``: ``snn.Lapicque``'s input factors), each with the product
    of the factors on its way (float64); None where anything else reads it."""
    out = []
    cons = graph.consumers(n)
    if not cons:
        return None
    for c in cons:
        node = graph.node(c)
        if isinstance(node, LIF):
            out.append((c, factor))
        elif isinstance(node, Scale) and graph.inputs(c) == [n]:
            v = np.asarray(node.value, np.float64)
            more = _neurons_reading(graph, c, factor * (v if v.ndim else float(v)))
            if more is None:
                return None
            out += more
        else:
            return None
    return out


def _reader_problem(graph: Graph, norm_name: str, norm, src: str, reader: str) -> str:
    return (f"{norm_name} ({norm.op}) follows {src} ({graph.node(src).op}), not a synapse, "
            f"and is read by {reader} ({graph.node(reader).op}); a norm after a neuron (or on "
            "the input) is folded only into the Linear or unpadded Conv2d layers that read "
            "it; move the norm before the neuron or remove it")


def _of_spikes(graph: Graph, n: str) -> bool:
    """Whether ``n`` holds spikes or the input, not a synapse's output: a neuron population,
    the Input, or a flattening or concatenation of such values (``BatchNorm1d`` of
    ``torch.cat([spk_a, spk_b], 1).flatten(1)``)."""
    node = graph.node(n)
    if isinstance(node, (LIF, Input)):
        return True
    if isinstance(node, Flatten) and len(graph.inputs(n)) == 1:
        return _of_spikes(graph, graph.inputs(n)[0])
    if isinstance(node, Concat) and graph.inputs(n):
        return all(_of_spikes(graph, i) for i in graph.inputs(n))
    return False


class FoldBatchNorm:
    """Fold every BatchNorm2d into the preceding conv / transposed conv / linear (exact),
    also through an unpadded average pool or a nearest upsampling between them; a norm of
    spikes (or of the input), also of their flattening or concatenation (``BatchNorm1d``
    of ``spk.view(B, -1)``), into the Linear / Conv2d layers reading it."""

    name = "fold-batchnorm"

    def __init__(self):
        self.report = {}

    def __call__(self, graph: Graph):
        names = graph.of_type(BatchNorm2d)
        for n in names:
            bn = graph.node(n)
            A = bn.weight.astype(np.float64) / np.sqrt(bn.var.astype(np.float64) + bn.eps)
            B = bn.bias.astype(np.float64) - bn.mean.astype(np.float64) * A
            (src,) = graph.inputs(n)
            if _of_spikes(graph, src):
                fold_into_readers(graph, n, A, B)
            else:
                fold_affine(graph, n, A, B)
        self.report = {"folded": names}
        return graph, bool(names)


def estimate(stats: dict[str, np.ndarray], estimator: str, eps: float):
    """Frozen per-group ``(mu, k)`` from recorded ``mean/var [T, B, G]``: GN output
    ``(x - mu) * k`` (before gamma/beta)."""
    mu_t = stats["mean"].astype(np.float64)
    var_t = stats["var"].astype(np.float64)
    if estimator == "pooled":
        mu = mu_t.mean(axis=(0, 1))
        var = (var_t + mu_t ** 2).mean(axis=(0, 1)) - mu ** 2
        return mu, 1.0 / np.sqrt(np.maximum(var, 0.0) + eps)
    if estimator == "per-timestep":
        return mu_t.mean(axis=(0, 1)), 1.0 / np.sqrt(var_t.mean(axis=(0, 1)) + eps)
    if estimator == "affine-mean":
        inv = 1.0 / np.sqrt(var_t + eps)
        k = inv.mean(axis=(0, 1))
        return (mu_t * inv).mean(axis=(0, 1)) / k, k
    raise UserError(f"unknown GroupNorm estimator {estimator!r}; use auto or one of "
                    f"{', '.join(ESTIMATORS)}")


def fold_groupnorms(graph: Graph, gn_stats: dict, estimator: str) -> Graph:
    """A copy of ``graph`` with every GroupNorm frozen by ``estimator`` and folded."""
    g = graph.copy()
    for n in g.of_type(GroupNorm):
        gn = g.node(n)
        mu, k = estimate(gn_stats[n], estimator, gn.eps)
        C = gn.weight.shape[0]
        grp = np.arange(C) // (C // gn.num_groups)
        gamma, beta = gn.weight.astype(np.float64), gn.bias.astype(np.float64)
        A = gamma * k[grp]
        B = beta - A * mu[grp]
        fold_affine(g, n, A, B)
    return g


class FoldGroupNorm:
    """Calibrated GroupNorm folding (see module docstring).

    ``calib``: calibration frames ``[N, ...]``; ``heldout``: frames for the fidelity report;
    ``estimator``: ``auto`` or one of :data:`ESTIMATORS`; ``calib_note``: where the frames
    came from (copied into the report). After the pass: ``report`` (per-estimator fidelity,
    choice and reason), ``lif_stats`` (membrane/input maxima of the chosen folded graph on
    the calibration frames, reused by quantization) and ``heldout_spikes`` (the chosen folded
    graph's spikes on the held-out frames, the reference for quantization fidelity).
    """

    name = "fold-groupnorm"

    def __init__(self, calib: np.ndarray, heldout: np.ndarray, timesteps: int,
                 estimator: str = "auto", calib_note: str = "",
                 candidates: tuple[str, ...] | None = None):
        if estimator != "auto" and estimator not in ESTIMATORS:
            raise UserError(f"--gn-estimator {estimator!r} is unknown; use auto or one of "
                            f"{', '.join(ESTIMATORS)}")
        self.calib, self.heldout = np.asarray(calib, np.float32), np.asarray(heldout, np.float32)
        self.timesteps, self.estimator, self.calib_note = int(timesteps), estimator, calib_note
        cands = list(candidates or DEFAULT_CANDIDATES)
        for c in cands:
            if c not in ESTIMATORS:
                raise UserError(f"unknown GroupNorm estimator {c!r}; use {', '.join(ESTIMATORS)}")
        if estimator != "auto" and estimator not in cands:
            cands.append(estimator)
        self.candidates = tuple(cands)
        self.report: dict = {}
        self.lif_stats: dict | None = None
        self.heldout_spikes: dict | None = None
        self.heldout_reference: dict | None = None

    def __call__(self, graph: Graph):
        gns = graph.of_type(GroupNorm)
        if not gns:
            self.report = {"folded": []}
            return graph, False
        t0 = time.perf_counter()
        T, nc = self.timesteps, len(self.calib)
        both = np.concatenate([self.calib, self.heldout])
        ref = run_with_stats(graph, both, T, n_stats=nc, gn=True, lif=False, spikes_from=nc)
        ref_h = ref.spikes
        outs = [graph.inputs(o)[0] for o in graph.output_names()]
        kp = keypoint_layer(graph)
        per_est, runs = {}, {}
        for est in self.candidates:
            folded = fold_groupnorms(graph, ref.gn, est)
            run = run_with_stats(folded, both, T, n_stats=nc, gn=False, lif=True,
                                  spikes_from=nc)
            test_h = run.spikes
            per_est[est] = fidelity_report(ref_h, test_h, outs, kp)
            runs[est] = (folded, run, test_h)
        cands = self.candidates
        scores = {e: per_est[e]["summary"]["mean_agreement"] for e in cands}
        if self.estimator == "auto":
            chosen = max(cands, key=lambda e: (scores[e], -cands.index(e)))
            ranking = ", ".join(f"{e} {scores[e]:.4f}" for e in
                                sorted(cands, key=lambda e: -scores[e]))
            why = (f"auto: highest mean per-layer spike agreement with the unfolded float "
                   f"model on the held-out frames ({ranking})")
        else:
            chosen = self.estimator
            why = f"requested with --gn-estimator {chosen}"
        folded, run, test_h = runs[chosen]
        self.lif_stats, self.heldout_spikes, self.heldout_reference = run.lif, test_h, ref_h
        self.report = {
            "folded": gns, "estimators": per_est, "chosen": chosen, "reason": why,
            "calibration": {"frames": int(nc), "heldout_frames": int(len(self.heldout)),
                            "frame_shape": list(self.calib.shape[1:]), "timesteps": T,
                            "source": self.calib_note},
            "seconds": round(time.perf_counter() - t0, 3),
        }
        return folded, True
