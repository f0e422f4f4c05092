"""Python API: ``nircompile.compile(model, target=..., ...)``; the CLI is a layer over it.

::

    import nircompile
    res = nircompile.compile(model, target="loihi2-sim", input_shape=(11, 64, 64),
                             timesteps=8, x=frames, calib=calib_frames, save_spikes=True)
    res.report        # the dict of report.json
    res.spikes        # LIF module path -> uint8 [T, B, ...] (save_spikes=True)
    res.save("out")   # the files the CLI writes to -o out

``model`` is an ``nn.Module`` (traced directly) or a model file path (``.pt`` checkpoint,
state dict with ``arch=``, ``.nir``). ``x`` and ``calib`` are arrays (``[B, C, H, W]`` or
``[C, H, W]``) or ``.npy`` paths. Every other keyword is a field of
:class:`~nircompile.options.CompileOptions`, named as the CLI option without dashes.
Errors: :class:`~nircompile.errors.UserError` (bad input; :class:`OptionError` names the
keyword), :class:`~nircompile.errors.ParityError` when ``parity_threshold`` fails (its
``result`` attribute holds the :class:`CompileOutput`).
"""

from __future__ import annotations

import dataclasses
import html as htmlmod
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
import weakref
from pathlib import Path

import numpy as np

from . import __version__
from .context import RunContext
from .data import as_float_frames, batch_of, default_input, load_npy
from .errors import OptionError, ParityError, UserError
from .inputs import checked_report_rates, rates_file
from .options import MAX_TIMESTEPS, SIMULATE, CompileOptions
from .outputs import OutputDir, json_text
from .passes.pipelines import PipelineConfig, compile_from_ctx, lower_for_mapping
from .file_kinds import sniff
from .preflight import check_run_memory, preflight
from .target_contract import Needs, Target
from .targets import BUNDLE_WRITER, TARGETS
from .timing import PhaseTimer

#: model file suffix -> "module:function(path, options) -> LoadedModel".
FRONTENDS = {
    ".nir": "nircompile.frontends.nir_import:load_from_args",
}
DEFAULT_FRONTEND = "nircompile.frontends.torch_file:load_from_args"
MODULE_FRONTEND = "nircompile.frontends.torch_file:load_module"
FAMILY = "nircompile.frontends.family:family_of"
#: ``(loaded, frame, timesteps) -> pending``: the trace check's model forward, now;
#: ``pending.finish(graph_run=None)`` compares the traced graph with it, or refuses
TRACE_CHECK = "nircompile.frontends.snntorch_check:start_check"
#: ``(graph, timesteps) -> int``: the steps the trace check compares
TRACE_CHECK_STEPS = "nircompile.frontends.snntorch_check:steps_compared"
DEFAULT_INPUT_SOURCE = "default: numpy.random.default_rng(0), U[0,1)"


def resolve(spec: str):
    """``"package.module:function"`` -> the function (imported on use)."""
    mod, _, fn = spec.partition(":")
    return getattr(importlib.import_module(mod), fn)


def load_model(model, options: CompileOptions):
    """``LoadedModel`` (traced graph, module, input shape, timesteps, source) from an
    ``nn.Module`` or a model file path."""
    try:
        import torch
        is_module = isinstance(model, torch.nn.Module)
    except ImportError:  # pragma: no cover - torch is a hard dependency
        is_module = False
    if is_module:
        return resolve(MODULE_FRONTEND)(model, input_shape=options.input_shape,
                                        timesteps=options.timesteps)
    if not isinstance(model, (str, os.PathLike)):
        raise UserError(f"model must be a torch.nn.Module or a model file path, not "
                        f"{type(model).__name__}")
    return resolve(frontend_of(model))(str(model), options)


def frontend_of(path) -> str:
    """The loader (``"module:function"``) for model file ``path``: by its content where its
    bytes tell (:func:`nircompile.file_kinds.sniff`: a NIR graph whatever its suffix), else
    by its suffix. A file no frontend reads is refused here, in one line."""
    path = Path(path)
    kind = sniff(path) if path.is_file() else None
    if kind is not None and kind.refusal:
        raise UserError(kind.refusal)
    if kind is not None and kind.frontend is not None:
        return FRONTENDS[".nir"] if kind.frontend == "nir" else DEFAULT_FRONTEND
    return FRONTENDS.get(path.suffix.lower(), DEFAULT_FRONTEND)


def check_trace(loaded, frame: np.ndarray, timesteps: int):
    """The first half of the trace check (models given as an ``nn.Module`` or a ``.pt``
    file: :data:`TRACE_CHECK`): the model's own forward on ``frame`` ``[1, *input shape]``,
    now, on every core. Returns the pending check (None for a NIR graph: no forward to
    compare with), which :func:`finish_trace_check` completes."""
    if loaded.module is None:
        return None
    return resolve(TRACE_CHECK)(loaded, frame, timesteps)


def finish_trace_check(ctx: RunContext) -> None:
    """Compare the traced graph with the forward the pending check ran (``ctx.pending_check``)
    and refuse a difference (:class:`UserError`); records ``model.trace_check``. Where the
    target's start handle runs the traced graph on this input anyway (``traced_steps``,
    :class:`~nircompile.target_contract.StartedWork`) the check reads that run's first
    steps instead of running the graph again. The driver finishes it after the pass pipeline
    (the handle's run has then done those steps beside the passes), and before the target
    runs, or at once when the pipeline fails."""
    pending, ctx.pending_check = ctx.pending_check, None
    if pending is None:
        return
    with ctx.timer.phase("trace check"):
        pending.finish(getattr(ctx.started, "traced_steps", None))
    for w in (pending.loaded.source or {}).get("warnings", []):
        ctx.warn(w)


def check_steps(loaded, timesteps: int) -> int:
    """The steps :func:`check_trace` compares (0 for a graph without a forward)."""
    return 0 if loaded.module is None else int(resolve(TRACE_CHECK_STEPS)(loaded.graph,
                                                                           timesteps))


def frames_from(value, shape, what: str) -> tuple[np.ndarray, str]:
    """``(frames [B, *shape] float32, source text)`` from an array or a ``.npy`` path."""
    if isinstance(value, (str, os.PathLike)):
        return batch_of(load_npy(value, what), shape, f"{what} {value}"), str(value)
    a = as_float_frames(value, what)
    return batch_of(a, shape, what), f"array {list(a.shape)} given to nircompile.compile"


def _timesteps(options: CompileOptions, loaded) -> int:
    T = options.timesteps if options.timesteps is not None else loaded.timesteps
    if T is None:
        raise OptionError("timesteps", None, "is not given and the model does not say how "
                          "many timesteps to run; pass timesteps T")
    T = int(T)
    if not 1 <= T <= MAX_TIMESTEPS:
        raise UserError(f"the model file's timesteps {T} is out of range; use "
                        f"1..{MAX_TIMESTEPS} (override it with --timesteps T)")
    return T


class CompileOutput:
    """The result of one compile run.

    ``report``: the dict of ``report.json``; ``files``: names of the files written (relative
    to :attr:`path`); ``path``: the directory holding them (``outdir``, or a temporary
    directory that lives as long as this object); ``exit_code``: the CLI's (0, or 3 when
    parity fell below ``parity_threshold``)."""

    def __init__(self, report: dict, path: Path, files: list[str], exit_code: int,
                 tmp: tempfile.TemporaryDirectory | None = None, html: Path | None = None):
        self.report, self.path, self.files, self.exit_code = report, path, files, exit_code
        self.html = html
        self._tmp = tmp
        if tmp is not None:
            weakref.finalize(self, tmp.cleanup)
        self._spikes = None

    @property
    def spikes(self) -> dict[str, np.ndarray] | None:
        """LIF module path -> uint8 ``[T, B, ...]`` when the run saved spikes, else None."""
        f = self.path / "spikes.npz"
        if "spikes.npz" not in self.files or not f.is_file():
            return None
        if self._spikes is None:
            with np.load(f, allow_pickle=False) as z:
                self._spikes = {k: z[k] for k in z.files}
        return self._spikes

    def save(self, outdir: str | Path) -> list[Path]:
        """Copy every file of the run to ``outdir`` (the CLI's ``-o``); all or nothing."""
        out = OutputDir(outdir)
        try:
            for name in self.files:
                shutil.copyfile(self.path / name, out.file(name))
        except BaseException:
            out.abort()
            raise
        return out.commit()

    def _repr_html_(self) -> str:
        return summary_html(self.report, self.path)

    def __repr__(self) -> str:
        r = self.report
        return (f"<CompileOutput target={r.get('target')!r} timesteps={r.get('timesteps')} "
                f"files={self.files} warnings={len(r.get('warnings') or [])}>")


def summary_html(report: dict, path=None) -> str:
    """A short HTML summary of a report (what a notebook shows for a result)."""
    e = htmlmod.escape
    rows = [("target", report.get("target")), ("timesteps", report.get("timesteps")),
            ("input", (report.get("input") or {}).get("shape"))]
    model = report.get("model") or {}
    rows.append(("model", model.get("path") or model.get("class") or model.get("format")))
    par = report.get("parity")
    if isinstance(par, dict):
        rows.append(("parity", f"{par.get('agreement')} ({par.get('verdict')})"))
    tot = report.get("totals")
    if isinstance(tot, dict) and "synaptic_events" in tot:
        rows.append(("synaptic events", tot.get("synaptic_events")))
    en = (report.get("energy") or {}).get("paper_model") if isinstance(
        report.get("energy"), dict) else None
    if isinstance(en, dict):
        rows.append(("energy / frame (paper model)", f"{en.get('e_snn_uj')} uJ"))
    mp = report.get("mapping")
    if isinstance(mp, dict):
        t = mp.get("totals") or {}
        rows.append(("cores / chips", f"{t.get('cores')} / {t.get('chips')} "
                                      f"({mp.get('system')})"))
    if isinstance(report.get("layers"), list):
        rows.append(("populations", len(report["layers"])))
    if path is not None:
        rows.append(("files in", str(path)))
    body = "".join(f"<tr><th style='text-align:left'>{e(str(k))}</th><td>{e(str(v))}</td></tr>"
                   for k, v in rows if v is not None)
    warns = report.get("warnings") or []
    w = "".join(f"<li>{e(x)}</li>" for x in warns)
    return (f"<div><b>nircompile {e(str(report.get('target')))}</b><table>{body}</table>"
            + (f"<details><summary>{len(warns)} warning(s)</summary><ul>{w}</ul></details>"
               if warns else "") + "</div>")


def _stage_html(report: dict, path: str | Path, out: OutputDir, raster=None,
                console=None) -> Path:
    """Write the HTML report to its staging place (:meth:`OutputDir.place`), moved to
    ``path`` by the commit, so a failed run leaves neither. spikes.npz and core_map.png are
    drawn from the output directory's staging folder."""
    from .reports.html import write_html
    staged = out.staging
    spikes, images = None, {}
    if (staged / "spikes.npz").is_file():
        with np.load(staged / "spikes.npz", allow_pickle=False) as z:
            spikes = {k: z[k] for k in z.files}
    if (staged / "core_map.png").is_file():
        images["core_map"] = (staged / "core_map.png").read_bytes()
    try:
        return write_html(report, out.place(path), spikes=spikes, images=images, raster=raster,
                          console=console)
    except OSError as exc:
        raise OptionError("html", str(path), "is not writable: cannot write the HTML report "
                          f"({exc.strerror or exc}); "
                          "choose another path") from exc


def _measure_rates(ctx: RunContext) -> None:
    """``rates_from``: firing rates for the mapping, from a loihi2-sim report or a loihi2-sim
    run of this input (``"simulate"``); sets ``ctx.measured_rates``/``ctx.rates_source``."""
    src = ctx.options.rates_from
    if str(src) == SIMULATE:
        sub_opts = dataclasses.replace(ctx.options, target="loihi2-sim", save_spikes=False,
                                       html=None, rates_from=None, parity_threshold=None,
                                       fit=None)
        with tempfile.TemporaryDirectory(prefix="nircompile-rates-") as tmp:
            sub = RunContext(options=sub_opts, graph=ctx.graph, module=ctx.module, x=ctx.x,
                             timesteps=ctx.timesteps, out=OutputDir(tmp), calib=ctx.calib,
                             console=None, compiled=ctx.compiled, timer=ctx.timer)
            run_target(sub)
            sub.out.abort()
        layers = sub.report["layers"]
        for w in sub.warnings:
            ctx.warn(w)
        ctx.report["rates_measurement"] = {
            "source": "loihi2-sim run of this input (rates_from=simulate)",
            "schedule": sub.report["schedule"]["schedule"],
            "frames": int(ctx.x.shape[0]),
            "parity_agreement": sub.report["parity"]["agreement"]}
        ctx.rates_source = "simulated (loihi2-sim, this input)"
    else:
        p = rates_file(src, ctx.options.outdir)
        try:
            rep = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise OptionError("rates_from", str(src), f"is not a readable report.json ({exc}); "
                              "pass the report.json of a loihi2-sim run, or simulate") from exc
        if not isinstance(rep, dict) or rep.get("target") != "loihi2-sim" or not isinstance(
                rep.get("layers"), list):
            raise OptionError("rates_from", str(src), "is not the report.json of a loihi2-sim "
                              "run (it needs target loihi2-sim and its layers)")
        layers = rep["layers"]
        if rep.get("timesteps") != ctx.timesteps:
            ctx.warn(f"rates_from {src}: measured with {rep.get('timesteps')} timesteps, this "
                     f"run has {ctx.timesteps}")
        if (rep.get("model") or {}).get("path") != (ctx.report.get("model") or {}).get("path"):
            ctx.warn(f"rates_from {src}: measured on model {(rep.get('model') or {}).get('path')}"
                     f", this run compiles {(ctx.report.get('model') or {}).get('path')}")
        ctx.report["rates_measurement"] = {"source": str(src),
                                           "input": (rep.get("input") or {}).get("source")}
        ctx.rates_source = f"measured (loihi2-sim report {p.name})"
    rates = checked_report_rates(ctx, src, layers) if str(src) != SIMULATE else {
        r["name"]: float(r["firing_rate"]) for r in layers if isinstance(r, dict)
        and isinstance(r.get("name"), str) and isinstance(r.get("firing_rate"), (int, float))}
    if not rates:
        raise OptionError("rates_from", str(src), "holds no per-population firing rates")
    ctx.measured_rates = rates


def target_of(name: str) -> Target:
    """The declaration of target ``name``; an :class:`OptionError` names the targets."""
    try:
        return TARGETS[name]
    except (KeyError, TypeError):
        raise OptionError("target", name, f"is not a target; use one of "
                          f"{', '.join(TARGETS)}") from None


def _hand_services(ctx: RunContext, target: Target) -> None:
    """Fill the services ``target`` declares (:data:`~nircompile.target_contract.SERVICES`)
    that ``ctx`` does not hold yet."""
    if "family" in target.services and ctx.family is None:
        ctx.family = resolve(FAMILY)(ctx.module, ctx.graph)
    if "bundle_writer" in target.services and ctx.bundle_writer is None:
        ctx.bundle_writer = BUNDLE_WRITER
    if "lower_member" in target.services and ctx.lower_member is None:
        config = PipelineConfig.from_options(ctx.options)
        ctx.lower_member = lambda graph: lower_for_mapping(graph, config)


def warn_saturated_input(ctx: RunContext, scale: float = 1.0, signed: bool = False) -> None:
    """A report warning for input or calibration frames outside ``[0, scale]`` (``[-scale,
    scale]`` for a signed Input; the compiled Input's scale and sign,
    :mod:`nircompile.passes.input_scale`): the integer targets send a frame as graded spikes
    ``clip(rint(x / scale * (2**b - 1)), lo, 2**b - 1)``
    (:func:`nircompile.intsem.encode_input`), so values outside saturate."""
    lo = -scale if signed else 0.0
    for what, a in (("input", ctx.x), ("calibration", ctx.calib)):
        if a is None or not a.size:
            continue
        out = float(np.mean((a < lo) | (a > scale)))
        if out:
            ctx.warn(f"{what} frames range {float(a.min()):.4g}..{float(a.max()):.4g}, but the "
                     f"chip's {ctx.options.input_bits}-bit graded input encodes "
                     f"[{lo:g}, {scale:g}]: {out:.1%} of the values saturate, so the integer "
                     "network sees another input than the float model; "
                     + ("the sign of the input frame was not seen in the calibration frames: "
                        "calibrate with frames like it (--calib)" if float(a.min()) < lo else
                        "calibrate with frames that reach the largest value (--calib)"))


def run_target(ctx: RunContext, target: Target | None = None) -> int:
    """The driver's part of a run: run the pass pipeline once for what ``target`` (default
    ``ctx.options.target``) needs, hand over its services, call ``target.run(ctx,
    compiled)``; returns its exit code. A second target of the same run (``rates_from``)
    reuses the compiled result (``ctx.compiled``)."""
    target = target or target_of(ctx.options.target)
    _hand_services(ctx, target)
    compiled = None
    ctx.started = target.start(ctx) if target.start is not None else None
    try:
        if target.needs is not Needs.FLOAT and (target.needs_passes is None
                                                or target.needs_passes(ctx.graph)):
            try:
                with ctx.timer.phase("passes"):
                    compiled = compile_from_ctx(ctx, quantize=target.needs is Needs.QUANTIZED,
                                                flow=target.flow(ctx.options))
            except Exception:
                finish_trace_check(ctx)   # a wrong trace is the first thing to say
                raise
        finish_trace_check(ctx)
        if compiled is not None and target.needs is Needs.QUANTIZED:
            (inp,) = compiled.graph.input_names()
            node = compiled.graph.node(inp)
            warn_saturated_input(ctx, float(node.scale), bool(node.signed))
        t0, before = time.perf_counter(), sum(ctx.timer.phases.values())
        code = target.run(ctx, compiled) or 0
        own = time.perf_counter() - t0 - (sum(ctx.timer.phases.values()) - before)
        ctx.timer.add(f"{target.name} (rest)", max(own, 0.0))
    finally:
        if ctx.started is not None:
            ctx.started.close()
            ctx.started = None
    return code


def run_options(options: CompileOptions, model=None, *, x=None, calib=None,
                console=None) -> CompileOutput:
    """Compile ``model`` (an ``nn.Module`` or a model file path; the CLI passes its MODEL)
    with typed ``options``; ``x`` / ``calib`` (arrays or paths) override ``options.input`` /
    ``options.calib``. Writes ``options.outdir`` (a temporary directory when None).
    ``console``: rich console for tables and progress bars (None: silent)."""
    timer = PhaseTimer()
    target = target_of(options.target)
    options.check()
    # option applicability, OUTDIR and html places, .npy header sizes: before any work
    preflight(options, model if isinstance(model, (str, os.PathLike)) else None)
    with timer.phase("load and trace"):
        loaded = load_model(model, options)
    T = _timesteps(options, loaded)
    shape = tuple(loaded.input_shape)
    x = options.input if x is None else x
    # the estimate comes before the default frame or a file's frames exist (headers were
    # checked by preflight)
    check_run_memory(options, loaded.graph, x if isinstance(x, np.ndarray) else None, T)
    xs, x_src = (frames_from(x, shape, "input") if x is not None
                 else (default_input(shape), DEFAULT_INPUT_SOURCE))
    calib = options.calib if calib is None else calib
    cal = frames_from(calib, shape, "calibration")[0] if calib is not None else None
    with timer.phase("trace check"):
        pending = check_trace(loaded, xs[:1], T)
    (inp,) = loaded.graph.input_names()
    gshape = tuple(loaded.graph.node(inp).shape)
    if gshape != shape:  # a 1-d signal (C, L) is the graph's (C, 1, L): the same values
        from nircompile.executor import frames_view
        xs = frames_view(xs, gshape)
        cal = None if cal is None else frames_view(cal, gshape)
    tmp = None
    if options.outdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="nircompile-")
    out = OutputDir(tmp.name if tmp is not None else options.outdir)
    html = None
    try:  # from the moment the staging exists: an interrupt must remove it
        ctx = RunContext(options=options, graph=loaded.graph, module=loaded.module, x=xs,
                         timesteps=T, out=out, calib=cal, console=console, timer=timer,
                         check_steps=check_steps(loaded, T))
        ctx.pending_check = pending
        for w in (loaded.source or {}).get("warnings", []):   # e.g. NIR import disagreements
            ctx.warn(w)
        ctx.report.update({
            "tool": {"name": "nircompile", "version": __version__},
            "target": options.target,
            "model": loaded.source,
            "timesteps": T,
            "input": {"shape": list(xs.shape), "source": x_src},
        })
        if options.rates_from is not None:
            finish_trace_check(ctx)    # before the measuring run
            _measure_rates(ctx)
        code = run_target(ctx, target)
        ctx.report["warnings"] = ctx.warnings
        passes = (ctx.report.get("passes") or {}).get("passes")
        if options.html:   # the page shows the timing up to here
            ctx.report["timing"] = timer.report(passes)
            with timer.phase("html writing"):
                _stage_html(json.loads(json_text(ctx.report)), options.html, out,
                            options.raster, console)
            html = Path(options.html)
        with timer.phase("report writing"):
            json_text(ctx.report)
        ctx.report["timing"] = timer.report(passes)
        report_file = out.write_json("report.json", ctx.report)
        report = json.loads(report_file.read_text())
        out.commit()
    except BaseException:
        out.abort()
        if tmp is not None:
            tmp.cleanup()
        raise
    res = CompileOutput(report, out.path, list(out.files), code, tmp=tmp, html=html)
    if options.json:
        print(json.dumps(report, indent=1, sort_keys=True, default=str))
    return res


def compile(model, target: str = "float", *, x=None, calib=None, outdir=None,
            verbose: bool = False, **options) -> CompileOutput:
    """Compile ``model`` for ``target`` (float, loihi2-sim, loihi2, nir, onnx).

    ``x`` / ``calib``: input and calibration frames (arrays or ``.npy`` paths; default input:
    one fixed pseudo-random frame, numpy seed 0). ``outdir``: also write the files there
    (default: a temporary directory; :meth:`CompileOutput.save` copies them later).
    ``verbose``: print the CLI's tables and progress bars. Other keywords: the fields of
    :class:`~nircompile.options.CompileOptions` (``input_shape``, ``timesteps``,
    ``save_spikes``, ``profile``, ``schedule``, ``parity_threshold``, ``rates_from``, ...).
    Raises :class:`ParityError` (with ``.result``) when ``parity_threshold`` fails."""
    unknown = sorted(set(options) - set(CompileOptions.names()))
    if unknown:
        raise TypeError(f"nircompile.compile() got unknown keyword(s) {', '.join(unknown)}; "
                        f"the options are {', '.join(CompileOptions.names())}")
    for k in ("input", "calib"):
        if k in options:
            raise TypeError(f"pass {k} frames as x= / calib= (arrays or .npy paths)")
    opts = CompileOptions(target=target, outdir=outdir, **options)
    console = None
    if verbose and not opts.json:
        from rich.console import Console
        console = Console(highlight=False, file=sys.stdout)
    res = run_options(opts, model, x=x, calib=calib, console=console)
    if res.exit_code == 3:
        err = ParityError(res.report.get("parity", {}).get("verdict", "parity below threshold"))
        err.result = res
        raise err
    return res
