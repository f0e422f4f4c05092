"""Fast simulator (torch), equal to :mod:`.reference` bit for bit.

Layout: populations are kept channels-last (``[B, H, W, C]``, ``[B, N]`` for 1-D), spikes
as int8, ``v`` (and ``u`` unless ``du = 4095``, where ``u[t] = wrap24(a[t] << 6)`` carries
nothing over) as int32. Only the current spikes (and, pipelined, the few past steps a
delayed group still needs) are kept. A recurrent group reads its population's spikes of the
previous step from the same history. Populations with a neuron variant the numba kernels do not
implement (bias into ``u``, immediate or refractory reset, per-channel ``du``/``dv``) run the
int64 torch neuron update.

Every synapse group's output before its exponent is an integer sum ``sum_i w_i s_i``
computed exactly by one of the methods of :mod:`.synapse` (why each is exact is stated
there); the exponent shift, the wrap of ``u``, decays and the clamp are integer operations
with the network's bit widths (:mod:`.neuron`).

The engine by responsibility:

* :mod:`.synapse`: a synapse group's exact methods, bands of rows, merged concatenations;
* :mod:`.methods`: which method each group uses (checked bit for bit, timed where it matters);
* :mod:`.neuron`: the neuron update of a population over a chunk of steps;
* :mod:`.bands`: chunk and band sizes of the layer-at-a-time run;
* :mod:`.layers`: the layer-at-a-time run (band tasks on a :mod:`.wavefront`);
* :mod:`.steps`: the step-by-step run;
* :mod:`.buffers`: the buffer pool and per-thread scratch buffers;
* :mod:`.events`: synaptic event and spike counts;
* this module: :class:`FastSimulator` (build, threads, :meth:`FastSimulator.run`).

Order: the aligned schedule of a feed-forward network runs population by population over
all steps, a spatial population band of output rows by band: the bands run as a wavefront
on the simulator's thread pool, each as soon as the source rows it reads are done (see
:meth:`.layers.LayerRun._run_layers`); recurrent networks and the
pipelined schedule run step by step. Other savings: the graded first layer sees the same
frame at every step and is computed once; step by step, a group whose source emitted no
spike is skipped (its output is zero); ``auto`` picks the faster exact method per group by
timing both on a realistic spike map.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

from nircompile.intsem import encode_input
from nircompile.lowered import Network

from . import lif_kernel
from .bands import BandPlan
from .buffers import BufferPool
from .events import EventCounts, fanout  # noqa: F401  (re-exported)
from .layers import LayerRun
from .methods import ChoiceCache, choose_methods, default_cache_path
from .neuron import NEURON_KERNELS, NeuronUpdate
from .result import SimResult, ir_train
from .schedule import lags
from .steps import StepRun
from .synapse import _HAS_QCONV, F32_EXACT, GroupKernel, concat_kernel  # noqa: F401
from .threads import ThreadChooser


def _one_omp_thread() -> None:
    """Pool-thread initializer: this thread's OpenMP (and torch intra-op) thread count is 1.
    (``torch.set_num_threads`` sets the calling thread's OpenMP count; the run restores the
    caller's setting when it ends.)"""
    torch.set_num_threads(1)


class FastSimulator(NeuronUpdate, BandPlan, LayerRun, StepRun, EventCounts):
    """Build once per network (kernels, method choice), then :meth:`run` per frame batch.

    ``neuron_kernel``: ``auto``/``numba`` (the compiled update of :mod:`.lif_kernel`; the
    torch ops when numba is missing) or ``torch`` (int64 torch ops, also used on CUDA). The
    kernel used is :attr:`neuron_kernel`; a CPU run on the torch ops adds a line to
    :attr:`warnings` (the target puts it into the report). ``threads``: threads of the
    synapse and neuron kernels; default: torch's count, but at most the cores idle when a run
    starts (:mod:`.threads`; :attr:`threads` is the last run's count). ``layered=False`` runs the aligned
    schedule step by step even where it could run layer by layer (same results).
    ``keep_buffers``: keep the layer-at-a-time run's buffers for the next run (faster repeated
    runs); False for a simulator that runs once (less memory beside the results).
    ``method_cache``: where timed method choices are kept between builds (True: the
    per-user cache directory, :func:`.methods.default_cache_path`; a path: that file;
    False: none, every build times its methods)."""

    def __init__(self, net: Network, device: str = "cpu", method: str = "auto",
                 measure: bool | None = None, neuron_kernel: str = "auto",
                 threads: int | None = None, layered: bool = True, keep_buffers: bool = True,
                 method_cache: bool | str = True):
        self.net, self.device = net, torch.device(device)
        self.layered = layered
        self.kernels = {n: GroupKernel(g, net.encoding_bits, self.device, method)
                        for n, g in net.groups.items()}
        if neuron_kernel not in NEURON_KERNELS:
            raise ValueError(f"neuron_kernel must be one of {NEURON_KERNELS}, got "
                             f"{neuron_kernel!r}")
        self.warnings: list[str] = []
        if self.device.type != "cpu":
            self.neuron_kernel = "torch"
        elif neuron_kernel != "torch" and lif_kernel.available():
            self.neuron_kernel = "numba"
        else:
            self.neuron_kernel = "torch"
            why = ("forced (neuron_kernel='torch')" if neuron_kernel == "torch"
                   else "numba is not installed (pip install numba)")
            self.warnings.append(f"loihi2-sim: the neuron update runs as int64 torch ops, "
                                 f"{why}; results are identical, the simulation is several "
                                 "times slower")
        self.fixed_threads = threads
        self.threads = threads or torch.get_num_threads()
        self._pool, self._pool_threads = None, 0
        self._chooser = ThreadChooser()
        self.buffers = BufferPool(keep_buffers)
        self.bits = bits = net.bits
        self.wid = lif_kernel.widths(bits)
        self._neuron_params()

        if measure is None:
            measure = method == "auto"
        path = (default_cache_path() if method_cache is True
                else Path(method_cache) if method_cache else None)
        choose_methods(self, method, measure, ChoiceCache(path) if path else None)

    def release(self) -> None:
        """Free the buffers and threads kept for the next run (:class:`BufferPool`, the
        thread pool and its threads' scratch buffers)."""
        self.buffers.free.clear()
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.shutdown(wait=False)

    @staticmethod
    def _nhwc_shape(shape):
        return (shape[1], shape[2], shape[0]) if len(shape) == 3 else tuple(shape)

    @staticmethod
    def _to_ir(a: torch.Tensor) -> np.ndarray:
        """channels-last ``[..., B, H, W, C]`` -> IR layout ``[..., B, C, H, W]`` numpy."""
        if a.dim() >= 4 and a.dim() - 4 in (0, 1):
            a = a.movedim(-1, -3)
        return a.cpu().numpy()

    def feedforward(self) -> bool:
        """Whether every synapse group reads the graded input or an earlier population (no
        recurrent group): then the aligned schedule runs layer by layer over all steps."""
        order = {n: i for i, n in enumerate(self.net.pops)}
        return all(g.graded or (g.src in order and order[g.src] < order.get(g.target, -1))
                   for g in self.net.groups.values())

    def _parallel(self, fn, items) -> list:
        """``[fn(*item) for item in items]``, on the simulator's thread pool when it has more
        than one thread (the kernels release the GIL) and there is more than one item."""
        if self._pool is None or len(items) < 2:
            return [fn(*it) for it in items]
        return list(self._pool.map(lambda it: fn(*it), items))

    def _graded(self, q, B):
        """The graded groups' outputs (the same frame every step) and events per step."""
        qt = torch.as_tensor(q, dtype=torch.float64)
        if qt.dim() == 4:
            qt = qt.permute(0, 2, 3, 1)
        qt = qt.contiguous().to(self.device)
        in_pix_sum = (qt != 0).sum(-1, dtype=torch.int32).sum(0).cpu()
        const, const_events = {}, {}
        for gname, g in self.net.groups.items():
            if g.graded:
                k = self.kernels[gname]
                const[gname] = k(qt, "f64" if k.bound >= F32_EXACT else "f32", raw=True)
                const_events[gname] = k.events(in_pix_sum)
        return const, const_events

    # -- run ----------------------------------------------------------------------------------
    @torch.no_grad()
    def run(self, x, timesteps: int, schedule: str = "aligned", keep_spikes=True,
            record_vmem=None, progress=None, max_threads: int | None = None) -> SimResult:
        """Simulate frames ``x`` ``[B, *input_shape]``. ``keep_spikes``: True (all
        populations), False/None (Output populations only) or a list of names;
        ``record_vmem``: True or a list of populations whose pre-reset ``v`` to return.
        ``max_threads``: at most this many threads for this run (other threads of this
        process use the other cores meanwhile; default: no limit beyond the usual choice).

        The aligned schedule of a feed-forward network runs layer by layer (each population
        over all steps, a synapse group's steps as one batch); otherwise step by step."""
        net = self.net
        if not self.fixed_threads:
            self._chooser.start()        # the load is measured while the run sets up
        lag, latency, depth, steps = lags(net, schedule, timesteps)
        q = encode_input(x, net.encoding_bits, scale=net.input_scale, signed=net.input_signed)
        B = q.shape[0]
        names = list(net.pops)
        out_lifs = set(net.outputs.values())
        keep = set(names) if keep_spikes is True else set(keep_spikes or []) | out_lifs
        rec = set(names) if record_vmem is True else set(record_vmem or [])
        counts = {"pops": {n: {"spikes": 0, "saturations": 0, "wraps": 0, "neuron_steps": 0}
                           for n in names},
                  "groups": {g: {"events": 0, "steps_active": 0} for g in net.groups}}
        vmems = {n: np.zeros((steps, B) + tuple(net.pops[n].shape), np.int32) for n in rec}
        old_torch = torch.get_num_threads()
        want = self.fixed_threads or old_torch
        top = self._top_threads = max(1, min(want, max_threads or want))
        layered = schedule == "aligned" and self.layered and self.feedforward()
        # the layer-at-a-time run does not wait for the load sample: it starts on the
        # previous choice (or the default) and settles when the sample is complete
        # (_settle_threads); the step-by-step run's parallel regions wait for it
        self._deciding = False
        if self.fixed_threads:
            self.threads = top
        elif layered:
            got = self._chooser.poll(top)
            self._deciding = got is None
            self.threads = min(got or self._chooser.provisional(top), top)
        else:
            self.threads = self._chooser.choose(top)
        if self.threads != old_torch:
            torch.set_num_threads(self.threads)
        # each pool thread runs its oneDNN calls on one thread: oneDNN (OpenMP) reads the
        # calling thread's own OpenMP thread count, which is the core count in a new thread.
        # The pool (as many threads as the run may use) is kept for the next run with the
        # same count (its threads keep their scratch buffers)
        if self._pool is not None and self._pool_threads != top:
            self._pool.shutdown()
            self._pool = None
        if self._pool is None and top > 1:
            self._pool = ThreadPoolExecutor(top, initializer=_one_omp_thread)
            self._pool_threads = top
        try:
            if layered:     # each kept population's own spikes, handed over
                trains = self._run_layers(q, steps, keep, vmems, counts, progress)
            else:
                trains = {n: ir_train(steps, B, tuple(net.pops[n].shape)) for n in keep}
                self._run_steps(q, schedule, lag, steps, trains, vmems, counts, progress)
        finally:
            if torch.get_num_threads() != old_torch:
                torch.set_num_threads(old_torch)
        res = SimResult(schedule=schedule, steps=steps, timesteps=timesteps, latency=latency,
                        depth=depth, engine="fast", output_lif=dict(net.outputs),
                        methods={n: k.method for n, k in self.kernels.items()})
        res.spikes = trains
        res.vmem = vmems
        res.outputs = {o: net.as_output(o, res.spikes[l]) for o, l in net.outputs.items()}
        res.counts = counts
        return res
