"""Same inputs give identical spikes, reports (minus timing) and files, across runs and
torch thread counts."""

import json

import pytest
import torch
import zoo
from helpers.snn import save_checkpoint

from nircompile.cli import main


def _run(tmp_path, ck, target, threads, extra=()):
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = tmp_path / f"{target}-{threads}"
        spikes = ["--save-spikes"] if target in ("float", "loihi2-sim") else []
        assert main([str(ck), "--target", target, "-o", str(out), *spikes,
                     "--json", *extra]) == 0
    finally:
        torch.set_num_threads(old)
    return out


def _strip_times(obj):
    """Drop wall-clock figures (``seconds``, ``*_s`` keys, ``timing``) anywhere in a report."""
    if isinstance(obj, dict):
        return {k: _strip_times(v) for k, v in obj.items()
                if k not in ("timing", "seconds", "simulation") and not k.endswith("_s")}
    if isinstance(obj, list):
        return [_strip_times(v) for v in obj]
    return obj


@pytest.mark.parametrize("target", ["float", "loihi2-sim", "loihi2", "onnx", "nir"])
def test_targets_deterministic_across_runs_and_threads(tmp_path, capsys, target):
    torch.manual_seed(0)
    if target == "nir":  # NIR cannot say ConcatAdd's strided ConvTranspose
        ck = save_checkpoint(zoo.ConvLinear().eval(), tmp_path / "m.pt", (2, 8, 8), 5,
                             arch="zoo:ConvLinear")
    else:
        ck = save_checkpoint(zoo.ConcatAdd().eval(), tmp_path / "m.pt", (2, 6, 6), 5,
                             arch="zoo:ConcatAdd")
    a = _run(tmp_path, ck, target, 1)
    b = _run(tmp_path, ck, target, 2)
    capsys.readouterr()
    ra = _strip_times(json.loads((a / "report.json").read_text()))
    rb = _strip_times(json.loads((b / "report.json").read_text()))
    assert ra == rb
    files = sorted(p.name for p in a.iterdir())
    assert files == sorted(p.name for p in b.iterdir())
    if target == "loihi2":   # the CLI hands the target the bundle writer
        assert {"network.json", "weights.npz", "mapping.json"} <= set(files)
    for name in files:
        if name != "report.json":
            assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_npz_writer_is_byte_stable(tmp_path):
    import time

    import numpy as np

    from nircompile.outputs import write_npz
    arrays = {"b": np.arange(5, dtype=np.uint8), "a": np.ones((2, 3), np.float32)}
    write_npz(tmp_path / "1.npz", arrays)
    time.sleep(2.1)  # zip timestamps have 2 s resolution
    write_npz(tmp_path / "2.npz", dict(reversed(list(arrays.items()))))
    assert (tmp_path / "1.npz").read_bytes() == (tmp_path / "2.npz").read_bytes()
    loaded = np.load(tmp_path / "1.npz")
    np.testing.assert_array_equal(loaded["a"], arrays["a"])
