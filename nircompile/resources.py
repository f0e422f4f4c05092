"""Memory bounds checked before anything big is allocated.

A hostile or careless file can declare sizes that no machine holds: a checkpoint with
``input_shape [3, 100000, 100000]``, constructor kwargs that build a 10^6 x 10^6 Linear, an
``.npy`` header declaring terabytes, a NIR graph with a huge input. Each is estimated from the
declared numbers first and refused with exit 2 and the estimate when it exceeds the limit.

The limit is the memory available now (``MemAvailable`` of ``/proc/meminfo``, else the physical
memory), or ``--max-memory SIZE`` (``64G``, ``512M``, ``1.5T``, plain bytes). Estimates are
lower bounds of what a run holds at its peak (bytes; float32 = 4 bytes, spikes 1 byte), not
predictions of the peak RSS.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from .errors import UserError

GiB = 1 << 30
_UNITS = {"": 1, "B": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30, "T": 1 << 40}
#: float32 copies of the parameters a compile run holds (module, IR, folded, quantized graph).
PARAM_COPIES = 4
#: float32 activation copies per node output in the executors (state, input, output).
ACTIVATION_COPIES = 3


class ResourceError(UserError):
    """A declared size would need more memory than the limit; the message gives the estimate."""


def parse_size(text) -> int:
    """``"64G"`` / ``"512M"`` / ``"1.5T"`` / ``"1000000"`` -> bytes (binary units)."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*([KMGT]?)(?:i?B)?\s*", str(text), re.IGNORECASE)
    if m is None or float(m.group(1)) <= 0:
        raise UserError(f"--max-memory {str(text)[:40]!r} is not a size; use e.g. 64G, 512M or "
                        "a number of bytes")
    return int(float(m.group(1)) * _UNITS[m.group(2).upper()])


def available_memory() -> int:
    """Bytes of memory available to a new allocation now (``MemAvailable``), else physical."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, AttributeError):
        return 1 << 62


def memory_limit(max_memory=None) -> int:
    """The limit in bytes: ``max_memory`` (a size, see :func:`parse_size`) or what is
    available now."""
    return available_memory() if max_memory in (None, "") else parse_size(max_memory)


def fmt_bytes(n: float) -> str:
    for unit, div in (("TiB", 1 << 40), ("GiB", GiB), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= div:
            return f"{n / div:,.1f} {unit}"
    return f"{int(n)} B"


def check_bytes(estimate: float, limit: int, what: str, fix: str = "",
                option: bool = True) -> None:
    """Raise :class:`ResourceError` when ``estimate`` bytes exceed ``limit``. ``option``:
    the message offers ``--max-memory`` (False where the limit is the memory available and
    the option does not reach)."""
    if estimate > limit:
        tail = (f"{fix + ' or ' if fix else ''}pass --max-memory SIZE if the machine really has "
                "that much") if option else (fix or "reduce it")
        raise ResourceError(f"{what} needs an estimated {fmt_bytes(estimate)}, more than the "
                            f"limit of {fmt_bytes(limit)}; {tail}")


def numel(shape) -> int:
    """Element count of a declared shape (Python ints: no overflow)."""
    n = 1
    for d in shape:
        n *= int(d)
    return n


def npy_header(path: str | Path, what: str) -> tuple[tuple[int, ...], np.dtype, int]:
    """``(shape, dtype, data_offset)`` from an ``.npy`` header, without reading the data."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = {(1, 0): np.lib.format.read_array_header_1_0,
                    (2, 0): np.lib.format.read_array_header_2_0}.get(version)
            if read is None:
                raise ValueError(f"unsupported .npy format version {version}")
            shape, _fortran, dtype = read(fh)
            return tuple(int(d) for d in shape), dtype, fh.tell()
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        msg = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
        raise UserError(f"{what} file {p} is not a readable .npy array ({msg}); save it with "
                        "numpy.save") from exc


def check_npy(path: str | Path, what: str, limit: int) -> tuple[int, ...]:
    """Check an ``.npy`` file's declared size against the file and ``limit`` before loading
    it (it is loaded as float32, so the float32 copy is counted too). Returns the shape."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{what} file {p} does not exist; check the path")
    shape, dtype, offset = npy_header(p, what)
    if dtype.hasobject:
        raise UserError(f"{what} file {p} holds Python objects; save a numeric array")
    n = numel(shape)
    stored = n * dtype.itemsize
    check_bytes(stored + 4 * n, limit, f"{what} file {p} ({list(shape)} {dtype})",
                "pass a smaller array")
    if stored > p.stat().st_size - offset:
        raise UserError(f"{what} file {p} declares {list(shape)} {dtype} "
                        f"({fmt_bytes(stored)}) but holds only "
                        f"{fmt_bytes(max(p.stat().st_size - offset, 0))} of data: truncated; "
                        "save it again with numpy.save")
    return shape


def graph_bytes(graph, batch: int, timesteps: int) -> int:
    """Lower bound of a run's peak on ``graph``: float32 activations of every node output
    (:data:`ACTIVATION_COPIES` each) for ``batch`` frames, plus one byte per LIF neuron per
    timestep and frame (the recorded spikes), plus the parameters
    (:data:`PARAM_COPIES` float32 copies)."""
    shapes = graph.infer_shapes()
    act = sum(numel(s) for s in shapes.values())
    lif = sum(numel(shapes[n]) for n in graph.lif_names())
    params = 0
    for name in graph.names():
        for v in vars(graph.node(name)).values():
            if isinstance(v, np.ndarray):
                params += v.size
    return (ACTIVATION_COPIES * 4 * act * batch + lif * batch * timesteps
            + PARAM_COPIES * 4 * params)


def check_run(graph, batch: int, timesteps: int, limit: int, what: str = "the run") -> None:
    """Refuse a run whose :func:`graph_bytes` exceed ``limit`` (before the input frame or
    any activation is allocated)."""
    (inp,) = [graph.node(n) for n in graph.input_names()] or [None]
    shape = list(inp.shape) if inp is not None else []
    check_bytes(graph_bytes(graph, batch, timesteps), limit,
                f"{what} (input {shape}, batch {batch}, {timesteps} timesteps)",
                "use a smaller input shape, batch or --timesteps")
