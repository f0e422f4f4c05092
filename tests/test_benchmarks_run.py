"""Every benchmark script starts (``--help`` in a fresh interpreter): a module that moved or a
renamed function breaks a benchmark here, not in front of a user."""

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPTS = sorted(p for p in (Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py")
                 if not p.name.startswith("_"))     # _machine.py: a module they share


@pytest.mark.parametrize("script", SCRIPTS, ids=[s.name for s in SCRIPTS])
def test_benchmark_starts(script):
    r = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "usage" in r.stdout.lower()


def test_main_job_child_runs_the_cli(tmp_path):
    """The main-job benchmark's child process runs the CLI (a small detector)."""
    import torch
    from nircompile.examples.bev_detector.model import SpikingBEVDetector
    torch.manual_seed(0)
    ck = tmp_path / "d.pt"
    torch.save({"arch": "nircompile.examples.bev_detector.model:SpikingBEVDetector",
                "kwargs": {"width": 0.125, "input_size": 32},
                "state_dict": SpikingBEVDetector(width=0.125, input_size=32).state_dict(),
                "input_shape": [11, 32, 32], "timesteps": 2}, ck)
    phases = tmp_path / "phases.json"
    script = SCRIPTS[[s.name for s in SCRIPTS].index("main_job.py")]
    r = subprocess.run([sys.executable, str(script), "--child", str(phases), "--", str(ck),
                        "--target", "loihi2-sim", "-o", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 3), r.stderr[-2000:]
    assert (tmp_path / "out" / "report.json").is_file() and phases.is_file()


def test_event_kernel_benchmark_runs_small():
    """The event-kernel benchmark's whole path on a small detector (every group shown)."""
    script = SCRIPTS[[s.name for s in SCRIPTS].index("event_kernel.py")]
    r = subprocess.run([sys.executable, str(script), "--width", "0.125", "--size", "32",
                        "--timesteps", "2", "--min-gmac", "0", "--densities", "0.1"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "event kernel faster than the fastest dense method, of" in r.stdout
