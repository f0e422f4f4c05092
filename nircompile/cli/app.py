"""Command line: ``nircompile MODEL --target T`` and ``nircompile inspect MODEL``.

Exit codes: 0 success; 2 bad input or usage (one line on stderr, no traceback unless
``--debug``); 3 parity below ``--parity-threshold``; 1 internal error; 130 Ctrl-C, 143 SIGTERM
(staging removed, OUTDIR untouched); 141 stdout closed (broken pipe).
"""

from __future__ import annotations

import argparse
import json
import sys

from ..api import TARGETS, load_model, run_options, run_target
from ..data import load_npy  # noqa: F401  (re-exported: older imports of cli.load_npy)
from ..errors import OptionError, ParityError, UserError
from ..options import CompileOptions, parse_shape
from ..targets import accepting, target_options
from ..timing import timing_line
from .common import _guard, _model_args, _parse, _Parser, _sigterm_as_interrupt


def _resolve(target):
    """``_resolve(TARGETS[name])(ctx)``: run a registered target on a ready ``RunContext`` as
    the driver does (:func:`nircompile.api.run_target`), for callers that hold the
    declaration."""
    return lambda ctx: run_target(ctx, target)


def build_parser() -> argparse.ArgumentParser:
    """The compile command's parser: the model arguments, the run's own options, then every
    option a target declares (:mod:`nircompile.targets`), with the table of which target
    takes which in the epilog."""
    p = _Parser(
        prog="nircompile", allow_abbrev=False,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Compile a trained snnTorch spiking network for Loihi-2-style "
                    "neuromorphic targets. Also: `nircompile inspect MODEL` and "
                    "`nircompile validate MODEL --data FRAMES -o OUTDIR`.",
        epilog=applicability_text())
    _model_args(p)
    p.add_argument("--target", required=True, choices=list(TARGETS), metavar="TARGET",
                   help="; ".join(f"{t.name}: {t.summary}" for t in TARGETS.values()))
    p.add_argument("-o", "--outdir", default="nircompile-out",
                   help="output directory (default: ./nircompile-out); report.json is always "
                        "written there")
    p.add_argument("--input", help=".npy frame(s) [B,C,H,W] or [C,H,W]; default: a fixed "
                                   "pseudo-random frame in [0,1) (numpy seed 0)")
    p.add_argument("--html", help="write a self-contained HTML report to this path")
    p.add_argument("--raster", metavar="POP[,POP]",
                   help="populations for the HTML report's spike raster (with --html and "
                        "--save-spikes; default: first, middle and output layers)")
    group = p.add_argument_group("target options (each accepted only by the targets of the "
                                 "table below)")
    for o in target_options():
        o.add_to(group)
    return p


def applicability_text() -> str:
    """Which target takes which option, one line per option (the ``--help`` epilog)."""
    names = list(TARGETS)
    width = max(len(o.flag) for o in target_options())
    head = f"{'option':<{width}}  " + "  ".join(names)
    rows = [head]
    for o in target_options():
        ok = accepting(o)
        rows.append((f"{o.flag:<{width}}  " + "  ".join(
            ("x" if n in ok else "-").center(len(n)) for n in names)).rstrip())
    return "which target takes which option (x):\n" + "\n".join(rows)


def build_inspect_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nircompile inspect", allow_abbrev=False,
                                description="Per-layer and per-block MACs (paper convention), "
                                            "connections, neurons and parameters.")
    _model_args(p)
    return p


def load_model_from_args(args):
    """The ``LoadedModel`` of ``args.model`` with the model options of ``args``."""
    return load_model(args.model, CompileOptions.from_namespace(args))


def _inspect(argv) -> int:
    args = _parse(build_inspect_parser(), argv)
    return _guard(args, lambda: _run_inspect(args))


def _run_inspect(args) -> int:
    from ..reports.static import static_report
    from ..reports.tables import print_static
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
    from ..reports.messages import print_run_end
    from ..reports.tables import console_for
    opts = CompileOptions.from_namespace(args)
    console = console_for(args)
    try:
        res = run_options(opts, args.model, console=console)
    except OptionError as exc:
        raise UserError(exc.cli_message()) from exc
    if console is not None:
        console.print(timing_line(res.report.get("timing") or {}), soft_wrap=True)
    print_run_end(console, res)
    if res.exit_code == 3:
        raise ParityError(res.report.get("parity", {}).get("verdict", "parity below threshold"))
    return res.exit_code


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
