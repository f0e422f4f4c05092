"""Buffers of the layer-at-a-time run: the pool of spike-train and state buffers, each
thread's scratch buffers, and numpy views of torch tensors."""

from __future__ import annotations

import threading

import numpy as np
import torch


_THREAD = threading.local()


def _scratch(shape: tuple, dtype, slot: str = "input") -> torch.Tensor:
    """A ``shape`` view of this thread's reusable buffer ``slot`` (contents undefined; valid
    until the thread's next call for the slot): a band's input rows (``input``) or recorded
    ``v`` (``vmem``), which a fresh allocation per band would page-fault in again every
    time. The buffer grows to the largest request."""
    n = int(np.prod(shape)) * torch.empty((), dtype=dtype).element_size()
    bufs = _THREAD.__dict__.setdefault("scratch", {})
    buf = bufs.get(slot)
    if buf is None or buf.numel() < n:
        buf = bufs[slot] = torch.empty(n, dtype=torch.uint8)
    return buf[:n].view(dtype).view(shape)


def _mat(a: torch.Tensor, rows: int) -> np.ndarray:
    """``a`` as a ``[rows, -1]`` numpy view of the same memory (torch's ``view`` raises rather
    than copy: the kernels write into it)."""
    return a.view(rows, -1).numpy()


class BufferPool:
    """Reusable CPU buffers for the layer-at-a-time run (spike trains, neuron state).

    A buffer of hundreds of MB that is freed goes back to the operating system and its
    pages are faulted in (and zeroed) again by the next allocation; the run keeps freed
    buffers here instead and hands out the smallest free one that is large enough (at most
    twice the size asked for). The pool outlives a run, so the next run of the same simulator
    reuses its buffers (a full-width detector frame faulted in about 130k pages with a fresh
    pool each run, about 400 now); :meth:`FastSimulator.release` empties it. No result refers to a
    pooled buffer (spike trains and readouts are copied out).

    With ``keep=False`` (a simulator for one run, like the main job's) a returned buffer is
    kept only while a request still to come in this run (:meth:`expect`) can take it, and
    the pool is emptied when the run ends: the memory of finished populations is not held
    beside the results."""

    def __init__(self, keep: bool = True):
        self.keep = keep
        self.free: list[torch.Tensor] = []
        self.wanted: list[int] = []       # byte sizes still to be asked for (keep=False)

    def expect(self, sizes) -> None:
        """The byte sizes the rest of this run will ask for (used when ``keep=False``)."""
        self.wanted = list(sizes)

    def get(self, shape, dtype, zero: bool = False) -> torch.Tensor:
        n = int(np.prod(shape)) * torch.empty((), dtype=dtype).element_size()
        if n in self.wanted:
            self.wanted.remove(n)
        fits = [i for i, b in enumerate(self.free) if n <= b.numel() <= 2 * n]
        if fits:
            buf = self.free.pop(min(fits, key=lambda i: self.free[i].numel()))
        else:
            buf = torch.empty(n, dtype=torch.uint8)
        t = buf[:n].view(dtype).view(shape)
        return t.zero_() if zero else t

    def put(self, t: torch.Tensor | None) -> None:
        """Return a tensor from :meth:`get` (its whole buffer) to the pool (``keep=False``:
        only if a request still to come can take it)."""
        if t is not None and t.device.type == "cpu":
            # the whole storage: ``t._base`` of a dtype view can be the truncated
            # ``buf[:n]``, which would shrink the buffer by every round trip
            nb = t.untyped_storage().nbytes()
            if self.keep or any(w <= nb <= 2 * w for w in self.wanted):
                self.free.append(torch.empty(0, dtype=torch.uint8).set_(t.untyped_storage()))

    def end_run(self) -> None:
        """A run ended: with ``keep=False`` the pool is emptied."""
        if not self.keep:
            self.free.clear()
            self.wanted = []
