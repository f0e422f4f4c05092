"""Input frames: reading ``.npy`` files, checking shapes, the documented default frame.

Frames are float32 ``[B, *input_shape]``; a single ``[*input_shape]`` frame gets a batch axis.
Errors are :class:`~nircompile.errors.UserError` lines naming the file and the fix.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import UserError


def load_npy(path: str | Path, what: str) -> np.ndarray:
    """One array from a ``.npy`` file (no pickles), as finite float32."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} file {p} does not exist; check the path")
    try:
        a = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise UserError(f"{what} file {p} is not a readable .npy array ({exc}); save it with "
                        "numpy.save") from exc
    if not isinstance(a, np.ndarray):
        raise UserError(f"{what} file {p} must hold one array (.npy), not an archive")
    return as_float_frames(a, f"{what} file {p}")


def as_float_frames(a, what: str) -> np.ndarray:
    """``a`` as finite float32 (integer, bool or float input; no complex or objects)."""
    a = np.asarray(a)
    if a.dtype.kind not in "fub" or a.dtype.kind == "f" and a.dtype.itemsize > 8:
        raise UserError(f"{what} has dtype {a.dtype}; use float32")
    a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise UserError(f"{what} contains NaN or Inf values; clean the data")
    return a


def batch_of(a: np.ndarray, shape: tuple[int, ...], what: str) -> np.ndarray:
    """``[B, *shape]`` from ``a`` of shape ``shape`` or ``[B, *shape]``, or of those shapes
    less ``shape``'s axes of size 1 (the same values in C order: a NIR file's 1-d signal
    ``(C, L)``, which the model holds as ``(C, 1, L)``)."""
    if tuple(a.shape) == tuple(shape):
        return a[None]
    if a.ndim == len(shape) + 1 and tuple(a.shape[1:]) == tuple(shape) and a.shape[0] >= 1:
        return a
    lean = tuple(d for d in shape if d != 1)
    if lean != tuple(shape):
        if tuple(a.shape) == lean:
            return a.reshape((1,) + tuple(shape))
        if a.ndim == len(lean) + 1 and tuple(a.shape[1:]) == lean and a.shape[0] >= 1:
            return a.reshape((a.shape[0],) + tuple(shape))
    raise UserError(f"{what} has shape {list(a.shape)}, the model needs "
                    f"[B, {', '.join(map(str, shape))}] or [{', '.join(map(str, shape))}]")


def default_input(shape) -> np.ndarray:
    """The documented default input: one frame, uniform in [0, 1), numpy seed 0."""
    return np.random.default_rng(0).random((1, *shape), dtype=np.float32)


def frame_names(path: str | Path) -> tuple[list[str], list]:
    """A frame set for validation: ``(names, sources)``.

    ``path`` is an ``.npy`` of ``[N, C, H, W]`` frames (names ``frame-00000`` ...; sources are
    indices into it) or a directory of ``.npy`` files, one ``[C, H, W]`` frame each (names are
    the file stems in sorted order; sources are the paths). Only ``*.npy`` directly inside the
    directory are read."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix == ".npy" and f.is_file())
        if not files:
            raise UserError(f"frame directory {p} holds no .npy files; save one [C, H, W] frame "
                            "per file with numpy.save")
        return [f.stem for f in files], files
    a = np.load(p, mmap_mode="r", allow_pickle=False) if p.is_file() else None
    if a is None:
        raise UserError(f"frames {p} do not exist; pass an .npy of [N, C, H, W] frames or a "
                        "directory of .npy frames")
    if a.ndim < 2:
        raise UserError(f"frames file {p} has shape {list(a.shape)}; expected [N, C, H, W]")
    n = int(a.shape[0])
    return [f"frame-{i:05d}" for i in range(n)], list(range(n))
