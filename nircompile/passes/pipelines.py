"""Explicit pass pipelines and the compile entry points used by the targets.

``compile_graph`` runs, in this order (names as used by ``--stop-after`` / ``--dump-ir``)::

    canonicalize, outputs-of-populations, scale-input, fold-batchnorm, fold-scale,
    fold-groupnorm, lower-maxpool,
    compose-pools, fold-pool-into-linear, insert-readout, lower-reset-none, lower-concat,
    select-channels, compose-convs,
    lower-add (to a fixed point), compose-upsample, compose-dense, identity-groups,
    neuron-before-flatten, split-shared-synapses, absorb-bias, check-lowered,
    quantize (unless quantize=False),
    [the target's flow], check-limits

A target declares its *flow*: the names of the passes of :data:`TARGET_PASSES` it needs
after quantization (``loihi2-sim --schedule pipelined``: ``("balance-delays",)``); they run
in the same pass manager, so ``--dump-ir`` and ``--stop-after`` see them, and before
``check-limits``, which checks what they wrote. The quantizer and these passes take their bit
widths from the profile (:meth:`nircompile.intsem.BitWidths.from_profile`).

Calibration data (``docs/passes.md``): with ``calib`` frames ``[N, ...]`` the first
``max_calib_frames`` are used; with N >= 2 the last ``max(1, N // 4)`` of them are held out
for the fidelity reports and the rest calibrate; with N == 1 the frame calibrates and the
held-out frame is ``x_default`` (or the calibration frame itself when they are equal).
Without ``calib`` the documented default is: calibrate on ``x_default`` (the ``--input``
frames, or the CLI's fixed pseudo-random frame), hold out a perturbed copy
(``x + N(0, (0.05 * range(x))**2)``, numpy seed 1), and add a warning to the report.

Cost: every calibration/fidelity run costs ``frames * T * MACs(frame)``. When the estimate
for the runs of the pipeline exceeds ``calib_budget_macs`` (``calib_crop='auto'``), the
frames are centre-cropped to the largest square (side a multiple of 16) that fits; the
network is convolutional, so it runs unchanged on the crop. The report says so; statistics
of a crop approximate those of the whole frame (fewer pixels, more border).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nircompile.errors import UserError
from nircompile.intsem import BitWidths
from nircompile.ir import Graph
from nircompile.options import OPTIONS
from nircompile.reports.progress import progress_bar

from .compose_dense import ComposeDense
from .compose_linear import ComposeConvs, ComposeUpsample, FoldScale, LowerResetNone
from .calibrate import center_crop, choose_crop, graph_accepts, synapse_macs_per_step
from .delays import BalanceDelays
from .fold import FoldBatchNorm, FoldGroupNorm
from .input_scale import ScaleInput
from .limits import CheckLimits, load_profile
from .lower import (AbsorbBias, CheckLowered, FoldPoolIntoLinear, IdentityGroups, LowerAdd,
                    LowerConcat, NeuronBeforeFlatten, OutputsOfPopulations,
                    SelectChannelsIntoConv,
                    SplitSharedSynapses)
from .manager import PassManager, pass_name
from .quantize import Quantize
from .structure import Canonicalize, ComposePools, InsertReadout, LowerMaxPool

LOWERING = ("canonicalize", "outputs-of-populations", "scale-input", "fold-batchnorm",
            "fold-scale", "fold-groupnorm",
            "lower-maxpool", "compose-pools", "fold-pool-into-linear", "insert-readout",
            "lower-reset-none", "lower-concat", "select-channels", "compose-convs", "lower-add",
            "compose-upsample", "compose-dense", "identity-groups", "neuron-before-flatten",
            "split-shared-synapses", "absorb-bias", "check-lowered")
DEFAULT_BUDGET_MACS = 1.0e11
_d = lambda name: OPTIONS[name].default  # noqa: E731
RUNS_PER_FRAME = 3.5  # reference + 2 GN estimators on calib+held-out, quant fidelity on held-out
#: passes a target may add to its flow (after quantize): name -> factory taking the bit widths
TARGET_PASSES = {
    "balance-delays": lambda widths: BalanceDelays(max_delay=widths.max_delay),
}


@dataclass
class CompileResult:
    graph: Graph
    folded_graph: Graph | None
    report: dict
    passes_run: list[str]
    warnings: list[str] = field(default_factory=list)
    violations: list[dict] = field(default_factory=list)


def _frames(a: np.ndarray, shape, what: str) -> np.ndarray:
    from nircompile.executor import frames_view
    a = frames_view(np.asarray(a, np.float32), shape)
    if tuple(a.shape) == tuple(shape):
        return a[None]
    if a.ndim == len(shape) + 1 and tuple(a.shape[1:]) == tuple(shape) and len(a):
        return a
    raise UserError(f"{what} has shape {list(a.shape)}, the model needs "
                    f"[N, {', '.join(map(str, shape))}]; pass frames of the model's input shape")


def split_calibration(calib, x_default, shape, max_frames: int, warnings: list[str]):
    """``(calib_frames, heldout_frames, note)`` following the module docstring."""
    x = _frames(x_default, shape, "the input")
    if calib is None:
        rng = np.random.default_rng(1)
        span = float(x.max() - x.min()) or 1.0
        held = (x[:1] + rng.normal(0, 0.05 * span, x[:1].shape)).astype(np.float32)
        warnings.append("no --calib given: GroupNorm statistics and quantization scales come "
                        "from the input frame(s); fidelity is measured on a perturbed copy. "
                        "Pass --calib FILE.npy with representative frames")
        return x[:max_frames], held, ("default: the input frame(s), held-out = perturbed copy "
                                      "(+N(0, (0.05*range)^2), seed 1)")
    c = _frames(calib, shape, "the calibration file")[:max_frames]
    if len(c) >= 2:
        k = max(1, len(c) // 4)
        return c[:-k], c[-k:], f"--calib: {len(c) - k} calibration + {k} held-out frame(s)"
    if x.shape[1:] == c.shape[1:] and not np.array_equal(x[:1], c):
        return c, x[:1], "--calib: 1 calibration frame; held-out = the input frame"
    warnings.append("only one calibration frame and no distinct input frame: fidelity is "
                    "measured on the calibration frame itself (not held out)")
    return c, c, "--calib: 1 frame, also used for fidelity (not held out)"


@dataclass(frozen=True)
class PipelineConfig:
    """How :func:`compile_graph` runs: the run's pass options (defaults: those of
    :data:`nircompile.options.OPTIONS`) and the pipeline's own settings.

    ``profile`` (name or JSON path), ``gn_estimator``, ``quant_mode``, ``input_bits``,
    ``maxpool_currents`` (``"refuse"`` a max pool of synaptic currents, which has no exact
    form, or ``"after-neuron"``: an opt-in approximation, named in the report), ``dump_ir``,
    ``stop_after``, ``strict``: as the options of the same name. ``quantize``: False stops
    after the lowering (``check-lowered``); ``flow``: the target's passes after quantize
    (names of :data:`TARGET_PASSES`). ``calib_crop`` (``"auto"``, a side, or None),
    ``max_calib_frames``, ``calib_budget_macs``: the calibration cost rule of the module
    docstring; ``headroom``: the quantizer's range headroom factor; ``signed_input``: the Input
    takes signed graded spikes even where no calibration or input frame holds a negative
    value (``nircompile validate``: another frame of the data set does)."""

    profile: str | Path = _d("profile")
    gn_estimator: str = _d("gn_estimator")
    quant_mode: str = _d("quant_mode")
    input_bits: int = _d("input_bits")
    maxpool_currents: str = _d("maxpool_currents")
    dump_ir: str | Path | None = _d("dump_ir")
    stop_after: str | None = _d("stop_after")
    strict: bool = _d("strict")
    quantize: bool = True
    flow: tuple[str, ...] = ()
    calib_crop: int | str | None = "auto"
    max_calib_frames: int = 4
    calib_budget_macs: float = DEFAULT_BUDGET_MACS
    headroom: float = 2.0
    signed_input: bool = False

    @classmethod
    def from_options(cls, options, **settings) -> "PipelineConfig":
        """The configuration of a run's :class:`~nircompile.options.CompileOptions` (the
        fields of the same name), with ``settings`` (``quantize``, ``flow``, ...) on top."""
        names = {f.name for f in dataclasses.fields(cls)}
        own = {k: getattr(options, k) for k in names if hasattr(options, k)}
        own["maxpool_currents"] = own.get("maxpool_currents") or _d("maxpool_currents")
        return cls(**{**own, **settings})


def compile_graph(graph: Graph, *, calib: np.ndarray | None, x_default: np.ndarray,
                  timesteps: int, config: PipelineConfig | None = None, console=None,
                  **settings) -> CompileResult:
    """Fold, lower, quantize and limit-check ``graph`` (a copy; the input is untouched) as
    ``config`` says (default :class:`PipelineConfig`; ``settings``: fields of it to replace,
    e.g. ``quantize=False``). ``console``: a rich console for the progress bar over the
    passes (None: no bar)."""
    cfg = dataclasses.replace(config or PipelineConfig(), **settings)
    profile, gn_estimator, quant_mode = cfg.profile, cfg.gn_estimator, cfg.quant_mode
    input_bits, dump_ir, stop_after, strict = (cfg.input_bits, cfg.dump_ir, cfg.stop_after,
                                               cfg.strict)
    quantize, calib_crop, max_calib_frames = cfg.quantize, cfg.calib_crop, cfg.max_calib_frames
    calib_budget_macs, headroom = cfg.calib_budget_macs, cfg.headroom
    maxpool_currents, flow = cfg.maxpool_currents, tuple(cfg.flow)
    t0 = time.perf_counter()
    unknown = [f for f in flow if f not in TARGET_PASSES]
    if unknown:
        raise ValueError(f"unknown target passes {unknown}; known: {', '.join(TARGET_PASSES)}")
    if flow and not quantize:
        raise ValueError(f"the target passes {list(flow)} need the quantized graph")
    prof = load_profile(profile)
    widths = BitWidths.from_profile(prof)
    graph = graph.copy()
    (inp,) = [graph.node(n) for n in graph.input_names()]
    shape = tuple(inp.shape)
    warnings: list[str] = []
    cal, held, note = split_calibration(calib, x_default, shape, max_calib_frames, warnings)
    frames = cal      # the calibration frames before any crop (held-out ones may be a
    crop = None       # perturbed copy, with noise below 0)
    full_cost = synapse_macs_per_step(graph) * timesteps * RUNS_PER_FRAME * (len(cal) + len(held))
    if calib_crop == "auto":
        crop = choose_crop(graph, len(cal) + len(held), timesteps, RUNS_PER_FRAME,
                           calib_budget_macs)
    elif calib_crop not in (None, 0):
        crop = int(calib_crop)
        if len(shape) != 3 or crop > min(shape[1:]) or not graph_accepts(
                graph, (shape[0], crop, crop)):
            raise UserError(f"calibration crop {crop} does not fit the model input {shape}; "
                            "use a side that is a multiple of 16 and at most the frame size")
    if crop is not None:
        cal, held = center_crop(cal, crop), center_crop(held, crop)
        warnings.append(f"calibration and fidelity runs use a centred {crop}x{crop} crop of the "
                        f"frames (full frames would cost ~{full_cost:.2e} MAC-steps, budget "
                        f"{calib_budget_macs:.2e}); statistics are approximate")
    gn = FoldGroupNorm(cal, held, timesteps, gn_estimator, calib_note=note)
    mp = LowerMaxPool(maxpool_currents)
    passes = [Canonicalize(), OutputsOfPopulations(),
              ScaleInput(frames, x_default, signed=cfg.signed_input), FoldBatchNorm(), FoldScale(), gn, mp,
              ComposePools(),
              FoldPoolIntoLinear(), InsertReadout(), LowerResetNone(), LowerConcat(),
              SelectChannelsIntoConv(), ComposeConvs(), LowerAdd(), ComposeUpsample(),
              ComposeDense(), IdentityGroups(), NeuronBeforeFlatten(), SplitSharedSynapses(),
              AbsorbBias(),
              CheckLowered()]
    q = None
    if quantize:
        q = Quantize(cal, timesteps, quant_mode, input_bits, headroom=headroom, heldout=held,
                     stats_source=gn, widths=widths)
        passes.append(q)
    passes += [TARGET_PASSES[f](widths) for f in flow]
    lim = CheckLimits(prof, strict=strict)
    passes.append(lim)
    pm = PassManager(passes, dump_ir=dump_ir, stop_after=stop_after, fixed_point=("lower-add",))
    kept = {}
    names = [pass_name(p) for p in passes]
    with progress_bar(console, f"passes: {names[0]}", total=len(passes)) as advance:
        def on_pass(name, g):
            if name == "check-lowered":
                kept["folded"] = g.copy()
            elif name in ("fold-groupnorm", "lower-maxpool"):
                kept[name] = g.copy()     # the folded float model, for the guard
            k = names.index(name) + 1
            advance(description=f"passes: {names[k] if k < len(names) else 'done'}")

        final = pm.run(graph, on_pass=on_pass)
    if mp.report.get("approximated"):
        warnings.append(f"approximation --maxpool-currents after-neuron: "
                        f"{', '.join(mp.report['approximated']['pools'])} (max of synaptic "
                        "currents) deployed as a max pool of full-resolution spikes; see "
                        "parity.references.float_groupnorm for its agreement with the model")
    if q is not None:
        warnings += q.warnings
    if lim.violations:
        warnings.append(f"{len(lim.violations)} chip-limit violation(s) with profile "
                        f"{prof.name}: " + "; ".join(v["message"] for v in lim.violations[:5])
                        + (" ..." if len(lim.violations) > 5 else ""))
    guard = _guard(kept, final if q is not None and "quantize" in pm.passes_run else None,
                   cal, timesteps, bool(mp.report.get("approximated")))
    report = {
        "pipeline": [type(p).__name__ for p in passes],
        "guard": guard,
        "passes": [{"name": r.name, "changed": r.changed, "seconds": round(r.seconds, 3),
                    "iterations": r.iterations} for r in pm.records],
        "stopped_after": stop_after,
        "calibration": {"source": note, "frames": int(len(cal)), "heldout_frames": int(len(held)),
                        "crop": crop, "timesteps": int(timesteps)},
        "groupnorm": pm.reports.get("fold-groupnorm"),
        "quantization": pm.reports.get("quantize"),
        "limits": pm.reports.get("check-limits"),
        "lowering": {k: pm.reports.get(k) for k in ("canonicalize", "scale-input", "fold-scale",
                                                    "lower-maxpool", "compose-pools",
                                                    "insert-readout", "lower-reset-none",
                                                    "lower-concat", "select-channels",
                                                    "compose-convs",
                                                    "lower-add", "compose-upsample",
                                                    "identity-groups",
                                                    "neuron-before-flatten",
                                                    "split-shared-synapses",
                                                    "absorb-bias")},
        **({"flow": {f: pm.reports.get(f) for f in flow}} if flow else {}),
        "warnings": warnings,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    return CompileResult(graph=final, folded_graph=kept.get("folded"), report=report,
                         passes_run=pm.passes_run, warnings=warnings,
                         violations=lim.violations)


def _guard(kept: dict, quantized: Graph | None, cal: np.ndarray, timesteps: int,
           maxpool_approximated: bool) -> dict:
    """The accepted-but-wrong checks of :mod:`nircompile.passes.guard` (raise on a failure):
    the lowered float graph against the folded one (after lower-maxpool when its opt-in
    approximation ran), and every quantized parameter against its float value."""
    from .guard import check_held, check_lowering
    out: dict = {}
    ref = kept.get("lower-maxpool" if maxpool_approximated else "fold-groupnorm")
    if ref is not None and kept.get("folded") is not None and len(cal):
        out["lowering"] = check_lowering(ref, kept["folded"], cal[:1], timesteps)
    if quantized is not None:
        out["parameters"] = check_held(quantized)
    return out


def compile_from_ctx(ctx, quantize: bool = True, flow: tuple[str, ...] = ()) -> CompileResult:
    """:func:`compile_graph` with the configuration of ``ctx.options``
    (:meth:`PipelineConfig.from_options`), the calibration frames ``ctx.calib`` and the
    target's ``flow``; adds ``ctx.report["passes"]`` and the warnings (``ctx.warn``). The
    result is kept in ``ctx.compiled`` (by ``quantize`` and ``flow``) so that a second target
    of the same run (``rates_from="simulate"``) does not recompile."""
    key = (quantize, tuple(flow))
    res = ctx.compiled.get(key)
    if res is None:
        cfg = PipelineConfig.from_options(ctx.options, quantize=quantize, flow=tuple(flow))
        res = compile_graph(ctx.graph, calib=ctx.calib, x_default=ctx.x,
                            timesteps=ctx.timesteps, config=cfg, console=ctx.console)
        ctx.compiled[key] = res
    ctx.report["passes"] = res.report
    for w in res.warnings:
        ctx.warn(w)
    return res


def lower_for_mapping(graph: Graph, config: PipelineConfig) -> Graph:
    """The quantized, lowered graph of a traced ``graph`` (a model family member of
    ``--fit``) by the same pipeline and options as the run (``config``), calibrated on one
    timestep of one pseudo-random frame in [0, 1) (numpy seed 0), centre-cropped to the
    smallest crop the graph accepts: the mapping reads the network's geometry and delays only
    (calibration sets neither), never its weights or scales, so the calibration only has to
    be cheap. No dump, no stop, no flow."""
    (inp,) = graph.input_names()
    x = np.random.default_rng(0).random((1, *graph.node(inp).shape), dtype=np.float32)
    cfg = dataclasses.replace(config, quantize=True, flow=(), dump_ir=None, stop_after=None,
                              strict=False, calib_budget_macs=1.0)
    return compile_graph(graph, calib=None, x_default=x, timesteps=1, config=cfg).graph
