"""``nircompile validate MODEL --data FRAMES -o OUTDIR``: the subcommand's parser, its
summary tables and its entry; the engine is :mod:`nircompile.validate`."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import OptionError, UserError
from ..validate import METRICS, OPTIONS, run_validate
from .common import _guard, _model_args, _parse, _Parser

CALIB_HELP = (".npy calibration frames [N,C,H,W] (default: the first frame of --data, with a "
              "warning)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="nircompile validate", allow_abbrev=False,
                description="Compile once, simulate every frame of a data set on loihi2-sim "
                            "and report per-frame and aggregate parity against the float "
                            "model.")
    _model_args(p)
    p.add_argument("--data", required=True,
                   help=".npy of [N,C,H,W] frames, or a directory of [C,H,W] .npy frames")
    p.add_argument("-o", "--outdir", required=True,
                   help="output directory: validation.json, validation.csv, frames.jsonl")
    p.add_argument("--workers", type=int, default=1,
                   help="parallel worker processes (or Ray actors with --ray); default 1")
    p.add_argument("--ray", metavar="ADDRESS",
                   help="run frames on a Ray cluster: an address, 'auto' (the local "
                        "`ray start` cluster) or 'local' (start one for this run); needs "
                        "pip install 'nircompile[ray]'")
    p.add_argument("--threads", type=int,
                   help="torch threads per worker (default: CPU cores / workers; on a "
                        "loaded machine 1 can be much faster)")
    p.add_argument("--save-outputs", action="store_true",
                   help="write OUTDIR/outputs/NAME.npz per frame: the output populations' "
                        "spikes, uint8 [T,1,...] (for task metrics such as the detector's AP)")
    p.add_argument("--restart", action="store_true",
                   help="discard the frames OUTDIR holds from an earlier run")
    for o in OPTIONS:   # the loihi2-sim target's declarations
        o.add_to(p, help=CALIB_HELP if o.name == "calib" else None)
    return p


def print_summary(doc: dict, console) -> None:
    from ..reports.tables import table
    agg = doc["aggregate"]
    cols = ["mean", "min", "p5", "p50", "p95", "max"]
    table(f"Validation over {doc['data']['frames']} frames ({doc['run']['backend']})",
          ["metric", *cols],
          [[m, *[agg[m].get(c, "") for c in cols]] for m in METRICS[:5]
           if agg[m].get("frames")], console)
    table("Worst frames (agreement)", ["name", "agreement", "worst_layer"],
          [[r["name"], r["agreement"], r["worst_layer"]] for r in doc["worst_frames"][:5]],
          console)
    r = doc["run"]
    console.print(f"{r['frames_simulated']} frame(s) simulated, {r['frames_resumed']} resumed; "
                  f"{r['frames_per_second']} frames/s")


def _run(args) -> int:
    from ..reports.tables import console_for
    console = console_for(args)
    try:
        doc = run_validate(args, console)
    except OptionError as exc:
        raise UserError(exc.cli_message()) from exc
    if args.json:
        print(json.dumps(doc, indent=1, sort_keys=True, default=str))
    elif console is not None:
        print_summary(doc, console)
        console.print(f"wrote {Path(args.outdir) / 'validation.json'}, "
                      f"{Path(args.outdir) / 'validation.csv'}")
    return 0


def main(argv) -> int:
    args = _parse(build_parser(), argv)
    return _guard(args, lambda: _run(args))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
