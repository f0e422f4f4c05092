"""Same inputs give identical spikes, reports (minus timing) and files, across runs and
torch thread counts."""

import json

import pytest
import torch
import zoo
from conftest import save_checkpoint

from nircompile.cli import main


def _strip(rep: dict) -> dict:
    return {k: v for k, v in rep.items() if k != "timing"}


def _run(tmp_path, ck, target, threads, extra=()):
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = tmp_path / f"{target}-{threads}"
        assert main([str(ck), "--target", target, "-o", str(out), "--save-spikes",
                     "--json", *extra]) == 0
    finally:
        torch.set_num_threads(old)
    return out


@pytest.mark.parametrize("target", ["float"])
def test_float_target_deterministic_across_threads(tmp_path, capsys, target):
    torch.manual_seed(0)
    ck = save_checkpoint(zoo.ConcatAdd().eval(), tmp_path / "m.pt", (2, 6, 6), 5,
                         arch="zoo:ConcatAdd")
    a = _run(tmp_path, ck, target, 1)
    b = _run(tmp_path, ck, target, 2)
    capsys.readouterr()
    ra = _strip(json.loads((a / "report.json").read_text()))
    rb = _strip(json.loads((b / "report.json").read_text()))
    assert ra == rb
    assert (a / "spikes.npz").read_bytes() == (b / "spikes.npz").read_bytes()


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
