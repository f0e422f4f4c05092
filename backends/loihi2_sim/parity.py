"""Parity of the integer simulation against the float models (spike variant).

References: (i) the traced float model with its original GroupNorm (``ctx.graph``), (ii) the
folded float model (after GN/BN folding and lowering, before quantization). LIF names are
unchanged by lowering, so layers are matched by name. Metrics come from
:mod:`nircompile.passes.fidelity` (per-layer spike agreement, output-rate MAE, keypoint
detection agreement: matched centres, precision/recall/F1) and, per output population, a
task-level agreement (:func:`output_agreement`: top-1 of the spike counts for classifiers,
per-pixel channel argmax for multi-channel maps, identical spike counts) plus an optional
user ``readout_agreement(ref_outputs, test_outputs) -> dict`` (e.g. the detector's box and
rotation agreement, ``examples/bev_detector/agreement.py``).
:func:`deployable_parity` measures a ``nircompile.finetune.Deployable``: the simulator against
the fine-tuned fake-quantized module (what was trained) and against its float weights.
"""

from __future__ import annotations

import threading
from contextlib import nullcontext

import numpy as np

from nircompile.passes.fidelity import SpikeTally, fidelity_from, keypoint_layer, same_neurons

from .reference_run import EVALUATION, ReferenceRun, channels_last


def output_agreement(ref: dict[str, np.ndarray], test: dict[str, np.ndarray]) -> dict:
    """Task-level agreement per output population of spike trains ``[T, B, ...]``:

    * ``count_agreement``: fraction of neurons with the same spike count over T;
    * ``top1`` (flat outputs ``[T, B, N]``): fraction of samples whose most-firing neuron
      (spike count argmax, first on ties) is the same: a classifier's top-1 agreement;
    * ``argmax_agreement`` (maps ``[T, B, C, H, W]`` with C > 1): fraction of pixels,
      among those where either run spikes, with the same channel argmax of the counts
      (e.g. a rotation-bin head).
    """
    out = {}
    for name, r in ref.items():
        if name not in test:
            continue
        cr = r.sum(0, dtype=np.int32)
        ct = same_neurons(name, r, test[name]).sum(0, dtype=np.int32)
        rep = {"count_agreement": float(np.mean(cr == ct))}
        if cr.ndim == 2:
            rep["top1"] = float(np.mean(cr.argmax(1) == ct.argmax(1)))
        elif cr.ndim == 4 and cr.shape[1] > 1:
            active = (cr.sum(1) > 0) | (ct.sum(1) > 0)
            same = cr.argmax(1) == ct.argmax(1)
            rep["argmax_agreement"] = float(same[active].mean()) if active.any() else 1.0
            rep["active_pixels"] = int(active.sum())
        out[name] = rep
    return out


def _compare(graph, x, timesteps: int, sim_spikes, output_lifs, kp, device,
             readout_agreement=None) -> dict:
    """Run the float ``graph`` (:class:`.reference_run.ReferenceRun`, in this thread) and
    compare it with the simulator's spikes (:func:`compare_reference`)."""
    ref = ReferenceRun(graph, x, timesteps, device).run()
    return compare_reference(ref, sim_spikes, output_lifs, kp, readout_agreement)


def compare_reference(ref: ReferenceRun, sim_spikes, output_lifs, kp,
                      readout_agreement=None) -> dict:
    """Per-layer, keypoint and output agreement of a finished float reference run ``ref``
    against the simulator's aligned trains ``sim_spikes`` (``[T, B, ...]`` per population),
    one step at a time (the float spikes are unpacked per step: on the full-width detector
    a whole float spike history is 720 MB)."""
    cmp = StepCompare(ref, sim_spikes, output_lifs, kp, readout_agreement)
    cmp.feed()
    return cmp.result()


class StepCompare:
    """:func:`compare_reference` one reference step at a time, as the steps come: attached
    to a running :class:`.reference_run.ReferenceRun` (:meth:`attach`), each
    step is compared by whichever thread gets to it first, the reference's own thread right
    after computing it or the main thread catching up, so that a run's comparison is not
    left for the end of the command. Steps are compared in order, one thread at a time; the
    thread that compares the last step also works out the report (:meth:`result`)."""

    def __init__(self, ref: ReferenceRun, sim_spikes, output_lifs, kp=None,
                 readout_agreement=None):
        self.ref, self.sim = ref, sim_spikes
        self.names = [n for n in ref.lifs if n in sim_spikes]
        self.output_lifs = list(output_lifs)
        self.kp, self.readout_agreement = kp, readout_agreement
        self._result: dict | None = None
        self.outs = [n for n in output_lifs if n in self.names]
        self.tally = SpikeTally()
        self.ref_out: dict[str, list] = {n: [] for n in self.outs}
        self.next = 0
        self._lock = threading.Lock()

    def feed(self, wait: bool = True) -> None:
        """Compare the steps the reference has finished and no thread has compared yet.
        ``wait`` False: return at once if another thread is comparing (a step it leaves is
        compared by a later call: at the latest the one after the run has ended)."""
        if not self._lock.acquire(blocking=wait):
            return
        try:
            while self.next < self.ref.steps_done:
                t = self.next
                for n in self.names:
                    r = self.ref.spikes(n, t)
                    self.tally.add(n, r, self.sim[n][t])
                    if n in self.ref_out:
                        self.ref_out[n].append(r)
                self.next = t + 1
            if self.next == self.ref.timesteps and self._result is None:
                self._result = self._report()
        finally:
            self._lock.release()

    def attach(self) -> "StepCompare":
        """Have the reference's thread compare each step it finishes from now on; compare
        the steps it finished before in this thread."""
        self.ref.listener = self
        self.feed()
        return self

    def result(self) -> dict:
        """The report of the compared steps (after the last :meth:`feed`)."""
        with self._lock:
            return self._result if self._result is not None else self._report()

    def _report(self) -> dict:
        ref_out = {n: np.stack(v) for n, v in self.ref_out.items()}
        return _with_task(self.tally.result(), ref_out, {n: self.sim[n] for n in self.outs},
                          self.output_lifs, self.kp, self.readout_agreement)


def _with_task(per_layer, ref_out, test_out, output_lifs, kp, readout_agreement) -> dict:
    kp_pair = (ref_out[kp], test_out[kp]) if kp in ref_out else None
    rep = fidelity_from(per_layer, output_lifs, kp_pair)
    rep["outputs"] = output_agreement(ref_out, test_out)
    if readout_agreement is not None:
        rep["readout"] = readout_agreement(ref_out, test_out)
    return rep


def readout_parity(graph, x, timesteps: int, sim_values: dict[str, np.ndarray],
                   device: str = "cpu", channels_last: bool = False) -> dict:
    """Non-spiking readouts: the float ``graph``'s Output values ``[T, B, ...]`` against the
    simulator's per-step readout values (``readout_values``): :func:`readout_errors` of a
    float run of ``graph``."""
    ref = ReferenceRun(graph, x, timesteps, device, values=list(sim_values),
                       channels_last=channels_last).run()
    return readout_errors(ref.values, sim_values)


def readout_errors(ref_values: dict[str, np.ndarray], sim_values: dict[str, np.ndarray]) -> dict:
    """Per Output name in both: ``max_abs_error`` and ``rel_error`` (max |error| over max
    |float value|), ``sum_rel_error`` (the same for the readout summed over time), and
    ``argmax_agreement``: the fraction of samples whose time-summed readout has the same
    largest entry (the classification)."""
    out = {}
    for o in [o for o in ref_values if o in sim_values]:
        r = np.asarray(ref_values[o], np.float64)
        q = same_neurons(o, r, np.asarray(sim_values[o], np.float64))
        err = float(np.max(np.abs(r - q))) if r.size else 0.0
        span = float(np.max(np.abs(r))) if r.size else 0.0
        rs, qs = r.sum(0).reshape(r.shape[1], -1), q.sum(0).reshape(q.shape[1], -1)
        sspan = float(np.max(np.abs(rs))) if rs.size else 0.0
        serr = float(np.max(np.abs(rs - qs))) if rs.size else 0.0
        out[o] = {"max_abs_error": err, "rel_error": err / span if span else 0.0,
                  "sum_rel_error": serr / sspan if sspan else 0.0,
                  "argmax_agreement": float(np.mean(rs.argmax(1) == qs.argmax(1)))}
    return out


def parity_report(sim_spikes: dict[str, np.ndarray], graph, folded, x, timesteps: int,
                  output_lifs: list[str], threshold: float | None, device: str = "cpu",
                  readout_agreement=None, timer=None, runs=None, threads=None) -> dict:
    """``sim_spikes``: aligned-equivalent trains ``[T, B, ...]`` of every population.
    ``readout_agreement``: optional ``f(ref_outputs, test_outputs) -> dict`` over the output
    populations' trains (reference = the float model), reported as ``readout``.
    ``basis``: the key of ``references`` the verdict and ``agreement`` come from (what other
    modules read; ``verdict_basis`` says the same in words). ``timer``: a
    :class:`nircompile.timing.PhaseTimer` that gets one phase per reference (the wait for its
    run and the comparison). ``runs``: ``{"float_groupnorm": ReferenceRun, "float_folded":
    ...}`` started earlier on ``graph`` / ``folded`` (:meth:`ReferenceRun.start`); a
    reference without one runs here, and the dict is filled with the finished runs (their
    recorded Output values serve the readout parity). ``threads``: torch threads of a
    reference run here (default: the current count)."""
    kp = keypoint_layer(graph)
    refs = {"float_groupnorm": graph}
    if folded is not None:
        refs["float_folded"] = folded
    runs = {} if runs is None else runs
    out = {"references": {}, "output_layers": list(output_lifs), "keypoint_layer": kp}
    # the runs started earlier are compared as their steps come, by their own threads from
    # now on (the steps already done by this thread first), so that little is left to
    # compare once the last run ends
    cmps = {key: StepCompare(runs[key], sim_spikes, output_lifs, kp,
                             readout_agreement).attach()
            for key in refs if key in runs}
    for key, g in refs.items():
        with (timer.phase(f"parity vs {key}") if timer is not None else nullcontext()):
            if key in cmps:
                runs[key].join()
                cmp = cmps[key]
            else:
                run = runs[key] = ReferenceRun(g, x, timesteps, device,
                                               channels_last=channels_last(key)).run(
                                                   threads=threads)
                cmp = StepCompare(run, sim_spikes, output_lifs, kp, readout_agreement)
            cmp.feed()
            rep = cmp.result()
        rep["layers_compared"] = len(rep["per_layer"])
        rep["evaluation"] = EVALUATION[key]
        out["references"][key] = rep
    basis = "float_folded" if "float_folded" in out["references"] else "float_groupnorm"
    metric = out["references"][basis]["summary"]["mean_agreement"]
    out["basis"] = basis
    out["verdict_basis"] = f"mean per-layer spike agreement vs {basis}"
    out["agreement"] = metric
    out["threshold"] = threshold
    if threshold is None:
        out["passed"] = None
        out["verdict"] = "no --parity-threshold given"
    else:
        out["passed"] = bool(metric is not None and metric >= threshold)
        worst = out["references"][basis]["summary"].get("worst_layer")
        out["verdict"] = (f"spike agreement {metric:.4f} {'>=' if out['passed'] else '<'} "
                          f"threshold {threshold} ({basis}; worst layer {worst})")
    return out


def deployable_parity(dm, frames, readout_agreement=None, device: str = "cpu") -> dict:
    """The compiled network of a :class:`nircompile.finetune.Deployable` in the bit-exact
    simulator on ``frames`` against (i) ``module``: the fake-quantized training module
    ``dm.model`` (what was fine-tuned), (ii) ``float_folded``: its float weights (the
    compiler's folded float graph). Per-layer spike agreement, summary, keypoint and output
    agreement (and ``readout`` when ``readout_agreement`` is given) for each."""
    from .fast import FastSimulator
    from nircompile.lowered import build_network
    res = dm.compile()
    net = build_network(res.graph)
    T = dm.timesteps
    x = np.asarray(frames, np.float32)
    sim = FastSimulator(net, device=device, keep_buffers=False).run(x, T, keep_spikes=True)
    spikes = {n: sim.window(n) for n in net.pops}
    out_lifs = list(dict.fromkeys(net.outputs.values()))
    kp = keypoint_layer(res.graph)
    mod = dm.spikes(x)
    tally = SpikeTally()
    for n in mod:
        for t in range(T):
            tally.add(n, mod[n][t], spikes[n][t])
    refs = {"module": _with_task(tally.result(), {n: mod[n] for n in out_lifs},
                                 {n: spikes[n] for n in out_lifs}, out_lifs, kp,
                                 readout_agreement),
            "float_folded": _compare(res.folded_graph, x, T, spikes, out_lifs, kp, device,
                                     readout_agreement)}
    for r in refs.values():
        r["layers_compared"] = len(r["per_layer"])
    return {"references": refs, "frames": int(len(x)), "timesteps": T,
            "output_layers": out_lifs, "keypoint_layer": kp,
            "approximations": dm.report.get("approximations", [])}
