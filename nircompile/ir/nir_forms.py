"""NIR-facing helpers shared by the NIR frontend and the NIR/ONNX backends (core, so that
frontends and backends never import each other).

* shapes as metadata text (``"4,1,1"``): HDF5 cannot compress scalar or empty arrays;
* exact weight permutations: a stride-1 transposed convolution as a convolution (flip +
  per-group transpose) and back; a grouped convolution as its block-diagonal dense kernel
  and back (nir 1.0.8's type check rejects grouped Conv2d nodes).
"""

from __future__ import annotations

import numpy as np


def shape_str(shape) -> str:
    """A shape as metadata text (HDF5 cannot compress scalar or empty arrays): ``"4,1,1"``."""
    return ",".join(str(int(s)) for s in shape)


def parse_shape(text) -> tuple[int, ...]:
    text = text.decode() if isinstance(text, bytes) else str(text)
    return tuple(int(s) for s in text.split(",") if s.strip())


def transpose_to_conv_weight(w: np.ndarray, groups: int) -> np.ndarray:
    """ConvTranspose2d weight ``[Cin, Cout/g, kh, kw]`` -> the Conv2d weight
    ``[Cout, Cin/g, kh, kw]`` computing the same stride-1 map (flip + per-group transpose)."""
    cin, coutg = w.shape[:2]
    ws = w.reshape(groups, cin // groups, coutg, *w.shape[2:])
    ws = ws.transpose(0, 2, 1, 3, 4)[..., ::-1, ::-1]
    return np.ascontiguousarray(ws.reshape(groups * coutg, cin // groups, *w.shape[2:]))


def grouped_to_dense(w: np.ndarray, groups: int) -> np.ndarray:
    """Grouped Conv2d weight ``[Cout, Cin/g, kh, kw]`` -> block-diagonal ``[Cout, Cin, ...]``."""
    cout, cing = w.shape[:2]
    coutg = cout // groups
    dense = np.zeros((cout, cing * groups) + w.shape[2:], w.dtype)
    for gi in range(groups):
        dense[gi * coutg:(gi + 1) * coutg, gi * cing:(gi + 1) * cing] = \
            w[gi * coutg:(gi + 1) * coutg]
    return dense


def dense_to_grouped(w: np.ndarray, groups: int) -> np.ndarray | None:
    """Inverse of :func:`grouped_to_dense`; None if ``w`` is not block diagonal."""
    cout, cin = w.shape[:2]
    if cout % groups or cin % groups:
        return None
    coutg, cing = cout // groups, cin // groups
    out = np.zeros((cout, cing) + w.shape[2:], w.dtype)
    rest = w.copy()
    for gi in range(groups):
        blk = (slice(gi * coutg, (gi + 1) * coutg), slice(gi * cing, (gi + 1) * cing))
        out[gi * coutg:(gi + 1) * coutg] = w[blk]
        rest[blk] = 0
    return out if not np.any(rest) else None


def conv_to_transpose_weight(w: np.ndarray, groups: int) -> np.ndarray:
    """Inverse of :func:`transpose_to_conv_weight` (an exact permutation)."""
    cout, cing = w.shape[:2]
    ws = w.reshape(groups, cout // groups, cing, *w.shape[2:])
    ws = ws.transpose(0, 2, 1, 3, 4)[..., ::-1, ::-1]
    return np.ascontiguousarray(ws.reshape(groups * cing, cout // groups, *w.shape[2:]))
