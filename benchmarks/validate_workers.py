"""Frames per second of ``nircompile validate`` with 1 and N local workers, side by side.

    python benchmarks/validate_workers.py [--frames 8] [--workers 2] [--timesteps T] [--ray]
                                          [--threads N]

Runs the shipped detector checkpoint over its calibration frames (the first ``--frames``),
once per worker count in a fresh output directory, and prints each run's simulation rate
(frames simulated / wall time of the simulation phase, compile excluded, worker start-up
included) and the ratio to one worker. ``--ray`` adds a run on a local Ray instance.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from nircompile.validate import build_parser, run_validate

EX = Path(__file__).resolve().parents[1] / "examples" / "bev_detector"


def _run(data: Path, calib: Path, out: Path, workers: int, timesteps, ray: str | None,
         threads: int | None):
    argv = [str(EX / "checkpoint.pt"), "--data", str(data), "--calib", str(calib), "-o",
            str(out), "--workers", str(workers)]
    if threads:
        argv += ["--threads", str(threads)]
    if timesteps:
        argv += ["--timesteps", str(timesteps)]
    if ray:
        argv += ["--ray", ray]
    return run_validate(build_parser().parse_args(argv))["run"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--timesteps", type=int)
    p.add_argument("--ray", action="store_true")
    p.add_argument("--threads", type=int, help="torch threads per worker (validate's "
                                               "default: CPU cores / workers)")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        frames = np.load(EX / "calib_frames.npy")
        np.save(tmp / "frames.npy", frames[:a.frames])
        runs = [("1 worker", 1, None), (f"{a.workers} workers", a.workers, None)]
        if a.ray:
            runs.append((f"ray local, {a.workers} actors", a.workers, "local"))
        rows = []
        for label, w, ray in runs:
            r = _run(tmp / "frames.npy", EX / "calib_frames.npy", tmp / label.replace(" ", "_")
                     .replace(",", ""), w, a.timesteps, ray, a.threads)
            rows.append((label, r))
        base = rows[0][1]["frames_per_second"]
        for label, r in rows:
            fps = r["frames_per_second"]
            print(f"{label:>24}: {r['frames_simulated']} frames in {r['simulate_s']:.1f} s = "
                  f"{fps:.4f} frames/s ({fps / base:.2f}x one worker)")
        print(json.dumps({label: r for label, r in rows}, indent=1))


if __name__ == "__main__":
    main()
