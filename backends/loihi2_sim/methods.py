"""Method choice: which exact method of :mod:`.synapse` each synapse group uses.

Every candidate is exact by its bound (:mod:`.synapse`). Each is first checked bit for bit
against ``intmm`` (or ``f64``) on a random spike map; then, where timing is asked for, the
fastest is kept (the first, preferred candidate unless another is ``SWITCH_MARGIN`` times
faster).

The event-driven method (``events``, :mod:`.event_kernel`) costs time in proportion to the
spikes of its input, the dense ones do not: it is timed on its own, at two spike densities
(``EVENT_DENSITIES``), against the chosen dense method, and kept where it is
``SWITCH_MARGIN`` times faster at the lower one; then :attr:`GroupKernel.events_max` is the
density up to which it is (interpolated linearly between the two), and each call counts its
spikes and runs the dense method above it (:meth:`GroupKernel._events`).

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

from nircompile.cachedir import user_cache_dir

from . import bands
from .synapse import concat_kernel, concat_key

SWITCH_MARGIN = 1.5   # another method must be this much faster than the preferred one
AUTO_MEASURE_MACS = 20_000_000   # groups smaller than this use the default without timing
MEASURE_STEPS = 8     # steps in the batch of a band timed by GroupKernel.choose
EVENT_DENSITIES = (0.02, 0.2)   # spike densities the event kernel is timed at
EVENT_TURNS = 2       # calls of the event kernel per density (it has no per-shape set-up)
EVENTS_MAX_MARGIN = 1.1   # events_max: the density up to which events is this much faster


def timing_call(self, x, force_events: bool = False):
    """``run(method)``: the call :func:`choose` times. A group that can compute a band of
    rows is timed on one band as the layer-at-a-time run computes it (``MEASURE_STEPS``
    steps as the batch, output rows within ``BAND_BYTES``: oneDNN's fastest method for a
    band is not the fastest for the whole map), any other group on the whole map ``x``."""
    step = self.row_step()
    if force_events:                        # the event kernel at any density
        keep_max = self.events_max
        inner = timing_call(self, x)

        def forced(m):
            self.events_max = 1.0
            try:
                inner(m)
            finally:
                self.events_max = keep_max
        return forced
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

def int8_vnni() -> bool:
    """Whether this CPU has int8 dot-product instructions (AVX-512 VNNI, AVX-VNNI or AMX),
    which oneDNN's int8 convolution uses (Linux ``/proc/cpuinfo`` flags; False elsewhere)."""
    flags = set(cpu_flags())
    return bool(flags & {"avx512_vnni", "avx_vnni", "amx_int8"})


def timed_candidates(self) -> list[str]:
    """The candidates worth timing. On a CPU with int8 dot-product instructions
    (:func:`int8_vnni`) a group with a oneDNN int8 convolution does not time ``f32``
    (measured on an AMD EPYC with AVX-512 VNNI, 38 groups of the full-width detector:
    ``f32`` was never ``SWITCH_MARGIN`` times faster than ``qconv``); ``f64`` is never timed
    when another candidate exists."""
    c = [m for m in self.candidates if m not in ("f64", "events")] or list(self.candidates)
    if int8_vnni() and any(m.startswith("qconv") for m in c):
        c = [m for m in c if m != "f32"]
    return c


def choose(self, measure: bool, density: float = 0.1, seed: int = 0,
           band: bool = False, cache: "ChoiceCache | None" = None,
           maps: dict | None = None) -> dict:
    """Choose the group's method: without ``measure`` the first candidate, with it the
    fastest of :func:`timed_candidates` (min of three calls each, the candidates taking
    turns so that load from other processes hits them alike, see :func:`timing_call`; two
    where a third cannot change the outcome, :func:`_undecided`;
    ``band``: the group's population runs in bands), kept only when it is ``SWITCH_MARGIN``
    times faster than the first. The chosen method is then checked bit for bit against
    ``intmm`` (where it applies, else ``f64``) on a random spike map; one that differs is
    dropped and the next is taken. The other methods' prepared weights are dropped.
    ``cache``: a timed choice is taken from it when it holds one for this group (no
    timing, no check; ``info["cached"]``) and stored in it otherwise. ``maps``: the build's
    random spike maps by shape (:func:`spike_map`), shared by its groups.

    A group whose population runs in bands is timed on one thread: the band run computes
    it in band tasks of one oneDNN thread each, one task per core (:mod:`.layers`). (Timed
    at torch's thread count, a dense method took half its band-run time on 2 cores
    against the serial event kernel, which then was hardly ever kept.)"""
    keep = torch.get_num_threads()
    if band and keep != 1:
        torch.set_num_threads(1)
    try:
        return _choose(self, measure, density, seed, band, cache, maps)
    finally:
        if band and keep != 1:
            torch.set_num_threads(keep)


def _choose(self, measure: bool, density: float, seed: int, band: bool,
            cache: "ChoiceCache | None", maps: dict | None) -> dict:
    """:func:`choose` at the thread count it runs at."""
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
    if hit is not None and self.set_choice(hit):
        self._prep = {m: w for m, w in self._prep.items() if m in (self.method,
                                                                    self.events_dense)}
        info.update(method=self.method, cached=True)
        if self.method == "events":
            info.update(events_dense=self.events_dense, events_max=self.events_max)
        return info
    x = spike_map(self, density, seed, maps)
    times: dict[str, float] = {}
    cands = timed_candidates(self) if measure else []
    order = list(self.candidates)
    if not self.auto and self.method in order:     # the method asked for comes first
        order.remove(self.method)
        order.insert(0, self.method)
    if len(cands) > 1:                       # one candidate: nothing to compare
        run = timing_call(self, x)
        pref = min(cands, key=order.index)   # the candidate kept without a clear win
        for rep in range(3):                 # the first call includes oneDNN's setup
            if rep == 2 and not _undecided(times, pref):
                break
            for m in cands:
                # far slower than the first one even with its setup: no more calls
                if rep and m in times and times[m] > 4 * SWITCH_MARGIN * times[cands[0]]:
                    continue
                t0 = time.perf_counter()
                run(m)
                times[m] = min(times.get(m, float("inf")), time.perf_counter() - t0)
    if times:
        first = min(order, key=lambda m: order.index(m) if m in times else len(order))
        best = min(times, key=times.get)
        # switch away from the preferred (first) candidate only for a clear win: timings
        # on a shared machine are noisy
        if times[best] * SWITCH_MARGIN <= times[first]:
            order.remove(best)
            order.insert(0, best)
    # the check: the reference is intmm where it applies (int32 accumulation, exact by the
    # bound check; its int8 im2col is an eighth of the float64 one), else f64
    base = "intmm" if "intmm" in self.candidates else "f64"
    ref = None
    for m in order:
        if m in (base, "f64"):
            break
        if ref is None:
            ref = self(x, base).to(torch.int64)
        if torch.equal(self(x, m).to(torch.int64), ref):
            break
        self.candidates.remove(m)            # not bit-exact here: never used
    del ref
    self.method = m
    timed = m in times
    if measure and "events" in self.candidates and len(self.candidates) > 1:
        timed = choose_events(self, x, times, info, seed, maps) or timed
    if key is not None and timed:
        cache.put(key, self.choice())
    info.update(method=self.method, candidates=list(self.candidates),
                times_s={k: round(v, 5) for k, v in times.items()})
    self._prep = {k: w for k, w in self._prep.items() if k in (self.method, self.events_dense)}
    return info


def _undecided(times: dict, first: str) -> bool:
    """Whether a third timing call can still change :func:`choose`'s outcome. Timings only
    fall with more calls (the minimum), and the second call has no oneDNN setup in it. With
    ``r`` the fastest other candidate's time over the preferred ``first``'s: at ``r >= 1``
    nothing beats ``first`` (a switch would need another to fall by ``SWITCH_MARGIN``
    against it); at ``r <= 1 / SWITCH_MARGIN**2`` the switch stands (``first`` would have
    to fall as far). In between, one more call each decides."""
    others = [t for m, t in times.items() if m != first]
    if first not in times or not others:
        return False
    r = min(others) / max(times[first], 1e-12)
    return 1 / SWITCH_MARGIN ** 2 < r < 1


def spike_map(self, density: float, seed: int, maps: dict | None = None) -> torch.Tensor:
    """A random spike map (int8, channels-last, batch 1) of the group's source, each value
    1 with probability ``density`` (the same map for the same shape, density and seed; kept
    in ``maps`` for the other groups of the build: nothing writes into it)."""
    shp = (1,) + tuple(self.g.src_shape[1:]) + (self.g.src_shape[0],) \
        if len(self.g.src_shape) == 3 else (1,) + tuple(self.g.src_shape)
    key = (shp, density, seed, str(self.device))
    if maps is not None and key in maps:
        return maps[key]
    gen = torch.Generator().manual_seed(seed)
    x = (torch.rand(shp, generator=gen) < density).to(torch.int8).to(self.device)
    if maps is not None:
        maps[key] = x
    return x


def choose_events(self, x, times: dict, info: dict, seed: int,
                  maps: dict | None = None) -> bool:
    """Time the event kernel (forced, :func:`timing_call`) on spike maps of the two
    ``EVENT_DENSITIES`` (min of ``EVENT_TURNS`` calls each, taking turns) against the group's
    chosen dense method, whose time does not depend on the density: its timing by
    :func:`choose` (timed here on the denser map only when :func:`choose` timed nothing). It
    is kept when it is ``SWITCH_MARGIN`` times faster at the lower density and bit for bit
    equal to the dense method on ``x`` and on an all-ones map: then ``events_max`` is the
    density up to which it is ``EVENTS_MAX_MARGIN`` times faster (linear between the two
    timings, at most the higher density). The smaller margin there: each call picks by its
    own density, and near that density both methods take about as long, so a misplaced
    ``events_max`` costs little, while the 1.5 margin left a call on the dense method where
    the event kernel took 0.67-0.9 of its time. Records the times in ``times`` (``events@<density>``, and
    ``<dense>@<density>`` where the dense method was timed here); returns whether anything
    was timed."""
    dense = self.method
    lo, hi = EVENT_DENSITIES
    runs = {d: timing_call(self, spike_map(self, d, seed + 1, maps), force_events=True)
            for d in (lo, hi)}
    calls = [(f"events@{lo}", runs[lo], "events"), (f"events@{hi}", runs[hi], "events")]
    if dense not in times:
        calls.insert(1, (f"{dense}@{hi}", runs[hi], dense))
    t = {}
    for rep in range(EVENT_TURNS):
        # far slower than the dense method even at the low density: no more calls
        if rep and t[f"events@{lo}"] > 2 * SWITCH_MARGIN * min(
                t.get(f"{dense}@{hi}", float("inf")), times.get(dense, float("inf"))):
            break
        for name, run, m in calls:
            t0 = time.perf_counter()
            run(m)
            t[name] = min(t.get(name, float("inf")), time.perf_counter() - t0)
    times.update(t)
    # the fastest timing of the dense method (load from other processes only ever adds)
    t_lo, t_hi = t[f"events@{lo}"], t[f"events@{hi}"]
    t_d = min(t.get(f"{dense}@{hi}", float("inf")), times.get(dense, float("inf")))
    if t_lo * SWITCH_MARGIN > t_d:
        self.candidates.remove("events")
        return True
    if t_hi * EVENTS_MAX_MARGIN <= t_d or t_hi <= t_lo:
        dmax = hi
    else:                                 # where t(d) * EVENTS_MAX_MARGIN == t_d
        dmax = lo + (t_d / EVENTS_MAX_MARGIN - t_lo) * (hi - lo) / (t_hi - t_lo)
    # the check: the event kernel against the dense method, on x and on all ones
    keep_max, self.events_max, self.events_dense = self.events_max, 1.0, dense
    ones = torch.ones_like(x)
    exact = all(torch.equal(self(v, "events").to(torch.int64), self(v, dense).to(torch.int64))
                for v in (x, ones))
    if not exact:
        self.events_max = keep_max
        self.candidates.remove("events")
        return True
    self.method, self.events_max = "events", float(round(dmax, 4))
    info.update(events_dense=dense, events_max=self.events_max)
    return True


def choose_methods(self, method: str, measure: bool, cache: "ChoiceCache | None") -> None:
    """Pick each group's exact method (:func:`choose`; a group of a
    population that runs in bands is timed on a band) and build the merged convolutions
    of concatenations (:func:`concat_kernel`, used by the band run only). ``cache``: timed
    choices already stored are reused, new ones stored (and written when the build ends)."""
    net = self.net
    self.method_info = {}
    maps: dict = {}        # the random spike maps of the timings, by shape (spike_map)
    for n, k in self.kernels.items():
        big = int(np.prod(net.groups[n].out_shape)) * (
            k.wm[0].size if k.wm.ndim else 1) > AUTO_MEASURE_MACS
        band = self._bandable(net.groups[n].target)
        self.method_info[n] = choose(k, measure and big, band=band, cache=cache, maps=maps) \
            if (big or method == "auto") else choose(k, False, band=band, maps=maps)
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
                    choose(k, measure, band=True, cache=cache, maps=maps)
                    self.concat.setdefault(n, []).append((k, names))
    if cache is not None:
        cache.save()


# raised when a method's speed changes, so that choices timed before are timed again
# (2: the event kernel's gather by blocks of output channels)
CACHE_FORMAT = 2


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of Linux ``/proc/cpuinfo`` (empty elsewhere)."""
    info: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                k, _, v = line.partition(":")
                info.setdefault(k.strip(), v.strip())
    except OSError:
        pass
    return info


def cpu_flags() -> list[str]:
    """The CPU's feature flags (sorted; empty where ``/proc/cpuinfo`` is missing)."""
    return sorted(_cpuinfo().get("flags", "").split())


def cpu_identity() -> str:
    """What a timed choice is valid for: the CPU's model name and feature flags (Linux
    ``/proc/cpuinfo``; elsewhere the platform's processor name), the core count, torch's
    version and intra-op thread count, and numpy's version."""
    model = _cpuinfo().get("model name") or platform.processor() or platform.machine()
    flags = " ".join(cpu_flags())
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
    """``<user cache>/methods/<CPU hash>.json`` (:func:`nircompile.cachedir.user_cache_dir`),
    or None when there is no writable cache directory (then nothing is cached)."""
    d = user_cache_dir("methods")
    if d is None:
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
