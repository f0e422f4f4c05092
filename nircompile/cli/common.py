"""What every ``nircompile`` subcommand shares: the parser class with one-line usage
errors, the model arguments, and the guard that turns exceptions into exit codes.

Exit codes: 0 success; 2 bad input or usage (one line on stderr, no traceback unless
``--debug``); 3 parity below ``--parity-threshold``; 1 internal error; 130 Ctrl-C, 143 SIGTERM
(staging removed, OUTDIR untouched); 141 stdout closed (broken pipe).
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import os
import signal
import sys
import threading

from ..errors import ParityError, UserError, storage_errors_as_user_errors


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
    p.add_argument("--dt", type=float, help="NIR files: time step in seconds for NIR's "
                   "continuous-time neurons (default: the file's dt, else 1e-4)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.add_argument("--max-memory", metavar="SIZE",
                   help="memory limit for the size estimates made before building anything "
                        "(e.g. 64G; default: the memory available now)")


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (the usage text is behind ``--help``), that
    names an unknown option with the closest valid spelling before anything else (argparse
    itself would first report a missing required option)."""

    def parse_known_args(self, args=None, namespace=None):
        argv = list(sys.argv[1:] if args is None else args)
        self._check_unknown(argv)
        return super().parse_known_args(argv, namespace)

    def _check_unknown(self, argv) -> None:
        known = [s for s in self._option_string_actions if s.startswith("--")]
        for arg in argv:
            if arg == "--":
                break
            if not arg.startswith("--"):
                continue
            name = arg.split("=", 1)[0]
            if name in self._option_string_actions:
                continue
            # a prefix of a known option first (--targ: --target), then the closest spelling
            close = [k for k in known if k.startswith(name)][:1] or \
                difflib.get_close_matches(name, known, n=1, cutoff=0.6)
            hint = f"did you mean {close[0]}?" if close else "it is not an option of this command;"
            self.error(f"unknown option {name}: {hint} see {self.prog} --help for the options",
                       plain=True)

    def error(self, message, plain: bool = False):
        if plain:
            self.exit(2, f"{self.prog}: error: {message}\n")
        missing = "the following arguments are required: "
        if message.startswith(missing):
            what = message[len(missing):]
            if what.split(",")[0].strip() == "model":
                message = ("the model file is required: give MODEL (a .pt checkpoint or a "
                           ".nir file) as the first argument")
            else:
                choices = self._choices_of(what)
                message = (f"{what} is required: give it"
                           + (f" (one of {', '.join(choices)})" if choices else ""))
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")

    def _choices_of(self, what: str) -> list[str]:
        act = self._option_string_actions.get(what.split(",")[0].strip())
        return list(act.choices) if act is not None and act.choices else []


def _parse(parser: argparse.ArgumentParser, argv):
    try:
        return parser.parse_args(argv)
    except SystemExit as exc:  # _Parser already printed its one-line usage error
        raise SystemExit(0 if exc.code == 0 else 2) from None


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
