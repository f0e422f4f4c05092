"""Method choice: which exact method of :mod:`.synapse` each synapse group uses.

Every candidate is exact by its bound (:mod:`.synapse`). Each is first checked bit for bit
against ``intmm`` (or ``f64``) on a random spike map; then, where timing is asked for, the
fastest is kept (the first, preferred candidate unless another is ``SWITCH_MARGIN`` times
faster).

Timed choices are cached per CPU (:class:`ChoiceCache`: the CPU's model name and feature
flags, torch's version and thread count) and per group geometry in the per-user cache
directory, so a later build of a network with the same layers on the same machine times
nothing (and skips the check: it ran when the choice was stored, with the same library
and CPU).
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import tempfile
import time
from pathlib import Path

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
           band: bool = False, cache: "ChoiceCache | None" = None) -> dict:
    """Verify every candidate against ``intmm`` (where it applies, else ``f64``) on a
    random spike map (a candidate that is not bit-exact here is dropped), then, when
    ``measure``, keep the fastest (min of three timed calls, see :func:`timing_call`;
    ``band``: the group's population runs in bands); the other methods' prepared weights
    are dropped. ``cache``: a timed choice is taken from it when it holds one for this
    group (no check, no timing; ``info["cached"]``) and stored in it otherwise."""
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
    key = group_key(self, band) if measure and cache is not None else None
    hit = cache.get(key) if key is not None else None
    if hit in self.candidates:
        self.method = hit
        self._prep = {m: w for m, w in self._prep.items() if m == hit}
        info.update(method=hit, cached=True)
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
        if key is not None:
            cache.put(key, best)
    elif self.method not in ok:
        self.method = ok[0]
    info.update(method=self.method, candidates=ok,
                times_s={k: round(v, 5) for k, v in times.items()})
    self._prep = {m: w for m, w in self._prep.items() if m == self.method}
    return info


def choose_methods(self, method: str, measure: bool, cache: "ChoiceCache | None") -> None:
    """Pick each group's exact method (:func:`choose`; a group of a
    population that runs in bands is timed on a band) and build the merged convolutions
    of concatenations (:func:`concat_kernel`, used by the band run only). ``cache``: timed
    choices already stored are reused, new ones stored (and written when the build ends)."""
    net = self.net
    self.method_info = {}
    for n, k in self.kernels.items():
        big = int(np.prod(net.groups[n].out_shape)) * (
            k.wm[0].size if k.wm.ndim else 1) > AUTO_MEASURE_MACS
        band = self._bandable(net.groups[n].target)
        self.method_info[n] = choose(k, measure and big, band=band, cache=cache) \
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
                    choose(k, measure, band=True, cache=cache)
                    self.concat.setdefault(n, []).append((k, names))
    if cache is not None:
        cache.save()


CACHE_FORMAT = 1


def cpu_identity() -> str:
    """What a timed choice is valid for: the CPU's model name and feature flags (Linux
    ``/proc/cpuinfo``; elsewhere the platform's processor name), the core count, torch's
    version and intra-op thread count, and numpy's version."""
    info: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                k, _, v = line.partition(":")
                info.setdefault(k.strip(), v.strip())     # the first processor's
    except OSError:
        pass
    model = info.get("model name") or platform.processor() or platform.machine()
    flags = " ".join(sorted(info.get("flags", "").split()))
    return (f"{model}|{flags}|cpus {os.cpu_count()}|torch {torch.__version__} "
            f"threads {torch.get_num_threads()}|numpy {np.__version__}|format {CACHE_FORMAT}")


def group_key(k, band: bool) -> str:
    """A synapse group's geometry as far as the speed of its methods goes: the node kind,
    weight shape, stride, padding, dilation, groups, source and output shapes, flatten,
    whether it runs in bands, and its exact candidates (they follow from its bound)."""
    n = k.node
    attrs = [type(n).__name__, tuple(np.shape(k.wm)), tuple(k.g.src_shape),
             tuple(k.g.out_shape), bool(k.g.flatten), bool(band), tuple(k.candidates)]
    for a in ("stride", "padding", "dilation", "groups", "output_padding", "kernel_size"):
        v = getattr(n, a, None)
        attrs.append(tuple(v) if isinstance(v, (list, tuple)) else v)
    return repr(attrs)


def default_cache_path() -> Path | None:
    """``<XDG_CACHE_HOME or ~/.cache>/nircompile/methods/<CPU hash>.json`` (created), or
    None when there is no writable cache directory (then nothing is cached)."""
    try:
        xdg = os.environ.get("XDG_CACHE_HOME", "")
        base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
        d = base / "nircompile" / "methods"
        d.mkdir(parents=True, exist_ok=True)
    except (OSError, RuntimeError):      # RuntimeError: no home directory
        return None
    h = hashlib.sha256(cpu_identity().encode()).hexdigest()[:20]
    return d / f"{h}.json"


class ChoiceCache:
    """Timed method choices of one CPU (:func:`cpu_identity`), by :func:`group_key`, in a
    JSON file ``{"cpu": identity, "choices": {key: method}}``. An unreadable file or one of
    another CPU is ignored (and replaced on :meth:`save`); the file is written whole
    (a temporary file renamed over it), so a concurrent build never reads half a file."""

    def __init__(self, path: Path | None):
        self.path, self.identity = path, cpu_identity()
        self.choices: dict[str, str] = {}
        self.dirty = False
        if path is None:
            return
        try:
            data = json.loads(Path(path).read_text())
            if data.get("cpu") == self.identity and isinstance(data.get("choices"), dict):
                self.choices = {str(k): str(v) for k, v in data["choices"].items()}
        except (OSError, ValueError, AttributeError):
            pass

    def get(self, key: str | None) -> str | None:
        return self.choices.get(key) if key is not None else None

    def put(self, key: str, method: str) -> None:
        if self.choices.get(key) != method:
            self.choices[key] = method
            self.dirty = True

    def save(self) -> None:
        """Write the file when a choice was added (nothing on any error: a cache only)."""
        if self.path is None or not self.dirty:
            return
        try:
            fd, tmp = tempfile.mkstemp(dir=self.path.parent, suffix=".tmp")
            with os.fdopen(fd, "w") as f:
                json.dump({"cpu": self.identity, "choices": self.choices}, f)
            os.replace(tmp, self.path)
            self.dirty = False
        except OSError:
            pass
