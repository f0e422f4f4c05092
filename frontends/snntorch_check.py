"""The traced graph against the model's own forward, before anything is deployed.

Tracing reads a model's Python forward as a graph. A form it read wrongly would deploy a
network that computes something else, and every report would describe that other network:
an accepted-but-wrong result. So every run from an ``nn.Module`` first runs both on the run's
first input frame for the first :data:`CHECK_STEPS` timesteps (a loop model: its forward's
loop, compared on those steps):

* the model itself, from reset, with forward hooks on its snnTorch neuron modules;
* the traced graph in the float executor (:func:`nircompile.executor.run_float`).

Compared bit for bit: every graph output against the forward's return value in the same
order (where the counts and sizes match), and every neuron layer's spikes against its
module's (where the module is called once per step and returns 0/1 spikes). A difference is
a tracing defect: the run is refused in one line naming the layer and step, unless the
frontend already noted that the float graph computes in another float order or precision
than the model (report ``model.warnings`` "float reference: ..."), where it is a warning.

Report ``model.trace_check``: ``steps``, ``outputs`` and ``populations`` compared, and
``result``: ``"equal"`` or what differed (or why nothing could be compared).
"""

from __future__ import annotations

import warnings

import numpy as np
import snntorch as snn
import torch

from nircompile.errors import UserError

from .snntorch_fx import _uncompiled

#: timesteps compared (a tracing defect shows in the first step, a state defect in the second)
CHECK_STEPS = 2


class TraceMismatch(UserError):
    """The traced graph computes something else than the model's forward."""


def steps_compared(graph, timesteps: int) -> int:
    """The timesteps :func:`check_against_module` compares for ``graph`` run ``timesteps``
    steps: :data:`CHECK_STEPS`, fewer where the run or the model's own loop is shorter."""
    loop = graph.meta.get("time_loop") or {}
    return min(CHECK_STEPS, int(timesteps), int(loop.get("steps") or timesteps))


def check_against_module(loaded, frame: np.ndarray, timesteps: int, graph_run=None) -> dict:
    """Compare ``loaded.graph`` with ``loaded.module`` on ``frame`` (``[1, *model input
    shape]``, float32); returns the report section, records it in ``loaded.source``
    (``trace_check``) and raises :class:`TraceMismatch` on a difference (see module
    docstring). ``graph_run``: as for :meth:`PendingCheck.finish`."""
    return start_check(loaded, frame, timesteps).finish(graph_run)


def start_check(loaded, frame: np.ndarray, timesteps: int) -> "PendingCheck":
    """The first half of :func:`check_against_module`: run the model's own forward now;
    :meth:`PendingCheck.finish` compares the traced graph with it later (a driver finishes
    the check once a float reference run it started anyway has done those steps, and
    before anything is written)."""
    graph, model = loaded.graph, _uncompiled(loaded.module)
    loop = graph.meta.get("time_loop") or {}
    steps = steps_compared(graph, timesteps)
    lifs = [n for n in graph.lif_names() if graph.node(n).op == "LIF"]
    pending = PendingCheck(loaded, frame, steps)
    try:
        pending.ref_out, pending.ref_spk = _module_run(model, frame, steps, loop, lifs)
    except _ForwardFailed as exc:
        pending.section = _record(loaded, {
            "steps": 0, "result": f"not compared: the model's forward raised "
                                  f"{type(exc.__cause__).__name__} on the input frame"})
    return pending


class PendingCheck:
    """A trace check whose model forward has run (:func:`start_check`); :meth:`finish`
    runs or reads the traced graph's steps and compares."""

    def __init__(self, loaded, frame: np.ndarray, steps: int):
        self.loaded, self.frame, self.steps = loaded, frame, steps
        self.ref_out: list = []
        self.ref_spk: dict = {}
        #: the report section once finished (or when there was nothing to compare)
        self.section: dict | None = None
        self.error: TraceMismatch | None = None

    def finish(self, graph_run=None) -> dict:
        """Compare; returns the report section, records it in ``loaded.source``
        (``trace_check``) and raises :class:`TraceMismatch` on a difference.
        ``graph_run``: ``steps -> FloatRun | None``, the traced graph's float run on this
        frame from elsewhere (a target's reference run that runs it anyway); None, or a
        None result, runs it here (:func:`nircompile.executor.run_float`)."""
        if self.error is not None:
            raise self.error
        if self.section is not None:
            return self.section
        from nircompile.executor import frames_view, run_float
        loaded, steps = self.loaded, self.steps
        graph, ref_out, ref_spk = loaded.graph, self.ref_out, self.ref_spk
        got = graph_run(steps) if graph_run is not None else None
        shared = got is not None
        if got is None:
            (inp,) = graph.input_names()
            gframe = frames_view(np.ascontiguousarray(self.frame, np.float32),
                                 tuple(graph.node(inp).shape))
            got = run_float(graph, gframe, steps)
        gouts = [got.outputs[n] for n in graph.output_names()]
        problems, n_out, n_pop = [], 0, 0
        if len(gouts) == len(ref_out) and all(r is not None and g.size == r.size
                                              for g, r in zip(gouts, ref_out)):
            for name, g, r in zip(graph.output_names(), gouts, ref_out):
                n_out += 1
                if (t := _first_difference(g.reshape(r.shape), r)) is not None:
                    problems.append(f"output {name} at step {t + 1}")
        for name, r in ref_spk.items():
            g = got.spikes.get(name)
            if g is None or g.size != r.size:
                continue
            n_pop += 1
            if (t := _first_difference(g.reshape(r.shape), r)) is not None:
                problems.append(f"the spikes of {name} at step {t + 1}")
        section = {"steps": steps, "outputs": n_out, "populations": n_pop,
                   "graph_run": ("the target's float reference run of the traced graph"
                                 if shared else "its own"),
                   "result": "equal" if not problems else "differs: " + "; ".join(problems)}
        if n_out + n_pop == 0:
            section["result"] = "not compared: no output or neuron layer matched one to one"
        self.section = _record(loaded, section)
        self.ref_out, self.ref_spk = [], {}
        if problems:
            notes = [w for w in loaded.source.get("warnings", [])
                     if w.startswith("float reference")]
            if notes:
                loaded.source.setdefault("warnings", []).append(
                    f"the float graph differs from the model's own forward ({problems[0]}), "
                    "as its float reference note says")
            else:
                self.error = TraceMismatch(
                    f"the traced graph does not compute what the model's forward computes: "
                    f"{problems[0]} differs on the input frame (of {steps} steps compared), "
                    "so nircompile read a form of this model wrongly and deploys nothing; "
                    "please report it with the model, and rewrite that part of the forward "
                    "in a plainer form meanwhile")
                raise self.error
        return section


def _record(loaded, section: dict) -> dict:
    loaded.source["trace_check"] = section
    if section["result"].startswith("not compared"):
        loaded.source.setdefault("warnings", []).append(
            f"the trace was not checked against the model's own forward "
            f"({section['result'][len('not compared: '):]})")
    return section


def _first_difference(a: np.ndarray, b: np.ndarray) -> int | None:
    """First step (axis 0) where ``a`` and ``b`` differ bit for bit (NaN equals NaN)."""
    for t in range(a.shape[0]):
        if not np.array_equal(a[t], b[t], equal_nan=True):
            return t
    return None


def _module_run(model, frame, steps: int, loop: dict, lifs: list[str]):
    """``(outputs, spikes)`` of ``model``'s own forward from reset: outputs as ``[steps, B,
    ...]`` arrays in return order; spikes ``[steps, B, ...]`` of each neuron module in
    ``lifs`` called once per step with 0/1 outputs."""
    dtype = next((p.dtype for p in model.parameters()), torch.float32)
    x = torch.as_tensor(np.asarray(frame, np.float32)).to(dtype)
    named = dict(model.named_modules())
    calls: dict[str, list] = {n: [] for n in lifs
                              if isinstance(named.get(n), snn.SpikingNeuron)}
    hooks = []
    for n in calls:
        def hook(mod, inp, out, n=n):
            spk = out[0] if isinstance(out, tuple) else out
            if isinstance(spk, torch.Tensor):
                calls[n].append(_binary(spk.detach()))
        hooks.append(named[n].register_forward_hook(hook))
    was = model.training
    model.eval()
    step = getattr(model, "step", None)
    fn = step if callable(step) else model
    try:
        _reset(model)
        # the forward's own warnings were reported when it was traced: not twice
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if loop:
                # a loop over the input's own time axis runs as many steps as it is given
                n = int(loop.get("steps") or steps)
                index = loop.get("time_index") if loop.get("time_major") else None
                xin = x if index is None else torch.stack([x] * n, dim=_time_axis(index))
                outs = [None if (a := _steps_first(o, n, int(x.shape[0]))) is None
                        else a[:steps] for o in _values(_call(fn, xin))]
            else:
                per = [_values(_call(fn, x)) for _ in range(steps)]
                outs = [None if any(s[k] is None or s[k].shape != per[0][k].shape
                                    for s in per) else np.stack([s[k] for s in per])
                        for k in range(len(per[0]))]
    finally:
        for h in hooks:
            h.remove()
        _reset(model)
        model.train(was)
    want = int(loop.get("steps") or steps) if loop else steps
    spikes = {}
    for n, v in calls.items():
        if len(v) == want and all(a is not None for a in v[:steps]):
            spikes[n] = np.stack(v[:steps])
    return outs, spikes


def _binary(spk: torch.Tensor) -> np.ndarray | None:
    """A neuron module's output as uint8 when every value is exactly 0 or 1 (then equal to
    the float values bit for bit, -0.0 as 0), else None (not compared as spikes). A quarter
    of the float copy's bytes: the full-width detector's 55 M neurons per step."""
    u8 = spk.to(torch.uint8)
    if u8.numel() and (int(u8.max()) > 1 or not bool((u8 == spk).all())):
        return None
    return u8.cpu().numpy()


def _time_axis(index: str) -> int:
    """The input's time axis of a loop that reads ``index`` (``"x[step]"``: 0,
    ``"x[:, step]"``: 1, ``"x[:, :, step]"``: 2, ``"x[..., step]"``: -1)."""
    return -1 if "..." in index else index.count(":")


class _ForwardFailed(Exception):
    """The model's own forward raised (``__cause__``) on the check's input."""


def _call(fn, x):
    try:
        return fn(x)
    except Exception as exc:   # noqa: BLE001  (the user's forward may raise anything)
        raise _ForwardFailed() from exc


def _values(out) -> list:
    """A forward's return value as arrays, in return order (None where not a tensor)."""
    return [o.detach().float().cpu().numpy().copy() if isinstance(o, torch.Tensor) else None
            for o in (out if isinstance(out, tuple) else (out,))]


def _steps_first(o, n: int, batch: int):
    """A loop forward's stacked output (a tensor, or the array :func:`_values` made of it) as
    ``[n, B, ...]`` (stacked on dim 0 or, batch-first, dim 1), else None (not comparable
    step by step)."""
    if o is None:
        return None
    a = o.detach().float().cpu().numpy() if isinstance(o, torch.Tensor) else np.asarray(o)
    if a.ndim >= 2 and a.shape[0] == n and a.shape[1] == batch:
        return a
    if a.ndim >= 2 and a.shape[0] == batch and a.shape[1] == n:
        return np.swapaxes(a, 0, 1)
    return None


def _reset(model) -> None:
    for m in model.modules():
        if isinstance(m, snn.SpikingNeuron):
            m.reset_mem()
