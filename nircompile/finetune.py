"""Deployment-aware fine-tuning: a PyTorch module whose forward is the deployed network.

:func:`deployable` takes a trained snnTorch model and calibration frames and returns a
:class:`Deployable`, whose ``.model`` is a copy of the model in which

* every GroupNorm is replaced by the folded per-channel affine the ``fold-groupnorm`` pass
  deploys (statistics from one float run of the original model on the calibration frames,
  the estimator chosen as the pass chooses it, ``docs/passes.md``), and every BatchNorm by
  its exact fold; both are folded into the preceding convolution (its weight and bias) and
  the norm module becomes ``nn.Identity``;
* every synapse weight, bias, LIF threshold and decay is *fake-quantized* (``torch.nn.utils.
  parametrize``, straight-through gradient: the forward uses the quantized value, the
  gradient reaches the float value unchanged) onto the grid the ``quantize`` pass gives the
  current float values (``docs/quantization.md``): per synapse group
  ``W' = clamp(rint(W S k / 2**e), -127, 127) 2**e / (S k)`` (``k = 1/(2**b - 1)`` for
  groups reading the graded input, else 1), threshold ``rint(S thr) / S``, bias
  ``rint(64 S b / 2**bias_exp) 2**bias_exp / (64 S)``, decay ``1 - rint((1 - beta) 4096) /
  4096``, with ``S`` the population scale per output channel;
* the frame is encoded as the chip encodes graded input, ``clip(rint(x (2**b - 1)), 0,
  2**b - 1) / (2**b - 1)``, before every layer that reads it.

The grid (``S`` and the group exponents ``e``) is a function of the float weights and the
membrane ranges on the calibration frames. :meth:`Deployable.refresh` recomputes it by
compiling the current float weights with :func:`nircompile.passes.pipelines.compile_graph`
(the same frames and options the deployment compile uses); between refreshes it is frozen
and mantissas are clamped to 8 bits. After a final :meth:`refresh` the module computes, in
float, the quantized network that compiling :meth:`Deployable.export` deploys, including the
floor of ``shift`` for negative group exponents (:class:`ShiftFloor`) and the integer
threshold comparison (ties, :class:`FakeQuantThreshold`); the integer simulator differs from
it by the truncation of ``decay`` toward zero, 24-bit saturation and float32 rounding of the
module's sums (measured by
``nircompile.backends.loihi2_sim.parity.deployable_parity``).

Train ``.model`` with any loss, exactly like the original model (same ``forward``/``step``,
same parameter names under ``parametrizations``); :meth:`Deployable.export` gives a plain
model (norms removed, float weights) to save and compile.
"""

from __future__ import annotations

import copy
import importlib
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from torch.nn.utils import parametrize

from .errors import UserError
from .ir import BatchNorm2d, Conv2d, ConvTranspose2d, GroupNorm, Input, Linear
from .passes.calibrate import run_with_stats, torch_threads
from .passes.fold import FoldGroupNorm, estimate
from .passes.pipelines import compile_graph, split_calibration
from .intsem import LOIHI2, BitWidths
from .profile import load_profile

#: the frontend that traces snnTorch models (imported on use, as the CLI does: the core
#: names it, it does not import it at module load)
DEFAULT_TRACER = "nircompile.frontends.snntorch_fx:trace"
_SYN = (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)


def _tracer(spec):
    if callable(spec):
        return spec
    mod, fn = spec.split(":")
    return getattr(importlib.import_module(mod), fn)


def _set_submodule(root: nn.Module, path: str, new: nn.Module) -> None:
    parent, _, leaf = path.rpartition(".")
    setattr(root.get_submodule(parent) if parent else root, leaf, new)


def _out_dim(mod: nn.Module) -> int:
    return 1 if isinstance(mod, nn.ConvTranspose2d) else 0


def _in_dim(mod: nn.Module) -> int:
    return 0 if isinstance(mod, nn.ConvTranspose2d) else 1


def _check_groups(mod: nn.Module, path: str) -> None:
    if isinstance(mod, nn.ConvTranspose2d) and mod.groups != 1:
        raise UserError(f"{path}: grouped ConvTranspose2d (groups={mod.groups}) cannot be "
                        "fine-tuned deployment-aware; use groups=1")


@torch.no_grad()
def _fold_into(mod: nn.Module, A: np.ndarray, B: np.ndarray) -> None:
    """``y = A z + B`` per output channel folded into synapse module ``mod``."""
    A_t = torch.as_tensor(A, dtype=torch.float64)
    shape = [1] * mod.weight.dim()
    shape[_out_dim(mod)] = -1
    mod.weight.copy_((mod.weight.double() * A_t.view(shape)).float())
    b = torch.zeros(len(A), dtype=torch.float64) if mod.bias is None else mod.bias.double()
    nb = (A_t * b + torch.as_tensor(B, dtype=torch.float64)).float()
    if mod.bias is None:
        mod.bias = nn.Parameter(nb)
    else:
        mod.bias.copy_(nb)


class FakeQuantWeight(nn.Module):
    """Parametrization of a synapse weight: per input-channel slice (one synapse group each)
    ``clamp(rint(W S k / 2**e), -127, 127) 2**e / (S k)``, straight-through. Buffers:
    ``scale`` ``S`` per output channel (float64), ``step_exp`` ``e`` and ``k`` per slice."""

    def __init__(self, out_dim: int, in_dim: int, bounds: list[tuple[int, int]],
                 widths: BitWidths = LOIHI2):
        super().__init__()
        self.out_dim, self.in_dim, self.bounds = out_dim, in_dim, bounds
        self.mant_max = widths.weight_mant_max
        self.register_buffer("scale", torch.ones(1, dtype=torch.float64))
        self.register_buffer("exps", torch.zeros(len(bounds), dtype=torch.float64))
        self.register_buffer("ks", torch.ones(len(bounds), dtype=torch.float64))

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        shape = [1] * w.dim()
        shape[self.out_dim] = -1
        S = self.scale.view(shape)
        parts = []
        for j, (lo, hi) in enumerate(self.bounds):
            part = w.narrow(self.in_dim, lo, hi - lo).double()
            step = 2.0 ** self.exps[j] / (S * self.ks[j])
            parts.append(torch.clamp(torch.round(part / step), -self.mant_max, self.mant_max)
                         * step)
        q = (parts[0] if len(parts) == 1 else torch.cat(parts, self.in_dim)).to(w.dtype)
        return w + (q - w).detach()


class FakeQuantBias(nn.Module):
    """``clamp(rint(64 S b / 2**bias_exp), -4096, 4095) 2**bias_exp / (64 S)``, straight-through
    (the mantissa range of the profile's ``bias_mant_bits``; 13 bits on Loihi 2)."""

    def __init__(self, widths: BitWidths = LOIHI2):
        super().__init__()
        self.lo, self.hi = widths.bias_mant_min, widths.bias_mant_max
        self.register_buffer("scale", torch.ones(1, dtype=torch.float64))
        self.register_buffer("bias_exp", torch.zeros((), dtype=torch.float64))

    def forward(self, b: torch.Tensor) -> torch.Tensor:
        step = 2.0 ** self.bias_exp / (64.0 * self.scale)
        q = (torch.clamp(torch.round(b.double() / step), self.lo, self.hi)
             * step).to(b.dtype)
        return b + (q - b).detach()


class FakeQuantThreshold(nn.Module):
    """Threshold per channel ``clamp(rint(S thr), 0, 2**17 - 1) / S``, shaped like the
    population's broadcast shape (``(C, 1, 1)`` or ``(N,)``); straight-through.

    ``margin`` (in units of the integer membrane, 0 or 0.5) is added: the chip's ``v`` is an
    integer, so ``v > theta`` is ``v >= theta + 1``, and membranes exactly at the threshold
    are frequent (``u`` and the bias are multiples of 64). With ``margin = 0.5`` the float
    module breaks those ties as the chip does; its reset then subtracts half a unit more
    than the chip's (``1 / (128 S)`` in float units, per spike)."""

    def __init__(self, pshape: tuple[int, ...], margin: float = 0.0,
                 widths: BitWidths = LOIHI2):
        super().__init__()
        self.pshape, self.margin = pshape, float(margin)
        self.vth_max = widths.vth_max
        self.register_buffer("scale", torch.ones(1, dtype=torch.float64))

    def forward(self, thr: torch.Tensor) -> torch.Tensor:
        S = self.scale.view(self.pshape)
        t = thr.double() * torch.ones_like(S)
        q = (torch.clamp(torch.round(t * S), 0, self.vth_max) + self.margin / 64.0) / S
        return (t + (q - t).detach()).to(thr.dtype)


class FakeQuantDecay(nn.Module):
    """``beta`` on the 12-bit decay grid, ``1 - rint((1 - clamp(mean beta, 0, 1)) 4096) /
    4096`` (one ``dv`` per population, as the quantizer uses), straight-through."""

    def __init__(self, widths: BitWidths = LOIHI2):
        super().__init__()
        self.one = widths.decay_one

    def forward(self, beta: torch.Tensor) -> torch.Tensor:
        m = beta.clamp(0, 1).mean()
        one = self.one
        q = 1.0 - torch.clamp(torch.round((1.0 - m.detach()) * one), 0, one - 1) / one
        return beta + (q - beta).detach()


class ShiftFloor:
    """Forward hook of a synapse module modelling the chip's ``shift`` for negative group
    exponents, ``a = floor(sum_i mant_i s_i / 2**-e)``: per such group the floored part
    ``(floor(y 2**e) - y 2**e) / S`` (``y`` the exact integer sum, computed in float64 from
    the integer payloads and mantissas) is added to the module's output (no gradient)."""

    def __init__(self, fq: FakeQuantWeight, graded_bits: dict[int, int]):
        self.fq, self.graded_bits = fq, graded_bits

    def __call__(self, mod, args, out):
        fq = self.fq
        neg = [j for j in range(len(fq.bounds)) if float(fq.exps[j]) < 0]
        if not neg:
            return out
        x = args[0].detach().double()
        w = mod.weight.detach().double()
        shape = [1] * w.dim()
        shape[fq.out_dim] = -1
        S = fq.scale.view(shape)
        delta = 0.0
        for j in neg:
            lo, hi = fq.bounds[j]
            xs = x.narrow(1, lo, hi - lo)
            if j in self.graded_bits:
                xs = torch.round(xs * (2 ** self.graded_bits[j] - 1))
            e = float(fq.exps[j])
            mant = torch.round(w.narrow(fq.in_dim, lo, hi - lo) * S * fq.ks[j] / 2.0 ** e)
            y = _synapse(mod, xs, mant) * 2.0 ** e
            oshape = [1] * y.dim()
            oshape[1] = -1
            delta = delta + (torch.floor(y) - y) / fq.scale.view(oshape)
        return out + delta.to(out.dtype)


def _synapse(mod: nn.Module, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    import torch.nn.functional as F
    if isinstance(mod, nn.Conv2d):
        return F.conv2d(x, w, None, mod.stride, mod.padding, mod.dilation, mod.groups)
    if isinstance(mod, nn.ConvTranspose2d):
        return F.conv_transpose2d(x, w, None, mod.stride, mod.padding, mod.output_padding,
                                  mod.groups, mod.dilation)
    return F.linear(x, w)


def encode_graded(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Graded-spike encoding of the input, as the chip sees it (no gradient needed)."""
    L = float(2 ** bits - 1)
    return torch.clamp(torch.round(x * L), 0, L) / L


@dataclass
class _Group:
    module: str                 # torch module path
    lo: int                     # input-channel slice [lo, hi) of the module's weight
    hi: int
    graded: bool                # reads the graded input


@dataclass
class Deployable:
    """``model``: the trainable deployable module (see module docstring); ``report``: what
    was folded (estimator, per GN layer), the grid (per population) and refresh count."""

    model: nn.Module
    plain: nn.Module
    calib: np.ndarray
    timesteps: int
    input_shape: tuple[int, ...]
    compile_kwargs: dict
    tracer: object
    groups: dict[str, list[_Group]] = field(default_factory=dict)   # LIF path -> groups
    weight_q: dict[str, FakeQuantWeight] = field(default_factory=dict)
    bias_q: dict[str, FakeQuantBias] = field(default_factory=dict)
    thr_q: dict[str, FakeQuantThreshold] = field(default_factory=dict)
    report: dict = field(default_factory=dict)
    last_compile: object = None

    # ---- export -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, torch.Tensor]:
        """Float (not yet quantized) parameters under the plain model's names."""
        out = {}
        for k, v in self.model.state_dict().items():
            if ".parametrizations." in k:
                if not k.endswith(".original"):
                    continue
                mod, _, rest = k.partition(".parametrizations.")
                k = f"{mod}.{rest[:-len('.original')]}"
            out[k] = v.detach().clone()
        return out

    def export(self) -> nn.Module:
        """The plain model (norms folded away, float weights): save it, trace it, compile it
        with the same calibration frames and options to deploy exactly ``model``."""
        self.plain.load_state_dict(self.state_dict())
        return self.plain

    # ---- the grid -----------------------------------------------------------------------
    def compile(self):
        """:func:`compile_graph` of :meth:`export` with the deployment's frames and options."""
        graph = self.tracer(self.export(), self.input_shape)
        with torch_threads():
            return compile_graph(graph, calib=self.calib, x_default=self.calib[:1],
                                 timesteps=self.timesteps, **self.compile_kwargs)

    @torch.no_grad()
    def refresh(self):
        """Recompute the quantization grid from the current float weights (one compile)."""
        was_training = self.model.training
        res = self.compile()
        self.model.train(was_training)
        g = res.graph
        shapes = g.infer_shapes()
        pops = {}
        for lif, groups in self.groups.items():
            q = g.node(lif).quant
            S = torch.as_tensor(np.asarray(q.scale, np.float64))
            for grp_name, grp in zip(g.inputs(lif), groups):
                fq = self.weight_q[grp.module]
                fq.scale = S.clone()
                j = fq.bounds.index((grp.lo, grp.hi))
                fq.exps[j] = float(g.node(grp_name).weight_exp)
            for mod in {grp.module for grp in groups}:
                if mod in self.bias_q:
                    self.bias_q[mod].scale = S.clone()
                    self.bias_q[mod].bias_exp.fill_(float(q.bias_exp))
            self.thr_q[lif].scale = S.clone()
            pops[lif] = {"scale_min": float(S.min()), "scale_max": float(S.max()),
                         "dv": int(q.dv), "bias_exp": int(q.bias_exp),
                         "weight_exp": {n: int(g.node(n).weight_exp) for n in g.inputs(lif)},
                         "shape": list(shapes[lif])}
        self.report["grid"] = pops
        self.report["refreshes"] = self.report.get("refreshes", 0) + 1
        self.last_compile = res
        return res

    # ---- running ------------------------------------------------------------------------
    @torch.no_grad()
    def spikes(self, frames, timesteps: int | None = None) -> dict[str, np.ndarray]:
        """Per-LIF spikes ``uint8 [T, B, ...]`` of ``model`` (fake-quantized, float) on
        ``frames``, one ``step`` per timestep after resetting every neuron."""
        return run_module(self.model, frames, timesteps or self.timesteps,
                          list(self.groups))


def run_module(model: nn.Module, frames, timesteps: int, lifs: list[str]) -> dict:
    """Spikes of the snnTorch LIF modules named ``lifs`` over ``timesteps`` calls of
    ``model.step`` (or ``model``) on ``frames``; neuron state reset first."""
    import snntorch as snn
    dtype = next(model.parameters()).dtype
    x = torch.as_tensor(np.asarray(frames, np.float32)).to(dtype)
    rec = {n: [] for n in lifs}
    hooks = []
    for n in lifs:
        def hook(mod, inp, out, n=n):
            rec[n].append((out[0] if isinstance(out, tuple) else out).to(torch.uint8))
        hooks.append(model.get_submodule(n).register_forward_hook(hook))
    was = model.training
    model.eval()
    try:
        for m in model.modules():
            if isinstance(m, snn.SpikingNeuron):
                m.reset_mem()
        step = getattr(model, "step", None) or model
        with torch_threads():
            for _ in range(timesteps):
                step(x)
    finally:
        for h in hooks:
            h.remove()
        model.train(was)
    return {n: torch.stack(v).numpy() for n, v in rec.items()}


def _fold_norms(model: nn.Module, graph, calib: np.ndarray, heldout: np.ndarray,
                timesteps: int, estimator: str) -> dict:
    """Fold BatchNorms (exact) and GroupNorms (calibrated) of ``model`` in place."""
    rep = {"batchnorm": [], "groupnorm": {}}
    for n in graph.of_type(BatchNorm2d):
        bn = graph.node(n)
        A = bn.weight.astype(np.float64) / np.sqrt(bn.var.astype(np.float64) + bn.eps)
        B = bn.bias.astype(np.float64) - bn.mean.astype(np.float64) * A
        src = _norm_source(model, graph, n)
        _fold_into(model.get_submodule(src), A, B)
        _set_submodule(model, n, nn.Identity())
        rep["batchnorm"].append(n)
    gns = graph.of_type(GroupNorm)
    if not gns:
        return rep
    chosen = estimator
    if estimator == "auto":
        # the pass's own choice (highest mean per-layer agreement on the held-out frames)
        fg = FoldGroupNorm(calib, heldout, timesteps, "auto")
        fg(graph.copy())
        chosen = fg.report["chosen"]
        rep["estimator_reason"] = fg.report["reason"]
    stats = run_with_stats(graph, calib, timesteps, gn=True, lif=False,
                           spikes_from=None).gn
    rep["estimator"] = chosen
    for n in gns:
        gn = graph.node(n)
        mu, k = estimate(stats[n], chosen, gn.eps)
        C = gn.weight.shape[0]
        grp = np.arange(C) // (C // gn.num_groups)
        A = gn.weight.astype(np.float64) * k[grp]
        B = gn.bias.astype(np.float64) - A * mu[grp]
        src = _norm_source(model, graph, n)
        _fold_into(model.get_submodule(src), A, B)
        _set_submodule(model, n, nn.Identity())
        rep["groupnorm"][n] = {"into": src, "A_range": [float(A.min()), float(A.max())]}
    return rep


def _norm_source(model: nn.Module, graph, norm: str) -> str:
    (src,) = graph.inputs(norm)
    node = graph.node(src)
    if not isinstance(node, (Conv2d, ConvTranspose2d, Linear)) or len(graph.consumers(src)) != 1:
        raise UserError(f"{norm}: deployment-aware fine-tuning folds a norm into the conv or "
                        f"linear right before it; {src} ({node.op}) is not one (or feeds other "
                        "layers too); give the norm its own conv")
    try:
        mod = model.get_submodule(src)
    except AttributeError:
        mod = None
    if not isinstance(mod, _SYN):
        raise UserError(f"{norm}: its input {src} is not a torch module of the model (a "
                        "functional conv?); use nn.Conv2d / nn.ConvTranspose2d / nn.Linear")
    _check_groups(mod, src)
    return src


def _map_groups(model: nn.Module, graph) -> dict[str, list[_Group]]:
    """LIF path -> its synapse groups as slices of torch module weights (checked by value)."""
    out: dict[str, list[_Group]] = {}
    offsets: dict[str, int] = {}
    for lif in graph.lif_names():
        groups = []
        for gname in graph.inputs(lif):
            node = graph.node(gname)
            base = gname.split("[", 1)[0]
            try:
                mod = model.get_submodule(base)
            except AttributeError:
                mod = None
            if not isinstance(mod, _SYN) or not isinstance(node, (Conv2d, ConvTranspose2d,
                                                                  Linear)):
                raise UserError(f"{gname} ({node.op}) feeds {lif}: deployment-aware "
                                "fine-tuning fake-quantizes Conv2d, ConvTranspose2d and "
                                "Linear synapses that are modules of the model; pooling "
                                "synapses and functional layers are not supported")
            _check_groups(mod, base)
            d = _in_dim(mod)
            full, n_in = mod.weight.shape[d], node.weight.shape[d]
            if n_in == full:
                lo = 0
            else:
                lo = offsets.get(base, 0)
                offsets[base] = lo + n_in
            src = graph.inputs(gname)[0]
            while graph.node(src).op == "Flatten":
                src = graph.inputs(src)[0]
            w = mod.weight.detach().narrow(d, lo, n_in).numpy()
            if w.shape != node.weight.shape or not np.allclose(w, node.weight, rtol=1e-5,
                                                                 atol=1e-7):
                raise UserError(f"{gname}: its weights are not a slice of {base}.weight "
                                "(a layer the compiler rewrites, e.g. pooling folded into "
                                "a linear); deployment-aware fine-tuning does not support it")
            groups.append(_Group(base, lo, lo + n_in, isinstance(graph.node(src), Input)))
        out[lif] = groups
    return out


def deployable(model: nn.Module, calib, timesteps: int, *, input_shape=None,
               gn_estimator: str = "auto", gn_calib=None, quant_mode: str = "per-channel",
               input_bits: int = 8, headroom: float = 2.0, max_calib_frames: int = 4,
               chip_rounding: bool = True, tracer=DEFAULT_TRACER,
               profile: str = "loihi2") -> Deployable:
    """Build the deployable, fake-quantized training module of ``model`` (module docstring).

    ``calib``: calibration frames ``[N, *input_shape]`` exactly as the deployment compile
    gets them (``--calib``; the compile uses the first ``max_calib_frames``, holding out the
    last quarter). ``gn_calib``: frames for the GroupNorm statistics (default: all of
    ``calib``). ``gn_estimator``: ``auto`` (the pass's choice) or one of the fold
    estimators. ``quant_mode``, ``input_bits``, ``headroom``: as the compile options of the
    same names. ``chip_rounding``: model the chip's integer rounding the dequantized graph
    leaves out, the floor of ``shift`` for negative group exponents (:class:`ShiftFloor`) and
    the integer threshold comparison (:class:`FakeQuantThreshold` ``margin``); False gives
    exactly the compiler's dequantized graph (``passes.quantize.dequantize``).
    ``tracer``: the frontend trace function (default: the snnTorch one). ``profile``: the
    chip profile (as ``--profile``): the compile and every fake quantizer take their bit
    widths from it (:meth:`nircompile.intsem.BitWidths.from_profile`).
    The input ``model`` is not modified.
    """
    trace = _tracer(tracer)
    calib = np.asarray(calib, np.float32)
    if input_shape is None:
        input_shape = tuple(calib.shape[1:])
    input_shape = tuple(int(s) for s in input_shape)
    if calib.ndim != len(input_shape) + 1 or tuple(calib.shape[1:]) != input_shape:
        raise UserError(f"calibration frames have shape {list(calib.shape)}; need "
                        f"[N, {', '.join(map(str, input_shape))}]")
    timesteps = int(timesteps)
    m = copy.deepcopy(model).eval()
    graph = trace(m, input_shape)
    gcal = calib if gn_calib is None else np.asarray(gn_calib, np.float32)
    _, held, _ = split_calibration(calib, calib[:1], input_shape, max_calib_frames, [])
    with torch_threads():
        folds = _fold_norms(m, graph, gcal, held, timesteps, gn_estimator)
    plain = copy.deepcopy(m)
    graph = trace(plain, input_shape)
    widths = BitWidths.from_profile(load_profile(profile))
    res = compile_graph(graph, calib=calib, x_default=calib[:1], timesteps=timesteps,
                        quant_mode=quant_mode, input_bits=input_bits, headroom=headroom,
                        max_calib_frames=max_calib_frames, profile=profile)
    lowered = res.folded_graph
    groups = _map_groups(plain, lowered)
    dm = Deployable(model=m, plain=plain, calib=calib, timesteps=timesteps,
                    input_shape=input_shape,
                    compile_kwargs={"quant_mode": quant_mode, "input_bits": input_bits,
                                    "headroom": headroom, "max_calib_frames": max_calib_frames,
                                    "profile": profile},
                    tracer=trace, groups=groups)
    _register(dm, lowered, input_bits, chip_rounding, widths)
    shared = [lif for lif, gs in groups.items()
              if sum(plain.get_submodule(m).bias is not None for m in {g.module for g in gs}) > 1]
    dm.report = {"folded": folds, "input_bits": int(input_bits), "quant_mode": quant_mode,
                 "populations": len(groups),
                 "approximations": (
                     ["the integer simulator truncates decay() toward zero and saturates at "
                      "24 bits; the module does not model these", "the module's reset "
                      "subtracts 1/(128 S) more than the chip's per spike (tie margin)"]
                     if chip_rounding else
                     ["the module is the dequantized graph: no floor in shift(), no integer "
                      "threshold ties, no decay truncation, no saturation"])
                 + ([f"{', '.join(shared)}: the biases of several modules are quantized one "
                     "by one; the chip quantizes their sum"] if shared else [])}
    dm.refresh()
    return dm


def _register(dm: Deployable, lowered, input_bits: int, chip_rounding: bool,
              widths: BitWidths = LOIHI2) -> None:
    m = dm.model
    shapes = lowered.infer_shapes()
    bounds: dict[str, list[tuple[int, int]]] = {}
    graded: set[str] = set()
    for groups in dm.groups.values():
        for grp in groups:
            b = bounds.setdefault(grp.module, [])
            if (grp.lo, grp.hi) not in b:
                b.append((grp.lo, grp.hi))
            if grp.graded:
                graded.add(grp.module)
    for path, b in bounds.items():
        mod = m.get_submodule(path)
        fq = FakeQuantWeight(_out_dim(mod), _in_dim(mod), sorted(b), widths)
        dm.weight_q[path] = fq
        parametrize.register_parametrization(mod, "weight", fq, unsafe=True)
        if mod.bias is not None:
            fb = FakeQuantBias(widths)
            dm.bias_q[path] = fb
            parametrize.register_parametrization(mod, "bias", fb, unsafe=True)
    for groups in dm.groups.values():
        for grp in groups:
            if grp.graded:
                fq = dm.weight_q[grp.module]
                fq.ks[fq.bounds.index((grp.lo, grp.hi))] = 1.0 / (2 ** input_bits - 1)
    for lif in dm.groups:
        mod = m.get_submodule(lif)
        shp = shapes[lif]
        ft = FakeQuantThreshold((-1,) + (1,) * (len(shp) - 1), 0.5 if chip_rounding else 0.0,
                                widths)
        dm.thr_q[lif] = ft
        parametrize.register_parametrization(mod, "threshold", ft, unsafe=True)
        parametrize.register_parametrization(mod, "beta", FakeQuantDecay(widths), unsafe=True)
    for path in graded:
        m.get_submodule(path).register_forward_pre_hook(
            lambda mod, args, b=input_bits: (encode_graded(args[0], b),) + tuple(args[1:]))
    for path, fq in (dm.weight_q.items() if chip_rounding else ()):
        gb = {j: input_bits for j in range(len(fq.bounds)) if float(fq.ks[j]) != 1.0}
        m.get_submodule(path).register_forward_hook(ShiftFloor(fq, gb))
