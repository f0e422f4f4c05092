"""A model file is read by what its bytes are, not by its suffix (nircompile.file_kinds).

Files no frontend reads (TorchScript and torch.export archives, ONNX models, NumPy frames,
safetensors, text) are refused in one line that names what the file is; before, their
messages called them corrupt or pickled. A NIR graph under another suffix is read as NIR,
a torch.save file named .nir as PyTorch; both compile to what the rightly named file gives.
"""

import json
import shutil
import struct

import numpy as np
import pytest
import torch
import zoo
from torch import nn

from nircompile.cli import main
from nircompile.file_kinds import sniff

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def _ck(path):
    torch.manual_seed(0)
    m = zoo.ConvLinear()
    torch.save({"arch": "zoo:ConvLinear", "kwargs": {}, "state_dict": m.state_dict(),
                "input_shape": [2, 8, 8], "timesteps": 2}, path)
    return m


class _Plain(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc = nn.Linear(8, 4)

    def forward(self, x):
        return (self.fc(x) > 0).float()


def _torchscript(p):
    torch.jit.save(torch.jit.script(_Plain()), p)


def _traced(p):
    torch.jit.save(torch.jit.trace(_Plain(), torch.rand(1, 8)), p)


def _exported(p):
    torch.export.save(torch.export.export(_Plain(), (torch.rand(1, 8),)), p)


def _onnx(p):
    torch.onnx.export(_Plain(), (torch.rand(1, 8),), str(p), dynamo=False)


def _npy(p):
    with open(p, "wb") as f:
        np.save(f, np.zeros((1, 2, 8, 8), np.float32))


def _npz(p):
    with open(p, "wb") as f:
        np.savez(f, x=np.zeros((1, 2, 8, 8), np.float32))


def _safetensors(p):
    header = json.dumps({"fc.weight": {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}})
    p.write_bytes(struct.pack("<Q", len(header)) + header.encode() + b"\0\0\0\0")


def _text(p):
    p.write_text("import torch\n\nclass Net(torch.nn.Module):\n    pass\n")


def _hdf5_not_nir(p):
    import h5py
    with h5py.File(p, "w") as f:
        f["weights"] = np.zeros(3)


CASES = {
    "torchscript": (_torchscript, "model.pt", "TorchScript archive"),
    "traced torchscript": (_traced, "model.pt", "TorchScript archive"),
    "torch.export": (_exported, "model.pt2", "torch.export program"),
    "onnx": (_onnx, "model.onnx", "is an ONNX model"),
    "npy as model": (_npy, "frames.npy", "NumPy array file"),
    "npz as model": (_npz, "frames.npz", "NumPy archive"),
    "safetensors": (_safetensors, "model.safetensors", "safetensors weights file"),
    "python source": (_text, "model.py", "is a text file"),
    "text named .pt": (_text, "model.pt", "is a text file"),
    "hdf5, not nir": (_hdf5_not_nir, "weights.h5", "HDF5 file but not a NIR graph"),
    "torchscript named .nir": (_torchscript, "model.nir", "TorchScript archive"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_file_no_frontend_reads_is_named_in_one_line(case, tmp_path, capsys):
    make, name, expected = CASES[case]
    path = tmp_path / name
    make(path)
    out = tmp_path / "out"
    code = main([str(path), "--target", "float", "-o", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert expected in err[0] and "Traceback" not in err[0], err[0]
    assert "corrupt" not in err[0] and "pickled" not in err[0], err[0]
    assert not out.exists()


def _spikes(out):
    return json.loads((out / "report.json").read_text())


def test_a_nir_graph_under_another_suffix_is_read_as_nir(tmp_path):
    _ck(tmp_path / "m.pt")
    assert main([str(tmp_path / "m.pt"), "--target", "nir", "-o", str(tmp_path / "exp")]) == 0
    nir_path = tmp_path / "exp" / "model.nir"
    for name in ("model.h5", "model.hdf5", "model"):
        shutil.copy(nir_path, tmp_path / name)
        assert sniff(tmp_path / name).frontend == "nir"
    outs = {}
    for name in ("exp/model.nir", "model.h5", "model"):
        out = tmp_path / f"float-{name.replace('/', '-')}"
        assert main([str(tmp_path / name), "--target", "float", "-o", str(out),
                     "--timesteps", "2", "--save-spikes"]) == 0
        outs[name] = np.load(out / "spikes.npz")
    want = outs["exp/model.nir"]
    for name, got in outs.items():
        assert sorted(got.files) == sorted(want.files)
        for k in want.files:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"{name} {k}")


def test_a_checkpoint_named_nir_is_read_as_pytorch(tmp_path):
    _ck(tmp_path / "m.pt")
    shutil.copy(tmp_path / "m.pt", tmp_path / "m.nir")
    assert sniff(tmp_path / "m.nir").frontend == "torch"
    for name in ("m.pt", "m.nir"):
        assert main([str(tmp_path / name), "--target", "float", "-o",
                     str(tmp_path / f"o-{name}"), "--save-spikes"]) == 0
    a, b = np.load(tmp_path / "o-m.pt" / "spikes.npz"), np.load(tmp_path / "o-m.nir" / "spikes.npz")
    for k in a.files:
        np.testing.assert_array_equal(a[k], b[k])


def test_a_legacy_pickle_checkpoint_still_reaches_the_torch_loader(tmp_path, capsys):
    """A non-zip torch.save file (a pickle) goes to the torch loader, which refuses pickled
    objects without --trust-pickle as before."""
    p = tmp_path / "legacy.pt"
    torch.save(_Plain(), p, _use_new_zipfile_serialization=False)
    assert sniff(p).frontend == "torch"
    assert main([str(p), "--target", "float", "-o", str(tmp_path / "o")]) == 2
    assert "pickled Python objects" in capsys.readouterr().err
