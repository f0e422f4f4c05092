"""Method choice: which exact method of :mod:`.synapse` each synapse group uses.

Every candidate is first checked bit for bit against ``intmm`` (or ``f64``) on a random
spike map; then, where timing is asked for, the fastest is kept (the first, preferred
candidate unless another is ``SWITCH_MARGIN`` times faster).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from . import bands
from .synapse import concat_kernel, concat_key

SWITCH_MARGIN = 1.5   # another method must be this much faster than the preferred one
AUTO_MEASURE_MACS = 20_000_000   # groups smaller than this use the default without timing
MEASURE_STEPS = 8     # steps in the batch of a band timed by GroupKernel.choose


def timing_call(self, x):
    """``run(method)``: the call :func:`choose` times. A group that can compute a band of
    rows is timed on one band as the layer-at-a-time run computes it (``MEASURE_STEPS``
    steps as the batch, output rows within ``BAND_BYTES``: oneDNN's fastest method for a
    band is not the fastest for the whole map), any other group on the whole map ``x``."""
    step = self.row_step()
    if step is None or len(self.g.src_shape) != 3:
        return lambda m: self(x, m, raw=True)
    co, ho, wo = self.g.out_shape
    rows = max(step, min(ho, bands.BAND_BYTES // (MEASURE_STEPS * wo * co * 4)) // step * step)
    # the source rows the band reads, the same spike map at every step
    i1 = self.in_rows(0, rows)[1]
    xb = x[:, :i1].expand((MEASURE_STEPS,) + tuple(x[:, :i1].shape[1:])).contiguous()

    def run(m):
        keep, self.method = self.method, m
        try:
            self.rows(xb, 0, rows)
        finally:
            self.method = keep
    return run

def choose(self, measure: bool, density: float = 0.1, seed: int = 0,
       band: bool = False) -> dict:
    """Verify every candidate against ``intmm`` (where it applies, else ``f64``) on a
    random spike map (a candidate that is not bit-exact here is dropped), then, when
    ``measure``, keep the fastest (min of three timed calls, see :func:`timing_call`;
    ``band``: the group's population runs in bands); the other methods' prepared weights
    are dropped."""
    if band and self.auto and "qconv_split" in self.candidates:
        # on a band oneDNN's single call is the faster one (measured: 15-30% on 240 and
        # 496 outputs at 40-80 rows); blocks pay off on whole large maps
        c = [m for m in self.candidates if m != "qconv"]
        c.insert(c.index("qconv_split"), "qconv")
        self.candidates = c
        if self.method == "qconv_split":
            self.method = "qconv"
    info = {"candidates": list(self.candidates), "method": self.method}
    if self.g.graded or len(self.candidates) < 2:
        return info
    gen = torch.Generator().manual_seed(seed)
    shp = (1,) + tuple(self.g.src_shape[1:]) + (self.g.src_shape[0],) \
        if len(self.g.src_shape) == 3 else (1,) + tuple(self.g.src_shape)
    x = (torch.rand(shp, generator=gen) < density).to(torch.int8).to(self.device)
    # the reference: intmm where it applies (int32 accumulation, exact by the bound
    # check; its int8 im2col is an eighth of the float64 one), else f64
    base = "intmm" if "intmm" in self.candidates else "f64"
    ref = self(x, base).to(torch.int64)
    ok = [m for m in self.candidates if m in (base, "f64")
          or torch.equal(self(x, m).to(torch.int64), ref)]
    del ref
    self.candidates = ok
    times = {}
    if measure:
        run = timing_call(self, x)
        for m in ok:
            if m == "f64" and len(ok) > 1:
                continue
            best = float("inf")
            for _ in range(3):             # the first includes oneDNN's setup
                t0 = time.perf_counter()
                run(m)
                best = min(best, time.perf_counter() - t0)
                # far slower than the preferred one even with its setup: no more calls
                if times and best > 4 * SWITCH_MARGIN * times[ok[0]]:
                    break
            times[m] = best
        best = min(times, key=times.get)
        first = ok[0]
        # switch away from the preferred (first) candidate only for a clear win: timings
        # on a shared machine are noisy
        if first in times and times[best] * SWITCH_MARGIN > times[first]:
            best = first
        self.method = best
    elif self.method not in ok:
        self.method = ok[0]
    info.update(method=self.method, candidates=ok,
                times_s={k: round(v, 5) for k, v in times.items()})
    self._prep = {m: w for m, w in self._prep.items() if m == self.method}
    return info


def choose_methods(self, method: str, measure: bool) -> None:
    """Pick each group's exact method (:func:`choose`; a group of a
    population that runs in bands is timed on a band) and build the merged convolutions
    of concatenations (:func:`concat_kernel`, used by the band run only)."""
    net = self.net
    self.method_info = {}
    for n, k in self.kernels.items():
        big = int(np.prod(net.groups[n].out_shape)) * (
            k.wm[0].size if k.wm.ndim else 1) > AUTO_MEASURE_MACS
        band = self._bandable(net.groups[n].target)
        self.method_info[n] = choose(k, measure and big, band=band) \
            if (big or method == "auto") else choose(k, False, band=band)
    # per population: the groups the band run computes as one convolution
    # (concat_kernel), as [(kernel, [group names])]
    self.concat = {}
    if self.device.type == "cpu":
        for n, p in net.pops.items():
            if not self._bandable(n):
                continue
            sets = {}
            for gname in p.groups:
                key = concat_key(net.groups[gname])
                if key is not None:
                    sets.setdefault(key, []).append(gname)
            for names in sets.values():
                k = concat_kernel([net.groups[m] for m in names], net.encoding_bits,
                                  self.device)
                if k is not None:
                    choose(k, measure, band=True)
                    self.concat.setdefault(n, []).append((k, names))
