"""Import NIR files written by other tools and compare nircompile's float spikes with an
independent float64 simulation of NIR's equations (``tests/nir_reference.py``).

    python benchmarks/nir_files.py FILE.nir [FILE.nir ...] [--steps 20]

For each file: its node types, the import warnings, and per neuron node the fraction of
(step, sample, neuron) spike values that agree, on two random frames in [0, 1), with the
total reference spike count. The NIR paper's reference graphs (github:neuromorphs/NIR,
``paper/02_cnn/cnn_sinabs.nir``, ``paper/03_rnn/braille_*.nir``, ``paper/01_lif/*.nir``)
are such files.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from nir_reference import simulate_nir  # noqa: E402

from nircompile.errors import UserError  # noqa: E402
from nircompile.executor import run_float  # noqa: E402
from nircompile.frontends.nir_import import load, read_nir  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="+")
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args(argv)
    for f in a.files:
        name = Path(f).name
        try:
            loaded = load(f)
        except UserError as exc:
            print(f"{name}: not imported: {exc}")
            continue
        ng = read_nir(f)
        meta = ng.metadata or {}
        dt = float(np.asarray(meta["dt"])) if "dt" in meta else 1e-4
        x = np.random.default_rng(0).random((2,) + tuple(loaded.input_shape)).astype(np.float32)
        ref = simulate_nir(ng, x, a.steps, dt=dt)
        ours = run_float(loaded.graph, x, a.steps).spikes
        kinds = sorted({type(v).__name__ for v in ng.nodes.values()})
        print(f"{name}: {', '.join(kinds)}")
        for w in loaded.source.get("warnings", []):
            print(f"  warning: {w}")
        for n, s in ref.items():
            agree = float(np.mean(ours[n] == s)) if n in ours else float("nan")
            print(f"  {n}: spike agreement {agree:.4f} ({int(s.sum())} reference spikes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
