"""Float reference runs that record what parity compares, on a thread of their own.

A :class:`ReferenceRun` runs a float graph (:class:`nircompile.executor.FloatExecutor`) on
the run's frame for ``T`` steps and keeps, per step,

* every LIF's spikes, bit-packed (``numpy.packbits`` of the ``[B, ...]`` 0/1 map in its
  memory order, channels-last in a channels-last run: one bit per neuron; 90 MB for the full-width detector's 55.4 M neurons over 13 steps,
  against 720 MB unpacked);
* the float32 value of every Output whose source is not a spiking population (readouts,
  membrane outputs), for the readout parity.

:meth:`ReferenceRun.start` runs it on a daemon thread with one torch (OpenMP) thread of its
own, so that it uses a core the rest of the run leaves idle (the calibration passes run on
one thread) and never joins an OpenMP team with the main thread. The target starts the run of
the traced graph before the pass pipeline and the run of the folded graph before the
simulation (with room in memory for three runs; else after it), and compares both with the
simulator once the simulation is done: the same figures as running the references one after
the other, on the cores the run had. While the main thread works, the runs share the core
it leaves by :class:`StepSlots`, a step at a time.
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time

import numpy as np
import torch

from nircompile.executor import FloatExecutor, FloatRun, as_batch, step_inputs
from nircompile.passes.fidelity import memory_order
from nircompile.ir import LIF, MembraneOutput, Readout


def _spiking(node) -> bool:
    return isinstance(node, LIF) and not isinstance(node, Readout)


class ReferenceRun:
    """One float run of ``graph`` on frames ``x`` (``[B, ...]``) for ``timesteps`` steps.

    After :meth:`run` (or :meth:`join` of a started run): :meth:`spikes` ``(name, t)`` is a
    LIF's ``[B, ...]`` uint8 spikes of step ``t``; :attr:`values` maps an Output name to its
    ``[T, B, ...]`` float32 values: the Outputs named in ``values``, by default those of
    non-spiking sources and membrane outputs."""

    def __init__(self, graph, x, timesteps: int, device: str = "cpu",
                 values: list[str] | None = None, channels_last: bool = False,
                 early: int = 0):
        self.graph, self.timesteps, self.device = graph, int(timesteps), device
        #: steps for which every Output's value is kept too (:meth:`first_steps`)
        self.early = min(int(early), self.timesteps)
        self.early_values: dict[str, list[np.ndarray]] = {o: [] for o in graph.output_names()}
        self._progress = threading.Condition()
        self.channels_last = bool(channels_last)
        (inp,) = [graph.node(n) for n in graph.input_names()]
        self.x = as_batch(x, inp.shape)
        self.lifs = [n for n in graph.lif_names()]
        self.shapes: dict[str, tuple] = {}
        #: per LIF, the axis order its spikes are packed in (their memory order)
        self.orders: dict[str, tuple] = {}
        self.packed: dict[str, list[np.ndarray]] = {n: [] for n in self.lifs}
        outs = graph.output_names()
        self.value_names = ([o for o in outs if o in values] if values is not None else
                            [o for o in outs if isinstance(graph.node(o), MembraneOutput)
                             or not _spiking(graph.node(graph.inputs(o)[0]))])
        self.values: dict[str, np.ndarray] = {}
        self.error: BaseException | None = None
        self.seconds = 0.0
        #: steps whose spikes are recorded (the ones :meth:`spikes` may be asked for)
        self.steps_done = 0
        #: an object whose ``feed(wait=False)`` this run calls after each step, from its
        #: own thread (:class:`.parity.StepCompare`)
        self.listener = None
        self._cancel = threading.Event()
        self._finished = False
        self._thread: threading.Thread | None = None
        self._slots: StepSlots | None = None

    # running -------------------------------------------------------------------------------
    def run(self, threads=None, slots: "StepSlots | None" = None) -> "ReferenceRun":
        """Run in this thread. ``threads``: torch threads for the run, an int or a function
        asked before each step (the count follows the cores the rest of the run leaves
        free); the thread's previous count is restored after. ``slots``: each step waits
        for a core from them (:class:`StepSlots`)."""
        t0 = time.perf_counter()
        old = torch.get_num_threads()
        try:
            ex = FloatExecutor(self.graph, self.device, spikes_uint8=True,
                               channels_last=self.channels_last)
            xt = self.x.to(ex.device)
            frame = step_inputs(self.graph, xt, self.timesteps)
            keep = set(self.lifs) | set(self.value_names)
            vals_t = {o: [] for o in self.value_names}
            for t in range(self.timesteps):
                with (slots.step(self._cancel) if slots is not None
                      else contextlib.nullcontext()):
                    if self._cancel.is_set():
                        return self
                    n = threads() if callable(threads) else threads
                    if n and n != torch.get_num_threads():
                        torch.set_num_threads(n)
                    vals = ex.step(frame(t), keep=keep if self.steps_done >= self.early
                                   else keep | set(self.early_values))
                    for name in self.lifs:    # the uint8 spikes the fused update wrote
                        u8 = ex.spikes_u8.get(name)
                        s = (vals[name].to(torch.uint8) if u8 is None else u8).cpu().numpy()
                        order = memory_order(s) or tuple(range(s.ndim))
                        self.shapes[name], self.orders[name] = s.shape, order
                        self.packed[name].append(np.packbits(s.transpose(order).reshape(-1)))
                    s = None   # no numpy view keeps a spike buffer from being reused
                    if self.steps_done < self.early:
                        for o, kept in self.early_values.items():
                            kept.append(vals[o].cpu().numpy().copy())
                    for o in self.value_names:
                        vals_t[o].append(vals[o].cpu().numpy().astype(np.float32,
                                                                      copy=False))
                    del vals
                with self._progress:
                    self.steps_done += 1
                    self._progress.notify_all()
                listener = self.listener
                if listener is not None:       # compare the step now, unless another
                    listener.feed(wait=False)  # thread is comparing (it takes this one)
            self.values = {o: np.stack(v) for o, v in vals_t.items()}
        finally:
            if torch.get_num_threads() != old:
                torch.set_num_threads(old)
            self.seconds = time.perf_counter() - t0
            with self._progress:
                self._finished = True
                self._progress.notify_all()
        return self

    def start(self, threads=None, slots: "StepSlots | None" = None) -> "ReferenceRun":
        """Run on a daemon thread (``threads`` and ``slots`` as for :meth:`run`; default
        one torch thread); :meth:`join` waits for it."""
        self._slots = slots

        def body():
            try:
                self.run(threads=threads or 1, slots=slots)
            except BaseException as e:   # handed to the joining thread, raised there
                self.error = e
        self._thread = threading.Thread(target=body, name="nircompile-reference",
                                        daemon=True)
        self._thread.start()
        return self

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self) -> "ReferenceRun":
        """Wait for a started run; re-raise what it raised."""
        if self._thread is not None:
            self._thread.join()
        if self.error is not None:
            raise self.error
        return self

    def cancel(self) -> None:
        """Stop a started run after its current step and wait for it (the run failed)."""
        self._cancel.set()
        if self._slots is not None:
            self._slots.wake()          # a step waiting for a core sees the cancel
        if self._thread is not None:
            self._thread.join()

    # reading -------------------------------------------------------------------------------
    def first_steps(self, n: int) -> FloatRun | None:
        """The first ``n`` steps as :func:`nircompile.executor.run_float` returns them (every
        LIF's uint8 spikes, every Output's values, ``[n, B, ...]``), waiting for a
        started run to reach step ``n``; None where this run keeps fewer early steps or
        stops (fails, is cancelled) before."""
        if n > self.early:
            return None
        with self._progress:
            self._progress.wait_for(lambda: self.steps_done >= n or self._finished)
        if self.steps_done < n:
            return None
        run = FloatRun()
        run.spikes = {name: np.stack([self.spikes(name, t) for t in range(n)])
                      for name in self.lifs}
        run.outputs = {o: np.stack(v[:n]) for o, v in self.early_values.items()}
        return run

    def spikes(self, name: str, t: int) -> np.ndarray:
        shape, order = self.shapes[name], self.orders[name]
        n = int(np.prod(shape))
        a = np.unpackbits(self.packed[name][t], count=n).reshape([shape[i] for i in order])
        return a.transpose(np.argsort(order))


#: how each parity reference evaluates its float graph (``report.json`` ``parity.references
#: [key].evaluation``). The traced graph is the user's model: NCHW, bit for bit snnTorch's
#: forward. The folded graph is no model snnTorch has (GroupNorm folded by calibration): it
#: runs channels-last, about a quarter faster (:class:`nircompile.executor.FloatExecutor`).
EVALUATION = {
    "float_groupnorm": "float32, NCHW convolutions: bit for bit snnTorch's forward of the model",
    "float_folded": "float32, channels-last convolutions (the same float32 values summed in "
                    "oneDNN's NHWC order; a membrane within rounding of its threshold may "
                    "spike differently than in an NCHW run)",
}


def channels_last(key: str) -> bool:
    """Whether parity reference ``key`` runs channels-last (see :data:`EVALUATION`)."""
    return key == "float_folded"


def usable_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


class StepSlots:
    """Cores for the reference runs, lent one step at a time in the order the steps ask
    (two runs sharing one core take turns step by step instead of being time-sliced by
    the operating system: three compute threads on two cores made the full-width
    simulation beside them take 11.7-14.7 s instead of 7, on a 2-core AMD EPYC).
    ``capacity``: a function giving the cores lent now; call :meth:`wake` when it grows."""

    def __init__(self, capacity):
        self._capacity = capacity
        self._cv = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._busy = 0

    @contextlib.contextmanager
    def step(self, cancel: threading.Event | None = None):
        """Hold a core for one step (or give up waiting once ``cancel`` is set)."""
        me = object()
        with self._cv:
            self._queue.append(me)
            self._cv.wait_for(lambda: (cancel is not None and cancel.is_set()) or (
                self._queue[0] is me and self._busy < max(1, self._capacity())))
            self._queue.remove(me)
            self._busy += 1
            self._cv.notify_all()
        try:
            yield
        finally:
            with self._cv:
                self._busy -= 1
                self._cv.notify_all()

    def wake(self) -> None:
        with self._cv:
            self._cv.notify_all()


class ParityRuns:
    """The float reference runs of one loihi2-sim run, by parity key (``float_groupnorm``,
    ``float_folded``), each started on its own thread as soon as its graph exists; the
    target's ``start`` handle (:meth:`close` stops what still runs when the run ends).
    Background runs are used on CPU with at least two usable cores and room in memory for
    two runs at once (``graph``: the traced graph the estimate is made for; ``max_memory``:
    the run's ``--max-memory``, default what is available); otherwise parity runs each
    reference itself, after the simulation."""

    def __init__(self, x, timesteps: int, device: str = "cpu", graph=None,
                 max_memory=None, check_steps: int = 0):
        self.x, self.timesteps, self.device = x, int(timesteps), device
        #: early steps the traced graph's run keeps for the trace check (one input frame:
        #: a batch of frames is another computation than the check's single frame)
        self.check_steps = int(check_steps) if int(np.shape(x)[0]) == 1 else 0
        self.enabled = device == "cpu" and usable_cores() >= 2
        #: whether both references may run beside the simulation (three runs in memory)
        self.both_beside = False
        if self.enabled and graph is not None:
            # a reference run beside the simulation holds both at once: only with room for
            # two runs' estimated peaks (nircompile.resources.graph_bytes) under the limit;
            # the second reference joins them early with room for three
            from nircompile.resources import graph_bytes, memory_limit
            one = graph_bytes(graph, int(np.shape(x)[0]), self.timesteps)
            limit = memory_limit(max_memory)
            self.enabled = 2 * one <= limit
            self.both_beside = 3 * one <= limit
        self.runs: dict[str, ReferenceRun] = {}
        self._main_waits = False
        self.slots = StepSlots(self.lent)

    @property
    def main_waits(self) -> bool:
        """Whether the main thread only waits for the runs now (parity), leaving its core
        to them."""
        return self._main_waits

    @main_waits.setter
    def main_waits(self, value: bool) -> None:
        self._main_waits = bool(value)
        self.slots.wake()

    def start(self, key: str, graph) -> None:
        if self.enabled and graph is not None and key not in self.runs:
            self.runs[key] = ReferenceRun(
                graph, self.x, self.timesteps, self.device, channels_last=channels_last(key),
                early=self.check_steps if key == "float_groupnorm" else 0).start(
                    self.share, self.slots)

    def traced_steps(self, n: int):
        """The traced graph's first ``n`` steps from its reference run (``float_groupnorm``),
        when it keeps them (:class:`nircompile.target_contract.StartedWork`); else None."""
        run = self.runs.get("float_groupnorm")
        return None if run is None else run.first_steps(n)

    def lent(self) -> int:
        """Cores the reference runs may use now: all but the main thread's (all of them
        while it only waits), at least 1."""
        return max(1, usable_cores() - (0 if self.main_waits else 1))

    def share(self) -> int:
        """Torch threads for each active run's next step: the lent cores divided among the
        active runs, at least 1."""
        return max(1, self.lent() // max(1, self.active()))

    def active(self) -> int:
        """Reference runs still running on their threads."""
        return sum(1 for r in self.runs.values() if r.running)

    def free_cores(self) -> int:
        """Cores the rest of the run may use now: the usable ones less those the active
        runs hold (at least 1)."""
        return max(1, usable_cores() - min(self.active(), self.lent()))

    def close(self) -> None:
        for r in self.runs.values():
            if r.running:
                r.cancel()
