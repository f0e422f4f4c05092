"""Command line: ``nircompile MODEL --target T`` and ``nircompile inspect MODEL``.

Exit codes: 0 success; 2 bad input or usage (one line on stderr, no traceback unless
``--debug``); 3 parity below ``--parity-threshold``; 1 internal error; 130 Ctrl-C, 143 SIGTERM
(staging removed, OUTDIR untouched); 141 stdout closed (broken pipe).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sys
import threading

from .api import TARGETS, load_model, run_options
from .api import resolve as _resolve  # noqa: F401  (re-exported for tests and plugins)
from .data import load_npy  # noqa: F401  (re-exported: older imports of cli.load_npy)
from .errors import OptionError, ParityError, UserError, storage_errors_as_user_errors
from .options import MAX_TIMESTEPS, CompileOptions, parse_shape  # noqa: F401

_PICKLE_HELP = ("load a fully pickled nn.Module. UNSAFE: unpickling runs arbitrary code "
                "stored in the file, so only use it for files you created or trust; prefer a "
                "checkpoint dict (loaded with torch.load(weights_only=True))")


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
    p.add_argument("--max-memory", metavar="SIZE",
                   help="memory limit for the size estimates made before building anything "
                        "(e.g. 64G; default: the memory available now)")


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (the usage text is behind ``--help``)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="nircompile", allow_abbrev=False,
        description="Compile a trained snnTorch spiking network for Loihi-2-style "
                    "neuromorphic targets. Also: `nircompile inspect MODEL` and "
                    "`nircompile validate MODEL --data FRAMES -o OUTDIR`.")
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
    p.add_argument("--rates-from", metavar="REPORT|simulate",
                   help="loihi2: firing rates for the time/energy estimate from a loihi2-sim "
                        "run's report.json, or 'simulate' to run loihi2-sim on --input first")
    p.add_argument("--parity-threshold", type=float,
                   help="minimum spike agreement; below it the run exits with code 3")
    p.add_argument("--html", help="write a self-contained HTML report to this path")
    p.add_argument("--raster", metavar="POP[,POP]",
                   help="populations for the HTML report's spike raster (with --html and "
                        "--save-spikes; default: first, middle and output layers)")
    p.add_argument("--fit", help="loihi2: find what fits this system (e.g. kapoho-point)")
    return p


def build_inspect_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nircompile inspect", allow_abbrev=False,
                                description="Per-layer and per-block MACs (paper convention), "
                                            "connections, neurons and parameters.")
    _model_args(p)
    return p


def _parse(parser: argparse.ArgumentParser, argv):
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:  # _Parser already printed its one-line usage error
        raise SystemExit(0 if exc.code == 0 else 2) from None


def load_model_from_args(args):
    """The ``LoadedModel`` of ``args.model`` with the model options of ``args``."""
    return load_model(args.model, CompileOptions.from_namespace(args))


def _inspect(argv) -> int:
    args = _parse(build_inspect_parser(), argv)
    return _guard(args, lambda: _run_inspect(args))


def _run_inspect(args) -> int:
    from .reports.static import static_report
    from .reports.tables import print_static
    try:
        args.input_shape = parse_shape(args.input_shape)
    except OptionError as exc:
        raise UserError(exc.cli_message()) from exc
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


def _run_compile(args) -> int:
    """The CLI over :func:`nircompile.api.run_options`: argparse -> typed options, tables and
    progress bars on the console (none with --json), the files written, exit codes."""
    from .reports.tables import console_for
    opts = CompileOptions.from_namespace(args)
    console = console_for(args)
    try:
        res = run_options(opts, args.model, console=console)
    except OptionError as exc:
        raise UserError(exc.cli_message()) from exc
    if console is not None:
        files = [res.path / f for f in res.files] + ([res.html] if res.html else [])
        console.print(f"wrote {', '.join(str(f) for f in files)}")
    if res.exit_code == 3:
        raise ParityError(res.report.get("parity", {}).get("verdict", "parity below threshold"))
    return res.exit_code


def _guard(args, fn) -> int:
    debug = getattr(args, "debug", False)
    try:
        return storage_errors_as_user_errors(fn)
    except UserError as exc:
        if debug:
            raise
        print(f"nircompile: error: {exc}", file=sys.stderr)
        return 2
    except ParityError as exc:
        print(f"nircompile: parity check failed: {exc}", file=sys.stderr)
        return 3
    except Terminated:
        print("nircompile: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("nircompile: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        _silence_stdout()
        print("nircompile: error: standard output was closed before everything was printed "
              "(broken pipe)", file=sys.stderr)
        return 141
    except Exception as exc:  # internal error: one line unless --debug
        if debug:
            raise
        print(f"nircompile: internal error: {type(exc).__name__}: {exc} "
              "(rerun with --debug for the traceback and report it)", file=sys.stderr)
        return 1


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that it unwinds like Ctrl-C: staging removed."""


def _on_sigterm(signum, frame):
    raise Terminated()


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """Handle SIGTERM as an interrupt while ``main`` runs (main thread only; the previous
    handler is restored after)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    prev = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, prev)


def _silence_stdout() -> None:
    """Point stdout at /dev/null so the interpreter's final flush into a closed pipe is
    silent (Python's documented recipe for SIGPIPE)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    with _sigterm_as_interrupt():
        if argv and argv[0] == "inspect":
            return _inspect(argv[1:])
        if argv and argv[0] == "validate":
            from .validate import main as validate_main
            return validate_main(argv[1:])
        return _compile(argv)


if __name__ == "__main__":
    sys.exit(main())
