"""What a model file is, told from its bytes: which frontend reads it, or why none does.

The model file's suffix is a hint, its content decides: a NIR graph saved as ``model.h5`` is
read as NIR, a ``torch.save`` file named ``model.nir`` as a PyTorch file, and a file no
frontend reads (a TorchScript or ``torch.export`` archive, an ONNX model, NumPy frames, a
text file) is refused with one line that says what it is and what to pass instead, before
any loader tries it (their own errors would call it corrupt, or pickled).

Nothing here runs or unpickles anything: it reads magic numbers and, for zip archives, the
member names of the central directory.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

#: ``torch.save``'s default (zip) format and TorchScript/torch.export archives are zip files
ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
#: the HDF5 signature (NIR's file format); it may follow a user block of 512 * 2**k bytes
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
HDF5_OFFSETS = (0, 512, 1024, 2048, 4096)
NPY_MAGIC = b"\x93NUMPY"
#: a pickle of protocol 2 or later (``torch.save``'s legacy format) starts with PROTO
PICKLE_PROTO = 0x80
HEAD_BYTES = 4096

_CHECKPOINT_FIX = ("save the Python model's checkpoint instead: torch.save({'arch': "
                   "'package.module:Class', 'kwargs': {...}, 'state_dict': model.state_dict(), "
                   "'input_shape': [C, H, W], 'timesteps': T}, 'model.pt') (see README), or "
                   "its state dict with --arch")


@dataclass(frozen=True)
class FileKind:
    """``name``: what the file is; ``frontend``: ``"torch"`` or ``"nir"`` for a file one of
    them reads, else None; ``refusal``: the one-line reason (with the fix) where none does."""

    name: str
    frontend: str | None = None
    refusal: str | None = None


def sniff(path: str | Path) -> FileKind | None:
    """The kind of the regular file ``path``, or None where its bytes say nothing (the
    suffix decides then, and that loader reports what it finds)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(HEAD_BYTES)
            hdf5 = any(_at(f, off, len(HDF5_MAGIC)) == HDF5_MAGIC for off in HDF5_OFFSETS)
    except OSError:
        return None
    if hdf5:
        return FileKind("HDF5 file", "nir")
    if head.startswith(ZIP_MAGIC):
        return _zip_kind(path)
    if head.startswith(NPY_MAGIC):
        return FileKind("NumPy array", refusal=(
            f"{path} is a NumPy array file (.npy), not a model: frames go to --input or "
            "--calib; give the model (a .pt checkpoint or a .nir graph) as the first argument"))
    if head[:1] == bytes([PICKLE_PROTO]):
        return FileKind("pickle", "torch")
    if _is_safetensors(head, path):
        return FileKind("safetensors", refusal=(
            f"{path} is a safetensors weights file, which nircompile does not read; load it "
            "and save its state dict with torch.save(state_dict, 'model.pt'), then pass "
            "--arch package.module:Class"))
    if _is_onnx(path):
        return FileKind("ONNX model", refusal=(
            f"{path} is an ONNX model; nircompile reads snnTorch models (.pt) and NIR graphs "
            "(.nir), not ONNX (an ONNX graph holds no spiking neuron state). Export the "
            "source model to NIR (for snnTorch: snntorch.export_to_nir) or " + _CHECKPOINT_FIX))
    if _is_text(head):
        return FileKind("text", refusal=(
            f"{path} is a text file, not a saved model (a Python source or a config?), so it "
            "cannot be read as a PyTorch file; "
            + _CHECKPOINT_FIX))
    return None


def _at(f, offset: int, n: int) -> bytes:
    f.seek(offset)
    return f.read(n)


def _zip_kind(path: Path) -> FileKind | None:
    try:
        with zipfile.ZipFile(path) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return FileKind("damaged zip archive", "torch")   # torch.load says how it is damaged
    tails = {n.split("/", 1)[1] if "/" in n else n for n in names}
    if "constants.pkl" in tails or any(t.startswith("code/") for t in tails):
        return FileKind("TorchScript archive", refusal=(
            f"{path} is a TorchScript archive (torch.jit.save): it holds compiled code, not "
            "the Python model nircompile traces; " + _CHECKPOINT_FIX))
    if "archive_format" in tails or any(t.startswith("models/") for t in tails):
        return FileKind("torch.export archive", refusal=(
            f"{path} is a torch.export program (.pt2): it holds an ATen graph, not the "
            "Python model nircompile traces; " + _CHECKPOINT_FIX))
    if names and all(n.endswith(".npy") for n in names):
        return FileKind("NumPy archive", refusal=(
            f"{path} is a NumPy archive (.npz), not a model: frames go to --input or "
            "--calib as a .npy file; give the model (a .pt checkpoint or a .nir graph) as "
            "the first argument"))
    if "data.pkl" in tails:
        return FileKind("PyTorch file", "torch")
    return None


def _is_safetensors(head: bytes, path: Path) -> bool:
    """safetensors: an 8-byte little-endian header length, then that many bytes of JSON."""
    if len(head) < 10:
        return False
    n = int.from_bytes(head[:8], "little")
    try:
        size = path.stat().st_size
    except OSError:
        return False
    return 2 <= n <= size - 8 and head[8:9] == b"{"


def _is_onnx(path: Path) -> bool:
    """An ONNX ModelProto: field 1 (ir_version, a varint) first, as every exporter writes
    it, and a parse with a graph and an opset."""
    try:
        with open(path, "rb") as f:
            if f.read(1) != b"\x08":
                return False
        import onnx
        from google.protobuf.message import DecodeError
    except (OSError, ImportError):
        return False
    try:
        model = onnx.load_model(str(path), load_external_data=False)
    except (DecodeError, ValueError, OSError, RuntimeError, UnicodeDecodeError):
        return False
    return bool(model.ir_version) and bool(model.opset_import) and model.HasField("graph")


def _is_text(head: bytes) -> bool:
    if not head or b"\x00" in head:
        return False
    try:
        head.decode("utf-8")
    except UnicodeDecodeError as exc:   # a multi-byte character cut at HEAD_BYTES is text
        return exc.start >= len(head) - 3
    return True
