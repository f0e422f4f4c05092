"""Layer-at-a-time run of the aligned schedule of a feed-forward network: every population
over all steps, a population with bands of rows (:mod:`.bands`) as band tasks of a
wavefront (:mod:`.wavefront`) on the simulator's thread pool, each as soon as the source rows
it reads are done, up to ``WINDOW`` populations in flight."""

from __future__ import annotations

import dataclasses
from collections import deque

import numpy as np
import torch

from . import bands as plan
from .buffers import _scratch
from .synapse import PhaseOutput
from .neuron import _as_input
from .wavefront import Wavefront


@dataclasses.dataclass
class _OpenPop:
    """A population of the layer-at-a-time run from its allocation to its close: state
    ``st`` (``v``, ``u``), spikes ``S`` (int8 ``[steps, B, ...]``), recorded ``v`` and, run in
    bands, ``band = (rows, tc)``, the spike counts ``pix`` (int32 ``[steps, H * W]``, summed
    over the batch), the result's ``v`` record its band tasks copy their rows into (int32
    ``[steps, B, C, H, W]``, or None), the summed ``(spikes, saturations, wraps)`` of its
    finished band tasks, how many tasks are left and its pooled buffers' bytes."""
    n: str
    band: tuple | None
    st: dict
    S: torch.Tensor
    vm_all: torch.Tensor | None
    pix: torch.Tensor | None = None
    vmem: np.ndarray | None = None
    bytes: int = 0
    tot: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3, np.int64))
    left: int = 0


@dataclasses.dataclass
class _LayerRun:
    """What one layer-at-a-time run shares between its populations: readers left per
    population, open spike trains and per-pixel counts by population, the graded groups'
    outputs and events, the populations whose trains the result keeps (``keep``) and those
    trains (``trains``: each population's own spikes ``S``, handed over at its close instead
    of copied), ``v`` records and counts,
    the open populations, each population's ``(rows, tc)`` (None: run whole) and whether
    its rows spiked per step (bool ``[steps, H]``)."""
    B: int
    steps: int
    readers: dict
    spikes: dict
    pixsum: dict
    const: dict
    const_events: dict
    keep: set
    trains: dict
    vmems: dict
    counts: dict
    open: dict
    bands: dict = dataclasses.field(default_factory=dict)
    rowany: dict = dataclasses.field(default_factory=dict)


class LayerRun:
    """:class:`.fast.FastSimulator`'s layer-at-a-time run (:meth:`_run_layers`)."""

    def _settle_threads(self, wf: Wavefront | None, wait: bool) -> None:
        """Once the load sample of a run that started on a provisional thread count is
        complete (with ``wait``: after sleeping the rest of it), use the chosen count from
        now on: the wavefront's workers and torch's threads of this thread."""
        if not self._deciding:
            return
        n = self._chooser.choose(self._top_threads) if wait \
            else self._chooser.poll(self._top_threads)
        if n is None:
            return
        self._deciding = False
        if n != self.threads:
            self.threads = n
            torch.set_num_threads(n)
            if wf is not None:
                wf.set_workers(n)

    def _band_task(self, op: "_OpenPop", t0, t1, src, r0, r1, rowany, const,
                   pixsum) -> np.ndarray:
        """Band task of population ``op``: output rows ``[r0, r1)`` over steps ``[t0, t1)``.
        It computes those rows of every group (:meth:`GroupKernel.rows`, one oneDNN thread)
        and at once their neuron update, so the synapse outputs are read from cache. Its
        source rows and the same rows' previous steps must be done (the wavefront's
        dependencies, :meth:`_open`). Same integer operations as the whole population at
        once. ``src``: the groups' source spikes of these steps (batch ``steps * B``);
        ``rowany[pop]``: whether a row of a population spiked, per step (bool ``[steps,
        H]``: this task writes its own); ``pixsum[pop]``: its spikes per step and pixel
        (summed over the batch; the ``events`` method decides from them whether to run).
        Returns ``(spikes, saturations, wraps)``."""
        net, n = self.net, op.n
        p = net.pops[n]
        W = p.shape[2]
        B = op.S.shape[1]
        st = op.st
        Tc = t1 - t0

        def busy(s, i0, i1) -> bool:
            """Whether rows ``[i0, i1)`` of source ``s`` hold a spike in these steps."""
            return bool(rowany[s][t0:t1, i0:i1].any())

        def spikes(k, srcs, i0, i1) -> int | None:
            """The spikes of sources ``srcs`` in rows ``[i0, i1)`` and these steps, for a
            group on the ``events`` method (else None: not needed)."""
            if k.method != "events":
                return None
            return sum(int(pixsum[s][t0:t1, i0:i1].sum()) for s in srcs)

        concat = self.concat.get(n, [])
        in_set = {m: names[0] for _, names in concat for m in names}
        outs = {}
        # source rows without a spike in all these steps give zero: not computed
        # (computing only some of the steps was measured slower: a new oneDNN
        # primitive per batch size, plus the scatter)
        for k, names in concat:             # merged groups: one convolution
            i0, i1 = k.in_rows(r0, r1)
            if any(busy(net.groups[m].src, i0, i1) for m in names):
                n_in = spikes(k, [net.groups[m].src for m in names], i0, i1)
                outs[names[0]] = k.rows_cat([src[m] for m in names], r0, r1, spikes=n_in)
        for gname, x in src.items():
            if gname in in_set:
                continue
            k = self.kernels[gname]
            i0, i1 = k.in_rows(r0, r1)
            if busy(net.groups[gname].src, i0, i1):
                outs[gname] = k.rows(x, r0, r1,
                                     spikes=spikes(k, [net.groups[gname].src], i0, i1))
        res = np.zeros(3, np.int64)
        pix_all = op.pix.numpy()
        for b in range(B):
            inputs = []
            for gname in p.groups:
                g = net.groups[gname]
                if g.graded:
                    inputs.append((const[gname][b, r0:r1].reshape(1, -1), 1, 1, g.exp))
                    continue
                if in_set.get(gname, gname) != gname:   # in its set's first group
                    continue
                if gname not in outs:          # silent source rows: zero input
                    continue
                y = outs[gname]
                if isinstance(y, PhaseOutput):
                    inputs.append((y.y.view(Tc, B, -1)[:, b], y.kh, y.kw, g.exp))
                else:
                    inputs.append((y.view(Tc, B, -1)[:, b], 1, 1, g.exp))
            part = {"v": st["v"][b, r0:r1],
                    "u": None if st["u"] is None else st["u"][b, r0:r1],
                    "s": op.S[t0 - 1, b, r0:r1] if t0 else None}
            # recorded v: this band's rows in scratch, copied into the result below
            vm = None if op.vmem is None else \
                _scratch((Tc, r1 - r0) + tuple(op.S.shape[3:]), torch.int32, "vmem")
            # every band writes its counts of every step (the batch's first sample
            # overwrites, the others add)
            pix_band = pix_all[t0:t1, r0 * W:r1 * W]
            pix, *c = self._update_numba(n, inputs, part, op.S[t0:t1, b, r0:r1], vm,
                                         rows=r1 - r0, split=False,
                                         pix=pix_band if b == 0 else None,
                                         fresh=t0 == 0)    # v is not zeroed beforehand
            if b:
                pix_band += pix.numpy()
            if vm is not None:
                op.vmem[t0:t1, b, :, r0:r1] = np.moveaxis(vm.numpy(), -1, 1)
            res += c
        rowany[n][t0:t1, r0:r1] = pix_all[t0:t1, r0 * W:r1 * W].reshape(Tc, r1 - r0, W).any(2)
        return res

    def _run_chunks(self, n, tc, spikes, pixsum, const, const_events, st, S, vm_all, counts):
        """Population ``n`` over all steps, ``tc`` steps at a time, each synapse group's
        steps as one call over the whole population. Returns the spikes per step and pixel
        (summed over the batch)."""
        net, p = self.net, self.net.pops[n]
        steps = S.shape[0]
        pix_all = []
        for t0 in range(0, steps, tc):
            t1 = min(steps, t0 + tc)
            inputs = []
            for gname in p.groups:
                g = net.groups[gname]
                self._count_events(counts, gname, t0, t1, pixsum, const_events)
                if g.graded:
                    inputs.append((*_as_input(const[gname], 1), g.exp))
                else:
                    src = spikes[g.src][t0:t1]
                    x = src.reshape((-1,) + tuple(src.shape[2:]))
                    inputs.append((*_as_input(self.kernels[gname](x, raw=True), t1 - t0),
                                   g.exp))
            vm = vm_all[t0:t1] if vm_all is not None else None
            pix, sp, sat, wr = self._update(n, inputs, st, S[t0:t1], vm)
            del inputs
            self._count(counts, n, sp, sat, wr, (t1 - t0) * st["v"].numel())
            pix_all.append(self._pix_sum(pix, tuple(S.shape[1:-1])))
        return torch.cat(pix_all)

    def _run_layers(self, q, steps, keep, vmems, counts, progress) -> dict:
        """Aligned schedule, feed-forward network: every population over all steps (a
        synapse group's steps as one batch). Populations with bands (:meth:`_band`) run as
        a wavefront of band tasks (:mod:`.wavefront`): a band starts when the source rows it
        reads are done, so up to ``WINDOW`` consecutive populations are in flight; any other
        population runs whole (:meth:`_run_chunks`), alone. A source's spikes (int8
        ``[steps, B, ...]`` channels-last) are freed after its last reader, unless ``keep``
        names it: then they are its train in the result (uint8, IR axis order, a view of
        the channels-last memory: :func:`.result.ir_train`'s layout, without a copy).
        Returns those trains."""
        net = self.net
        B = q.shape[0]
        const, const_events = self._graded(q, B)
        readers = {n: 0 for n in net.pops}
        for g in net.groups.values():
            if not g.graded:
                readers[g.src] += 1
        names = list(net.pops)
        bands = {n: self._band(n, B, steps) for n in names}       # once per run
        sizes = {n: self._buffer_bytes(n, B, steps, bands[n]) for n in names}
        if not self.buffers.keep:
            self.buffers.expect(b for n in names for b in sizes[n])
        ctx = _LayerRun(B, steps, readers, {}, {}, const, const_events, set(keep), {},
                        vmems, counts, {})
        wf = Wavefront(self._pool, self.threads)
        opened: deque = deque()
        nxt = done_steps = 0
        try:
            while opened or nxt < len(names):
                # open populations ahead (a whole one only alone)
                while nxt < len(names) and len(opened) < plan.WINDOW:
                    band = bands[names[nxt]]
                    if opened and (band is None or opened[-1].band is None):
                        break
                    need = sum(sizes[names[nxt]])
                    # beyond the next population only within WINDOW_BYTES (memory)
                    if (len(opened) >= 2
                            and need + sum(o.bytes for o in opened) > plan.WINDOW_BYTES):
                        break
                    opened.append(self._open(ctx, wf, nxt, names[nxt], band))
                    opened[-1].bytes = need
                    nxt += 1
                op = opened[0]
                self._settle_threads(wf, wait=op.band is None)
                if op.band is None:              # nothing else is open
                    pix = ctx.pixsum[op.n] = self._run_chunks(
                        op.n, self._chunk(op.n, B, steps), ctx.spikes, ctx.pixsum, const,
                        const_events, op.st, op.S, op.vm_all, counts)
                    ctx.rowany[op.n] = pix.reshape(pix.shape[0], pix.shape[1], -1) \
                        .any(-1).numpy()
                    op.left = 0
                else:
                    for key, res in wf.step():
                        o = ctx.open[key[0]]
                        if res is not None:
                            o.tot += res
                        o.left -= 1
                while opened and opened[0].left == 0:
                    self._close(ctx, opened.popleft())
                    if progress is not None:
                        while done_steps < (nxt - len(opened)) * steps // len(names):
                            progress()
                            done_steps += 1
        finally:
            wf.drain()
            self.buffers.end_run()
        return ctx.trains

    def _open(self, ctx: "_LayerRun", wf: Wavefront, index: int, n: str, band):
        """Allocate population ``n``'s state and spikes and, with ``band = (rows, tc)``, add
        its band tasks to ``wf``: task ``(n, k, j)`` is chunk ``k`` of ``tc`` steps of band
        ``j`` of ``rows`` output rows, after the same band's previous chunk and the source
        tasks whose rows and steps it reads (a source that runs whole is done by now)."""
        net, B, steps = self.net, ctx.B, ctx.steps
        p = net.pops[n]
        shp = (B,) + self._nhwc_shape(p.shape)
        # a band run zeroes each band's rows of v itself (in parallel)
        st = {"v": self.buffers.get(shp, torch.int32, zero=band is None), "u": None,
              "s": None}
        if p.has_start_state:        # runs whole (BandPlan._bandable)
            st = self._start_state(n, B, st["v"])
        S = self.buffers.get((steps,) + shp, torch.int8)
        # recorded v: a band run writes its rows into the result itself
        vm_all = torch.empty((steps,) + shp, dtype=torch.int32) \
            if n in ctx.vmems and band is None else None
        op = _OpenPop(n, band, st, S, vm_all, left=1,
                      vmem=ctx.vmems.get(n) if band is not None else None)
        if ctx.readers[n]:
            ctx.spikes[n] = S
        ctx.open[n] = op
        ctx.bands[n] = band
        if band is None:
            return op
        rows, tc = band
        C, H, W = p.shape
        if self.params[n]["fu"] != 0:
            st["u"] = self.buffers.get(shp, torch.int32, zero=True)
        op.pix = self.buffers.get((steps, H * W), torch.int32)
        ctx.pixsum[n] = op.pix.view(steps, H, W)
        ctx.rowany[n] = np.zeros((steps, H), bool)
        op.left = 0
        for k, t0 in enumerate(range(0, steps, tc)):
            t1 = min(steps, t0 + tc)
            src = {}
            for gname in p.groups:
                g = net.groups[gname]
                if not g.graded:
                    a = ctx.spikes[g.src][t0:t1]
                    src[gname] = a.reshape((-1,) + tuple(a.shape[2:]))
            for j, r0 in enumerate(range(0, H, rows)):
                r1 = min(H, r0 + rows)
                deps = [(n, k - 1, j)] if k else []
                for gname in src:
                    sb = ctx.bands[net.groups[gname].src]
                    i0, i1 = self.kernels[gname].in_rows(r0, r1)
                    if sb is None or i1 <= i0:
                        continue
                    srows, stc = sb
                    deps += [(net.groups[gname].src, ks, js)
                             for ks in range(t0 // stc, (t1 - 1) // stc + 1)
                             for js in range(i0 // srows, (i1 - 1) // srows + 1)]
                wf.add((n, k, j), (index, k, j), self._band_task, op, t0, t1, src, r0, r1,
                       ctx.rowany, ctx.const, ctx.pixsum, deps=deps)
                op.left += 1
        # the synaptic events of its groups, once its sources' counts are complete (on a
        # worker: the main thread keeps starting tasks)
        nk, nj = k + 1, j + 1
        wf.add((n, "events"), (index, nk, nj), self._events_task, ctx, n,
               deps=[(n, a, b) for a in range(nk) for b in range(nj)]
               + [(net.groups[gname].src, "events") for gname in src])
        op.left += 1
        return op

    def _close(self, ctx: "_LayerRun", op: "_OpenPop") -> None:
        """Population ``op`` is done (and every earlier one): count its events, hand its
        spikes to the result (``ctx.keep``), return its buffers and those of sources it was
        the last reader of (spikes handed over stay with the result)."""
        net, n, steps = self.net, op.n, ctx.steps
        p = net.pops[n]
        if op.band is not None:
            self._count(ctx.counts, n, *(int(v) for v in op.tot), steps * op.st["v"].numel())
        if n in ctx.keep:
            ctx.trains[n] = self._to_ir(op.S).view(np.uint8)
        if op.vm_all is not None:
            ctx.vmems[n][:] = self._to_ir(op.vm_all)
        self.buffers.put(op.st["v"])
        self.buffers.put(op.st["u"])
        del ctx.open[n]
        if not ctx.readers[n]:
            if n not in ctx.keep:
                self.buffers.put(op.S)
            self.buffers.put(ctx.pixsum.pop(n))
        for gname in p.groups:
            g = net.groups[gname]
            if not g.graded:
                ctx.readers[g.src] -= 1
                if ctx.readers[g.src] == 0:
                    S = ctx.spikes.pop(g.src, None)
                    if g.src not in ctx.keep:
                        self.buffers.put(S)
                    self.buffers.put(ctx.pixsum.pop(g.src, None))
