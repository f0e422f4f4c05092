"""Parameter helpers of the NIR importer (``frontends/nir_import.py``): NIR node parameters
as float arrays of a population's shape, node metadata, integer pairs."""

from __future__ import annotations

import numpy as np


def arr(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def fit(a, shape) -> np.ndarray | None:
    """Parameter ``a`` (a NIR node's per-neuron array) broadcast to the IR population
    ``shape`` by NIR's numpy rules, read in NIR's own coordinates; None when it does not fit.

    Three readings numpy's rules on the IR shape alone miss: leading axes beyond the
    population's rank that hold one slice (size 1: an exporter's ``(1, N)`` for ``(N,)``,
    ``(1, C, L)`` for a signal's ``(C, L)``; or copies of one slice: sinabs writes its
    neuron's ``v_mem`` shape, ``(B, C, H, W)`` after a batch of ``B``) are dropped, the
    same values per neuron; a
    1-d signal, NIR's ``(C, L)`` held by the IR as ``(C, 1, L)``, broadcasts a parameter
    against ``(C, L)`` (its per-channel ``(C, 1)``, its full ``(C, L)``), then takes the
    IR's middle axis. A ``(C, 1, L)`` that is an image of height 1 reads such a parameter
    the same wherever numpy's rules on ``(C, 1, W)`` accept it at all. A parameter that
    differs from ``shape`` only in axes of size 1 holds the same values in C order.

    A parameter no reading fits but whose values are all one number (snnTorch's
    ``RLeaky``/``RSynaptic`` export of a convolutional recurrence sizes its neuron's
    parameters by the channels, ``(C,)``, for a ``(C, H, W)`` population) is that number
    for every neuron: whatever axis it was meant for, each neuron gets the same value."""
    a = np.asarray(a)
    shape = tuple(int(d) for d in shape)
    a = _drop_copies(a, len(shape))
    try:
        return np.broadcast_to(a, shape)
    except ValueError:
        pass
    if a.size == int(np.prod(shape)) and [d for d in a.shape if d != 1] == \
            [d for d in shape if d != 1]:
        # only axes of size 1 differ (NIR's (C, 1) after a flatten the IR holds as (C,)):
        # the same values in C order
        return a.reshape(shape)
    if len(shape) == 3 and shape[1] == 1:
        sig = _drop_copies(a, 2)   # (1, C, L), (B, C, L): leading axes of NIR's (C, L)
        try:
            if sig.ndim <= 2:
                return np.broadcast_to(sig, (shape[0], shape[2])).reshape(shape)
        except ValueError:
            pass
    return _uniform(a, shape)


def _drop_copies(a: np.ndarray, rank: int) -> np.ndarray:
    """``a`` less its leading axes beyond ``rank`` along which every slice is the same (an
    axis of size 1, or a batch of copies)."""
    while a.ndim > rank and (a.shape[0] == 1 or np.array_equal(
            a, np.broadcast_to(a[:1], a.shape))):
        a = a[0]
    return a


def _uniform(a: np.ndarray, shape) -> np.ndarray | None:
    """``a``'s one value broadcast to ``shape`` when every value of ``a`` is the same
    (NaN never is), else None."""
    if a.size and np.all(a == a.flat[0]):
        return np.broadcast_to(a.flat[0], shape)
    return None


def collapse(a, shape) -> np.ndarray:
    """float32 array broadcastable to ``shape``: ``()`` if uniform, ``(C,1,1)`` if constant per
    channel of a (C,H,W) population, else the full shape."""
    a = np.broadcast_to(np.asarray(a, np.float32), shape)
    if a.size and np.all(a == a.flat[0]):
        return np.array(a.flat[0], dtype=np.float32)
    if len(shape) == 3 and np.array_equal(a, np.broadcast_to(a[:, :1, :1], shape)):
        return np.array(a[:, :1, :1], dtype=np.float32)
    return np.array(a, dtype=np.float32)


def unbroadcast(full: np.ndarray, shape) -> np.ndarray:
    """The array of ``shape`` that broadcasts to ``full`` (right-aligned numpy rules)."""
    shape = tuple(shape)
    lead = full.ndim - len(shape)
    if lead < 0:
        return np.ascontiguousarray(full)
    idx = (0,) * lead + tuple(slice(0, d) for d in shape)
    out = np.array(full[idx], dtype=np.float32)
    return out if out.shape == shape else np.array(full, dtype=np.float32)


def meta(node) -> dict:
    m = getattr(node, "metadata", None)
    return m if isinstance(m, dict) else {}


def text(v) -> str:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray) and v.shape == ():
        return text(v[()])
    return str(v)


def meta_array(meta: dict, key: str, shape_key: str):
    from nircompile.ir.nir_forms import parse_shape
    if key not in meta:
        return None
    a = np.asarray(meta[key], np.float32)
    shp = parse_shape(meta.get(shape_key, ",".join(map(str, a.shape))))
    try:
        return a.reshape(shp)
    except ValueError:
        return None


def pair(v, what: str, name: str, problems: list[str]):
    a = np.atleast_1d(np.asarray(v)).astype(np.int64).ravel()
    if a.size == 1:
        return (int(a[0]), int(a[0]))
    if a.size == 2:
        return (int(a[0]), int(a[1]))
    problems.append(f"{name}: {what} {a.tolist()} is not one or two integers")
    return None


def same_padding(w: np.ndarray, dil: tuple[int, int]):
    """PyTorch's ``padding='same'`` (stride 1) of a ``[C_out, C_in/g, kh, kw]`` kernel with
    dilation ``dil`` as a symmetric padding: ``(w, padding, dilation)``. Per axis the total
    padding is ``d (k - 1)``, ``total // 2`` before and the rest after; an odd total (an even
    kernel) is made symmetric by writing the dilated kernel densely (zero taps between) and
    putting one zero tap before it, then padding ``ceil(total / 2)`` on both sides: the same
    windows, the same output size, the extra taps multiply only zeros."""
    total = [dil[a] * (w.shape[2 + a] - 1) for a in (0, 1)]
    if all(t % 2 == 0 for t in total):
        return w, tuple(t // 2 for t in total), tuple(dil)
    dense = np.zeros(w.shape[:2] + tuple(t + 1 for t in total), w.dtype)
    dense[:, :, ::dil[0], ::dil[1]] = w
    lead = tuple(t % 2 for t in total)       # one zero tap before an axis of odd total
    out = np.zeros(w.shape[:2] + tuple(t + 1 + e for t, e in zip(total, lead)), w.dtype)
    out[:, :, lead[0]:, lead[1]:] = dense
    return out, tuple((t + e) // 2 for t, e in zip(total, lead)), (1, 1)
