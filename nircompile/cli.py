"""Command line: ``nircompile MODEL --target T`` and ``nircompile inspect MODEL``.

Exit codes: 0 success; 2 bad input or usage (one line on stderr, no traceback unless
``--debug``); 3 parity below ``--parity-threshold``; 1 internal error.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from . import __version__
from .context import RunContext
from .errors import ParityError, UserError
from .outputs import OutputDir

#: target name -> "module:function" taking a RunContext (explicit list, imported on use).
TARGETS = {
    "float": "nircompile.backends.float_target:run",
    "loihi2-sim": "nircompile.backends.loihi2_sim.target:run",
    "loihi2": "nircompile.backends.loihi2_map.target:run",
    "nir": "nircompile.backends.nir_export:run",
    "onnx": "nircompile.backends.onnx_export:run",
}
#: model file suffix -> "module:function(path, args) -> LoadedModel".
FRONTENDS = {
    ".nir": "nircompile.frontends.nir_import:load_from_args",
}
DEFAULT_FRONTEND = "nircompile.frontends.torch_file:load_from_args"
MAX_TIMESTEPS = 10_000

_PICKLE_HELP = ("load a fully pickled nn.Module. UNSAFE: unpickling runs arbitrary code "
                "stored in the file, so only use it for files you created or trust; prefer a "
                "checkpoint dict (loaded with torch.load(weights_only=True))")


def _resolve(spec: str):
    mod, _, fn = spec.partition(":")
    return getattr(importlib.import_module(mod), fn)


def _model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="model file: checkpoint .pt, state dict .pt with --arch, "
                                 "or .nir")
    p.add_argument("--arch", help="package.module:Class for a plain state dict")
    p.add_argument("--arch-kwargs", help="JSON dict of constructor kwargs for --arch")
    p.add_argument("--trust-pickle", action="store_true", help=_PICKLE_HELP)
    p.add_argument("--input-shape", help="per-sample input shape C,H,W (overrides the file)")
    p.add_argument("--timesteps", type=int, help="timesteps T (default: from the checkpoint)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (the usage text is behind ``--help``)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="nircompile",
        description="Compile a trained snnTorch spiking network for Loihi-2-style "
                    "neuromorphic targets. Also: `nircompile inspect MODEL`.")
    _model_args(p)
    p.add_argument("--target", required=True, choices=list(TARGETS))
    p.add_argument("-o", "--outdir", default="nircompile-out",
                   help="output directory (default: ./nircompile-out); report.json is always "
                        "written there")
    p.add_argument("--input", help=".npy frame(s) [B,C,H,W] or [C,H,W]; default: a fixed "
                                   "pseudo-random frame in [0,1) (numpy seed 0)")
    p.add_argument("--calib", help=".npy calibration frames [N,C,H,W] for GroupNorm folding "
                                   "and quantization scales")
    p.add_argument("--save-spikes", action="store_true",
                   help="write OUTDIR/spikes.npz: LIF path -> uint8 [T,B,...]")
    p.add_argument("--dump-ir", metavar="DIR", help="write the IR after every pass to DIR")
    p.add_argument("--stop-after", metavar="PASS", help="stop the pipeline after this pass")
    p.add_argument("--strict", action="store_true",
                   help="treat chip-limit violations as errors (exit 2)")
    p.add_argument("--profile", default="loihi2",
                   help="chip profile: loihi1, loihi2 or a JSON file (default loihi2)")
    p.add_argument("--gn-estimator", default="auto",
                   help="GroupNorm statistics estimator: auto, pooled, per-timestep, affine-mean")
    p.add_argument("--quant-mode", default="per-channel", choices=["per-channel", "per-population"],
                   help="quantization scale granularity (default per-channel)")
    p.add_argument("--input-bits", type=int, default=8,
                   help="bits of the graded input spikes (default 8)")
    p.add_argument("--maxpool-currents", default="refuse", choices=["refuse", "after-neuron"],
                   help="conv -> MaxPool2d -> LIF has no exact form: refuse (default) or "
                        "approximate it as conv -> LIF -> max pool of spikes (parity reported)")
    p.add_argument("--schedule", default="aligned", choices=["aligned", "pipelined"],
                   help="loihi2-sim timing: aligned (snnTorch) or pipelined (hardware)")
    p.add_argument("--device", default="cpu", help="torch device for simulation (cpu, cuda)")
    p.add_argument("--firing-rates", help="JSON of per-block firing rates for the paper's "
                                          "energy model")
    p.add_argument("--parity-threshold", type=float,
                   help="minimum spike agreement; below it the run exits with code 3")
    p.add_argument("--html", help="write a self-contained HTML report to this path")
    p.add_argument("--fit", help="loihi2: find what fits this system (e.g. kapoho-point)")
    return p


def build_inspect_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nircompile inspect",
                                description="Per-layer and per-block MACs (paper convention), "
                                            "connections, neurons and parameters.")
    _model_args(p)
    return p


def _parse(parser: argparse.ArgumentParser, argv):
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:  # _Parser already printed its one-line usage error
        raise SystemExit(0 if exc.code == 0 else 2) from None


def _shape_arg(text: str | None):
    if text is None:
        return None
    try:
        shape = tuple(int(s) for s in text.replace("x", ",").split(",") if s.strip())
    except ValueError:
        raise UserError(f"--input-shape {text!r} is not a list of integers like 11,320,320")
    if not shape or min(shape) < 1:
        raise UserError(f"--input-shape {text!r} must be positive integers like 11,320,320")
    return shape


def load_npy(path: str, what: str) -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} file {p} does not exist; check the path")
    try:
        a = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise UserError(f"{what} file {p} is not a readable .npy array ({exc}); save it with "
                        "numpy.save") from exc
    if not isinstance(a, np.ndarray):
        raise UserError(f"{what} file {p} must hold one array (.npy), not an archive")
    if a.dtype.kind not in "fub" or a.dtype.kind == "f" and a.dtype.itemsize > 8:
        raise UserError(f"{what} file {p} has dtype {a.dtype}; use float32")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise UserError(f"{what} file {p} contains NaN or Inf values; clean the data")
    return a


def _frames(a: np.ndarray, shape: tuple[int, ...], what: str, path: str) -> np.ndarray:
    if tuple(a.shape) == tuple(shape):
        return a[None]
    if a.ndim == len(shape) + 1 and tuple(a.shape[1:]) == tuple(shape) and a.shape[0] >= 1:
        return a
    raise UserError(f"{what} {path} has shape {list(a.shape)}, the model needs "
                    f"[B, {', '.join(map(str, shape))}] or [{', '.join(map(str, shape))}]")


def default_input(shape) -> np.ndarray:
    """The documented default input: one frame, uniform in [0, 1), numpy seed 0."""
    return np.random.default_rng(0).random((1, *shape), dtype=np.float32)


def load_model_from_args(args):
    suffix = Path(args.model).suffix.lower()
    loader = _resolve(FRONTENDS.get(suffix, DEFAULT_FRONTEND))
    return loader(args.model, args)


def _timesteps(args, loaded) -> int:
    T = args.timesteps if args.timesteps is not None else loaded.timesteps
    if T is None:
        raise UserError("the model file does not say how many timesteps to run; pass "
                        "--timesteps T")
    if not 1 <= int(T) <= MAX_TIMESTEPS:
        raise UserError(f"--timesteps {T} is out of range; use 1..{MAX_TIMESTEPS}")
    return int(T)


def _inspect(argv) -> int:
    args = _parse(build_inspect_parser(), argv)
    return _guard(args, lambda: _run_inspect(args))


def _run_inspect(args) -> int:
    from .reports.static import static_report
    from .reports.tables import print_static
    args.input_shape = _shape_arg(args.input_shape)
    loaded = load_model_from_args(args)
    rep = static_report(loaded.graph)
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print_static(rep)
    return 0


def _compile(argv) -> int:
    args = _parse(build_parser(), argv)
    return _guard(args, lambda: _run_compile(args))


def _check_device(name: str) -> None:
    """``--device``: a torch device this torch build can use."""
    import torch
    try:
        dev = torch.device(name)
    except RuntimeError as exc:
        raise UserError(f"--device {name!r} is not a torch device; use cpu or cuda") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise UserError(f"--device {name}: this torch build sees no CUDA device; use --device "
                        "cpu, or install a CUDA build of torch on a machine with a GPU")
    if dev.type not in ("cpu", "cuda"):
        raise UserError(f"--device {name}: only cpu and cuda are supported")


def _run_compile(args) -> int:
    from .reports.tables import console_for
    t0 = time.perf_counter()
    args.input_shape = _shape_arg(args.input_shape)
    if args.timesteps is not None and not 1 <= args.timesteps <= MAX_TIMESTEPS:
        raise UserError(f"--timesteps {args.timesteps} is out of range; use 1..{MAX_TIMESTEPS}")
    if args.input_bits is not None and not 1 <= args.input_bits <= 24:
        raise UserError(f"--input-bits {args.input_bits} is out of range; use 1..24")
    if args.parity_threshold is not None and not 0.0 <= args.parity_threshold <= 1.0:
        raise UserError(f"--parity-threshold {args.parity_threshold} is out of range; it is a "
                        "spike agreement, use 0..1")
    _check_device(args.device)
    if args.target == "float" and (args.stop_after or args.dump_ir):
        raise UserError("--stop-after and --dump-ir apply to the deployment passes, which "
                        "--target float does not run; use --target loihi2-sim (or loihi2, "
                        "nir, onnx)")
    x = load_npy(args.input, "input") if args.input else None
    loaded = load_model_from_args(args)
    T = _timesteps(args, loaded)
    shape = tuple(loaded.input_shape)
    x = _frames(x, shape, "input", args.input) if x is not None else default_input(shape)
    run = _resolve(TARGETS[args.target])
    out = OutputDir(args.outdir)
    ctx = RunContext(args=args, graph=loaded.graph, module=loaded.module, x=x, timesteps=T,
                     out=out, console=console_for(args))
    for w in (loaded.source or {}).get("warnings", []):   # e.g. NIR import disagreements
        ctx.warn(w)
    ctx.report.update({
        "tool": {"name": "nircompile", "version": __version__},
        "target": args.target,
        "model": loaded.source,
        "timesteps": T,
        "input": {"shape": list(x.shape),
                  "source": args.input or "default: numpy.random.default_rng(0), U[0,1)"},
    })
    try:
        code = run(ctx) or 0
        ctx.report["warnings"] = ctx.warnings
        ctx.report["timing"] = {"total_s": round(time.perf_counter() - t0, 3)}
        out.write_json("report.json", ctx.report)
        html = _write_html(ctx.report, args.html) if args.html else None   # staged
    except BaseException:
        out.abort()
        raise
    try:
        files = out.commit()
    except BaseException:
        if html is not None:
            html.unlink(missing_ok=True)
        raise
    if html is not None:
        os.replace(html, args.html)
        files.append(Path(args.html))
    if args.json:
        print(json.dumps(ctx.report, indent=1, sort_keys=True, default=str))
    elif ctx.console is not None:
        ctx.console.print(f"wrote {', '.join(str(f) for f in files)}")
    if code == 3:
        raise ParityError(ctx.report.get("parity", {}).get("verdict", "parity below threshold"))
    return code


def _write_html(report: dict, path: str) -> Path:
    """Write the HTML report next to ``path`` under a temporary name (moved into place once
    the output directory is complete, so a failed run leaves neither)."""
    from .reports.html import write_html
    tmp = Path(path).with_name(Path(path).name + ".partial")
    try:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        return write_html(report, tmp)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise UserError(f"cannot write the HTML report {path} ({exc.strerror or exc}); "
                        "choose another --html path") from exc


def _guard(args, fn) -> int:
    debug = getattr(args, "debug", False)
    try:
        return fn()
    except UserError as exc:
        if debug:
            raise
        print(f"nircompile: error: {exc}", file=sys.stderr)
        return 2
    except ParityError as exc:
        print(f"nircompile: parity check failed: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("nircompile: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # internal error: one line unless --debug
        if debug:
            raise
        print(f"nircompile: internal error: {type(exc).__name__}: {exc} "
              "(rerun with --debug for the traceback and report it)", file=sys.stderr)
        return 1


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "inspect":
        return _inspect(argv[1:])
    return _compile(argv)


if __name__ == "__main__":
    sys.exit(main())
